r"""`python -m training.fit_ablation`: how the latent's metric moves e_t's AUROC and q_max, and
how the margin head's kind moves the ranking of the frames before failures.

One trained world model (a `fit` work folder), the same held-out episodes, three metrics for the
one-step error: the raw stochastic latent, each coordinate whitened by its nominal residual
("diag"), and the full residual whitening ("full", training/latent_norm.py). The whitening is
computed on the training split's residuals, q_max on the calibration split, the AUROCs on the
validation split (never trained on) against the synthetic control-rate shift, stale
observations, and the recorded shift where one is given. It costs minutes, not a refit: the
world model is shared, and none of these figures depends on the value.

    python -m training.fit_ablation --data D/train_*.h5 --work runs/fit-x --shift D/shift_*.h5 \
        --out docs/results/fit_ablation_x.csv

With `--margin-heads` it refits the margin both ways on the training split, in the fit's own
whitened latent (`latent_norm.pt`), and reports how each ranks the frames within the gate's
horizon before a failure against never-failing frames (the gate's value_auroc with l for V), on
the validation split and on `--test` episodes the fit never saw.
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
from torch import nn

from service.bundle.quality import auroc
from training.fit_quality import margin_auroc, skip_frame_errors
from training.latent_norm import NORM_KINDS, fold, residual_whitening
from training.margin import MarginFitConfig, fit_linear_margin, fit_margin
from training.pipeline import (
    episode_errors,
    episode_k_step_errors,
    filtered_episodes,
    margin_samples,
)
from training.quality import trajectory_q_max
from training.recordings import ReadOptions, Recording, concat, read
from training.rssm import RSSM, mlp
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


def _auroc(model: RSSM, head: nn.Module, t: RecordedTask, split: Recording) -> float:
    keep, model.margin_head = model.margin_head, head
    try:
        return margin_auroc(model, t.episode_inputs(split), t.failures(split), t.p.gate.horizon)
    finally:
        model.margin_head = keep


def margin_heads(t: RecordedTask, model: RSSM, test: Recording | None) -> list[dict[str, Any]]:
    """Each margin head kind fitted on the training split (the fit's samples and band
    weighting), judged on held-out episodes."""
    p = t.p
    assert p.margin_scale is not None
    x, y, g = margin_samples(model, t, t.recordings["train"], p.margin_scale)
    feat = model.cfg.deter + model.cfg.stoch
    rows = []
    for kind in ("mlp", "linear"):
        cfg = MarginFitConfig(**{**p.margin_fit.__dict__, "head": kind})
        torch.manual_seed(cfg.seed)
        head: nn.Module
        if kind == "linear":
            head = nn.Linear(feat, 1)
            stats = fit_linear_margin(head, x, y, g, cfg)
        else:
            head = mlp(feat, model.cfg.hidden, 1)
            stats = fit_margin(head, x, y, cfg, progress=False)
        row: dict[str, Any] = {"head": kind, "train_mae": stats["mae"],
                               "ridge": stats.get("ridge", ""),
                               "auroc validation": _auroc(model, head, t,
                                                          t.recordings["validation"])}
        if test is not None:
            row["auroc test"] = _auroc(model, head, t, test)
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
    ap.add_argument("--margin-heads", action="store_true",
                    help="compare the margin head kinds instead of the latent's metrics")
    ap.add_argument("--test", type=Path, nargs="+", default=None,
                    help="with --margin-heads: episodes the fit never saw, judged too")
    a = ap.parse_args(argv)
    spec = FitData(data=tuple(a.data), read=ReadOptions(privileged=tuple(a.privileged or ()),
                                                        progress=False),
                   calib=tuple(a.calib or ()), shift=tuple(a.shift or ()))
    t = task(spec, a.preset)
    raw = load_world_model(a.work / "world_model.pt")
    if a.margin_heads:
        saved = torch.load(a.work / "latent_norm.pt", weights_only=False)
        fold(raw, saved["whitening"])
        test = (concat([read(path, ReadOptions(progress=False)) for path in a.test])
                if a.test else None)
        rows = margin_heads(t, raw, test)
    else:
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
