"""Command line for building bundles: ``python -m training <bundle> [--out DIR]``.

One subcommand per bundle: ``toy`` (analytic), the case studies ``dubins`` and ``franka`` (tasks
of training/pipeline.py, in training/tasks/), and ``fit`` (a bundle from a recorded trajectory
file, training/tasks/recorded.py); argparse rejects an unknown one with the list of known ones.
Two more sign bundles (training/signing.py): ``keygen --out DIR`` writes an ed25519 key pair,
``sign --bundle DIR --key PRIVATE.pem`` writes the bundle's detached manifest.sig.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from service.bundle.manifest import Manifest
from service.bundle.signature import MANIFEST_NAME

__all__ = ["build_parser", "main", "summary"]


def _toy(args: argparse.Namespace) -> Manifest:
    from training.toy import build_toy

    return build_toy(args.out)


def _pipeline(args: argparse.Namespace, module_name: str) -> Manifest:
    """A case study's task through training/pipeline.py, with the command line's overrides."""
    import importlib

    from training.pipeline import Job, run

    module = importlib.import_module(f"training.tasks.{module_name}")
    changes: dict[str, object] = {}
    if args.wm_steps is not None:
        if args.wm_steps < 1:
            raise SystemExit(f"error: --wm-steps must be >= 1, got {args.wm_steps}")
        changes["wm"] = {"steps": args.wm_steps}
    if args.margin_clip is not None:
        changes["value"] = {"margin_clip": args.margin_clip if args.margin_clip > 0 else None}
    task = module.task(args.preset, **changes)
    work = args.work or Path("runs") / task.bundle_name
    if args.preset != "full" and args.out == Path("exported_models") / task.name:
        args.out = work / "bundle"  # a test preset never overwrites the shipped bundle
    return run(task, Job(work=work, out=args.out, seed=args.seed, progress=not args.no_progress,
                         threads=args.threads, device=args.device))


def _dubins(args: argparse.Namespace) -> Manifest:
    return _pipeline(args, "dubins")


def _franka(args: argparse.Namespace) -> Manifest:
    return _pipeline(args, "franka")


def _fit(args: argparse.Namespace) -> Manifest:
    """A bundle from recorded trajectories (training/tasks/recorded.py), no code."""
    from training.pipeline import Job, run
    from training.recordings import ReadOptions
    from training.tasks.recorded import FitData, task

    if args.calib and args.calib_fraction is not None:
        raise SystemExit("error: give --calib or --calib-fraction, not both")
    changes: dict[str, object] = {}
    if args.wm_steps is not None:
        if args.wm_steps < 1:
            raise SystemExit(f"error: --wm-steps must be >= 1, got {args.wm_steps}")
        changes["wm"] = {"steps": args.wm_steps}
    if args.margin_clip is not None:
        changes["value"] = {"margin_clip": args.margin_clip if args.margin_clip > 0 else None}
    if args.margin_scale is not None:
        if args.margin_scale <= 0:
            raise SystemExit(f"error: --margin-scale must be > 0, got {args.margin_scale}")
        changes["margin_scale"] = args.margin_scale
    opts = ReadOptions(cameras=tuple(args.cameras) if args.cameras else None,
                       state=tuple(args.state) if args.state else None, action=args.action or "",
                       failure=args.failure, distance=args.distance,
                       privileged=tuple(args.privileged or ()), progress=not args.no_progress)
    spec = FitData(data=tuple(args.data), read=opts, calib=tuple(args.calib or ()),
                   shift=tuple(args.shift or ()), name=args.name, action_low=args.action_low,
                   action_high=args.action_high)
    for flag, key in (("calib_fraction", "calib_fraction"), ("alpha_cal", "alpha_cal"),
                      ("alpha_traj", "alpha_traj"), ("holdout", "validation_fraction"),
                      ("delta_rate", "delta_rate")):
        v = getattr(args, flag)
        if v is not None:
            if not 0 < v < 1:
                raise SystemExit(f"error: --{flag.replace('_', '-')} must be in (0, 1), got {v}")
            changes[key] = v
    t = task(spec, args.preset, baselines=args.baselines, **changes)
    work = args.work or Path("runs") / f"fit-{t.bundle_name}"
    return run(t, Job(work=work, out=args.out, seed=args.seed,
                      progress=not args.no_progress, threads=args.threads, device=args.device))


WEAK_EXIT = 3
"""`fit`'s exit code when it wrote the bundle but the held-out gate found it weak."""


