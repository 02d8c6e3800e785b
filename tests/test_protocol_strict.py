"""The strict decoder: every hostile body is a ProtocolError with its status and code, never
another exception; every well-formed body decodes to what was encoded."""

from __future__ import annotations

import base64
import collections
import json
import random
from collections.abc import Callable
from typing import Any

import msgpack
import msgspec
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.wire.codec import MAX_DEPTH, MAX_ELEMENTS, MAX_RANK, decode_body, encode_body
from service.wire.errors import ProtocolError
from service.wire.names import JSON_TYPE, MSGPACK_TYPE
from service.wire.schema import decode_array, encode_array
from service.wire.step_codec import StepRequest, parse_step_request
from tests.conftest import step_body

J, M = JSON_TYPE, MSGPACK_TYPE
VALID = json.dumps(step_body("ep-s", 1)).encode()


def refusal(body: bytes, ctype: str = J) -> ProtocolError:
    with pytest.raises(ProtocolError) as e:
        parse_step_request(body, ctype)
    return e.value


def raw_step(t: bytes = b"1", state: bytes = b"[0.5, 0.1]", action: bytes = b"[0, 0]") -> bytes:
    return (b'{"episode_id": "ep-s", "t": ' + t + b', "observation": {"state": ' + state
            + b'}, "nominal_action": ' + action + b"}")


def nested(depth: int) -> bytes:
    return b"[" * depth + b"]" * depth


def mp_nested(depth: int) -> bytes:
    return b"\x91" * (depth - 1) + b"\x90"  # fixarray(1) ... fixarray(0)


def mp_map(*pairs: tuple[bytes, bytes]) -> bytes:
    """A msgpack map from packed keys and values, duplicates kept (packb cannot write them)."""
    return bytes([0x80 | len(pairs)]) + b"".join(k + v for k, v in pairs)


def p(x: Any) -> bytes:
    return msgpack.packb(x, use_bin_type=True)


BIG_400 = b"9" * 400
JSON_BATTERY: dict[str, tuple[bytes, int, str, str | None]] = {
    # encoding: RFC 8259 JSON is UTF-8, with no byte-order mark
    "bom": (b"\xef\xbb\xbf" + VALID, 400, "malformed_body", None),
    "utf-16": (VALID.decode().encode("utf-16"), 400, "malformed_body", None),
    "utf-16-le-no-bom": (VALID.decode().encode("utf-16-le"), 400, "malformed_body", None),
    "utf-32": (VALID.decode().encode("utf-32"), 400, "malformed_body", None),
    "invalid-utf-8": (VALID.replace(b"ep-s", b"ep-\xff"), 400, "malformed_body", None),
    "truncated": (VALID[:-3], 400, "malformed_body", None),
    # integers outside int64
    "t-10^30": (raw_step(t=str(10**30).encode()), 422, "invalid_request", "t"),
    "t-2^63": (raw_step(t=str(2**63).encode()), 422, "invalid_request", "t"),
    "t-2^64": (raw_step(t=str(2**64).encode()), 422, "invalid_request", "t"),
    "t-400-digits": (raw_step(t=BIG_400), 422, "invalid_request", None),
    "array-2^63": (raw_step(state=b"[0.5, 9223372036854775808]"), 422, "invalid_request",
                   "observation.state"),
    "array-below-int64": (raw_step(action=b"[0, -9223372036854775809]"), 422, "invalid_request",
                          "nominal_action"),
    "array-10^30": (raw_step(state=b"[1000000000000000000000000000000, 0]"), 422,
                    "invalid_request", "observation.state"),
    "array-400-digits": (raw_step(state=b"[" + BIG_400 + b", 0]"), 422, "invalid_request", None),
    # non-finite numbers
    "nan": (raw_step(state=b"[NaN, 0]"), 422, "non_finite", None),
    "infinity": (raw_step(action=b"[Infinity, 0]"), 422, "non_finite", None),
    "minus-infinity": (raw_step(action=b"[0, -Infinity]"), 422, "non_finite", None),
    "1e400": (raw_step(state=b"[1e400, 0]"), 422, "non_finite", None),
    "minus-1e400": (raw_step(state=b"[-1e400, 0]"), 422, "non_finite", None),
    # nesting: orjson's own limit (1024) and ours
    "depth-2000": (raw_step(state=nested(2000)), 400, "too_deep", None),
    "depth-1024": (raw_step(state=nested(1024)), 400, "too_deep", None),
    "depth-40": (raw_step(state=nested(40)), 400, "too_deep", "observation.state"),
    "rank-65": (raw_step(state=nested(65)), 400, "too_deep", "observation.state"),
    # duplicate keys: orjson would keep the last one silently
    "duplicate-t": (raw_step().replace(b'"t": 1,', b'"t": 1, "t": 2,'), 400, "duplicate_key", None),
    "duplicate-spaced": (raw_step().replace(b'"t": 1,', b'"t" : 1, "t"\n: 2,'), 400,
                         "duplicate_key", None),
    "duplicate-escaped": (raw_step().replace(b'"t": 1,', b'"t": 1, "\\u0074": 2,'), 400,
                          "duplicate_key", None),
    "duplicate-nested": (raw_step(state=b'[0.5, 0.1], "state": [0, 0]'), 400, "duplicate_key",
                         None),
    "duplicate-in-packed": (raw_step(state=b'{"dtype": "float32", "dtype": "float64", '
                                           b'"shape": [2], "data": "AAAAAAAAAAA="}'),
                            400, "duplicate_key", None),
}


