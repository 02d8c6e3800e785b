"""A step request checked against the bundle's manifest: names, shapes, dtypes, ranges, bounds.

Everything here runs before any episode state is touched, so a refused request changes nothing.
The common step (raw-byte arrays of the input's own dtype and shape, flat float actions) is
accepted without numpy's per-call costs where it can be (a step's checks run on the event
loop); anything else, and every refusal, goes the general way, which words the error.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from math import isfinite
from typing import Any

import numpy as np

from service.bundle.manifest import ActionSpec, Manifest, ObservationInput
from service.wire.errors import ProtocolError
from service.wire.schema import _WIRE_DTYPES, decode_array


@dataclass(frozen=True)
class CheckedStep:
    observation: dict[str, np.ndarray]
    nominal: np.ndarray
    executed: np.ndarray | None


class StepChecker:
    """`check_step` for one manifest, with what it reads from the manifest worked out once (the
    service checks every step of every robot against the same bundle)."""

    def __init__(self, manifest: Manifest) -> None:
        self.wanted = {o.name: o for o in manifest.observation}
        self.names = set(self.wanted)
        self.fields = {name: f"observation.{name}" for name in self.wanted}
        self.action = manifest.action
        self.low = np.asarray(manifest.action.low)
        self.high = np.asarray(manifest.action.high)
        self.bounds = (list(zip(manifest.action.low, manifest.action.high, strict=True))
                       if len(manifest.action.shape) == 1 else None)
        """Per-component (low, high) of a flat action, for `_plain_action`."""
        self.raw = {}
        """Per input: what `_raw` accepts (shape, the wire dtypes with the bytes they take)."""
        for spec in manifest.observation:
            names = ("uint8",) if spec.dtype == "uint8" else ("float32", "float64")
            size = math.prod(spec.shape)
            wire = {n: (np.dtype(_WIRE_DTYPES[n]), size * np.dtype(_WIRE_DTYPES[n]).itemsize)
                    for n in names}
            self.raw[spec.name] = (list(spec.shape), tuple(spec.shape), wire,
                                   spec.dtype == "uint8", spec.low, spec.high)

    def __call__(self, req: Any) -> CheckedStep:
        """`req`: a service.wire.step_codec.StepRequest (its arrays nested lists or packed)."""
        if req.observation.keys() != self.names:
            given = set(req.observation)
            missing = sorted(self.names - given)
            unknown = sorted(given - self.names)
            if missing:
                raise ProtocolError(422, "missing_observation", f"missing inputs {missing}",
                                    "observation")
            raise ProtocolError(422, "unknown_observation", f"unknown inputs {unknown}",
                                "observation")
        obs = {}
        for name, spec in self.wanted.items():
            payload = req.observation[name]
            arr = self._raw(payload, self.raw[name])
            obs[name] = arr if arr is not None else _observation(payload, spec, self.fields[name])
        nominal = _action(req.nominal_action, self.action, "nominal_action", self.low, self.high,
                          self.bounds)
        executed = None
        if req.executed_action is not None:
            executed = _action(req.executed_action, self.action, "executed_action", self.low,
                               self.high, self.bounds)
        return CheckedStep(obs, nominal, executed)

    @staticmethod
    def _raw(payload: Any, raw: tuple[Any, ...]) -> np.ndarray | None:
        """A packed array of raw bytes with the input's dtype and shape, finite and in range,
        as the general path would make it; None for anything else."""
        if type(payload) is list or isinstance(payload, Mapping):
            return None
        shape, dims, wire, is_uint8, low, high = raw
        kind = wire.get(payload.dtype)
        data = payload.data
        if (kind is None or payload.shape != shape or type(data) is not bytes
                or len(data) != kind[1]):
            return None
        arr = np.frombuffer(data, dtype=kind[0]).reshape(dims)
        if is_uint8:
            return arr
        if not _finite_within(arr, low, high):
            return None
        return arr.astype(np.float32, copy=False)


def check_step(req: Any, manifest: Manifest) -> CheckedStep:
    """A step checked against the manifest (names, shapes, dtypes, ranges, action bounds)."""
    return StepChecker(manifest)(req)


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


def _observation(payload: object, spec: ObservationInput, field: str) -> np.ndarray:
    arr = decode_array(payload, field)
    if list(arr.shape) != list(spec.shape):
        raise ProtocolError(
            422, "wrong_shape", f"shape {list(arr.shape)}, the bundle expects {spec.shape}", field
        )
    if spec.dtype == "uint8":
        if arr.dtype != np.uint8:
            if arr.dtype.kind != "f" or not np.array_equal(arr, np.round(arr)):
                raise ProtocolError(422, "wrong_dtype", "expected uint8 values", field)
            if arr.min(initial=0) < 0 or arr.max(initial=0) > 255:
                raise ProtocolError(422, "out_of_range", "uint8 values lie in [0, 255]", field)
        arr = arr.astype(np.uint8, copy=False)
    else:
        if arr.dtype.kind != "f":
            raise ProtocolError(422, "wrong_dtype", f"expected float data, got {arr.dtype}", field)
        if spec.low is not None and arr.min(initial=spec.low) < spec.low:
            raise ProtocolError(422, "out_of_range", f"values below {spec.low}", field)
        if spec.high is not None and arr.max(initial=spec.high) > spec.high:
            raise ProtocolError(422, "out_of_range", f"values above {spec.high}", field)
        arr = arr.astype(np.float32, copy=False)
    return arr


def _plain_action(payload: object, bounds: list[tuple[float, float]] | None) -> np.ndarray | None:
    """The common action, a flat list of finite floats within bounds, accepted without numpy's
    per-call cost (a step's checks run on the event loop); None for anything else, which the
    rest of `_action` then accepts or refuses with its exact error. The same float64
    comparisons and the same float32 array."""
    if bounds is None or type(payload) is not list or len(payload) != len(bounds):
        return None
    for x, (lo, hi) in zip(payload, bounds, strict=True):
        # type(x) is float: no bool, int or nested list
        if type(x) is not float or not (isfinite(x) and lo <= x <= hi):
            return None
    return np.array(payload, dtype=np.float32)


def _action(payload: object, spec: ActionSpec, field: str, low: np.ndarray | None = None,
            high: np.ndarray | None = None,
            bounds: list[tuple[float, float]] | None = None) -> np.ndarray:
    plain = _plain_action(payload, bounds)
    if plain is not None:
        return plain
    arr = decode_array(payload, field)
    if arr.dtype.kind != "f":
        raise ProtocolError(422, "wrong_dtype", "actions are float arrays", field)
    if list(arr.shape) != list(spec.shape):
        raise ProtocolError(
            422, "wrong_shape", f"shape {list(arr.shape)}, the bundle expects {spec.shape}", field
        )
    flat = arr.reshape(-1)
    low = np.asarray(spec.low) if low is None else low
    high = np.asarray(spec.high) if high is None else high
    bad = np.nonzero((flat < low) | (flat > high))[0]
    if bad.size:
        i = int(bad[0])
        raise ProtocolError(
            422,
            "action_out_of_bounds",
            f"component {i} = {flat[i]:.6g} is outside [{low[i]:.6g}, {high[i]:.6g}]",
            field,
        )
    return arr.astype(np.float32)
