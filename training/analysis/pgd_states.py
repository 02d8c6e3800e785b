"""`python -m training.analysis.pgd_states`: the (feat', r) pairs a pessimistic filter meets for
real.

benchmarks/pgd_gap.py measures how far a PGD setting falls short of a long reference solve; on
random observations the radius is always q_max and the features are off every manifold, so this
writes the real thing, one episode after another in order (`episode_start` marks each first
step, so `pgd_gap --whole-episodes` runs warm starts as the service does):

- Franka, from a trained work folder: along each held-out nominal-policy episode, the filter's
  prediction feat' = (h', prior mean of s') under the recorded action, and the ACI radius
  (service.core.aci, the bundle's alpha, lambda and q_max) the filter would have used.
- Dubins, from the bundle alone (its work folder is not kept): episodes driven in envs.dubins by
  the nominal controller through the bundle's own filter in process (the service's code and
  defaults), without the slippery zone and with it (where the errors, and so the radius, grow),
  keeping each step's feat' under the nominal action and the radius the filter used. The starts
  are the task's own, from seeds apart from the closed-loop study's (0..99).

    python -m training.analysis.pgd_states --work runs/franka --bundle exported_models/franka \
        --out runs/franka/pgd_states.npz
    python -m training.analysis.pgd_states --env dubins --bundle exported_models/dubins \
        --episodes 50 --seed 1000 --slip-factor 1.5 --out runs/dubins/pgd_states.npz
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from envs.dubins import DubinsConfig, DubinsEnv, in_slip_zone, nominal_action
from service.bundle.loader import Bundle, SessionOptions
from service.bundle.manifest import Manifest, read_manifest
from service.core.aci import episode_radii
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings, aci_config
from service.wire.schema import FILTERS
from training import franka_data
from training.rssm import DynamicsRole
from training.tasks import franka
from training.world_model import load_world_model


@torch.no_grad()
def franka_states(work: Path, manifest: Manifest, split: str = "calib") -> dict[str, np.ndarray]:
    model = load_world_model(work / "world_model.pt")
    model.eval()
    d = franka_data.load_split(work / "data", split)
    cfg = aci_config(manifest.filter)
    centres, radii, starts = [], [], []
    for sl in franka.episodes(d):
        h, post, prior = franka.filtered(model, d, sl)
        act = torch.from_numpy(d.action[sl].astype(np.float32))
        h2, s2 = DynamicsRole(model)(h, post, act)
        feat = torch.cat([h2, s2], -1)[:-1].numpy()  # the last frame has no action
        errors = (post - prior).norm(dim=-1).numpy()
        radii += episode_radii(errors[:len(feat)], cfg)
        centres.append(feat)
        starts.append(np.arange(len(feat)) == 0)
    return {"center": np.concatenate(centres).astype(np.float32),
            "radius": np.asarray(radii, dtype=np.float64),
            "episode_start": np.concatenate(starts)}


@dataclass(frozen=True)
class DubinsDrive:
    """Which Dubins episodes to drive, and through which filter."""

    episodes: int = 50
    """Per condition: that many without the zone, then as many with it (seeds seed, seed+1, ...
    in each)."""
    seed: int = 1000
    slip_factor: float = 1.5
    """The zone's speed factor; 1.0 drives the no-zone episodes only."""
    filter: str = "pessimistic"
    """The filter whose decisions steer the car (the bundle's PGD defaults)."""
    max_steps: int | None = None
    threads: int = 1


