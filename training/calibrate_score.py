r"""Calibrate q_max for the k-step prediction error of a shipped bundle, from its ONNX networks.

`python -m training.calibrate_score --bundle DIR --k 2 4 8 (--franka-data DIR | --data PATH...)
[--out DIR] [--version V] [--json OUT]`

The one-step e_t (the posterior at t against the prior from the posterior at t - 1) sees an
undeclared delay only where the command changed within it. The k-step error compares the
posterior at t with the prior rolled open loop k steps from the posterior at t - k through the
executed actions (docs/design.md, "An undeclared delay"): it accumulates k steps of lag. ACI's
coverage bound holds for any score, but the radius is in the score's units, so each k needs its
own cap. This computes it exactly as q_max was: trajectory-level conformal calibration
(`training.quality.trajectory_q_max`, the manifest's alpha_cal and alpha_traj) over the same
kind of held-out nominal episodes, with the score computed by the bundle's own ONNX networks the
way the service computes it (so it needs no training checkpoint, and k = 1 reproduces the
bundle's q_max, a check the tool prints). The caps are written into the manifest's
`filter.k_step_q_max`; the bundle must then be signed again (`python -m training sign`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from service.bundle.loader import Bundle
from service.bundle.manifest import BundleError, Manifest
from service.bundle.signature import MANIFEST_NAME, SIGNATURE_NAME
from training.quality import trajectory_q_max
from training.recordings import ReadOptions

Episode = tuple[dict[str, np.ndarray], np.ndarray]
"""One episode: the encoder's inputs by name, each [T, ...], and the actions [>= T - 1, A]."""


@dataclass(frozen=True)
class Config:
    bundle: Path
    ks: tuple[int, ...] = (2, 4, 8)
    franka_data: Path | None = None
    """A `python -m training.franka_data` folder: its calib split (the Franka bundle's own)."""
    data: tuple[Path, ...] = ()
    """Recorded nominal episodes (ManiSkill .h5 or LeRobot folders), read as `fit` reads them."""
    read: ReadOptions = field(default_factory=ReadOptions)
    out: Path | None = None
    """Write the bundle here (a copy with the new manifest); None: report only."""
    version: str | None = None
    json: Path | None = None


def franka_episodes(folder: Path) -> Iterator[Episode]:
    from training import franka_data

    d = franka_data.load_split(folder, "calib")
    for s, n in zip(d.episode_start, d.episode_frames, strict=True):
        sl = slice(int(s), int(s) + int(n))
        yield ({"wrist_rgb": d.wrist_rgb[sl], "top_rgb": d.top_rgb[sl],
                "proprio": d.proprio[sl].astype(np.float32)}, d.action[sl].astype(np.float32))


def recorded_episodes(paths: Sequence[Path], names: Sequence[str],
                      opts: ReadOptions | None = None) -> Iterator[Episode]:
    """Cameras by the manifest's names, the last (vector) input from the recording's state;
    `opts` reads the files as `fit` did (its --cameras and --state)."""
    from training.recordings import read

    cams, state = tuple(names[:-1]), names[-1]
    for path in paths:
        rec = read(path, replace(opts or ReadOptions(), progress=False))
        missing = [c for c in cams if c not in rec.cameras]
        if missing:
            raise ValueError(f"{path}: no camera {missing} of the bundle's inputs (the file "
                             f"has {sorted(rec.cameras)}; give --cameras as fit was given)")
        for sl in rec.slices():
            obs = {c: rec.cameras[c][sl] for c in cams}
            obs[state] = rec.state[sl].astype(np.float32)
            yield obs, rec.action[sl].astype(np.float32)