def verdict_lines(manifest: Manifest) -> list[str]:
    """The gate's verdict per metric, then the bundle's, in words."""
    q = manifest.quality
    if q is None:
        return ["quality: not measured (no quality block)"]
    lines = [f"quality {'PASS' if m.passed else 'FAIL'}  {m.words()}" for m in q.metrics]
    lines.append(f"quality: measured on {q.measured_on}")
    if q.verdict == "usable":
        lines.append(f"bundle {manifest.name} is usable")
    else:
        lines.append(f"bundle {manifest.name} is WEAK: written, but the checker and the service "
                     "refuse it (serve it knowingly with --allow-weak-bundle). What helps: more "
                     "episodes, more failures, longer training (--wm-steps), cameras that show "
                     "what fails")
    return lines


def _add_fit(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    help_ = ("a bundle from recorded trajectories, no code: a ManiSkill trajectory file (.h5 "
             "with its .json) or a LeRobot dataset folder, with a per-frame failure label")
    p = sub.add_parser("fit", help=help_, description=help_)
    p.add_argument("--data", type=Path, nargs="+", required=True, metavar="PATH",
                   help="trajectory file(s) or dataset folder(s)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="bundle folder")
    p.add_argument("--name", default=None,
                   help="bundle name (default: the data's file name, with -PRESET unless full)")
    p.add_argument("--work", type=Path, default=None,
                   help="work folder (default runs/fit-NAME[-PRESET])")
    p.add_argument("--calib", type=Path, nargs="+", default=None, metavar="PATH",
                   help="nominal episodes that calibrate q_max (default: a held-out fraction)")
    p.add_argument("--calib-fraction", type=float, default=None,
                   help="fraction of the episodes held out for calibration (default 0.2)")
    p.add_argument("--shift", type=Path, nargs="+", default=None, metavar="PATH",
                   help="episodes recorded under a shift, for the quality gate")
    p.add_argument("--cameras", nargs="+", default=None,
                   help="camera names (ManiSkill: under obs/sensor_data; LeRobot: image/video "
                        "features; default: all)")
    p.add_argument("--state", nargs="+", default=None, metavar="KEY",
                   help="state keys, concatenated (default: obs/agent/qpos; LeRobot: "
                        "observation.state)")
    p.add_argument("--action", default=None, metavar="KEY",
                   help="action key (default: actions; LeRobot: action)")
    p.add_argument("--failure", default="fail", metavar="KEY",
                   help="per-step (ManiSkill) or per-frame (LeRobot) failure label")
    p.add_argument("--distance", default=None, metavar="KEY",
                   help="a privileged signed distance to failure per frame, for the margin "
                        "(default: graded by steps to the next failure)")
    p.add_argument("--privileged", nargs="+", default=None, metavar="KEY",
                   help="privileged training targets (default: the standardised state)")
    p.add_argument("--margin-scale", type=float, default=None,
                   help="steps (or distance units) over which the margin grades (default 10)")
    p.add_argument("--action-low", type=float, default=None)
    p.add_argument("--action-high", type=float, default=None)
    p.add_argument("--holdout", type=float, default=None, metavar="FRACTION",
                   help="fraction of the episodes held out for the quality gate (default 0.2)")
    p.add_argument("--alpha-cal", type=float, default=None,
                   help="q_max's miscoverage over calibration trajectories (default 0.05)")
    p.add_argument("--alpha-traj", type=float, default=None,
                   help="the per-trajectory quantile's miscoverage (default 0.1)")
    p.add_argument("--delta-rate", type=float, default=None, metavar="RATE",
                   help="set the intervention threshold delta where the filter would act on "
                        "this share of the never-failing calibration episodes' steps (default "
                        "0.2)")
    p.add_argument("--baselines", action="store_true",
                   help="also train ACoFi's and UNISafe's networks (for a five-filter study; "
                        "doubles the time)")
    _add_pipeline_options(p, "fit", full="a deployable bundle", work=False, small=True)
    p.set_defaults(build=_fit)


def _add_bundle(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    help_: str,
    build: Callable[[argparse.Namespace], Manifest],
) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help_, description=help_)
    p.add_argument(
        "--out",
        type=Path,
        default=Path("exported_models") / name,
        help=f"bundle folder (default: exported_models/{name}, relative to the current directory)",
    )
    p.set_defaults(build=build)
    return p


def _add_pipeline_options(p: argparse.ArgumentParser, name: str, full: str = "the case study",
                          work: bool = True, small: bool = False) -> None:
    """What every trained bundle's pipeline takes (training/pipeline.py)."""
    p.add_argument("--preset", default="full", choices=["full", "small", "tiny"] if small
                   else ["full", "tiny"],
                   help=f"full: {full}; " + ("small: a third of the updates; " if small else "")
                   + "tiny: minutes, for tests")
    if work:
        p.add_argument("--work", type=Path, default=None, help="work folder for data, "
                       f"checkpoints, logs (default runs/{name}[-PRESET])")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                   help="where the world model trains (default: cpu; autocast per device)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")
    p.add_argument("--wm-steps", type=int, default=None, metavar="N",
                   help="world-model updates (default: the preset's); use a fresh --work and "
                        "--out, since every later stage depends on the world model (a work "
                        "folder trained toward another count is refused)")
    p.add_argument("--margin-clip", type=float, default=None,
                   help="clip of the margin in the value backups (0: none; default: preset's)")


