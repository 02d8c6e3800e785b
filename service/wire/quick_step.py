"""The common step body, a msgpack map of packed arrays, parsed and checked in one pass.

Why a second path: the event loop parses every admitted step of a fleet, and the general path
(`parse_step_request`: msgpack, the tree walk that bounds any body, pydantic's validation; then
`StepChecker`) is costly there, costlier still while the engine's batches share the caches
(benchmarks/decode_cost.py measures both paths). Most steps are alike: a msgpack map with the
episode id, t, one packed array (dtype, shape, bytes) per observation input and a flat list of
floats as the nominal action. `QuickStep` accepts such a body only when every field has exactly
the type and range the general path accepts, and builds the same `StepRequest` (pydantic's
`model_construct` on values already checked) and the same arrays. Anything else (JSON, base64 or
nested-list arrays, an integer-valued float for t, an unknown key, a value out of range) returns
None and takes the general path, which gives the exact error. tests/test_quick_step.py compares
the two paths on valid and broken bodies.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from service.bundle.manifest import Manifest
from service.wire.codec import INT64_MAX, _msgpack_loads
from service.wire.names import EPISODE_ID_PATTERN, MSGPACK_TYPE
from service.wire.schema import (
    _WIRE_DTYPES,
    EPISODE_SECRET_PATTERN,
    FILTERS,
    MAX_OBS_AGE,
    MIN_DEADLINE_MS,
    EncodedArray,
    StepRequest,
)
from service.wire.validation import CheckedStep, _plain_action

_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))
_FIELDS = frozenset(StepRequest.model_fields)
_REQUIRED = frozenset(k for k, f in StepRequest.model_fields.items() if f.is_required())
_FILTERS = frozenset(FILTERS)
_ORDER = tuple(StepRequest.model_fields)
"""The fields in declaration order, as `model_validate` fills `__dict__`."""
MAX_DEADLINE_MS = 60_000.0
"""StepRequest.deadline_ms's upper bound."""


def _construct(cls: type[Any], values: dict[str, Any], fields_set: set[str]) -> Any:
    """`cls.model_construct(_fields_set=fields_set, **values)` for values that name every
    field: pydantic's own fills defaults field by field in Python, on every model. The four
    slots are BaseModel's; the tests compare the result with `model_validate`'s."""
    obj = cls.__new__(cls)
    object.__setattr__(obj, "__dict__", values)
    object.__setattr__(obj, "__pydantic_fields_set__", fields_set)
    object.__setattr__(obj, "__pydantic_extra__", None)
    object.__setattr__(obj, "__pydantic_private__", None)
    return obj


SMALL = 64
"""Arrays up to this size are checked as Python floats: on a few floats three numpy reductions
cost several times the same checks on a list."""


def _finite_within(arr: np.ndarray, low: float | None, high: float | None) -> bool:
    """All finite and within [low, high]. A small array's values compare as doubles, where
    numpy may compare in float32: a float32 value within the double bound is within its
    rounding too, so this never accepts what `_observation` refuses."""
    if arr.size <= SMALL:
        vals = arr.ravel().tolist()
        if not all(map(math.isfinite, vals)):
            return False
        if vals and low is not None and min(vals) < low:
            return False
        return not (vals and high is not None and max(vals) > high)
    if not np.isfinite(arr).all():
        return False
    if low is not None and arr.min(initial=low) < low:
        return False
    return not (high is not None and arr.max(initial=high) > high)


def _anchored(pattern: str) -> re.Pattern[str]:
    """A `^...$` pattern for `fullmatch`: Python's `$` also matches before a final newline,
    which pydantic's (Rust) regex does not."""
    return re.compile(pattern.removeprefix("^").removesuffix("$"))


_EPISODE_ID = _anchored(EPISODE_ID_PATTERN)
_SECRET = _anchored(EPISODE_SECRET_PATTERN)


