"""QuickStep, the one-pass parse of a common msgpack step, against the general path
(parse_step_request, then StepChecker) on valid and broken bodies of the toy and Franka bundles:
whatever it accepts, the general path accepts as the same request and the same arrays; whatever
the general path refuses, it leaves to the general path (None)."""

from __future__ import annotations

import base64
import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from service.bundle.loader import Bundle
from service.bundle.manifest import Manifest
from service.wire.errors import ProtocolError
from service.wire.names import JSON_TYPE, MSGPACK_TYPE
from service.wire.quick_step import QuickStep
from service.wire.schema import StepRequest, parse_step_request
from service.wire.validation import CheckedStep, StepChecker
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
"""Mutations the quick path must take itself (not leave to the general path): a test that
passed because QuickStep always said None would prove nothing."""


def _general(body: bytes, ctype: str, checker: StepChecker
             ) -> tuple[StepRequest, CheckedStep] | ProtocolError:
    try:
        req = parse_step_request(body, ctype, max_bytes=MAX)
        return req, checker(req)
    except ProtocolError as e:
        return e


def _same_arrays(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is b
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)


def _agree(quick: tuple[StepRequest, CheckedStep], general: tuple[StepRequest, CheckedStep]
           ) -> None:
    (qr, qc), (gr, gc) = quick, general
    assert qr == gr
    assert qr.__dict__ == gr.__dict__ and list(qr.__dict__) == list(gr.__dict__)
    assert qr.model_fields_set == gr.model_fields_set
    assert qr.model_dump() == gr.model_dump()
    assert type(qr.observation[next(iter(qr.observation))]) is type(
        gr.observation[next(iter(gr.observation))])
    assert qc.observation.keys() == gc.observation.keys()
    for name in gc.observation:
        assert _same_arrays(qc.observation[name], gc.observation[name]), name
    assert _same_arrays(qc.nominal, gc.nominal)
    assert _same_arrays(qc.executed, gc.executed)


@pytest.mark.parametrize("bundle", BUNDLES)
@pytest.mark.parametrize("mutation", sorted(MUTATIONS))
def test_the_quick_path_takes_only_what_the_general_path_takes_and_builds_the_same(
        bundle: str, mutation: str) -> None:
    m = _manifest(bundle)
    quick, checker = QuickStep(m), StepChecker(m)
    for seed in range(3):
        data = _valid(m, np.random.default_rng(seed))
        MUTATIONS[mutation](data, m)
        try:
            body = msgpack.packb(data, use_bin_type=True)
        except (OverflowError, ValueError):
            continue
        general = _general(body, MSGPACK_TYPE, checker)
        try:
            fast = quick(body, MSGPACK_TYPE, MAX)
        except ProtocolError as e:  # only what msgpack itself refuses, as the general path does
            assert isinstance(general, ProtocolError) and general.code == e.code
            continue
        if isinstance(general, ProtocolError):
            assert fast is None, (mutation, general.code)
            continue
        if mutation in ACCEPTED:
            assert fast is not None, mutation
        if fast is not None:
            _agree(fast, general)


def test_what_is_not_a_plain_msgpack_step_is_left_to_the_general_path() -> None:
    m = _manifest("toy")
    quick = QuickStep(m)
    data = _valid(m, np.random.default_rng(0))
    body = msgpack.packb(data, use_bin_type=True)
    assert quick(body, MSGPACK_TYPE, MAX) is not None
    assert quick(body, MSGPACK_TYPE + "; charset=binary", MAX) is None  # the general path's
    assert quick(body, JSON_TYPE, MAX) is None
    assert quick(body, None, MAX) is None
    assert quick(body, MSGPACK_TYPE, len(body) - 1) is None  # the general path's 413
    with pytest.raises(ProtocolError) as e:  # duplicate keys: msgpack's own refusal, shared
        quick(body[:1].replace(b"\x84", b"\x85") + body[1:] + b"\xa1t\x00", MSGPACK_TYPE, MAX)
    assert e.value.code == "duplicate_key"


def test_a_float_bound_compares_as_numpy_does_or_is_left_to_it(tmp_path: Path) -> None:
    """An input bound that float32 cannot hold: the quick path's double comparison may leave
    a value to the general path, never accept one the general path refuses."""
    m = _manifest("toy")
    spec = m.observation[0]
    edge = copy.deepcopy(m)
    edge.observation[0] = spec.model_copy(update={"low": -0.1, "high": 0.1})
    quick, checker = QuickStep(edge), StepChecker(edge)
    for x in (np.float32(0.1), np.nextafter(np.float32(0.1), np.float32(1)), np.float32(-0.1),
              np.nextafter(np.float32(-0.1), np.float32(-1)), np.float32(0.0)):
        data = _valid(edge, np.random.default_rng(0))
        data["observation"][spec.name] = _packed(np.full(spec.shape, x, dtype=np.float32))
        body = msgpack.packb(data, use_bin_type=True)
        general = _general(body, MSGPACK_TYPE, checker)
        fast = quick(body, MSGPACK_TYPE, MAX)
        if isinstance(general, ProtocolError):
            assert fast is None, float(x)
        elif fast is not None:
            _agree(fast, general)
    assert quick(msgpack.packb(_valid(edge, np.random.default_rng(1)) | {
        "observation": {spec.name: _packed(np.zeros(spec.shape, np.float32))}},
        use_bin_type=True), MSGPACK_TYPE, MAX) is not None
