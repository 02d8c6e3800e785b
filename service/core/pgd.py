"""Pessimistic value by projected gradient descent over the uncertainty ball.

V_bar = min V(f) over ||f_P - c_P||_2 <= r on the perturbed coordinates P of feat. The exported
value network returns V and dV/dfeat together, so every iteration is one onnxruntime call with all
restarts of every episode in its batch (`PessimisticValue.solve`: each episode its own centre,
radius and warm start; one episode is a batch of one). One restart starts at the centre, so its
first evaluation is V(c) itself and tracking the best value of every iterate makes V_bar <= V
hold by construction. Steps are normalised-gradient steps of size step_scale * r / K, each
followed by projection onto the ball.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

ValueFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""feat [B, F] float32 -> (V [B], dV/dfeat [B, F])."""


@dataclass(frozen=True)
class PGDConfig:
    steps: int = 20
    restarts: int = 4
    step_scale: float = 2.5
    seed: int = 0
    warm_start: bool = False
    """Start one restart from the previous step's worst-case offset (scaled to the new radius)."""

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError("steps must be >= 0")
        if self.restarts < 1:
            raise ValueError("restarts must be >= 1")
        if not self.step_scale > 0:
            raise ValueError("step_scale must be > 0")


@dataclass(frozen=True)
class PGDBatch:
    """`PessimisticValue.solve` over B episodes; row b is episode b."""

    value: np.ndarray
    """[B] V at each centre."""
    pessimistic: np.ndarray
    """[B] the smallest V found in each ball (<= value)."""
    worst: np.ndarray
    """[B, F] the feat that attained it."""
    iterations: np.ndarray
    """[B] gradient steps taken (0 where r = 0)."""
    offsets: list[np.ndarray | None]
    """worst - centre on the perturbed coordinates (None where r = 0), for warm starts."""

    def row(self, b: int) -> PGDResult:
        return PGDResult(float(self.value[b]), float(self.pessimistic[b]), self.worst[b].copy(),
                         int(self.iterations[b]), self.offsets[b])


@dataclass(frozen=True)
class PGDResult:
    value: float
    """V at the centre."""
    pessimistic: float
    """The smallest V found in the ball (<= value)."""
    worst: np.ndarray
    """The feat that attained it."""
    iterations: int
    """Gradient steps taken (0 when r = 0)."""
    offset: np.ndarray | None = None
    """worst - centre on the perturbed coordinates, for warm starts."""


def ball_starts(rng: np.random.Generator, count: int, dim: int) -> np.ndarray:
    """Points uniform in the unit ball of R^dim (direction Gaussian, radius U^(1/dim))."""
    d = rng.standard_normal((count, dim))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return d * rng.random((count, 1)) ** (1.0 / dim)


