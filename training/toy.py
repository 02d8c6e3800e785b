"""The analytic toy bundle (docs/design.md, The bundle): a point in the plane, an obstacle at the
unit disc.

The latent is the state itself and every network has a closed form, so the filter's numbers can be
checked exactly: V(s) = ||s|| - 1, and the worst value over the ball of radius r around s' is
V_bar = ||s'|| - r - 1 for r < ||s'||. Tests and benchmarks lean on that identity.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from service.bundle.manifest import (
    ActionSpec,
    CalibrationRecord,
    FilterDefaults,
    LatentLayout,
    Manifest,
    ObservationInput,
    TrainingRecord,
)
from training.export import write_bundle

__all__ = ["NAME", "VERSION", "build_toy", "toy_networks"]

NAME = "toy"
VERSION = "1.0.0"
STEP = 0.1
"""s' = s + STEP * a."""
_EPS = 1e-12
"""Norm floor: the gradient and the policy are 0 at the origin instead of NaN."""

GAMMA = 0.9999
DATA_RADIUS = 3.0
"""The baselines' toy: transitions ending beyond this radius are out of the "training data"."""
OOD_THRESHOLD = 0.5

DESCRIPTION = (
    "Analytic toy bundle: the latent is the planar state s itself, dynamics s' = s + 0.1 a with "
    "a in [-1, 1]^2, value V(s) = ||s||_2 - 1 (the unit disc at the origin is the obstacle), "
    "margin l = V, safety policy a = s / ||s||. No learning involved: for the prior s' and any "
    "radius r < ||s'||, the pessimistic value is exactly V_bar = ||s'|| - r - 1. Baselines: "
    "critic Q(s, a) = (1 - gamma) l(s) + gamma min(l(s), V(s + 0.1 a)); OOD score "
    "relu(||s + 0.1 a|| - 3) with threshold 0.5; UNISafe value min(||s|| - 1, 3.5 - ||s||)."
)


def _norm(s: Tensor) -> Tensor:
    return torch.sqrt((s * s).sum(dim=-1))


class ToyEncoder(nn.Module):
    """embed = state."""

    def forward(self, state: Tensor) -> Tensor:
        return state.clone()


class ToyDynamics(nn.Module):
    """h_next = h (zero-width), prior = s + 0.1 a."""

    def forward(self, h: Tensor, s: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        return h.clone(), s + STEP * action


class ToyPosterior(nn.Module):
    """post = embed; h is part of the role's signature even though nothing reads it."""

    def forward(self, h: Tensor, embed: Tensor) -> Tensor:
        del h
        return embed.clone()


class ToyValue(nn.Module):
    """V = ||s|| - 1 and dV/ds = s / max(||s||, 1e-12)."""

    def forward(self, feat: Tensor) -> tuple[Tensor, Tensor]:
        n = _norm(feat)
        return n - 1.0, feat / n.clamp_min(_EPS).unsqueeze(-1)


class ToyPolicy(nn.Module):
    """a = s / max(||s||, 1e-12): straight away from the obstacle."""

    def forward(self, feat: Tensor) -> Tensor:
        return feat / _norm(feat).clamp_min(_EPS).unsqueeze(-1)


class ToyMargin(nn.Module):
    """l = V = ||s|| - 1."""

    def forward(self, feat: Tensor) -> Tensor:
        return _norm(feat) - 1.0


class ToyCritic(nn.Module):
    """ACoFi's Q(s, a) = (1 - gamma) l(s) + gamma min(l(s), V(s + 0.1 a)), exact for the toy."""

    def forward(self, feat: Tensor, action: Tensor) -> Tensor:
        margin = _norm(feat) - 1.0
        v_next = _norm(feat + STEP * action) - 1.0
        return (1 - GAMMA) * margin + GAMMA * torch.minimum(margin, v_next)


class ToyOOD(nn.Module):
    """UNISafe's score stand-in: how far the transition ends outside the data disc (radius 3)."""

    def forward(self, h: Tensor, s: Tensor, action: Tensor) -> Tensor:
        del h
        return torch.relu(_norm(s + STEP * action) - DATA_RADIUS)


class ToyUnisafeValue(nn.Module):
    """V_u = min(||s|| - 1, 3.5 - ||s||): the obstacle, and the edge of the known region."""

    def forward(self, feat: Tensor) -> tuple[Tensor, Tensor]:
        n = _norm(feat)
        unit = feat / n.clamp_min(_EPS).unsqueeze(-1)
        inner = n - 1.0
        outer = DATA_RADIUS + OOD_THRESHOLD - n
        near = (inner <= outer).unsqueeze(-1)
        return torch.minimum(inner, outer), torch.where(near, unit, -unit)


def toy_networks(batch: int = 4) -> dict[str, tuple[nn.Module, tuple[Tensor, ...]]]:
    """Every role with seeded example inputs (the values only steer the parity check)."""
    gen = torch.Generator().manual_seed(0)

    def rand(*shape: int) -> Tensor:
        return 2.0 * torch.randn(*shape, generator=gen)

    h = torch.zeros(batch, 0)
    s = rand(batch, 2)
    a = torch.rand(batch, 2, generator=gen) * 2 - 1
    return {
        "encoder": (ToyEncoder(), (s,)),
        "dynamics": (ToyDynamics(), (h, s, a)),
        "posterior": (ToyPosterior(), (h, s)),
        "value": (ToyValue(), (s,)),
        "policy": (ToyPolicy(), (s,)),
        "margin": (ToyMargin(), (s,)),
        "critic": (ToyCritic(), (s, a)),
        "ood": (ToyOOD(), (h, s * 2.0, a)),
        "unisafe_value": (ToyUnisafeValue(), (s,)),
    }


def build_toy(out_dir: Path | str) -> Manifest:
    """Write the toy bundle to out_dir and return its verified manifest."""
    return write_bundle(
        Path(out_dir),
        name=NAME,
        version=VERSION,
        observation=[ObservationInput(name="state", shape=[2], low=-10.0, high=10.0)],
        action=ActionSpec(shape=[2], low=[-1.0, -1.0], high=[1.0, 1.0]),
        latent=LatentLayout(deter_size=0, stoch_size=2, stoch_kind="identity", embed_size=2),
        filter=FilterDefaults(
            delta=0.0,
            gamma=GAMMA,
            aci_alpha=0.2,
            aci_lambda=0.05,
            window=None,
            q_max=0.5,
            pgd_steps=20,
            pgd_restarts=4,
            pgd_step_scale=2.5,
            default_filter="pessimistic",
            acofi_q_max=0.5,
            ood_threshold=OOD_THRESHOLD,
            ood_penalty=1.0,
        ),
        networks=toy_networks(),
        calibration=CalibrationRecord(method="fixed by design (analytic toy): q_max = 0.5"),
        training=TrainingRecord(dataset="analytic", seed=0),
        description=DESCRIPTION,
    )
