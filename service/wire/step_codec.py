"""The step body's one decoder: bytes to a typed step request and its checked arrays (msgspec).

msgspec decodes JSON or msgpack straight into the structs below, checking types, patterns,
integer ranges and unknown keys as it goes; what it cannot say is checked after, here: no key
twice (msgspec keeps the last silently), the free-form parts (nested-list arrays, a packed
array's data) bounded like any body (`codec._check_tree`: depth, int64, finite, known types), a
JSON integer sent as 3.0 (JSON has numbers, not integers). Then `validation.StepChecker` checks
the step against the bundle. Whatever fails here is worded by the strict untyped parse that
clients use too (`codec.decode_body`), then by the structs (`msgspec.convert`), so a refusal's
status, code and field do not depend on which check found it first.

The structs are the request's schema for decoding; the OpenAPI document's request schema is
written from the bundle (service/wire/openapi.py) with the same constants, and
tests/test_step_codec.py holds the two to the same fields. This module reads msgspec's error
texts ("- at `$.t`", "field `x`"), which are not its public API: it relies on the msgspec
minor version pinned in pyproject.toml, and tests/test_step_codec.py words every kind of error.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

import msgpack
import msgspec
import numpy as np
from msgspec import Meta, Struct

from service.bundle.manifest import Manifest
from service.wire.codec import INT64_MAX, INT64_MIN, _check_tree, _msgpack_loads, decode_body
from service.wire.errors import ProtocolError, too_large
from service.wire.names import EPISODE_ID_PATTERN, JSON_TYPE, MSGPACK_TYPE
from service.wire.schema import (
    EPISODE_SECRET_PATTERN,
    MAX_BODY_BYTES,
    MAX_DEADLINE_MS,
    MAX_OBS_AGE,
    MIN_DEADLINE_MS,
    OWNER_PATTERN,
)
from service.wire.validation import CheckedStep, StepChecker


def _whole(pattern: str) -> str:
    """A `^...$` pattern for msgspec (Python's `re.search`), whose `$` also matches before a
    final newline: `\\Z` does not."""
    return pattern.removesuffix("$") + r"\Z"


Int64 = Annotated[int, Meta(ge=INT64_MIN, le=INT64_MAX)]
Filter = Literal["none", "latentsafe", "pessimistic", "acofi", "unisafe"]


class Packed(Struct, forbid_unknown_fields=True):
    """An array as {"dtype", "shape", "data"}: data base64 in JSON, raw bytes in msgpack."""

    dtype: Literal["float32", "float64", "uint8"]
    shape: list[Int64]
    data: Any
    """str or bytes (checked after): msgspec allows one string-like type in a union."""


Array = Packed | list[Any]


class Fence(Struct, forbid_unknown_fields=True):
    """The owner and epoch of the last answer the robot accepted for this episode: a worker
    holding the episode at a lower epoch restarts it (docs/deploy.md, "Fencing")."""

    owner: Annotated[str, Meta(pattern=_whole(OWNER_PATTERN))]
    epoch: Annotated[int, Meta(ge=0, le=INT64_MAX)] | float


class StepRequest(Struct, forbid_unknown_fields=True):
    """One step (docs/design.md, "The wire protocol"). An integer field also takes a float
    that is an integer (12.0), made an int after decoding."""

    episode_id: Annotated[str, Meta(pattern=_whole(EPISODE_ID_PATTERN))]
    t: Annotated[int, Meta(ge=0, le=INT64_MAX)] | float
    observation: dict[str, Array]
    nominal_action: Array
    executed_action: Array | None = None
    obs_age: Annotated[int, Meta(ge=0, le=MAX_OBS_AGE)] | float | None = None
    """Steps since the observation was taken (it is of step t - obs_age); None or 0: of t."""
    filter: Filter | None = None
    episode_secret: Annotated[str, Meta(pattern=_whole(EPISODE_SECRET_PATTERN))] | None = None
    """Set on an episode's first step: every later step (and GET or end) must carry it."""
    deadline_ms: Annotated[float, Meta(ge=MIN_DEADLINE_MS, le=MAX_DEADLINE_MS)] | None = None
    """How long after its arrival the answer is still of use (503 overloaded if it cannot be)."""
    fence: Fence | None = None


FIELDS = StepRequest.__struct_fields__
_JSON = msgspec.json.Decoder(StepRequest)


def _no_ext(code: int, data: memoryview) -> Any:
    raise ProtocolError(400, "malformed_body", f"msgpack extension type {code} is not accepted")


_MSGPACK = msgspec.msgpack.Decoder(StepRequest, ext_hook=_no_ext)


class _DoubtError(Exception):
    """The quick checks could not accept the body: the exact path decides and words it."""


def _kind(content_type: str | None) -> str:
    kind = (content_type or JSON_TYPE).split(";")[0].strip().lower()
    if kind in (MSGPACK_TYPE, "application/x-msgpack"):
        return MSGPACK_TYPE
    if kind in (JSON_TYPE, "text/json") or kind.endswith("+json"):
        return JSON_TYPE
    raise ProtocolError(415, "unsupported_media_type", f"content type {kind!r} is not accepted")


def parse_step_request(body: bytes, content_type: str | None,
                       max_bytes: int = MAX_BODY_BYTES) -> StepRequest:
    """Bytes to a StepRequest, not yet checked against a bundle; every failure is a
    ProtocolError with a status."""
    if len(body) > max_bytes:
        raise too_large(max_bytes, len(body))
    if isinstance(body, bytearray | memoryview):
        body = bytes(body)
    kind = _kind(content_type)
    try:
        return _quick(body, kind)
    except _DoubtError:
        return _exact(body, kind)


def _quick(body: bytes, kind: str) -> StepRequest:
    try:
        req = (_MSGPACK if kind == MSGPACK_TYPE else _JSON).decode(body)
        members, free = _settle(req)
    except (msgspec.MsgspecError, ProtocolError, RecursionError, ValueError) as e:
        raise _DoubtError from e
    if kind == MSGPACK_TYPE:
        if free:  # objects inside nested lists: msgpack's parser, keys checked per map
            try:
                _msgpack_loads(body)
            except ProtocolError as e:
                raise _DoubtError from e
        elif not _msgpack_keys_unique(body, req):
            raise _DoubtError
    elif _colons(body) != members:  # a key twice, a null, or a ':' in a string
        raise _DoubtError
    return req


def _exact(body: bytes, kind: str) -> StepRequest:
    """The structural refusals first, worded as the clients' decoder words them, then the
    structs' own."""
    data = decode_body(body, kind)
    if not isinstance(data, dict):
        raise ProtocolError(422, "invalid_request", "the body must be an object")
    try:
        req = msgspec.convert(data, StepRequest, strict=True)
    except msgspec.ValidationError as e:
        raise _refusal(str(e), data) from None
    _settle(req)
    return req


def _settle(req: StepRequest) -> tuple[int, int]:
    """The checks msgspec cannot make, and integer fields sent as integral floats made ints.
    Returns the body's object members when it holds no nulls (JSON's duplicate-key check) and
    how many of them are inside nested lists."""
    req.t = _integral(req.t, "t", INT64_MAX)
    if req.obs_age is not None:
        req.obs_age = _integral(req.obs_age, "obs_age", MAX_OBS_AGE)
    members = 4
    if req.fence is not None:
        req.fence.epoch = _integral(req.fence.epoch, "fence.epoch", INT64_MAX)
        members += 3
    for name in ("executed_action", "obs_age", "filter", "episode_secret", "deadline_ms"):
        members += getattr(req, name) is not None
    members += len(req.observation)
    members += 3 * sum(type(v) is Packed for v in (*req.observation.values(), req.nominal_action,
                                                   req.executed_action))
    free = 0
    for key, value in req.observation.items():
        free += _bounded(value, f"observation.{key}", 3)
    free += _bounded(req.nominal_action, "nominal_action", 2)
    if req.executed_action is not None:
        free += _bounded(req.executed_action, "executed_action", 2)
    return members + free, free


def _integral(x: int | float, field: str, high: int) -> int:
    if type(x) is int:
        return x
    if not (x == x and abs(x) != float("inf") and float(x).is_integer() and 0 <= x <= high):
        raise ProtocolError(422, "invalid_request", f"{field}: must be an integer in [0, {high}]",
                            field)
    return int(x)


def _bounded(value: Packed | list[Any], field: str, depth: int) -> int:
    """A free-form value bounded like any body; returns the object members inside nested lists
    (a packed array's three are counted by `_settle`)."""
    if type(value) is Packed:
        if type(value.data) is not bytes and type(value.data) is not str:
            raise ProtocolError(422, "invalid_request", f"{field}.data: base64 text or raw bytes",
                                f"{field}.data")
        return 0
    return _check_tree(value, json_floats=False, depth=depth)[0]


def _colons(raw: bytes) -> int:
    return raw.count(b":") if len(raw) < 4096 else int(
        np.count_nonzero(np.frombuffer(raw, dtype=np.uint8) == 0x3A))


_AT = re.compile(r" - at `\$(.*)`$")
_NAMED = re.compile(r"field `([^`]*)`")


def _refusal(text: str, data: dict[str, Any]) -> ProtocolError:
    """msgspec's validation error as the wire's 422: its path (`$.observation[...].dtype`) as
    the field (`observation.state.dtype`, the key found again by trying each input)."""
    m = _AT.search(text)
    path = m.group(1) if m else ""
    message = text[:m.start()] if m else text
    parts = [p for p in re.split(r"\.|\[\.\.\.\]|\[\d+\]", path) if p]
    if path.startswith(".observation[...]"):
        for key, value in data.get("observation", {}).items():
            try:
                msgspec.convert(value, Array, strict=True)
            except msgspec.ValidationError:
                parts.insert(1, str(key))
                break
    named = _NAMED.search(message)
    if named and ("unknown" in message or "missing" in message):
        parts.append(named.group(1))
    field = ".".join(parts) or None
    return ProtocolError(422, "invalid_request", f"{field}: {message}" if field else message,
                         field)


def _msgpack_keys_unique(body: bytes, req: StepRequest) -> bool:
    """Whether the body's objects that msgspec decoded as the structs (the request, its
    observation, packed arrays and fence) have distinct keys: msgpack's C unpacker reads their
    headers and keys and skips every other value, led by what msgspec found in each place."""
    u = msgpack.Unpacker(raw=False, read_size=len(body), max_buffer_size=len(body))
    u.feed(body)
    top = _keys(u)
    seen = set()
    for _ in range(top):
        key = u.unpack()
        seen.add(key)
        value = getattr(req, key)
        if key == "observation":
            inputs = _keys(u)
            names = set()
            for _ in range(inputs):
                name = u.unpack()
                names.add(name)
                if not _packed_unique(u, req.observation[name]):
                    return False
            if len(names) != inputs:
                return False
        elif key == "fence" and value is not None:
            if len({_skip_value(u) for _ in range(_keys(u))}) != 2:
                return False
        elif not _packed_unique(u, value):
            return False
    return top == len(seen)


def _keys(u: msgpack.Unpacker) -> int:
    return int(u.read_map_header())


def _skip_value(u: msgpack.Unpacker) -> str:
    key = u.unpack()
    u.skip()
    return str(key)


def _packed_unique(u: msgpack.Unpacker, value: Any) -> bool:
    if type(value) is not Packed:
        u.skip()
        return True
    return len({_skip_value(u) for _ in range(_keys(u))}) == 3


class StepCodec:
    """`(StepRequest, CheckedStep)` of a body for one bundle, or the ProtocolError refusing it."""

    def __init__(self, manifest: Manifest, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.check = StepChecker(manifest)
        self.max_bytes = max_bytes

    def __call__(self, body: bytes, content_type: str | None) -> tuple[StepRequest, CheckedStep]:
        req = parse_step_request(body, content_type, self.max_bytes)
        return req, self.check(req)
