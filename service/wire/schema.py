"""The wire schema: the step request and response, the episode summary, and arrays on the wire.

One schema for HTTP (JSON or msgpack) and zenoh (the same bytes). Clients import it (with
service.wire.names, .errors and .codec) and nothing else of the service, so it depends on
pydantic, numpy and orjson only. Arrays travel as nested lists, or as {"dtype", "shape",
"data"} with base64 data in JSON and raw bytes in msgpack (an image is four times smaller raw
than as a JSON list). A body becomes a `StepRequest` through `parse_step_request`: the codec's
strict parse (service/wire/codec.py), then pydantic's validation; every failure is a
ProtocolError with a status.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, ValidationError

from service.wire.codec import INT64_MAX, MAX_ELEMENTS, MAX_RANK, decode_body
from service.wire.errors import ProtocolError
from service.wire.names import EPISODE_ID_PATTERN

FilterName = Literal["none", "latentsafe", "pessimistic", "acofi", "unisafe"]
FILTERS: tuple[str, ...] = ("none", "latentsafe", "pessimistic", "acofi", "unisafe")
"""acofi and unisafe are the paper's baselines; they need their networks in the bundle."""
MAX_BODY_BYTES = 4 * 1024 * 1024
_WIRE_DTYPES = {"float32": np.float32, "float64": np.float64, "uint8": np.uint8}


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
MAX_OBS_AGE = 64
"""The oldest observation (in steps) a request may declare: the service keeps the actions
executed since the last observation it assimilated, so this bounds every episode's state (a
service may set a lower bound, `python -m service --max-obs-age`)."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class EncodedArray(_Model):
    dtype: Literal["float32", "float64", "uint8"]
    shape: list[StrictInt]
    data: str | bytes


ArrayPayload = EncodedArray | list[Any]


OWNER_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"
"""A worker's name as answers carry it (`owner`): a fleet worker's name, or HOST:PORT."""


class Fence(_Model):
    """The owner and epoch of the last answer the robot accepted for this episode.

    A worker that holds the episode at a lower epoch knows that another worker has owned it
    since: it restarts the episode (radius q_max, `restarted`) at a higher epoch instead of
    resuming a state the robot moved past (docs/deploy.md, "Fencing")."""

    owner: str = Field(pattern=OWNER_PATTERN)
    epoch: WireInt = Field(ge=0, le=INT64_MAX)


class StepRequest(_Model):
    episode_id: str = Field(pattern=EPISODE_ID_PATTERN)
    t: WireInt = Field(ge=0, le=INT64_MAX)
    observation: dict[str, ArrayPayload]
    nominal_action: ArrayPayload
    executed_action: ArrayPayload | None = None
    obs_age: WireInt | None = Field(default=None, ge=0, le=MAX_OBS_AGE)
    """How many steps old the observation is: it was taken at step t - obs_age (a camera
    pipeline's latency, from the frame's timestamp). The service rolls its belief forward from
    that step through the actions executed since; None or 0: the observation is of step t."""
    filter: FilterName | None = None
    episode_secret: str | None = Field(default=None, pattern=EPISODE_SECRET_PATTERN)
    """Set on an episode's first step, it makes the episode its robot's: every later step (and
    GET or end, with the X-Episode-Secret header) must carry it, or is refused with 403."""
    deadline_ms: float | None = Field(default=None, ge=MIN_DEADLINE_MS, le=60_000)
    """How long after its arrival the answer is still of use; a step that the service predicts
    it cannot answer by then is refused at once (503 overloaded). Default: the service's."""
    fence: Fence | None = None
    """The last answer the robot accepted (its owner and epoch); None from older clients."""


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
    bundle_quality: Literal["usable", "weak", "unknown"] = "unknown"
    """The served bundle's held-out quality verdict (weak only with --allow-weak-bundle)."""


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
    bundle_digest: str = ""
    """sha256 of the loaded bundle's manifest (which holds every network's hash)."""
    owner: str | None = None
    """The worker that answered (None from a service that names none)."""
    epoch: int | None = None
    """The answering worker's ownership epoch of this episode: higher for each new owner, so a
    robot never executes an answer whose epoch is below one it already accepted."""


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
    """Turn a wire array into numpy, refusing ragged, non-numeric and non-finite data (422).

    Rank and size are checked before numpy sees the data: at most MAX_RANK dimensions (422) and
    MAX_ELEMENTS elements (413), so no shape can make numpy allocate, overflow or raise."""
    if isinstance(payload, EncodedArray | Mapping):
        enc = payload if isinstance(payload, EncodedArray) else _encoded(payload, field)
        _check_shape(enc.shape, field)
        raw = enc.data
        if isinstance(raw, str):
            try:
                raw = base64.b64decode(raw, validate=True)
            except ValueError as e:
                raise ProtocolError(422, "invalid_array", f"bad base64 data: {e}", field) from e
        dtype = np.dtype(_WIRE_DTYPES[enc.dtype])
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
        _check_rank(payload, field)
        try:
            arr = np.asarray(payload, dtype=np.float64)
        except (ValueError, TypeError, OverflowError) as e:
            raise ProtocolError(
                422, "invalid_array", "expected a rectangular array of numbers", field
            ) from e
        if arr.ndim > MAX_RANK:  # a ragged list numpy still read as deeper than its first items
            raise ProtocolError(422, "invalid_array", f"more than {MAX_RANK} dimensions", field)
        if _has_bool(payload):
            raise ProtocolError(422, "invalid_array", "booleans are not numbers here", field)
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ProtocolError(422, "non_finite", "NaN or infinity in array", field)
    return arr


def _check_shape(shape: Sequence[int], field: str) -> None:
    """A packed array's declared shape, bounded before any product or reshape."""
    if len(shape) > MAX_RANK:
        raise ProtocolError(422, "invalid_array", f"{len(shape)} dimensions, at most {MAX_RANK}",
                            field)
    if any(d < 0 for d in shape):
        raise ProtocolError(422, "invalid_array", "negative dimension in shape", field)
    n = 1
    for d in shape:  # each dimension bounded too: [0, 2**62, 2**62] has 0 elements
        n *= d
        if d > MAX_ELEMENTS or n > MAX_ELEMENTS:
            raise ProtocolError(413, "too_large", f"shape of more than {MAX_ELEMENTS} elements",
                                field)


def _check_rank(payload: Any, field: str) -> None:
    """Nested lists' rank, read down the first items (numpy refuses ragged ones after)."""
    x, rank = payload, 0
    while isinstance(x, list | tuple):
        rank += 1
        if rank > MAX_RANK:
            raise ProtocolError(422, "invalid_array", f"more than {MAX_RANK} dimensions", field)
        x = x[0] if x else None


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
