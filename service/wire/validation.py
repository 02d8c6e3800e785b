"""A step request checked against the bundle's manifest: names, shapes, dtypes, ranges, bounds.

Everything here runs before any episode state is touched, so a refused request changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import isfinite

import numpy as np

from service.bundle.manifest import ActionSpec, Manifest, ObservationInput
from service.wire.errors import ProtocolError
from service.wire.schema import StepRequest, decode_array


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

    def __call__(self, req: StepRequest) -> CheckedStep:
        if req.observation.keys() != self.names:
            given = set(req.observation)
            missing = sorted(self.names - given)
            unknown = sorted(given - self.names)
            if missing:
                raise ProtocolError(422, "missing_observation", f"missing inputs {missing}",
                                    "observation")
            raise ProtocolError(422, "unknown_observation", f"unknown inputs {unknown}",
                                "observation")
        obs = {name: _observation(req.observation[name], spec, self.fields[name])
               for name, spec in self.wanted.items()}
        nominal = _action(req.nominal_action, self.action, "nominal_action", self.low, self.high,
                          self.bounds)
        executed = None
        if req.executed_action is not None:
            executed = _action(req.executed_action, self.action, "executed_action", self.low,
                               self.high, self.bounds)
        return CheckedStep(obs, nominal, executed)


def check_step(req: StepRequest, manifest: Manifest) -> CheckedStep:
    """A step checked against the manifest (names, shapes, dtypes, ranges, action bounds)."""
    return StepChecker(manifest)(req)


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