class PessimisticValue:
    """PGD solver for one value network and one perturbed slice of feat.

    Random starts are drawn once (from the seed) as unit-ball points and scaled by r at each call,
    so a step's answer is reproducible, a retry gives the same number, and an episode's answer
    does not depend on which other episodes share its batch.
    """

    def __init__(self, value_fn: ValueFn, feat_size: int, perturbed: slice, config: PGDConfig):
        self.value_fn = value_fn
        self.config = config
        self.perturbed = perturbed
        self.dim = len(range(*perturbed.indices(feat_size)))
        rng = np.random.default_rng(config.seed)
        self._unit_starts = ball_starts(rng, max(config.restarts - 1, 0), self.dim).astype(
            np.float32
        )

    def value(self, center: np.ndarray) -> float:
        v, _ = self.value_fn(center[None, :].astype(np.float32, copy=False))
        return float(v[0])

    def __call__(
        self,
        center: np.ndarray,
        radius: float,
        warm_offset: np.ndarray | None = None,
        steps: int | None = None,
        restarts: int | None = None,
    ) -> PGDResult:
        """One episode: `solve` on a batch of one."""
        res = self.solve(center[None, :], np.array([radius], dtype=np.float64), [warm_offset],
                         steps=steps, restarts=restarts)
        return res.row(0)

    def _unit(self, R: int) -> np.ndarray:
        """The R - 1 unit-ball starts (drawing more than the config's count when asked)."""
        starts = self._unit_starts[: R - 1]
        if len(starts) < R - 1:
            extra = ball_starts(np.random.default_rng(self.config.seed + 1),
                                R - 1 - len(starts), self.dim).astype(np.float32)
            starts = np.concatenate([starts, extra])
        return starts

    def solve(
        self,
        centers: np.ndarray,
        radii: np.ndarray,
        warm_offsets: list[np.ndarray | None] | None = None,
        steps: int | None = None,
        restarts: int | None = None,
    ) -> PGDBatch:
        """B episodes at once: centres [B, F], radii [B]; one value call per iterate for all.

        Rows with r = 0 cost one shared value call and no iterations."""
        cfg = self.config
        K = cfg.steps if steps is None else steps
        R = cfg.restarts if restarts is None else restarts
        C = np.asarray(centers, dtype=np.float32)
        B = len(C)
        r = np.asarray(radii, dtype=np.float64).reshape(B)
        value = np.empty(B, dtype=np.float64)
        pess = np.empty(B, dtype=np.float64)
        worst = C.copy()
        iterations = np.zeros(B, dtype=np.int64)
        offsets: list[np.ndarray | None] = [None] * B
        active = (r > 0.0) & (K > 0)
        if not active.all():
            idle = np.flatnonzero(~active)
            v, _ = self.value_fn(C[idle])
            value[idle] = v
            pess[idle] = v
        idx = np.flatnonzero(active)
        n = len(idx)
        if n == 0:
            return PGDBatch(value, pess, worst, iterations, offsets)

        P = self.perturbed
        c = C[idx]
        rr = r[idx].astype(np.float32)
        X = np.repeat(c, R, axis=0)  # episode-major: rows b*R .. b*R + R - 1
        if R > 1:
            starts = self._unit(R)[None, :, :] * rr[:, None, None]  # [n, R - 1, dim]
            if cfg.warm_start and warm_offsets is not None:
                for j, b in enumerate(idx):
                    off = warm_offsets[b]
                    nrm = 0.0 if off is None else float(np.linalg.norm(off))
                    if nrm > 0:
                        starts[j, 0] = off * np.float32(float(r[b]) / nrm)
            X.reshape(n, R, -1)[:, 1:, P] += starts
        step = np.repeat((cfg.step_scale * r[idx] / K).astype(np.float32), R)[:, None]
        row_r = np.repeat(rr, R)[:, None]
        cP = X[:, P].copy() if R == 1 else np.repeat(c[:, P], R, axis=0)

        best_v = np.full(n * R, np.inf, dtype=np.float64)
        best_x = X.copy()
        v0 = np.empty(n, dtype=np.float64)
        for k in range(K + 1):
            v, g = self.value_fn(X)
            if k == 0:
                v0[:] = v.reshape(n, R)[:, 0]
            better = v < best_v
            if better.any():
                best_v[better] = v[better]
                best_x[better] = X[better]
            if k == K:
                break
            gP = g[:, P]
            norm = np.linalg.norm(gP, axis=1, keepdims=True)
            X[:, P] -= step * gP / np.maximum(norm, np.float32(1e-12))
            d = X[:, P] - cP
            dn = np.linalg.norm(d, axis=1, keepdims=True)
            scale = np.minimum(np.float32(1.0), row_r / np.maximum(dn, 1e-30))
            X[:, P] = cP + d * scale
        bv = best_v.reshape(n, R)
        pick = np.argmin(bv, axis=1)
        rows = np.arange(n)
        w = best_x.reshape(n, R, -1)[rows, pick]
        value[idx] = v0
        pess[idx] = bv[rows, pick]
        worst[idx] = w
        iterations[idx] = K
        offs = w[:, P] - c[:, P]
        for j, b in enumerate(idx):
            offsets[b] = offs[j].copy()
        return PGDBatch(value, pess, worst, iterations, offsets)
