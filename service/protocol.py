"""The wire protocol: one schema for HTTP (JSON or msgpack) and zenoh (the same bytes).

Clients import this module and nothing else of the service, so it depends on pydantic, numpy and
orjson only (orjson: a Franka request's JSON is encoded in 2 us instead of 70 and parsed in 13
instead of 33, a tenth of a millisecond of the HTTP budget). Arrays travel as nested lists, or as
{"dtype", "shape", "data"} with base64 data in JSON and raw bytes in msgpack (images are 12 KiB
raw and four times that as a JSON list).
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import numpy as np
import orjson
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, ValidationError

from service.wire import EPISODE_ID_PATTERN, JSON_TYPE, MSGPACK_TYPE

FilterName = Literal["none", "latentsafe", "pessimistic", "acofi", "unisafe"]
FILTERS: tuple[str, ...] = ("none", "latentsafe", "pessimistic", "acofi", "unisafe")
"""acofi and unisafe are the paper's baselines; they need their networks in the bundle."""
MAX_BODY_BYTES = 4 * 1024 * 1024
_WIRE_DTYPES = {"float32": np.float32, "float64": np.float64, "uint8": np.uint8}


class ProtocolError(Exception):
    """A request the service refuses; carries the HTTP status and the error body's fields."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field

    def body(self) -> dict[str, Any]:
        return {"error": {"code": self.code, "message": self.message, "field": self.field}}


def _integral(x: Any) -> Any:
    """JSON has numbers, not integers: 12.0 is the integer 12 (as JSON Schema says), 12.5 and
    true are not."""
    if isinstance(x, bool):
        raise ValueError("must be an integer, not a boolean")
    if isinstance(x, float):
        if not (math.isfinite(x) and x.is_integer()):
            raise ValueError("must be an integer")
        return int(x)
    return x


WireInt = Annotated[StrictInt, BeforeValidator(_integral)]
EPISODE_SECRET_PATTERN = r"^[A-Za-z0-9_.~+/=-]{16,128}$"
MIN_DEADLINE_MS = 10.0
"""A deadline shorter than this (a 100 Hz loop) is a malformed request, not an overload."""
INT64_MAX = 2**63 - 1


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class EncodedArray(_Model):
    dtype: Literal["float32", "float64", "uint8"]
    shape: list[StrictInt]
    data: str | bytes


ArrayPayload = EncodedArray | list[Any]


class StepRequest(_Model):
    episode_id: str = Field(pattern=EPISODE_ID_PATTERN)
    t: WireInt = Field(ge=0, le=INT64_MAX)
    observation: dict[str, ArrayPayload]
    nominal_action: ArrayPayload
    executed_action: ArrayPayload | None = None
    filter: FilterName | None = None
    episode_secret: str | None = Field(default=None, pattern=EPISODE_SECRET_PATTERN)
    """Set on an episode's first step, it makes the episode its robot's: every later step (and
    GET or end, with the X-Episode-Secret header) must carry it, or is refused with 403."""
    deadline_ms: float | None = Field(default=None, ge=MIN_DEADLINE_MS, le=60_000)
    """How long after its arrival the answer is still of use; a step that the service predicts
    it cannot answer by then is refused at once (503 overloaded). Default: the service's."""


class Diagnostics(_Model):
    prediction_error: float | None
    alpha: float
    quantile: float | None
    radius: float
    value: float
    pessimistic_value: float | None
    threshold: float
    filter: FilterName
    pgd_iterations: int
    acofi_score: float | None = None
    """ACoFi: max(Q(z_{t-1}, a_{t-1}) - R_{t-1}, 0), the critic's Bellman residual."""
    ood_score: float | None = None
    """UNISafe: the Jensen-Renyi divergence of the dynamics ensemble for (z_t, a_nom)."""


class StepResponse(_Model):
    episode_id: str
    t: int
    action: list[float]
    intervened: bool
    source: Literal["nominal", "safety"]
    diagnostics: Diagnostics
    restarted: bool = False
    gap: bool = False
    latency_ms: float
    """Server time from the body's arrival to the decision (parse, validate, filter)."""
    bundle: str
    bundle_version: str


class EpisodeSummary(_Model):
    episode_id: str
    filter: FilterName
    steps: int
    last_t: int | None
    interventions: int
    miscoverage: float | None
    alpha: float
    ended: bool = False


class ErrorBody(_Model):
    error: dict[str, Any]


def decode_array(payload: Any, field: str) -> np.ndarray:
    """Turn a wire array into numpy, refusing ragged, non-numeric and non-finite data (422)."""
    if isinstance(payload, EncodedArray | Mapping):
        enc = payload if isinstance(payload, EncodedArray) else _encoded(payload, field)
        raw = enc.data
        if isinstance(raw, str):
            try:
                raw = base64.b64decode(raw, validate=True)
            except ValueError as e:
                raise ProtocolError(422, "invalid_array", f"bad base64 data: {e}", field) from e
        dtype = np.dtype(_WIRE_DTYPES[enc.dtype])
        if any(d < 0 for d in enc.shape):
            raise ProtocolError(422, "invalid_array", "negative dimension in shape", field)
        if len(raw) != math.prod(enc.shape) * dtype.itemsize:
            raise ProtocolError(
                422,
                "invalid_array",
                f"{len(raw)} bytes do not make a {enc.dtype} array of shape {enc.shape}",
                field,
            )
        arr = np.frombuffer(raw, dtype=dtype).reshape(enc.shape)
    else:
        if isinstance(payload, bool | str | bytes) or payload is None:
            raise ProtocolError(422, "invalid_array", "expected an array of numbers", field)
        try:
            arr = np.asarray(payload, dtype=np.float64)
        except (ValueError, TypeError) as e:
            raise ProtocolError(
                422, "invalid_array", "expected a rectangular array of numbers", field
            ) from e
        if _has_bool(payload):
            raise ProtocolError(422, "invalid_array", "booleans are not numbers here", field)
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ProtocolError(422, "non_finite", "NaN or infinity in array", field)
    return arr


