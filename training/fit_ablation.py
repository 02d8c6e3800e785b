r"""`python -m training.fit_ablation`: how the latent's metric moves e_t's AUROC and q_max.

One trained world model (a `fit` work folder), the same held-out episodes, three metrics for the
one-step error: the raw stochastic latent, each coordinate whitened by its nominal residual
("diag"), and the full residual whitening ("full", training/latent_norm.py). The whitening is
computed on the training split's residuals, q_max on the calibration split, the AUROCs on the
validation split (never trained on) against the synthetic control-rate shift, stale
observations, and the recorded shift where one is given. It costs minutes, not a refit: the
world model is shared, and none of these figures depends on the value.

    python -m training.fit_ablation --data D/train_*.h5 --work runs/fit-x --shift D/shift_*.h5 \
        --out docs/results/fit_ablation_x.csv
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from service.bundle_quality import auroc
from training.fit_quality import skip_frame_errors
from training.latent_norm import NORM_KINDS, fold, residual_whitening
from training.pipeline import episode_errors, episode_k_step_errors, filtered_episodes
from training.quality import trajectory_q_max
from training.recordings import ReadOptions
from training.rssm import RSSM
from training.tasks.recorded import FitData, RecordedTask, task
from training.world_model import load_world_model

K_STEPS = (2, 4, 8)


def ablate(t: RecordedTask, raw: RSSM) -> list[dict[str, Any]]:
    data, p = t.recordings, t.p
    rows = []
    for kind in NORM_KINDS:
        model = copy.deepcopy(raw)
        if kind != "none":
            res = [(post - prior)[1:] for _, post, prior in
                   filtered_episodes(model, t, data["train"])]
            fold(model, residual_whitening(torch.cat(res), kind))
        nominal = np.concatenate(episode_errors(model, t, data["validation"]))
        shifts = {f"frames skipped x{p.synthetic_skip}":
                  skip_frame_errors(model, t.episode_inputs(data["validation"]),
                                    p.synthetic_skip)}
        for L in p.staleness:
            shifts[f"staleness {L}"] = episode_errors(model, t, data["validation"], staleness=L)
        if "shift" in data:
            shifts["recorded shift"] = episode_errors(model, t, data["shift"])
        q_max, _ = trajectory_q_max(episode_errors(model, t, data["calib"]), p.alpha_traj,
                                    p.alpha_cal)
        row: dict[str, Any] = {"latent": kind, "q_max": q_max,
                               "e_nominal_median": float(np.median(nominal)),
                               "q_max_over_median": q_max / float(np.median(nominal))}
        for name, errs in shifts.items():
            row[f"auroc {name}"] = auroc(nominal, np.concatenate(errs))
        if "shift" in data:  # the k-step error: a rate mismatch accumulates over k steps
            for k, nom_k in episode_k_step_errors(model, t, data["validation"], K_STEPS).items():
                sh_k = episode_k_step_errors(model, t, data["shift"], (k,))[k]
                row[f"auroc recorded shift, {k}-step error"] = auroc(
                    np.concatenate(nom_k), np.concatenate(sh_k))
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.fit_ablation",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, nargs="+", required=True)
    ap.add_argument("--work", type=Path, required=True, help="the fit's work folder")
    ap.add_argument("--shift", type=Path, nargs="+", default=None)
    ap.add_argument("--calib", type=Path, nargs="+", default=None)
    ap.add_argument("--privileged", nargs="+", default=None)
    ap.add_argument("--out", type=Path, required=True, help="CSV (a .json beside it)")
    ap.add_argument("--preset", default="full", help="the fit's preset (its splits and alphas)")
    a = ap.parse_args(argv)
    spec = FitData(data=tuple(a.data), read=ReadOptions(privileged=tuple(a.privileged or ()),
                                                        progress=False),
                   calib=tuple(a.calib or ()), shift=tuple(a.shift or ()))
    t = task(spec, a.preset)
    raw = load_world_model(a.work / "world_model.pt")
    rows = ablate(t, raw)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with a.out.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    a.out.with_suffix(".json").write_text(json.dumps(rows, indent=2) + "\n")
    for r in rows:
        print(" | ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{v}"
                         for k, v in r.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
