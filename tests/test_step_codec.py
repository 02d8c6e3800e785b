"""The step codec (service/wire/step_codec.py) on valid and broken bodies of the toy and Franka
bundles, as msgpack and as JSON: the same outcome in both (the same arrays, or the same status,
code and field), the common step taken by msgspec's pass itself (not by the exact path that
words refusals), msgspec's error texts worded as the wire's, and the structs' fields those of
the OpenAPI document."""

from __future__ import annotations

import base64
import copy
import json
import math
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from service.bundle.loader import Bundle
from service.bundle.manifest import Manifest
from service.wire import step_codec
from service.wire.errors import ProtocolError
from service.wire.names import JSON_TYPE, MSGPACK_TYPE
from service.wire.openapi import step_request_schema
from service.wire.step_codec import FIELDS, StepCodec, parse_step_request
from tests.conftest import ROOT

BUNDLES = ["toy", "franka_int8"]
MAX = 1 << 22


def _manifest(name: str) -> Manifest:
    return Bundle.load(ROOT / "exported_models" / name).manifest


def _packed(arr: np.ndarray) -> dict[str, Any]:
    return {"dtype": str(arr.dtype), "shape": list(arr.shape), "data": arr.tobytes()}


def _valid(m: Manifest, rng: np.random.Generator) -> dict[str, Any]:
    obs = {}
    for spec in m.observation:
        if spec.dtype == "uint8":
            obs[spec.name] = _packed(rng.integers(0, 256, spec.shape, dtype=np.uint8))
        else:
            lo = -1.0 if spec.low is None else spec.low
            hi = 1.0 if spec.high is None else spec.high
            obs[spec.name] = _packed(rng.uniform(lo, hi, spec.shape).astype(np.float32))
    low, high = np.asarray(m.action.low), np.asarray(m.action.high)
    return {"episode_id": "robot-7", "t": int(rng.integers(0, 1000)), "observation": obs,
            "nominal_action": rng.uniform(low, high).astype(float).tolist()}


def _float_input(m: Manifest) -> str | None:
    return next((s.name for s in m.observation if s.dtype != "uint8"), None)


def _any_input(m: Manifest) -> str:
    return m.observation[0].name


Mutation = Callable[[dict[str, Any], Manifest], Any]


def _set(key: str, value: Any) -> Mutation:
    def f(d: dict[str, Any], m: Manifest) -> None:
        d[key] = value
    return f


def _obs(change: Callable[[dict[str, Any]], Any], which: Callable[[Manifest], str | None]
         ) -> Mutation:
    def f(d: dict[str, Any], m: Manifest) -> None:
        name = which(m)
        if name is not None:
            change(d["observation"][name])
    return f


def _scale_float(value: float) -> Mutation:
    def f(d: dict[str, Any], m: Manifest) -> None:
        name = _float_input(m)
        if name is not None:
            enc = d["observation"][name]
            arr = np.frombuffer(enc["data"], dtype=enc["dtype"]).copy()
            arr.flat[0] = value
            enc["data"] = arr.tobytes()
    return f


def _action(i: int, value: Any, key: str = "nominal_action") -> Mutation:
    def f(d: dict[str, Any], m: Manifest) -> None:
        a = list(d["nominal_action"])
        a[i] = value
        d[key] = a
    return f


def _bound(d: dict[str, Any], m: Manifest) -> None:
    d["nominal_action"] = [float(x) for x in m.action.high]


def _past_bound(d: dict[str, Any], m: Manifest) -> None:
    d["nominal_action"] = [float(np.nextafter(x, math.inf)) for x in m.action.high]


def _float64_input(d: dict[str, Any], m: Manifest) -> None:
    name = _float_input(m)
    if name is not None:
        enc = d["observation"][name]
        arr = np.frombuffer(enc["data"], dtype=enc["dtype"]).astype(np.float64)
        enc.update(dtype="float64", data=arr.tobytes())


def _as_lists(d: dict[str, Any], m: Manifest) -> None:
    name = _any_input(m)
    enc = d["observation"][name]
    d["observation"][name] = np.frombuffer(enc["data"], dtype=enc["dtype"]).reshape(
        enc["shape"]).tolist()


def _drop(key: str) -> Mutation:
    def f(d: dict[str, Any], m: Manifest) -> None:
        d.pop(key, None)
    return f