@pytest.mark.parametrize("name", list(JSON_BATTERY))
def test_json_battery(name: str) -> None:
    body, status, code, field = JSON_BATTERY[name]
    e = refusal(body)
    assert (e.status, e.code) == (status, code), e.message
    assert e.field == field and e.message


def test_depth_limit_is_exact() -> None:
    assert decode_body(nested(MAX_DEPTH), J) is not None
    assert refusal(nested(MAX_DEPTH + 1)).code == "too_deep"
    obj = b'{"a": ' * MAX_DEPTH + b"1" + b"}" * MAX_DEPTH
    assert decode_body(obj, J) is not None
    with pytest.raises(ProtocolError) as e:
        decode_body(b'{"a": ' * (MAX_DEPTH + 1) + b"1" + b"}" * (MAX_DEPTH + 1), J)
    assert (e.value.status, e.value.code) == (400, "too_deep")


def test_int64_bounds_are_exact() -> None:
    lo, hi = -(2**63), 2**63 - 1
    assert decode_body(f"[{lo}, {hi}]".encode(), J) == [lo, hi]
    assert decode_body(p([lo, hi]), M) == [lo, hi]
    req = parse_step_request(raw_step(t=str(hi).encode()), J)
    assert req.t == hi
    for bad in (lo - 1, hi + 1):
        with pytest.raises(ProtocolError) as e:
            decode_body(f"[{bad}]".encode(), J)
        assert (e.value.status, e.value.code) == (422, "invalid_request")
    # floats beyond int64 are floats, not integers: accepted (the range checks judge them)
    assert decode_body(b"[1e30, -1e30, 9.3e18]", J) == [1e30, -1e30, 9.3e18]


