"""A bundle with random weights at Franka size, so step latency can be measured before training.

`python -m benchmarks.synthetic_bundle --out DIR [--seed 0] [--preset franka|franka_full|small]`

The networks have the shapes a DreamerV3-like world model for the Franka task would have (two
64x64 RGB cameras as uint8 HWC plus proprioception, a CNN per camera, a GRU with a 512-wide
deterministic state, 1024 Gaussian stochastic units, a 1536 -> 512x3 -> 1 value network with
LayerNorm and SiLU), but their weights are random: only the timing means anything.

Presets:

- ``franka``: the sizes the benchmarks report on, held under 20 MB (a committable bundle). The
  value network and the feat width (512 + 1024) are the ones the latency targets are about; to
  fit the cap, the two cameras share one CNN's weights (the compute is still one CNN pass per
  camera), each camera's 4096 features are projected to 64 before the embed, and the GRU reads a
  256-wide input projection of concat(s, a).
- ``franka_full``: the wider variant (separate CNNs, 8192 + 128 -> 1024 embed, 512-wide GRU
  input and hidden layers), about 3x the cap; built only to show how latency scales with size.
- ``small``: tiny sizes with the same structure, so tests build one in a few seconds.

delta is set so that roughly half of the steps intervene under `latentsafe`: it is the median of
V(feat') over 16 random episodes of 50 steps run through the torch modules before export (random
observations and nominal actions, the filter's own recursion; measured through the filter it
gives 40 to 50 % under `latentsafe`); `pessimistic` then intervenes more often.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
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
from training.export import MLP, ValueAndGrad, write_bundle

__all__ = ["PRESETS", "Preset", "SyntheticNets", "build_synthetic", "main", "make_networks"]

MB = 1_000_000
CAMERAS = ("wrist_rgb", "top_rgb")
PROPRIO = "proprio"


@dataclass(frozen=True)
class Preset:
    """Every size of the synthetic world model; see the module docstring for the choices."""

    image: int
    cnn_depths: tuple[int, ...]
    share_cnn: bool
    camera_proj: int | None
    """Per-camera Linear after the CNN flatten (None: the flatten goes straight to the embed)."""
    proprio_size: int
    proprio_hidden: int
    embed: int
    deter: int
    stoch: int
    gru_input: int
    prior_hidden: int
    post_hidden: int
    value_hidden: tuple[int, ...]
    policy_hidden: int
    margin_hidden: int
    action: int
    q_max: float
    pgd_steps: int
    pgd_restarts: int
    max_bytes: int | None
    """Refuse to write a bundle larger than this (None: no cap)."""


PRESETS: dict[str, Preset] = {
    "franka": Preset(
        image=64, cnn_depths=(32, 64, 128, 256), share_cnn=True, camera_proj=64,
        proprio_size=18, proprio_hidden=64, embed=256, deter=512, stoch=1024, gru_input=256,
        prior_hidden=256, post_hidden=256, value_hidden=(512, 512, 512), policy_hidden=128,
        margin_hidden=32, action=7, q_max=2.0, pgd_steps=20, pgd_restarts=4, max_bytes=20 * MB,
    ),
    "franka_full": Preset(
        image=64, cnn_depths=(32, 64, 128, 256), share_cnn=False, camera_proj=None,
        proprio_size=18, proprio_hidden=128, embed=1024, deter=512, stoch=1024, gru_input=512,
        prior_hidden=512, post_hidden=512, value_hidden=(512, 512, 512), policy_hidden=512,
        margin_hidden=256, action=7, q_max=2.0, pgd_steps=20, pgd_restarts=4, max_bytes=None,
    ),
    "small": Preset(
        image=16, cnn_depths=(4, 8), share_cnn=False, camera_proj=8,
        proprio_size=4, proprio_hidden=8, embed=16, deter=8, stoch=6, gru_input=8,
        prior_hidden=8, post_hidden=8, value_hidden=(16, 16), policy_hidden=8,
        margin_hidden=8, action=3, q_max=2.0, pgd_steps=5, pgd_restarts=3, max_bytes=1 * MB,
    ),
}


class CameraCNN(nn.Module):
    """DreamerV3-style: uint8 HWC -> [0, 1) - 0.5, stride-2 4x4 convs with SiLU, flatten."""

    def __init__(self, depths: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 3
        for d in depths:
            layers += [nn.Conv2d(width, d, kernel_size=4, stride=2, padding=1), nn.SiLU()]
            width = d
        self.net = nn.Sequential(*layers)

    def forward(self, img: Tensor) -> Tensor:
        x = img.to(torch.float32).permute(0, 3, 1, 2) / 255.0 - 0.5
        return self.net(x).flatten(1)


class Encoder(nn.Module):
    """One CNN pass per camera (weights optionally shared), an MLP of proprio, a Linear to embed."""

    def __init__(self, p: Preset) -> None:
        super().__init__()
        cnn_a = CameraCNN(p.cnn_depths)
        self.cnns = nn.ModuleList([cnn_a, cnn_a if p.share_cnn else CameraCNN(p.cnn_depths)])
        flat = p.cnn_depths[-1] * (p.image // 2 ** len(p.cnn_depths)) ** 2
        if p.camera_proj is None:
            self.proj: nn.Module = nn.Identity()
            cam = flat
        else:
            self.proj = nn.Sequential(nn.Linear(flat, p.camera_proj), nn.SiLU())
            cam = p.camera_proj
        self.proprio = MLP(p.proprio_size, [p.proprio_hidden], p.proprio_hidden,
                           final_activation="silu")
        self.out = nn.Linear(2 * cam + p.proprio_hidden, p.embed)

    def forward(self, wrist_rgb: Tensor, top_rgb: Tensor, proprio: Tensor) -> Tensor:
        parts = [self.proj(cnn(img)) for cnn, img in zip(self.cnns, (wrist_rgb, top_rgb),
                                                          strict=True)]
        return self.out(torch.cat([*parts, self.proprio(proprio)], dim=-1))


class Dynamics(nn.Module):
    """h' = GRUCell(Linear(concat(s, a)), h); prior mean = MLP(h')."""

    def __init__(self, p: Preset) -> None:
        super().__init__()
        self.inp = nn.Sequential(nn.Linear(p.stoch + p.action, p.gru_input), nn.SiLU())
        self.gru = nn.GRUCell(p.gru_input, p.deter)
        self.prior = MLP(p.deter, [p.prior_hidden], p.stoch)

    def forward(self, h: Tensor, s: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        h_next = self.gru(self.inp(torch.cat([s, action], dim=-1)), h)
        return h_next, self.prior(h_next)


class Posterior(nn.Module):
    """Posterior mean = MLP(concat(h, embed))."""

    def __init__(self, p: Preset) -> None:
        super().__init__()
        self.net = MLP(p.deter + p.embed, [p.post_hidden], p.stoch)

    def forward(self, h: Tensor, embed: Tensor) -> Tensor:
        return self.net(torch.cat([h, embed], dim=-1))


class Margin(nn.Module):
    """l(feat) as a [B] vector."""

    def __init__(self, p: Preset) -> None:
        super().__init__()
        self.net = MLP(p.deter + p.stoch, [p.margin_hidden], 1)

    def forward(self, feat: Tensor) -> Tensor:
        return self.net(feat).squeeze(-1)


@dataclass
class SyntheticNets:
    encoder: Encoder
    dynamics: Dynamics
    posterior: Posterior
    value: ValueAndGrad
    policy: MLP
    margin: Margin

    def modules(self) -> dict[str, nn.Module]:
        return {
            "encoder": self.encoder, "dynamics": self.dynamics, "posterior": self.posterior,
            "value": self.value, "policy": self.policy, "margin": self.margin,
        }

    def parameter_count(self) -> int:
        """Unique parameters (a shared CNN counts once, as it is stored once)."""
        seen: dict[int, int] = {}
        for m in self.modules().values():
            for q in m.parameters():
                seen[id(q)] = q.numel()
        return sum(seen.values())


def make_networks(p: Preset, seed: int) -> SyntheticNets:
    """Random-weight modules (torch default initialisation, seeded)."""
    torch.manual_seed(seed)
    F = p.deter + p.stoch
    value_mlp = MLP(F, list(p.value_hidden), 1, layer_norm=True)
    nets = SyntheticNets(
        encoder=Encoder(p),
        dynamics=Dynamics(p),
        posterior=Posterior(p),
        value=ValueAndGrad(value_mlp),
        policy=MLP(F, [p.policy_hidden], p.action, final_activation="tanh"),
        margin=Margin(p),
    )
    for m in nets.modules().values():
        m.eval()
    return nets


def observation_specs(p: Preset) -> list[ObservationInput]:
    cams = [
        ObservationInput(name=c, shape=[p.image, p.image, 3], dtype="uint8", low=0, high=255)
        for c in CAMERAS
    ]
    return [*cams, ObservationInput(name=PROPRIO, shape=[p.proprio_size], low=-10.0, high=10.0)]


def _random_obs(p: Preset, n: int, gen: torch.Generator) -> tuple[Tensor, ...]:
    imgs = [torch.randint(0, 256, (n, p.image, p.image, 3), generator=gen, dtype=torch.uint8)
            for _ in CAMERAS]
    proprio = torch.rand(n, p.proprio_size, generator=gen) * 20.0 - 10.0
    return (*imgs, proprio)


def _actions(p: Preset, n: int, gen: torch.Generator) -> Tensor:
    return torch.rand(n, p.action, generator=gen) * 2.0 - 1.0


@torch.no_grad()
def median_value(nets: SyntheticNets, p: Preset, seed: int, episodes: int = 16,
                 steps: int = 50) -> float:
    """Median V(feat') along random episodes, run the way the filter runs them (batched)."""
    gen = torch.Generator().manual_seed(seed + 1)
    h = torch.zeros(episodes, p.deter)
    s = nets.posterior(h, nets.encoder(*_random_obs(p, episodes, gen)))
    a = _actions(p, episodes, gen)
    values = []
    for t in range(steps):
        if t > 0:
            h, _ = nets.dynamics(h, s, a)
            s = nets.posterior(h, nets.encoder(*_random_obs(p, episodes, gen)))
        a = _actions(p, episodes, gen)
        h_pred, s_pred = nets.dynamics(h, s, a)
        v, _ = nets.value(torch.cat([h_pred, s_pred], dim=-1))
        values.append(v)
    return float(torch.cat(values).median())


def _examples(nets: SyntheticNets, p: Preset, gen: torch.Generator, batch: int = 4
              ) -> dict[str, tuple[Tensor, ...]]:
    obs = _random_obs(p, batch, gen)
    with torch.no_grad():
        embed = nets.encoder(*obs)
    h = torch.randn(batch, p.deter, generator=gen)
    s = torch.randn(batch, p.stoch, generator=gen)
    feat = torch.randn(batch, p.deter + p.stoch, generator=gen)
    return {
        "encoder": obs,
        "dynamics": (h, s, _actions(p, batch, gen)),
        "posterior": (h, embed),
        "value": (feat,),
        "policy": (feat,),
        "margin": (feat,),
    }


def bundle_bytes(out_dir: Path | str) -> int:
    return sum(f.stat().st_size for f in Path(out_dir).iterdir() if f.is_file())


def build_synthetic(out_dir: Path | str, preset: str = "franka", seed: int = 0) -> Manifest:
    """Write the preset's random-weight bundle to out_dir and return its verified manifest."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    p = PRESETS[preset]
    nets = make_networks(p, seed)
    params = nets.parameter_count()
    if p.max_bytes is not None and 4 * params > p.max_bytes:
        raise ValueError(f"preset {preset}: {params:,d} float32 parameters exceed "
                         f"{p.max_bytes:,d} bytes")
    delta = median_value(nets, p, seed)
    gen = torch.Generator().manual_seed(seed + 2)
    examples = _examples(nets, p, gen)
    F = p.deter + p.stoch
    manifest = write_bundle(
        Path(out_dir),
        name=f"synthetic-{preset.replace('_', '-')}",
        version="0.0.0",
        observation=observation_specs(p),
        action=ActionSpec(shape=[p.action], low=[-1.0] * p.action, high=[1.0] * p.action),
        latent=LatentLayout(deter_size=p.deter, stoch_size=p.stoch, stoch_kind="gaussian",
                            embed_size=p.embed),
        filter=FilterDefaults(delta=delta, q_max=p.q_max, pgd_steps=p.pgd_steps,
                              pgd_restarts=p.pgd_restarts),
        networks={role: (m, examples[role]) for role, m in nets.modules().items()},
        calibration=CalibrationRecord(method="none: random weights; q_max fixed at "
                                      f"{p.q_max} for timing"),
        training=TrainingRecord(
            dataset="none (random weights, for latency benchmarks only)",
            seed=seed,
            metrics={"preset": preset, "parameters": params, "feat_size": F,
                     "delta_rule": "median V(feat') over 16 random episodes x 50 steps"},
        ),
        description=(
            f"Synthetic {preset} bundle with random weights (seed {seed}): shapes of a "
            "DreamerV3-like world model for the Franka task, numbers meaningless. For latency "
            "benchmarks only (benchmarks/synthetic_bundle.py)."
        ),
    )
    size = bundle_bytes(out_dir)
    if p.max_bytes is not None and size > p.max_bytes:
        raise ValueError(f"bundle {out_dir} is {size:,d} bytes, over the {p.max_bytes:,d} cap")
    return manifest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.synthetic_bundle",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="bundle folder to write")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", choices=sorted(PRESETS), default="franka")
    a = ap.parse_args(argv)
    m = build_synthetic(a.out, a.preset, a.seed)
    print(f"bundle {m.name} -> {a.out}: {bundle_bytes(a.out) / MB:.2f} MB, "
          f"{m.training.metrics['parameters']:,d} parameters, delta {m.filter.delta:.6g}")
    for role, net in m.networks.items():
        print(f"  {role:<10} {(a.out / net.file).stat().st_size / MB:8.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
