"""`python -m training.analysis.latent_geometry`: how far failure is from each state in the
ball's metric.

The pessimistic filter asks whether any point within the ACI radius of feat' has V <= delta, on
the perturbed (stochastic) coordinates. Whether that is caution or paranoia depends on where the
data's failed states lie in those coordinates: if the nearest recorded failure of a state 15 cm
from the vase is closer than q_max, the ball reaches real failures and intervening is what the
method should do; if it is much farther, V_bar is falling off the data's manifold. This measures
it on a Franka work folder's training bank, by clearance band (the graded margin's metres).

    python -m training.analysis.latent_geometry --work runs/franka --bundle exported_models/franka \
        --json docs/results/franka_geometry.json
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from service.bundle.manifest import read_manifest
from service.core.aci import ACIConfig, episode_radii
from service.core.settings import aci_config
from training import franka_data
from training.quality import auroc
from training.rssm import RSSM
from training.tasks import franka
from training.world_model import load_world_model

BANDS: tuple[tuple[float, float], ...] = ((0.0, 0.03), (0.03, 0.1), (0.1, 0.2), (0.2, 10.0))
"""Clearance bands in metres (the graded margin saturates at 0.1 m)."""


def nearest(queries: np.ndarray, refs: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Euclidean distance from every query row to its nearest reference row."""
    out = np.empty(len(queries))
    r2 = (refs * refs).sum(1)
    for i in range(0, len(queries), chunk):
        q = queries[i:i + chunk]
        d2 = (q * q).sum(1)[:, None] - 2 * q @ refs.T + r2[None, :]
        out[i:i + chunk] = np.sqrt(np.maximum(d2.min(1), 0.0))
    return out


def geometry(work: Path, aci: ACIConfig, per_band: int = 500, seed: int = 0) -> dict[str, Any]:
    train = franka_data.load_split(work / "data", "train")
    bank = torch.load(work / "bank.pt").numpy()
    if len(bank) != len(train.proprio):
        raise ValueError(f"bank.pt has {len(bank)} rows for {len(train.proprio)} frames")
    model = load_world_model(work / "world_model.pt")
    model.eval()
    s = bank[:, model.cfg.deter:].astype(np.float64)
    clr = franka.vase_clearance(train)
    failed = s[clr < 0]
    if len(failed) == 0:
        raise ValueError(f"{work}: the training data hold no failed state to measure against")
    rng = np.random.default_rng(seed)
    rows = []
    for lo, hi in BANDS:
        idx = np.flatnonzero((clr >= lo) & (clr < hi))
        if len(idx) == 0:
            continue
        idx = rng.choice(idx, min(per_band, len(idx)), replace=False)
        d = nearest(s[idx], failed)
        pct = {f"p{q}": float(np.percentile(d, q)) for q in (10, 50, 90)}
        rows.append({"clearance_m": [lo, hi], "states": len(idx), "nearest_failure": pct})
    return {"work": str(work), "perturbed_dims": int(s.shape[1]), "failed_states": len(failed),
            "norm_p50": float(np.median(np.linalg.norm(s, axis=1))), "bands": rows,
            "calibration_errors": errors_by_band(work, model),
            "staleness_visibility": staleness_visibility(work, model),
            "staleness_coverage": staleness_coverage(work, model, aci)}


def staleness_visibility(work: Path, model: RSSM, lags: tuple[int, ...] = (2, 4),
                         changed: float = 0.1) -> list[dict[str, Any]]:
    """Fed o_{t-L}, the prior predicts the stale state moved by a_{t-1}, the posterior sees it
    moved by a_{t-1-L}: e_t grows mostly where the hand's command changed in between. On the
    nominal test episodes, the AUROC of e_t (stale against fresh) where
    ||a_{t-1} - a_{t-1-L}|| (hand dims) is below `changed` and where it is not."""
    d = franka_data.load_split(franka.test_dir(work, 0.1), "calib")
    fresh = franka.episode_errors(model, d)
    out = []
    for lag in lags:
        stale = franka.episode_errors(model, d, staleness=lag)
        groups: dict[bool, tuple[list[np.ndarray], list[np.ndarray]]] = {False: ([], []),
                                                                           True: ([], [])}
        for sl, e0, e1 in zip(franka.episodes(d), fresh, stale, strict=True):
            a = d.action[sl][:, :3].astype(np.float64)
            t = np.arange(1, len(e0) + 1)  # e[k] is the error at step t = k + 1
            prev = a[t - 1]
            older = a[np.maximum(t - 1 - lag, 0)]
            moved = np.linalg.norm(prev - older, axis=1) >= changed
            for flag in (False, True):
                groups[flag][0].append(e0[moved == flag])
                groups[flag][1].append(e1[moved == flag])
        row: dict[str, Any] = {"staleness": lag}
        for flag, name in ((False, "steady"), (True, "changed")):
            e0 = np.concatenate(groups[flag][0])
            e1 = np.concatenate(groups[flag][1])
            row[name] = {"transitions": len(e0), "e_fresh": float(e0.mean()),
                         "e_stale": float(e1.mean()), "auroc": auroc(e0, e1)}
        out.append(row)
    return out