MSGPACK_BATTERY: dict[str, tuple[bytes, int, str, str | None]] = {
    # msgpack has no integer beyond 64 bits: 10^30 can only be sent as a float, 2^63..2^64-1 as
    # a uint64; both are refused as a `t`
    "t-10^30": (p({**step_body("ep-s", 1), "t": 1e30}), 422, "invalid_request", "t"),
    "t-2^63": (p({**step_body("ep-s", 1), "t": 2**63}), 422, "invalid_request", "t"),
    "t-uint64-max": (p({**step_body("ep-s", 1), "t": 2**64 - 1}), 422, "invalid_request", "t"),
    "array-2^63": (p(step_body("ep-s", 1, state=(0.5, 2**63))), 422, "invalid_request",
                   "observation.state"),
    "nan": (p(step_body("ep-s", 1, state=(float("nan"), 0.1))), 422, "non_finite",
            "observation.state"),
    "infinity": (p(step_body("ep-s", 1, action=(float("inf"), 0.0))), 422, "non_finite",
                 "nominal_action"),
    "depth-2000": (mp_map((p("episode_id"), p("ep-s")), (p("observation"), mp_map(
        (p("state"), mp_nested(2000))))), 400, "too_deep", None),
    "depth-40": (mp_map((p("episode_id"), p("ep-s")), (p("state"), mp_nested(40))), 400,
                 "too_deep", "state"),
    "duplicate-top": (mp_map((p("episode_id"), p("ep-s")), (p("t"), p(1)), (p("t"), p(2))),
                      400, "duplicate_key", None),
    "duplicate-nested": (mp_map((p("t"), p(1)), (p("observation"), mp_map(
        (p("state"), p([0.5, 0.1])), (p("state"), p([0.0, 0.0]))))), 400, "duplicate_key", None),
    "ext-type": (p({**step_body("ep-s", 1), "t": msgpack.ExtType(1, b"\x00")}), 400,
                 "malformed_body", None),
    "timestamp": (p({**step_body("ep-s", 1), "t": msgpack.Timestamp(1, 0)}), 400,
                  "malformed_body", "t"),
    "invalid-utf-8": (p(step_body("ep-s", 1)).replace(b"ep-s", b"ep-\xff"), 400,
                      "malformed_body", None),
    "integer-keys": (p({1: 2}), 400, "malformed_body", None),
    "lying-array-header": (b"\xdd\xff\xff\xff\xff", 400, "malformed_body", None),
    "truncated": (p(step_body("ep-s", 1))[:-2], 400, "malformed_body", None),
}


@pytest.mark.parametrize("name", list(MSGPACK_BATTERY))
def test_msgpack_battery(name: str) -> None:
    body, status, code, field = MSGPACK_BATTERY[name]
    e = refusal(body, M)
    assert (e.status, e.code) == (status, code), e.message
    assert e.field == field and e.message


def test_the_depth_2000_msgpack_body_is_what_it_says() -> None:
    """The battery's deep body must be deep, not just broken: one level less parses as depth."""
    with pytest.raises(ProtocolError) as e:
        decode_body(mp_nested(2000), M)
    assert e.value.code == "too_deep"
    with pytest.raises(ProtocolError) as e:
        decode_body(mp_nested(MAX_DEPTH + 1), M)
    assert e.value.code == "too_deep"
    assert decode_body(mp_nested(MAX_DEPTH), M) is not None


@pytest.mark.parametrize("ctype", [J, M])
def test_element_count_is_bounded(ctype: str) -> None:
    doc = [0] * (MAX_ELEMENTS + 1)
    body = json.dumps(doc).encode() if ctype == J else p(doc)
    with pytest.raises(ProtocolError) as e:
        decode_body(body, ctype)
    assert (e.value.status, e.value.code) == (413, "too_large")
    assert decode_body(body[:1] + b"0]" if ctype == J else p([0]), ctype) == [0]