def dubins_states(bundle_dir: Path, drive: DubinsDrive = DubinsDrive()) -> dict[str, np.ndarray]:
    """Drive the episodes and keep, per step, feat' (FilterState.imagined) and the radius;
    beside them `in_zone` (the car is in the zone at this step), `slip_factor` (the episode's),
    `intervened` (the driving filter's decision) and `episode_seed`."""
    bundle = Bundle.load(bundle_dir, SessionOptions(intra_op_threads=drive.threads))
    safety = SafetyFilter(LatentModel(bundle), FilterSettings.from_defaults(bundle.manifest.filter))
    base = DubinsConfig()
    if drive.max_steps is not None:
        base = replace(base, max_steps=drive.max_steps)
    configs = [base.no_slip()]
    if drive.slip_factor != 1.0:
        configs.append(replace(base, slip_factor=drive.slip_factor))
    cols: dict[str, list] = {k: [] for k in ("center", "radius", "episode_start", "in_zone",
                                             "slip", "intervened", "episode_seed")}
    for cfg in configs:
        env = DubinsEnv(cfg)
        for seed in range(drive.seed, drive.seed + drive.episodes):
            obs, info = env.reset(seed=seed)
            state, t, outcome = None, 0, None
            while outcome is None:
                nominal = np.array([nominal_action(info["state"], cfg)], dtype=np.float32)
                decision, state = safety.step(state, obs, nominal, drive.filter, anchor=t == 0)
                assert state.imagined is not None
                cols["center"].append(state.imagined)
                cols["radius"].append(decision.radius)
                cols["episode_start"].append(t == 0)
                # in the zone now (info["in_zone"] says where the last step started)
                cols["in_zone"].append(bool(in_slip_zone(info["state"], cfg)))
                cols["slip"].append(cfg.slip_factor)
                cols["intervened"].append(decision.intervened)
                cols["episode_seed"].append(seed)
                obs, _, _, _, info = env.step(decision.action)
                outcome = info["outcome"]
                t += 1
    return {"center": np.stack(cols["center"]).astype(np.float32),
            "radius": np.asarray(cols["radius"], dtype=np.float64),
            "episode_start": np.asarray(cols["episode_start"], dtype=bool),
            "in_zone": np.asarray(cols["in_zone"], dtype=bool),
            "slip_factor": np.asarray(cols["slip"], dtype=np.float64),
            "intervened": np.asarray(cols["intervened"], dtype=bool),
            "episode_seed": np.asarray(cols["episode_seed"], dtype=np.int64)}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.analysis.pgd_states", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="franka", choices=["franka", "dubins"])
    ap.add_argument("--bundle", type=Path, default=None,
                    help="default: exported_models/<env>")
    ap.add_argument("--out", type=Path, required=True)
    fr = ap.add_argument_group("franka (from a trained work folder)")
    fr.add_argument("--work", type=Path, default=Path("runs/franka"))
    fr.add_argument("--split", default="calib", choices=["calib", "train"])
    du = ap.add_argument_group("dubins (episodes driven through the bundle's filter)")
    d0 = DubinsDrive()
    du.add_argument("--episodes", type=int, default=d0.episodes,
                    help="episodes per condition (no zone, then the zone)")
    du.add_argument("--seed", type=int, default=d0.seed, help="first episode seed")
    du.add_argument("--slip-factor", type=float, default=d0.slip_factor,
                    help="the zone's speed factor (1.0: no-zone episodes only)")
    du.add_argument("--filter", default=d0.filter, choices=FILTERS,
                    help="the filter that steers the car")
    du.add_argument("--max-steps", type=int, default=None)
    du.add_argument("--threads", type=int, default=d0.threads, help="onnxruntime threads")
    a = ap.parse_args(argv)
    bundle = a.bundle or Path("exported_models") / a.env
    if not (bundle / "manifest.json").is_file():
        ap.error(f"{bundle / 'manifest.json'} does not exist")
    if a.env == "franka":
        if not (a.work / "world_model.pt").is_file():
            ap.error(f"{a.work / 'world_model.pt'} does not exist")
        states = franka_states(a.work, read_manifest(bundle), a.split)
    else:
        if a.episodes < 1 or not a.slip_factor > 0 or (a.max_steps is not None
                                                       and a.max_steps < 1):
            ap.error("--episodes and --max-steps must be >= 1, --slip-factor > 0")
        states = dubins_states(bundle, DubinsDrive(
            episodes=a.episodes, seed=a.seed, slip_factor=a.slip_factor, filter=a.filter,
            max_steps=a.max_steps, threads=a.threads))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(a.out, **states)
    r = states["radius"]
    print(f"wrote {a.out}: {len(r)} states, {int(states['episode_start'].sum())} episodes, "
          f"radius mean {r.mean():.3f} (max {r.max():.3f})")
    if "in_zone" in states:
        z = states["in_zone"]
        print(f"  in the zone: {int(z.sum())} states, radius mean "
              f"{r[z].mean() if z.any() else float('nan'):.3f}; "
              f"{a.filter} intervened on {int(states['intervened'].sum())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
