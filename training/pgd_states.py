"""`python -m training.pgd_states`: the (feat', r) pairs a pessimistic filter meets for real.

benchmarks/pgd_gap.py measures how far a PGD setting falls short of a long reference solve; on
random observations the radius is always q_max and the features are off every manifold, so this
writes the real thing from a trained Franka work folder: along each held-out nominal-policy
episode, the filter's prediction feat' = (h', prior mean of s') under the recorded action, and
the ACI radius (service.aci, the bundle's alpha, lambda and q_max) the filter would have used.

    python -m training.pgd_states --work runs/franka --bundle exported_models/franka \
        --out runs/franka/pgd_states.npz
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from service.aci import episode_radii
from service.bundle import Manifest, read_manifest
from training import franka, franka_data
from training.rssm import DynamicsRole
from training.world_model import load_world_model


@torch.no_grad()
def franka_states(work: Path, manifest: Manifest, split: str = "calib") -> dict[str, np.ndarray]:
    model = load_world_model(work / "world_model.pt")
    model.eval()
    d = franka_data.load_split(work / "data", split)
    cfg = manifest.filter.aci()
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


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.pgd_states", description=__doc__)
    ap.add_argument("--work", type=Path, default=Path("runs/franka"))
    ap.add_argument("--bundle", type=Path, default=Path("exported_models/franka"))
    ap.add_argument("--split", default="calib", choices=["calib", "train"])
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    for f in (a.work / "world_model.pt", a.bundle / "manifest.json"):
        if not f.is_file():
            ap.error(f"{f} does not exist")
    states = franka_states(a.work, read_manifest(a.bundle), a.split)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(a.out, **states)
    r = states["radius"]
    print(f"wrote {a.out}: {len(r)} states, {int(states['episode_start'].sum())} episodes, "
          f"radius mean {r.mean():.3f} (q_max {r.max():.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
