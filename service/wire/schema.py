"""The wire schema: the step response, the episode summary, the request's constants, and
arrays on the wire.

One schema for HTTP (JSON or msgpack) and zenoh (the same bytes). Clients import it (with
service.wire.names, .errors and .codec) and nothing else of the service, so it depends on
pydantic, numpy and orjson only. Arrays travel as nested lists, or as {"dtype", "shape",
"data"} with base64 data in JSON and raw bytes in msgpack (an image is four times smaller raw
than as a JSON list). The request itself is decoded by the service only, into the msgspec
structs of service/wire/step_codec.py; the responses stay pydantic models here, which also
write their part of the OpenAPI document.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from service.wire.codec import MAX_ELEMENTS, MAX_RANK
from service.wire.errors import ProtocolError

FilterName = Literal["none", "latentsafe", "pessimistic", "acofi", "unisafe"]
FILTERS: tuple[str, ...] = ("none", "latentsafe", "pessimistic", "acofi", "unisafe")
"""acofi and unisafe are the paper's baselines; they need their networks in the bundle."""
MAX_BODY_BYTES = 4 * 1024 * 1024
_WIRE_DTYPES = {"float32": np.float32, "float64": np.float64, "uint8": np.uint8}


EPISODE_SECRET_PATTERN = r"^[A-Za-z0-9_.~+/=-]{16,128}$"
MIN_DEADLINE_MS = 10.0
"""A deadline shorter than this (a 100 Hz loop) is a malformed request, not an overload."""
MAX_DEADLINE_MS = 60_000.0
MAX_OBS_AGE = 64
"""The oldest observation (in steps) a request may declare: the service keeps the actions
executed since the last observation it assimilated, so this bounds every episode's state (a
service may set a lower bound, `python -m service --max-obs-age`)."""
OWNER_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"
"""A worker's name as answers carry it (`owner`): a fleet worker's name, or HOST:PORT."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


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
    """Turn a wire array (nested lists, or a {dtype, shape, data} mapping) into numpy, refusing
    ragged, non-numeric and non-finite data (422). The service's packed arrays (msgspec structs
    with the mapping's three fields as attributes) go to `packed_array` directly.

    Rank and size are checked before numpy sees the data: at most MAX_RANK dimensions (422) and
    MAX_ELEMENTS elements (413), so no shape can make numpy allocate, overflow or raise."""
    if hasattr(payload, "__struct_fields__"):  # service.wire.step_codec.Packed, its types checked
        return packed_array(payload.dtype, payload.shape, payload.data, field)
    if isinstance(payload, Mapping):
        if set(payload) != _PACKED_KEYS:
            raise ProtocolError(422, "invalid_array", "a packed array has exactly the keys "
                                "dtype, shape and data", field)
        dtype, shape, data = payload["dtype"], payload["shape"], payload["data"]
        if (dtype not in _WIRE_DTYPES or type(shape) is not list
                or any(type(d) is not int for d in shape)
                or not isinstance(data, str | bytes)):
            raise ProtocolError(422, "invalid_array", "dtype is float32, float64 or uint8, "
                                "shape a list of integers, data base64 text or bytes", field)
        return packed_array(dtype, shape, data, field)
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
    return _finite(arr, field)


_PACKED_KEYS = frozenset(("dtype", "shape", "data"))


def packed_array(dtype: str, shape: list[int], data: str | bytes, field: str) -> np.ndarray:
    """A {dtype, shape, data} array whose parts have their types: the shape bounded before any
    product or reshape, base64 text decoded, the bytes counted, the values finite."""
    _check_shape(shape, field)
    raw = data
    if isinstance(raw, str):
        try:
            raw = base64.b64decode(raw, validate=True)
        except ValueError as e:
            raise ProtocolError(422, "invalid_array", f"bad base64 data: {e}", field) from e
    dt = np.dtype(_WIRE_DTYPES[dtype])
    if len(raw) != math.prod(shape) * dt.itemsize:
        raise ProtocolError(
            422, "invalid_array",
            f"{len(raw)} bytes do not make a {dtype} array of shape {shape}", field)
    return _finite(np.frombuffer(raw, dtype=dt).reshape(shape), field)


def _finite(arr: np.ndarray, field: str) -> np.ndarray:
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


def encode_array(arr: np.ndarray, binary: bool = False) -> dict[str, Any]:
    """Packed form of an array (base64 in JSON, raw bytes when the body is msgpack)."""
    a = np.ascontiguousarray(arr)
    if a.dtype.name not in _WIRE_DTYPES:
        a = a.astype(np.float32)
    data: str | bytes = a.tobytes() if binary else base64.b64encode(a.tobytes()).decode()
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": data}