def _has_bool(x: Any) -> bool:
    if isinstance(x, bool):
        return True
    if isinstance(x, list):
        return any(_has_bool(v) for v in x)
    return False


def _encoded(payload: Mapping[str, Any], field: str) -> EncodedArray:
    try:
        return EncodedArray.model_validate(payload)
    except ValidationError as e:
        raise ProtocolError(422, "invalid_array", _first_error(e), field) from e


def encode_array(arr: np.ndarray, binary: bool = False) -> dict[str, Any]:
    """Packed form of an array (base64 in JSON, raw bytes when the body is msgpack)."""
    a = np.ascontiguousarray(arr)
    if a.dtype.name not in _WIRE_DTYPES:
        a = a.astype(np.float32)
    data: str | bytes = a.tobytes() if binary else base64.b64encode(a.tobytes()).decode()
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": data}


def _first_error(e: ValidationError) -> str:
    err = e.errors()[0]
    loc = ".".join(str(p) for p in err.get("loc", ()))
    return f"{loc}: {err.get('msg', 'invalid')}" if loc else str(err.get("msg", "invalid"))


def _error_field(e: ValidationError) -> str | None:
    err = e.errors()[0]
    loc = [str(p) for p in err.get("loc", ()) if not str(p).startswith(("list[", "EncodedArray"))]
    return ".".join(loc) or None


def parse_step_request(
    body: bytes, content_type: str | None, max_bytes: int = MAX_BODY_BYTES
) -> StepRequest:
    """Bytes to a validated StepRequest; every failure is a ProtocolError with a status."""
    if len(body) > max_bytes:
        raise ProtocolError(413, "too_large", f"body of {len(body)} bytes exceeds {max_bytes}")
    data = decode_body(body, content_type)
    if not isinstance(data, dict):
        raise ProtocolError(422, "invalid_request", "the body must be an object")
    try:
        return StepRequest.model_validate(data)
    except ValidationError as e:
        raise ProtocolError(422, "invalid_request", _first_error(e), _error_field(e)) from e


def decode_body(body: bytes, content_type: str | None) -> Any:
    kind = (content_type or JSON_TYPE).split(";")[0].strip().lower()
    if kind in (MSGPACK_TYPE, "application/x-msgpack"):
        import msgpack

        try:
            return msgpack.unpackb(body, raw=False, strict_map_key=True)
        except Exception as e:  # msgpack raises several unrelated types
            raise ProtocolError(400, "malformed_body", f"body is not valid msgpack: {e}") from e
    if kind not in (JSON_TYPE, "text/json") and not kind.endswith("+json"):
        raise ProtocolError(415, "unsupported_media_type", f"content type {kind!r} is not accepted")
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError:
        pass  # not strict UTF-8 RFC 8259 JSON: the stdlib parser decides, and names NaN a 422
    try:
        return json.loads(body, parse_constant=_reject_constant)
    except ProtocolError:
        raise
    except (ValueError, UnicodeDecodeError) as e:
        raise ProtocolError(400, "malformed_body", f"body is not valid JSON: {e}") from e


def _reject_constant(name: str) -> float:
    raise ProtocolError(422, "non_finite", f"{name} is not a number this service accepts")


_SNIFFED = ("", "zenoh/bytes", "zenoh/string", "text/plain", "application/octet-stream")
_MSGPACK_MAPS = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])


def content_type_of(encoding: str | None, payload: bytes) -> str:
    """JSON or msgpack for a transport without content types (zenoh): the encoding if it names
    one, else the payload's first byte (a msgpack map marker means msgpack, anything else JSON,
    so that a JSON array gets JSON's 422 like over HTTP). Other named encodings are a 415."""
    kind = (encoding or "").split(";")[0].strip().lower()
    if kind in (MSGPACK_TYPE, "application/x-msgpack"):
        return MSGPACK_TYPE
    if kind in (JSON_TYPE, "text/json") or kind.endswith("+json"):
        return JSON_TYPE
    if kind in _SNIFFED:
        return MSGPACK_TYPE if payload[:1] and payload[0] in _MSGPACK_MAPS else JSON_TYPE
    raise ProtocolError(415, "unsupported_media_type", f"encoding {kind!r} is not accepted")


def encode_body(data: Any, content_type: str = JSON_TYPE) -> bytes:
    if content_type.startswith(MSGPACK_TYPE):
        import msgpack

        return msgpack.packb(data, use_bin_type=True)
    _require_finite(data)
    return orjson.dumps(data)


def _require_finite(data: Any) -> None:
    """orjson writes NaN and infinities as null; JSON has no such numbers, so refuse them as
    json.dumps(allow_nan=False) does rather than send a silent null."""
    if isinstance(data, float):
        if not math.isfinite(data):
            raise ValueError(f"out of range float value {data!r} is not JSON compliant")
    elif isinstance(data, Mapping):
        for v in data.values():
            _require_finite(v)
    elif isinstance(data, list | tuple):
        for v in data:
            _require_finite(v)