def _keygen(args: argparse.Namespace) -> int:
    from training.signing import generate_keypair

    try:
        pair = generate_keypair(args.out, args.name)
    except FileExistsError as e:
        raise SystemExit(f"error: {e}") from None
    print(f"key {pair.key_id}: private {pair.private} (mode 0600, keep it out of the "
          f"repository), public {pair.public}")
    return 0


def _sign(args: argparse.Namespace) -> int:
    from service.bundle.manifest import BundleError
    from training.signing import sign_bundle

    try:
        sig = sign_bundle(args.bundle, args.key)
    except (BundleError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    print(f"signed {args.bundle}: manifest sha256 {sig.digest}, key {sig.key_id}")
    return 0


def _add_signing(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    k = sub.add_parser("keygen", help="write an ed25519 key pair for signing bundles",
                       description="Write NAME.pem (private, mode 0600) and NAME.pub (public "
                                   "PEM) in --out; existing files are never overwritten.")
    k.add_argument("--out", type=Path, required=True, help="folder for the two key files")
    k.add_argument("--name", default="skeptic-bundles", help="file stem (default: %(default)s)")
    k.set_defaults(run=_keygen)
    s = sub.add_parser("sign", help="write a bundle's manifest.sig (detached ed25519 signature)",
                       description="Sign the sha256 of DIR/manifest.json with PRIVATE.pem and "
                                   "write DIR/manifest.sig; the bundle is then loaded with the "
                                   "public key as a check.")
    s.add_argument("--bundle", type=Path, required=True, metavar="DIR")
    s.add_argument("--key", type=Path, required=True, metavar="PRIVATE.pem")
    s.set_defaults(run=_sign)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m training",
        description="Build Skeptic bundles (manifest + ONNX files), and sign them.",
    )
    sub = parser.add_subparsers(dest="bundle", metavar="BUNDLE", required=True)
    _add_bundle(sub, "toy", "the analytic toy bundle (docs/design.md, The bundle)", _toy)
    d = _add_bundle(sub, "dubins", "the Dubins car bundle: collect, world model, value, "
                    "calibrate, quality, export (each stage resumable)", _dubins)
    _add_pipeline_options(d, "dubins")
    f = _add_bundle(sub, "franka", "the Franka GlobeShelf bundle (ManiSkill3): collect, world "
                    "model, value, calibrate, quality, export (each stage resumable)", _franka)
    _add_pipeline_options(f, "franka")
    _add_fit(sub)
    _add_signing(sub)
    return parser


def summary(out_dir: Path, manifest: Manifest) -> str:
    """Files, sizes and hashes: what a reviewer wants to see before committing a bundle."""
    lines = [
        f"bundle {manifest.name} {manifest.version} -> {out_dir}",
        f"  created {manifest.created}, git {manifest.git_revision}",
    ]
    manifest_path = out_dir / MANIFEST_NAME
    lines.append(f"  {MANIFEST_NAME:<16} {manifest_path.stat().st_size:>9,d} B")
    for role, net in manifest.networks.items():
        size = (out_dir / net.file).stat().st_size
        lines.append(f"  {net.file:<16} {size:>9,d} B  sha256 {net.sha256}  ({role})")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if hasattr(args, "run"):  # keygen, sign: no torch needed
        return int(args.run(args))
    from training.recordings import RecordingError
    from training.world_model import CheckpointMismatchError

    try:
        manifest = args.build(args)
    except (CheckpointMismatchError, RecordingError) as err:
        raise SystemExit(f"error: {err}") from None
    print(summary(Path(args.out), manifest))
    if args.bundle == "fit":
        print("\n".join(verdict_lines(manifest)))
        return 0 if manifest.quality_verdict == "usable" else WEAK_EXIT
    return 0


if __name__ == "__main__":
    sys.exit(main())