def _deep_objects(depth: int) -> bytes:
    return b'[{"a": ' * (depth // 2) + b"1" + b"}]" * (depth // 2)


HIDDEN: dict[str, tuple[bytes, int, str]] = {
    "int-in-list-of-objects": (b'[{"a": 1}, {"b": [1, 9223372036854775808]}]', 422,
                               "invalid_request"),
    "int-in-mixed-list": (b'[{}, 1, "x", null, [2, [18446744073709551615]]]', 422,
                          "invalid_request"),
    "float-int-in-mixed-list": (b'[{}, 1.5, 18446744073709551616, true]', 422,
                                "invalid_request"),
    "int-in-big-object": (b"{" + b", ".join(b'"k%d": %d' % (i, i) for i in range(100))
                          + b', "z": [9223372036854775808]}', 422, "invalid_request"),
    "duplicate-in-big-object": (b"{" + b", ".join(b'"k%d": %d' % (i, i % 7) for i in range(100))
                                + b', "k5": 0}', 400, "duplicate_key"),
    "duplicate-in-list-of-objects": (b'[{"a": 1}, {"b": 1, "b": 2}]', 400, "duplicate_key"),
    "pixel-list-then-2^63": (json.dumps([*range(256), 2**63]).encode(), 422, "invalid_request"),
    "long-int-list-then-2^63": (json.dumps([*range(0, 10**6, 999), 2**63]).encode(), 422,
                                "invalid_request"),
    "long-float-list-then-int": (json.dumps([0.5] * 100 + [2**64 - 1]).encode(), 422,
                                 "invalid_request"),
    "deep-through-objects": (_deep_objects(MAX_DEPTH + 2), 400, "too_deep"),
    "deep-empty-objects": (b"[" * MAX_DEPTH + b"{}" + b"]" * MAX_DEPTH, 400, "too_deep"),
    "deep-mixed": (b"[1, {}, " + b"[" * MAX_DEPTH + b"]" * MAX_DEPTH + b"]", 400, "too_deep"),
}


@pytest.mark.parametrize("name", list(HIDDEN))
def test_refusals_are_found_wherever_they_hide(name: str) -> None:
    """The checks batch a list's items by kind; each kind must still be checked everywhere."""
    body, status, code = HIDDEN[name]
    with pytest.raises(ProtocolError) as e:
        decode_body(body, J)
    assert (e.value.status, e.value.code) == (status, code), e.value.message
    doc = json.loads(body)
    # the same document as msgpack is refused alike (where msgpack can carry it: no duplicate
    # keys through packb, no integer beyond 64 bits)
    if code != "duplicate_key" and name != "float-int-in-mixed-list":
        with pytest.raises(ProtocolError) as e:
            decode_body(p(doc), M)
        assert (e.value.status, e.value.code) == (status, code), e.value.message


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_floats_in_long_msgpack_lists(bad: float) -> None:
    for doc in ([0.25] * 100 + [bad], [[1.0, 2.0]] * 50 + [[bad, 0.0]], [bad] + [1] * 40):
        with pytest.raises(ProtocolError) as e:
            decode_body(p({"x": doc}), M)
        assert (e.value.status, e.value.code, e.value.field) == (422, "non_finite", "x")


def test_element_count_reaches_through_objects() -> None:
    n = MAX_ELEMENTS // 2 + 1
    body = p([{"a": 0}] * n)  # n objects and n members: 2n values
    with pytest.raises(ProtocolError) as e:
        decode_body(body, M)
    assert (e.value.status, e.value.code) == (413, "too_large")
    assert len(decode_body(p([{"a": 0}] * 1000), M)) == 1000


PACKED_REFUSALS: dict[str, tuple[dict[str, Any], int]] = {
    "rank-65-shape": ({"dtype": "uint8", "shape": [1] * 65, "data": ""}, 422),
    "rank-9-shape": ({"dtype": "uint8", "shape": [1] * (MAX_RANK + 1), "data": "AA=="}, 422),
    "huge-shape": ({"dtype": "float32", "shape": [2**40, 2**40], "data": ""}, 413),
    "product-over-cap": ({"dtype": "uint8", "shape": [2048, 2049], "data": ""}, 413),
    "zero-times-huge": ({"dtype": "uint8", "shape": [0, 2**62, 2**62], "data": ""}, 413),
    "int64-max-dims": ({"dtype": "uint8", "shape": [0, 2**63 - 1], "data": ""}, 413),
    "negative-dim": ({"dtype": "uint8", "shape": [-1, 2], "data": ""}, 422),
}


@pytest.mark.parametrize("name", list(PACKED_REFUSALS))
def test_packed_shapes_are_bounded_before_numpy(name: str) -> None:
    payload, status = PACKED_REFUSALS[name]
    for binary in (False, True):
        body = {**step_body("ep-s", 1), "observation": {"state": payload}}
        raw = p(body) if binary else json.dumps(body).encode()
        req = parse_step_request(raw, M if binary else J)
        with pytest.raises(ProtocolError) as e:
            decode_array(req.observation["state"], "observation.state")
        assert e.value.status == status and e.value.field == "observation.state", e.value.message


def test_nested_list_rank_is_bounded() -> None:
    deep = 1.0
    for _ in range(MAX_RANK + 1):
        deep = [deep]
    with pytest.raises(ProtocolError) as e:
        decode_array(deep, "x")
    assert (e.value.status, e.value.code) == (422, "invalid_array")
    ragged = [[[[[[[[[[1.0]]]]]]]]], 2.0]  # first item deep, second flat: numpy's own refusal
    with pytest.raises(ProtocolError) as e:
        decode_array(ragged, "x")
    assert e.value.code == "invalid_array"
    ok = 1.0
    for _ in range(MAX_RANK):
        ok = [ok]
    assert decode_array(ok, "x").ndim == MAX_RANK


WELL_FORMED = {
    "toy-lists": step_body("ep-w", 3, filter="latentsafe"),
    "toy-executed": step_body("ep-w", 0, executed_action=[0.5, -0.5]),
    "ints-and-floats": step_body("ep-w", 2**62, state=(-2, 1e-300), action=(-0.0, 1)),
    "packed-float32": {**step_body("ep-w", 7), "observation": {
        "state": encode_array(np.array([0.25, -1.5], np.float32))}},
    "image-lists": {**step_body("ep-w", 1), "observation": {
        "rgb": np.random.default_rng(0).integers(0, 256, (16, 16, 3)).tolist(),
        "proprio": np.random.default_rng(1).uniform(-1, 1, 11).tolist()}},
    "image-packed": {**step_body("ep-w", 1), "observation": {
        "rgb": encode_array(np.random.default_rng(2).integers(0, 256, (64, 64, 3), np.uint8))}},
    "empty-arrays": {**step_body("ep-w", 1), "observation": {"state": [], "x": [[], []]}},
}


def _encodings(doc: dict[str, Any]) -> dict[str, tuple[bytes, str]]:
    """The same request as JSON (orjson's, indented, with escaped keys) and as msgpack."""
    binary = {**doc, "observation": {
        k: {**v, "data": base64.b64decode(v["data"])} if isinstance(v, dict) else v
        for k, v in doc["observation"].items()}}
    return {
        "orjson": (encode_body(doc), J),
        "stdlib-indented": (json.dumps(doc, indent=2).encode(), J),
        "escaped-keys": (encode_body(doc).replace(b'"episode_id"', b'"\\u0065pisode_id"')
                         .replace(b'"t":', b'"\\u0074":'), J),
        "msgpack": (p(binary), M),
    }


@pytest.mark.parametrize("name", list(WELL_FORMED))
def test_well_formed_requests_parse_to_the_same_step_request(name: str) -> None:
    doc = WELL_FORMED[name]
    for how, (raw, ctype) in _encodings(doc).items():
        want_doc = json.loads(raw) if ctype == J else msgpack.unpackb(raw)
        got = parse_step_request(raw, ctype)
        assert got == msgspec.convert(want_doc, StepRequest, strict=True), how
        assert decode_body(raw, ctype) == want_doc, how


def test_colons_in_strings_take_the_exact_path_and_still_parse() -> None:
    """A ':' inside a string defeats the fast duplicate check; the exact one must agree."""
    doc = {"a": "x:y::z", "b": {"c": ["1:2", {"d": ":"}]}, "e": 1.5}
    assert decode_body(json.dumps(doc).encode(), J) == doc
    with pytest.raises(ProtocolError) as e:
        decode_body(b'{"a": "x:y", "b": 1, "b": 2}', J)
    assert e.value.code == "duplicate_key"


def test_mutated_bodies_raise_nothing_but_protocol_errors() -> None:
    """Seeded byte mutations of valid JSON and msgpack bodies: each one decodes or is refused
    with a ProtocolError with a 4xx status, never another exception."""
    rng = random.Random(0)
    seeds = [encode_body(WELL_FORMED["toy-lists"]), encode_body(WELL_FORMED["packed-float32"]),
             p(WELL_FORMED["toy-executed"])]
    alphabet = b'[]{}",:0123456789-+.eE \\ntruefalsenullNaInfity\x00\xff\x91\xdc\xde\xcb\xcf\xd3'
    outcomes = {"ok": 0, "refused": 0}
    for i in range(3000):
        raw = bytearray(seeds[i % len(seeds)])
        for _ in range(rng.randint(1, 4)):
            j = rng.randrange(len(raw))
            op = rng.randrange(3)
            if op == 0:
                raw[j] = rng.choice(alphabet)
            elif op == 1:
                raw[j:j] = bytes([rng.choice(alphabet)]) * rng.randint(1, 40)
            else:
                del raw[j:j + rng.randint(1, 8)]
        for ctype in (J, M):
            try:
                req = parse_step_request(bytes(raw), ctype)
                for v in (*req.observation.values(), req.nominal_action):
                    decode_array(v, "x")
                outcomes["ok"] += 1
            except ProtocolError as e:
                assert 400 <= e.status < 500 and e.code
                outcomes["refused"] += 1
    assert outcomes["refused"] > 0 and outcomes["ok"] > 0


def test_the_service_answers_the_battery_without_a_500(
        make_client: Callable[..., TestClient]) -> None:
    """Through HTTP: each bad body gets its status and code, and the episode is untouched."""
    c = make_client()
    assert c.post("/step", content=encode_body(step_body("ep-s", 0)),
                  headers={"content-type": J}).status_code == 200
    before = c.get("/episodes/ep-s").json()
    cases = [(n, b, s, k, J) for n, (b, s, k, _) in JSON_BATTERY.items()]
    cases += [(n, b, s, k, M) for n, (b, s, k, _) in MSGPACK_BATTERY.items()]
    for name, body, status, code, ctype in cases:
        r = c.post("/step", content=body, headers={"content-type": ctype})
        assert r.status_code == status, (name, r.text)
        assert r.json()["error"]["code"] == code, name
    assert c.get("/episodes/ep-s").json() == before
    ok = c.post("/step", content=encode_body(step_body("ep-s", 1)), headers={"content-type": J})
    assert ok.status_code == 200, ok.text


def _checked_or_error(checker: Any, req: StepRequest) -> tuple[str, Any]:
    try:
        c = checker(req)
    except ProtocolError as e:
        return "error", (e.status, e.code, e.field, e.message)
    return "ok", (c.nominal.dtype, c.nominal.tolist(),
                  None if c.executed is None else (c.executed.dtype, c.executed.tolist()))


def test_the_plain_action_path_accepts_and_refuses_exactly_as_the_general_one() -> None:
    """Flat lists of finite in-bounds floats skip numpy in `StepChecker`; every other action
    (and every refusal) still goes the general way. Both must agree on every payload: the same
    array, or the same status, code, field and message."""
    from service.bundle.manifest import read_manifest
    from service.wire.validation import StepChecker
    from tests.conftest import TOY

    manifest = read_manifest(TOY)
    fast = StepChecker(manifest)
    slow = StepChecker(manifest)
    slow.bounds = None  # the general path only
    low, high = manifest.action.low, manifest.action.high
    n = len(low)
    rng = random.Random(0)
    specials: list[Any] = [float("nan"), float("inf"), -float("inf"), True, False, 1, 0, -3,
                           None, "1.0", [0.5], 1e308, -1e308, 5e-324, -0.0]
    payloads: list[Any] = []
    for _ in range(400):
        a: list[Any] = [rng.uniform(lo, hi) for lo, hi in zip(low, high, strict=True)]
        kind = rng.randrange(6)
        if kind == 1:  # one component swapped for something odd
            a[rng.randrange(n)] = rng.choice(specials)
        elif kind == 2:  # one component just past, or exactly on, a bound
            i = rng.randrange(n)
            a[i] = rng.choice([low[i], high[i], np.nextafter(high[i], np.inf),
                               np.nextafter(low[i], -np.inf)])
            a[i] = float(a[i])
        elif kind == 3:  # the wrong length
            a = a[:-1] if rng.random() < 0.5 else [*a, 0.0]
        elif kind == 4:  # nested
            a = [a]
        payloads.append(a)
    payloads.append({"dtype": "float32", "shape": [n], "data": base64.b64encode(
        np.zeros(n, np.float32).tobytes()).decode()})
    seen = collections.Counter()
    for a in payloads:
        for extra in ({}, {"executed_action": a}):
            body = {**step_body("ep-plain", 0), "nominal_action": a, **extra}
            try:
                req = msgspec.convert(body, StepRequest, strict=True)
            except msgspec.ValidationError:  # refused before the checker: not this test's concern
                continue
            got, want = _checked_or_error(fast, req), _checked_or_error(slow, req)
            assert got == want, a
            seen[got[0]] += 1
    assert seen["ok"] > 100 and seen["error"] > 100  # both sides were exercised