class QuickStep:
    """`(StepRequest, CheckedStep)` of a common msgpack step for one manifest, or None."""

    def __init__(self, manifest: Manifest) -> None:
        self.inputs = []
        for spec in manifest.observation:
            names = ("uint8",) if spec.dtype == "uint8" else ("float32", "float64")
            size = math.prod(spec.shape)
            # the wire dtypes this input accepts: numpy's dtype and the bytes a body must carry
            wire = {n: (np.dtype(_WIRE_DTYPES[n]), size * np.dtype(_WIRE_DTYPES[n]).itemsize)
                    for n in names}
            self.inputs.append((spec.name, list(spec.shape), tuple(spec.shape), wire,
                                spec.dtype == "uint8", spec.low, spec.high))
        self.names = frozenset(spec.name for spec in manifest.observation)
        self.bounds = (list(zip(manifest.action.low, manifest.action.high, strict=True))
                       if len(manifest.action.shape) == 1 else None)

    def __call__(self, body: bytes, content_type: str | None,
                 max_bytes: int) -> tuple[StepRequest, CheckedStep] | None:
        if content_type != MSGPACK_TYPE or len(body) > max_bytes or self.bounds is None:
            return None
        data = _msgpack_loads(body)  # what it refuses, the general path refuses the same way
        if type(data) is not dict or not data.keys() <= _FIELDS or not data.keys() >= _REQUIRED:
            return None
        eid = data["episode_id"]
        t = data["t"]
        if (type(eid) is not str or _EPISODE_ID.fullmatch(eid) is None or type(t) is not int
                or not 0 <= t <= INT64_MAX):
            return None
        fields: dict[str, Any] = {"episode_id": eid, "t": t}
        if not self._optional(data, fields):
            return None
        nominal = _plain_action(data["nominal_action"], self.bounds)
        if nominal is None:
            return None
        executed = data.get("executed_action")
        executed_arr = None
        if executed is not None:
            executed_arr = _plain_action(executed, self.bounds)
            if executed_arr is None:
                return None
        fields["nominal_action"] = data["nominal_action"]
        fields["executed_action"] = executed
        observation = data["observation"]
        if type(observation) is not dict or observation.keys() != self.names:
            return None
        arrays: dict[str, np.ndarray] = {}
        payloads: dict[str, EncodedArray] = {}
        for name, shape, dims_t, wire, is_uint8, low, high in self.inputs:
            enc = observation[name]
            if type(enc) is not dict or enc.keys() != _ARRAY_KEYS:
                return None
            dtype, dims, raw = enc["dtype"], enc["shape"], enc["data"]
            kind = wire.get(dtype) if type(dtype) is str else None
            if (kind is None or type(dims) is not list or dims != shape
                    or type(raw) is not bytes or len(raw) != kind[1]
                    or any(type(d) is not int for d in dims)):
                return None
            arr = np.frombuffer(raw, dtype=kind[0]).reshape(dims_t)
            if not is_uint8:
                if not _finite_within(arr, low, high):
                    return None
                arr = arr.astype(np.float32, copy=False)
            arrays[name] = arr
            payloads[name] = _construct(EncodedArray, {"dtype": dtype, "shape": dims,
                                                       "data": raw}, set(_ARRAY_KEYS))
        fields["observation"] = payloads
        req = _construct(StepRequest, {k: fields[k] for k in _ORDER}, set(data))
        return req, CheckedStep(arrays, nominal, executed_arr)

    @staticmethod
    def _optional(data: dict[str, Any], fields: dict[str, Any]) -> bool:
        """The optional fields into `fields`, or False if one is not plainly valid."""
        age = data.get("obs_age")
        if age is not None and (type(age) is not int or not 0 <= age <= MAX_OBS_AGE):
            return False
        name = data.get("filter")
        if name is not None and (type(name) is not str or name not in _FILTERS):
            return False
        secret = data.get("episode_secret")
        if secret is not None and (type(secret) is not str or _SECRET.fullmatch(secret) is None):
            return False
        deadline = data.get("deadline_ms")
        if deadline is not None:
            if type(deadline) is not float and type(deadline) is not int:
                return False
            deadline = float(deadline)
            if not MIN_DEADLINE_MS <= deadline <= MAX_DEADLINE_MS:  # NaN fails too
                return False
        if data.get("fence") is not None:  # rare (after a move): the general path checks it
            return False
        fields.update(obs_age=age, filter=name, episode_secret=secret, deadline_ms=deadline,
                      fence=None)
        return True