MUTATIONS: dict[str, Mutation] = {
    "as is": lambda d, m: None,
    "t zero": _set("t", 0),
    "t int64 max": _set("t", 2**63 - 1),
    "t past int64": _set("t", 2**63),
    "t negative": _set("t", -1),
    "t float": _set("t", 3.0),
    "t bool": _set("t", True),
    "id invalid": _set("episode_id", "a b"),
    "id newline": _set("episode_id", "robot\n"),
    "id too long": _set("episode_id", "r" * 65),
    "id not str": _set("episode_id", 7),
    "unknown key": _set("extra", 1),
    "no t": _drop("t"),
    "no action": _drop("nominal_action"),
    "no observation": _drop("observation"),
    "observation not a map": _set("observation", [1, 2]),
    "input missing": lambda d, m: d["observation"].pop(_any_input(m)),
    "input unknown": lambda d, m: d["observation"].__setitem__("other", d["observation"][
        _any_input(m)]),
    "shape wrong": _obs(lambda e: e.__setitem__("shape", [*e["shape"], 1]), _any_input),
    "shape with bool": _obs(lambda e: e.__setitem__("shape", [True if x == 1 else x
                                                             for x in e["shape"]]),
                            _any_input),
    "data short": _obs(lambda e: e.__setitem__("data", e["data"][:-1]), _any_input),
    "data base64": _obs(lambda e: e.__setitem__("data", base64.b64encode(e["data"]).decode()),
                        _any_input),
    "array extra key": _obs(lambda e: e.__setitem__("scale", 1), _any_input),
    "dtype unknown": _obs(lambda e: e.__setitem__("dtype", "int8"), _any_input),
    "dtype uint8 for a float input": _obs(
        lambda e: e.update(dtype="uint8", data=bytes(len(e["data"]) // 4)), _float_input),
    "float64 input": _float64_input,
    "nested lists": _as_lists,
    "NaN input": _scale_float(math.nan),
    "inf input": _scale_float(math.inf),
    "input past high": _scale_float(1e9),
    "input past low": _scale_float(-1e9),
    "action at bound": _bound,
    "action past bound": _past_bound,
    "action int": _action(0, 0),
    "action bool": _action(0, False),
    "action NaN": _action(0, math.nan),
    "action nested": _action(0, [0.0]),
    "action short": lambda d, m: d.__setitem__("nominal_action", d["nominal_action"][:-1]),
    "executed": lambda d, m: d.__setitem__("executed_action", list(d["nominal_action"])),
    "executed null": _set("executed_action", None),
    "executed past bound": lambda d, m: (_past_bound(d, m), d.__setitem__(
        "executed_action", d["nominal_action"]), d.__setitem__("nominal_action", [
            float(x) for x in m.action.low])),
    "obs_age": _set("obs_age", 3),
    "obs_age too old": _set("obs_age", 65),
    "obs_age bool": _set("obs_age", True),
    "filter": _set("filter", "latentsafe"),
    "filter unknown": _set("filter", "magic"),
    "filter null": _set("filter", None),
    "secret": _set("episode_secret", "s3cret-secret-0123456789"),
    "secret short": _set("episode_secret", "short"),
    "secret newline": _set("episode_secret", "s3cret-secret-0123456789\n"),
    "deadline float": _set("deadline_ms", 50.0),
    "deadline int": _set("deadline_ms", 50),
    "deadline too short": _set("deadline_ms", 1.0),
    "deadline too long": _set("deadline_ms", 1e9),
    "deadline NaN": _set("deadline_ms", math.nan),
    "deadline bool": _set("deadline_ms", True),
    "deadline str": _set("deadline_ms", "50"),
}
ACCEPTED = {"as is", "t zero", "t int64 max", "action at bound", "executed", "executed null",
            "obs_age", "filter", "filter null", "secret", "deadline float", "deadline int",
            "float64 input"}
"""Mutations msgspec's pass must take itself, without the exact path."""
ALSO_ACCEPTED = {"t float", "data base64", "nested lists", "action int", "shape with bool"}
"""Accepted too, as before the codec (an integral float is an integer; base64 or nested lists
in msgpack), some by the exact path."""




def _outcome(codec: StepCodec, body: bytes, ctype: str) -> tuple[Any, ...]:
    try:
        req, c = codec(body, ctype)
    except ProtocolError as e:
        assert e.message
        return ("refused", e.status, e.code, e.field)
    return ("ok", req.t, {k: (v.dtype.str, v.shape, v.tobytes()) for k, v in c.observation.items()},
            c.nominal.tobytes(), None if c.executed is None else c.executed.tobytes())


def _json_doc(d: dict[str, Any]) -> dict[str, Any]:
    d = copy.deepcopy(d)
    for v in (d.get("observation") if isinstance(d.get("observation"), dict) else {}).values():
        if isinstance(v, dict) and isinstance(v.get("data"), bytes):
            v["data"] = base64.b64encode(v["data"]).decode()
    return d


@pytest.mark.parametrize("bundle", BUNDLES)
@pytest.mark.parametrize("mutation", sorted(MUTATIONS))
def test_msgpack_and_json_bodies_meet_the_same_outcome(bundle: str, mutation: str,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    m = _manifest(bundle)
    codec = StepCodec(m, MAX)

    def no_exact(body: bytes, kind: str) -> Any:
        raise AssertionError("took the exact path")

    for seed in range(3):
        data = _valid(m, np.random.default_rng(seed))
        MUTATIONS[mutation](data, m)
        try:
            body = msgpack.packb(data, use_bin_type=True)
            text = json.dumps(_json_doc(data), allow_nan=False).encode()
        except (OverflowError, ValueError):
            continue
        with monkeypatch.context() as mp:
            if mutation in ACCEPTED:  # msgspec's pass alone takes the common msgpack step
                mp.setattr(step_codec, "_exact", no_exact)
            got = _outcome(codec, body, MSGPACK_TYPE)
        if mutation in ACCEPTED | ALSO_ACCEPTED:
            assert got[0] == "ok", (mutation, got)
        else:
            assert got[0] == "refused", mutation
        if "base64" not in mutation:  # JSON has no raw bytes: base64 is its packed form
            assert _outcome(codec, text, JSON_TYPE) == got, mutation


def test_keys_twice_are_refused_in_either_form() -> None:
    m = _manifest("toy")
    codec = StepCodec(m, MAX)
    body = msgpack.packb(_valid(m, np.random.default_rng(0)), use_bin_type=True)
    twice = body[:1].replace(b"\x84", b"\x85") + body[1:] + b"\xa1t\x00"
    assert _outcome(codec, twice, MSGPACK_TYPE)[:3] == ("refused", 400, "duplicate_key")
    req = step_codec._MSGPACK.decode(twice)  # msgspec alone keeps the last t
    assert step_codec._msgpack_keys_unique(body, req) is True
    assert step_codec._msgpack_keys_unique(twice, req) is False
    doc = {"episode_id": "e", "t": 1, "observation": {"s": [[{"a": 1}]]}, "nominal_action": [0.0]}
    packed = msgpack.packb(doc).replace(b"\x81\xa1a\x01", b"\x82\xa1a\x01\xa1a\x02")
    assert _outcome(codec, packed, MSGPACK_TYPE)[:3] == ("refused", 400, "duplicate_key")
    with pytest.raises(ProtocolError) as e:
        codec(body, "text/plain")
    assert e.value.status == 415
    with pytest.raises(ProtocolError) as e:
        codec(body, MSGPACK_TYPE + "; x=1") if len(body) > MAX else StepCodec(m, 10)(
            body, MSGPACK_TYPE)
    assert (e.value.status, e.value.code) == (413, "too_large")


WORDED = {
    "unknown key": ({"surprise": 1}, "surprise"),
    "unknown key in a packed array": ({"observation": {"state": {
        "dtype": "float32", "shape": [2], "data": "AAAAAAAAAAA=", "scale": 1}}},
        "observation.state.scale"),
    "packed array of a bad dtype": ({"observation": {"state": {
        "dtype": "int8", "shape": [2], "data": "AAA="}}}, "observation.state.dtype"),
    "input of a number": ({"observation": {"state": 5}}, "observation.state"),
    "missing action": ({"nominal_action": None}, "nominal_action"),
    "fence owner": ({"fence": {"owner": "a/b", "epoch": 1}}, "fence.owner"),
    "fence epoch": ({"fence": {"owner": "h:80", "epoch": -1}}, "fence.epoch"),
    "data of a list": ({"observation": {"state": {"dtype": "float32", "shape": [2],
                                                  "data": [1]}}}, "observation.state.data"),
}


@pytest.mark.parametrize("name", list(WORDED))
def test_msgspec_errors_are_worded_as_the_wire_words_them(name: str) -> None:
    """msgspec's texts are not its API (pinned in pyproject.toml): each kind read here."""
    change, field = WORDED[name]
    doc = {"episode_id": "e", "t": 1, "observation": {"state": [0.0, 0.0]},
           "nominal_action": [0.0, 0.0], **change}
    if doc["nominal_action"] is None:
        del doc["nominal_action"]
    for body, ctype in ((json.dumps(doc).encode(), JSON_TYPE),
                        (msgpack.packb(doc), MSGPACK_TYPE)):
        with pytest.raises(ProtocolError) as e:
            parse_step_request(body, ctype)
        assert (e.value.status, e.value.code, e.value.field) == (422, "invalid_request", field)
        assert e.value.message.startswith(f"{field}: ")


def test_a_fence_and_nulls_decode_by_the_exact_path_alike() -> None:
    doc = {"episode_id": "e", "t": 3.0, "observation": {}, "nominal_action": [0.0],
           "fence": {"owner": "h:8000", "epoch": 7.0}, "filter": None}
    req = parse_step_request(json.dumps(doc).encode(), JSON_TYPE)
    assert req == parse_step_request(msgpack.packb(doc), MSGPACK_TYPE)
    assert (req.t, req.fence.epoch, req.filter) == (3, 7, None)
    assert type(req.t) is int and type(req.fence.epoch) is int


def test_the_structs_have_the_openapi_documents_fields() -> None:
    m = _manifest("toy")
    documented = step_request_schema(m, ["none"])["properties"]
    assert set(documented) == set(FIELDS)