class Scorer:
    """The service's filter along one episode (no delay), with its one-step and k-step errors."""

    def __init__(self, bundle: Bundle) -> None:
        lat = bundle.manifest.latent
        self.s = bundle.sessions
        self.deter = lat.deter_size
        self.compared = lat.compared_slice

    def _dyn(self, h: np.ndarray, s: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h2, prior = self.s["dynamics"].run(None, {"h": h, "s": s, "action": a})
        return h2, prior

    def scores(self, obs: dict[str, np.ndarray], actions: np.ndarray,
               ks: Sequence[int]) -> dict[int, np.ndarray]:
        """k -> the k-step error at steps k..T-1 (k = 1: e_t at steps 1..T-1)."""
        embed = self.s["encoder"].run(None, obs)[0]
        T = len(embed)
        h = np.zeros((1, self.deter), dtype=np.float32)
        s = self.s["posterior"].run(None, {"h": h, "embed": embed[:1]})[0]
        H, S = [h[0]], [s[0]]
        for t in range(1, T):
            h, _ = self._dyn(h, s, actions[t - 1][None])
            s = self.s["posterior"].run(None, {"h": h, "embed": embed[t:t + 1]})[0]
            H.append(h[0])
            S.append(s[0])
        Hs, Ss = np.stack(H), np.stack(S)
        c = self.compared
        out: dict[int, np.ndarray] = {}
        for k in ks:
            if k >= T:
                out[k] = np.zeros(0)
                continue
            t = np.arange(k, T)
            hk, sk = Hs[t - k], Ss[t - k]
            for j in range(k):
                hk, sk = self._dyn(hk, sk, actions[t - k + j])
            post = np.concatenate([Hs[t], Ss[t]], -1)[:, c]
            pred = np.concatenate([Hs[t], sk], -1)[:, c]
            out[k] = np.linalg.norm(post - pred, axis=1)
        return out


def calibrate(cfg: Config) -> dict[str, Any]:
    if any(k < 1 for k in cfg.ks):
        raise ValueError(f"every k must be >= 1, got {list(cfg.ks)}")
    bundle = Bundle.load(cfg.bundle)
    m = bundle.manifest
    cal = m.calibration
    if cal.alpha_cal is None or cal.alpha_traj is None:
        raise ValueError(f"{cfg.bundle}: its manifest records no alpha_cal / alpha_traj to "
                         "calibrate with")
    names = [o.name for o in m.observation]
    if (cfg.franka_data is None) == (not cfg.data):
        raise ValueError("give exactly one of --franka-data or --data")
    episodes = (franka_episodes(cfg.franka_data) if cfg.franka_data is not None
                else recorded_episodes(cfg.data, names, cfg.read))
    ks = sorted({1, *cfg.ks})
    scorer = Scorer(bundle)
    per_k: dict[int, list[np.ndarray]] = {k: [] for k in ks}
    try:
        from tqdm import tqdm
        it = tqdm(episodes, desc="calibration episodes", unit="ep", file=sys.stderr)
    except ImportError:  # pragma: no cover - tqdm ships with the train extra
        it = episodes
    for obs, actions in it:
        for k, e in scorer.scores(obs, actions, ks).items():
            per_k[k].append(e)
    n = len(per_k[1])
    if n == 0:
        raise ValueError("no calibration episodes were read")
    result: dict[str, Any] = {"bundle": f"{m.name} {m.version}", "episodes": n,
                              "alpha_cal": cal.alpha_cal, "alpha_traj": cal.alpha_traj,
                              "manifest_q_max": m.filter.q_max, "scores": {}}
    for k in ks:
        q, q_i = trajectory_q_max(per_k[k], cal.alpha_traj, cal.alpha_cal)
        e = np.concatenate(per_k[k]) if per_k[k] else np.zeros(0)
        result["scores"][k] = {"q_max": q, "trajectories": len(q_i),
                               "mean": float(e.mean()) if len(e) else None,
                               "p90": float(np.quantile(e, 0.9)) if len(e) else None}
    return result


def write(cfg: Config, result: dict[str, Any]) -> Path:
    """A copy of the bundle with `filter.k_step_q_max` set (unsigned until signed again)."""
    import shutil

    assert cfg.out is not None
    src, dst = cfg.bundle.resolve(), cfg.out.resolve()
    if dst != src:
        if dst.exists():
            raise ValueError(f"{dst} exists: give a new folder or the bundle itself")
        shutil.copytree(src, dst)
    doc = json.loads((dst / MANIFEST_NAME).read_text())
    caps = {int(k): v["q_max"] for k, v in result["scores"].items() if int(k) > 1}
    bad = {k: q for k, q in caps.items() if not math.isfinite(q)}
    if bad:
        raise ValueError(f"too few calibration trajectories for a finite cap at k = "
                         f"{sorted(bad)}")
    merged = {int(k): v for k, v in (doc["filter"].get("k_step_q_max") or {}).items()}
    merged.update(caps)  # other k the bundle already has stay
    doc["filter"]["k_step_q_max"] = {str(k): merged[k] for k in sorted(merged)}
    if cfg.version:
        doc["version"] = cfg.version
    (dst / MANIFEST_NAME).write_text(json.dumps(doc, indent=2) + "\n")
    (dst / SIGNATURE_NAME).unlink(missing_ok=True)  # it signed the old manifest
    Manifest.model_validate_json((dst / MANIFEST_NAME).read_text())  # the schema accepts it
    return dst


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.calibrate_score", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, required=True, metavar="DIR")
    p.add_argument("--k", type=int, nargs="+", default=[2, 4, 8], metavar="K",
                   help="steps of the errors to calibrate (default: 2 4 8)")
    src = p.add_argument_group("calibration episodes (exactly one)")
    src.add_argument("--franka-data", type=Path, default=None, metavar="DIR",
                     help="a python -m training.franka_data folder (its calib split)")
    src.add_argument("--data", type=Path, nargs="+", default=(), metavar="PATH",
                     help="recorded nominal episodes: ManiSkill .h5 files or LeRobot folders")
    src.add_argument("--cameras", nargs="+", default=None, metavar="KEY",
                     help="with --data: the camera keys fit was given (default: every camera)")
    src.add_argument("--state", nargs="+", default=None, metavar="KEY",
                     help="with --data: the state keys fit was given (default: the format's)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="write the bundle with the caps here (may be --bundle itself); then "
                        "sign it again")
    p.add_argument("--version", default=None, help="the written bundle's new version")
    p.add_argument("--json", type=Path, default=None, help="write the result here")
    a = p.parse_args(argv)
    if any(k < 2 for k in a.k):
        p.error("--k values must be >= 2 (k = 1 is the bundle's own q_max, always checked)")
    cfg = Config(bundle=a.bundle, ks=tuple(a.k), franka_data=a.franka_data,
                 data=tuple(a.data), out=a.out,
                 read=ReadOptions(cameras=tuple(a.cameras) if a.cameras else None,
                                  state=tuple(a.state) if a.state else None),
                 version=a.version, json=a.json)
    try:
        result = calibrate(cfg)
    except (BundleError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{result['bundle']}: {result['episodes']} calibration episodes, alpha_cal "
          f"{result['alpha_cal']}, alpha_traj {result['alpha_traj']}")
    for k, r in result["scores"].items():
        tag = "one-step e_t" if k == 1 else f"{k}-step error"
        note = (f" (manifest q_max {result['manifest_q_max']:.4f})" if k == 1 else "")
        print(f"  {tag:>14}: q_max {r['q_max']:.4f}{note}, mean {r['mean']:.4f}, "
              f"p90 {r['p90']:.4f}")
    if cfg.json:
        cfg.json.parent.mkdir(parents=True, exist_ok=True)
        cfg.json.write_text(json.dumps(result, indent=2) + "\n")
    if cfg.out is not None:
        try:
            dst = write(cfg, result)
        except (BundleError, ValueError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"wrote {dst / MANIFEST_NAME} (unsigned: python -m training sign --bundle {dst} "
              "--key PRIVATE.pem)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