def staleness_coverage(work: Path, model: RSSM, aci: ACIConfig, lags: tuple[int, ...] = (2, 4),
                       near: float = 0.1) -> list[dict[str, Any]]:
    """Does the ball reach where the arm really is? Fed o_{t-L}, the filter's belief (posterior
    mean) lags the one fresh observations give by L steps of motion; the ACI radius grows only
    with the one-step error e_t. On the nominal test episodes: the belief gap
    ||s_t(stale) - s_t(fresh)|| on the perturbed coordinates against the radius the service
    would hold (service.core.aci on the stale e_t, the bundle's alpha, lambda and q_max), over all
    steps and over the steps within `near` metres of the vase."""
    d = franka_data.load_split(franka.test_dir(work, 0.1), "calib")
    clr = franka.vase_clearance(d)
    out = []
    for lag in lags:
        gaps, radii, close = [], [], []
        for sl in franka.episodes(d):
            _, fresh, _ = franka.filtered(model, d, sl)
            _, post, prior = franka.filtered(model, d, sl, staleness=lag)
            gaps.append((post - fresh).norm(dim=-1).numpy())
            radii.append(np.asarray(episode_radii((post - prior).norm(dim=-1).numpy(), aci)))
            close.append((clr[sl] >= 0) & (clr[sl] < near))
        gap, radius, near_mask = (np.concatenate(x) for x in (gaps, radii, close))
        row: dict[str, Any] = {"staleness": lag}
        for name, m in (("all", np.ones_like(near_mask)), ("near", near_mask)):
            nan = float("nan")
            row[name] = {"steps": int(m.sum()),
                         "gap_p50": float(np.median(gap[m])) if m.any() else nan,
                         "radius_p50": float(np.median(radius[m])) if m.any() else nan,
                         "covered": float((radius[m] >= gap[m]).mean()) if m.any() else nan}
        out.append(row)
    return out


def errors_by_band(work: Path, model: RSSM) -> list[dict[str, Any]]:
    """The one-step error e_t of the calibration episodes (what q_max is made of), by the
    clearance of the frame it is measured at."""
    d = franka_data.load_split(work / "data", "calib")
    clr = franka.vase_clearance(d)
    e = np.concatenate(franka.episode_errors(model, d))
    c = np.concatenate([clr[sl][1:] for sl in franka.episodes(d)])
    out = []
    for lo, hi in ((-10.0, 0.0), *BANDS):
        m = (c >= lo) & (c < hi)
        if m.any():
            out.append({"clearance_m": [lo, hi], "transitions": int(m.sum()),
                        "mean": float(e[m].mean()), "p90": float(np.quantile(e[m], 0.9))})
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.analysis.latent_geometry",
                                 description=__doc__)
    ap.add_argument("--work", type=Path, default=Path("runs/franka"))
    ap.add_argument("--bundle", type=Path, default=Path("exported_models/franka"),
                    help="the bundle built from --work: its ACI alpha, lambda and q_max")
    ap.add_argument("--per-band", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    for f in ("bank.pt", "world_model.pt"):
        if not (a.work / f).is_file():
            ap.error(f"{a.work / f} does not exist (run python -m training franka first)")
    if not (a.bundle / "manifest.json").is_file():
        ap.error(f"{a.bundle / 'manifest.json'} does not exist")
    res = geometry(a.work, aci_config(read_manifest(a.bundle).filter), a.per_band, a.seed)
    print(f"{res['failed_states']} failed states; perturbed coordinates: {res['perturbed_dims']}, "
          f"median norm {res['norm_p50']:.2f}")
    print("| clearance (m) | states | nearest recorded failure p10 / p50 / p90 |")
    print("| --- | ---: | --- |")
    for r in res["bands"]:
        n = r["nearest_failure"]
        print(f"| {r['clearance_m'][0]:g} to {r['clearance_m'][1]:g} | {r['states']} | "
              f"{n['p10']:.2f} / {n['p50']:.2f} / {n['p90']:.2f} |")
    print("\none-step error e_t of the calibration episodes, by clearance (failed: below 0)")
    print("| clearance (m) | transitions | mean e_t | p90 |")
    print("| --- | ---: | ---: | ---: |")
    for r in res["calibration_errors"]:
        lo, hi = r["clearance_m"]
        print(f"| {'failed' if hi <= 0 else f'{lo:g} to {hi:g}'} | {r['transitions']} | "
              f"{r['mean']:.2f} | {r['p90']:.2f} |")
    print("\ne_t under staleness on the nominal test episodes, by whether the hand's command "
          "changed between a_(t-1-L) and a_(t-1) (norm >= 0.1)")
    print("| staleness | steps | transitions | mean e_t fresh / stale | AUROC |")
    print("| --- | --- | ---: | --- | ---: |")
    for r in res["staleness_visibility"]:
        for name in ("steady", "changed"):
            g = r[name]
            print(f"| {r['staleness']} | {name} | {g['transitions']} | {g['e_fresh']:.2f} / "
                  f"{g['e_stale']:.2f} | {g['auroc']:.3f} |")
    print("\nstaleness: the belief gap ||s(stale) - s(fresh)|| against the ACI radius "
          "(near: within 0.1 m of the vase)")
    print("| staleness | steps | gap p50 | radius p50 | radius >= gap |")
    print("| --- | --- | ---: | ---: | ---: |")
    for r in res["staleness_coverage"]:
        for name in ("all", "near"):
            g = r[name]
            print(f"| {r['staleness']} | {name} ({g['steps']}) | {g['gap_p50']:.2f} | "
                  f"{g['radius_p50']:.2f} | {100 * g['covered']:.0f} % |")
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
