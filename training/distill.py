"""A bundle whose encoder is a narrower network trained to give another bundle's embedding.

Why: the encoder is most of a batched step's CPU (about half of the step engine's time at 64
Franka robots, `docs/results/fleet.md`), and its cost is in the CNN branch: three strided
convolutions whose width, `cnn_depth` (32 in the case-study bundles), sets their arithmetic by
its square. A student with the teacher's architecture at a smaller depth (16: about a quarter of
the CNN's multiply-adds) is fitted to the teacher's embedding on recorded observations; the
colour-detector centroids and the output layer are the teacher's own weights, frozen (they are
cheap, and they carry the precise positions the prediction error depends on), so only the CNN
and its projection learn, starting from the teacher's own: in each convolution the channels of
largest weight norm (`--no-prune`: from scratch). Everything after the encoder (dynamics,
posterior, value, policies, calibration) is the teacher bundle's, byte for byte: the embedding
is the only interface, so a student within a few percent of it decides as the teacher does, which
`python -m benchmarks.bundle_agreement` then counts on recorded episodes, as for the int8
variants.

    python -m training.distill --bundle exported_models/franka --franka-data DATA \
        --out exported_models/franka_small [--depth 16] [--cnn-pool 2] [--steps 4000] [--seed 0]

`--cnn-pool 2` also gives the student's CNN the image average-pooled 2x2, its convolutions a
quarter of the work (the Franka encoder about 37 % cheaper a row at depth 16), while the
centroids keep the full image: computed on pooled pixels they moved the Franka embedding by up
to 62 %, since objects a few pixels wide lose their mass. The projection of each coarser cell
starts as the sum of the source's weights over the block of cells it stands for.

Data: a folder `python -m training.franka_data` wrote (`--franka-data DIR`: its train split,
episode by episode), ManiSkill trajectory files whose observation datasets are named like the
encoder's inputs (`--data`), or frame caches (`--frames`, .npz, as `training.quantize` reads).
Whole episodes (or files) are held out (`--held-out`) and the embedding's relative error on them
is reported; above `--max-rel-error` nothing is written (`--extra-data`: folders fitted on in
full, the held-out episodes unchanged). `--mix` blends pairs of frames into part
of each batch with the teacher's embedding of the blend as the target, the teacher evaluated as
the batch is drawn (function matching, as in Beyer et al., "Knowledge distillation: a good
teacher is patient and consistent"): the worst held-out frames are rare ones (a toppling vase)
that matching the teacher only at the recorded frames leaves loose; `--shift K` also moves
those blends by up to K pixels (edges repeated), since the last of them are objects at the
camera's edge. The new bundle has its own name (the networks' version is the teacher's), its
manifest says what it was distilled from; quantize it (`training.quantize`) and sign it
(`python -m training sign`) after. One job in one file, in the manner of CleanRL.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import tempfile
from dataclasses import dataclass, fields
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import Tensor, nn

from service.bundle.manifest import read_manifest
from service.bundle.signature import MANIFEST_NAME
from training.quantize import (
    load_rows,
    relative_errors,
    split_episodes,
    variant_arguments,
    write_encoder_variant,
)
from training.rssm import Encoder, RSSMConfig

DETECTOR_WEIGHT = "/encoder/centroids/detect/Conv_output_0/detect_weight"
DETECTOR_BIAS = "/encoder/centroids/detect/Conv_output_0/detect_bias"
"""The detector as `training.graph_passes.centroids_channels_last` leaves it: a Gemm on the raw
channels-last pixels, x / 255 - 0.5 folded in."""


@dataclass(frozen=True)
class DistillConfig:
    bundle: Path
    out: Path
    frames: tuple[Path, ...] = ()
    data: tuple[Path, ...] = ()
    franka_data: tuple[Path, ...] = ()
    """Folders of `training.franka_data`: their train split."""
    extra_data: tuple[Path, ...] = ()
    """More such folders, every episode fitted on and none held out: more data with the held-out
    frames unchanged, so that fits compare on the same frames and a continued fit (`init`) is
    never measured on frames it was fitted to."""
    depth: int = 16
    """The student's cnn_depth (the teacher's is in its manifest)."""
    cnn_pool: int = 1
    """The student's CNN sees the image average-pooled by this factor (`RSSMConfig.cnn_pool`;
    the centroids stay at full resolution)."""
    steps: int = 4000
    batch: int = 128
    lr: float = 1e-3
    held_out: float = 0.2
    max_rel_error: float = 0.05
    name: str | None = None
    """The new bundle's name (default: the teacher's with `_d<depth>`)."""
    prune: bool = True
    """Start the CNN from the teacher's strongest channels (else fresh)."""
    init: Path | None = None
    """A bundle whose encoder's CNN the student starts from (one this job wrote, to continue)."""
    mix: float = 0.0
    """The share of each batch that is a blend of two recorded frames, its target the teacher's
    embedding of that blend (computed as the batch is drawn)."""
    shift: int = 0
    """Those blends also translated by up to this many pixels (edges repeated): the same objects
    at new places in the image, which rare frames (an object entering at an edge) need."""
    seed: int = 0
    threads: int = 2
    progress: bool = True


@dataclass(frozen=True)
class DistillReport:
    out: Path
    depth: int
    teacher_depth: int
    train_rows: int
    held_out_rows: int
    rel_error_start: float
    """The held-out median before training: what the fit gained."""
    rel_error_p50: float
    rel_error_p99: float
    rel_error_max: float


def rssm_config(manifest_doc: dict) -> RSSMConfig:
    """The teacher's RSSM configuration, as its training recorded it (`training.metrics.rssm`)."""
    rssm = manifest_doc.get("training", {}).get("metrics", {}).get("rssm")
    if not isinstance(rssm, dict):
        raise ValueError("the bundle's manifest records no RSSM configuration "
                         "(training.metrics.rssm): its encoder is not training.rssm's")
    known = {f.name for f in fields(RSSMConfig)}
    return RSSMConfig(**{k: v for k, v in rssm.items() if k in known})


class _Holder(nn.Module):
    """`training.pipeline.CameraEncoder` reads `.encoder`; the export names follow from it."""

    def __init__(self, encoder: Encoder) -> None:
        super().__init__()
        self.encoder = encoder


def student_from(teacher: onnx.ModelProto, cfg: RSSMConfig, depth: int,
                 prune: bool = True, cnn_pool: int | None = None) -> Encoder:
    """An encoder at `depth` (its CNN on the image pooled by `cnn_pool`, default the
    teacher's), the teacher's detector and output layer copied in, frozen; with `prune`, its
    CNN starts as the teacher's with the weakest channels removed (`_prune`), else fresh."""
    w = {t.name: numpy_helper.to_array(t) for t in teacher.graph.initializer}
    missing = [k for k in (DETECTOR_WEIGHT, DETECTOR_BIAS, "m.encoder.out.0.weight",
                           "m.encoder.out.0.bias", "m.encoder.out.1.weight",
                           "m.encoder.out.1.bias") if k not in w]
    if missing:
        raise ValueError(f"the teacher's encoder lacks {', '.join(missing)}: not an export of "
                         "training.rssm.Encoder")
    pool = cfg.cnn_pool if cnn_pool is None else cnn_pool
    student = Encoder(RSSMConfig(**{**cfg.__dict__, "cnn_depth": depth, "cnn_pool": pool}))
    folded, folded_b = w[DETECTOR_WEIGHT].astype(np.float64), w[DETECTOR_BIAS].astype(np.float64)
    weight = 255.0 * folded.T  # [K, C]: undo x / 255
    bias = folded_b + 0.5 * weight.sum(axis=1)  # undo - 0.5
    with torch.no_grad():
        det = student.centroids.detect
        det.weight.copy_(torch.from_numpy(weight).float().reshape(det.weight.shape))
        det.bias.copy_(torch.from_numpy(bias).float())
        for i in (0, 1):
            layer = student.out[i]
            layer.weight.copy_(torch.from_numpy(w[f"m.encoder.out.{i}.weight"].copy()))
            layer.bias.copy_(torch.from_numpy(w[f"m.encoder.out.{i}.bias"].copy()))
    if prune:
        _prune(student, w)
    for p in (*student.centroids.parameters(), *student.out.parameters()):
        p.requires_grad_(False)
    return student


def _prune(student: Encoder, w: dict[str, np.ndarray]) -> None:
    """A CNN's weights `w` (the teacher's, or another student's to continue its fit) with, in
    each convolution, the output channels of largest weight norm kept (as many as the student
    has) and its inputs cut to the channels kept before it; the projection's inputs cut alike. A
    start close to that CNN (the same, at its own width), which the fit then corrects.

    A student whose CNN sees a coarser image (`cnn_pool`) has fewer cells in its last feature
    map: each of its cells stands for a block of the source's, and its projection weight is
    the block's sum (what the source's projection gives a map constant over each block)."""
    convs = ("conv1", "conv2", "conv3")
    if any(f"m.encoder.{c}.weight" not in w for c in convs) or "m.encoder.glob.weight" not in w:
        raise ValueError("the teacher's encoder lacks its CNN's weights: use prune=False")
    keep_in = np.arange(w["m.encoder.conv1.weight"].shape[1])
    with torch.no_grad():
        for c in convs:
            tw, tb = w[f"m.encoder.{c}.weight"], w[f"m.encoder.{c}.bias"]
            layer = getattr(student, c)
            n_out = layer.weight.shape[0]
            norms = np.linalg.norm(tw[:, keep_in].reshape(len(tw), -1), axis=1)
            keep = np.sort(np.argsort(-norms, kind="stable")[:n_out])
            layer.weight.copy_(torch.from_numpy(tw[keep][:, keep_in].copy()))
            layer.bias.copy_(torch.from_numpy(tb[keep].copy()))
            keep_in = keep
        gw = w["m.encoder.glob.weight"]  # [64, C * h * w], flattened channel-major
        channels = w["m.encoder.conv3.weight"].shape[0]
        side = math.isqrt(gw.shape[1] // channels)
        mine = math.isqrt(student.glob.weight.shape[1] // len(keep_in))
        if side % mine or mine * mine * len(keep_in) != student.glob.weight.shape[1]:
            raise ValueError(f"a {side}x{side} feature map does not pool to {mine}x{mine}")
        f = side // mine
        maps = gw.reshape(len(gw), channels, mine, f, mine, f)[:, keep_in]
        student.glob.weight.copy_(torch.from_numpy(
            maps.sum(axis=(3, 5)).reshape(len(gw), -1).astype(np.float32)))
        student.glob.bias.copy_(torch.from_numpy(w["m.encoder.glob.bias"].copy()))


def franka_episodes(folders: tuple[Path, ...], names: list[str]) -> list[dict[str, np.ndarray]]:
    """Each recorded episode of these `training.franka_data` folders' train split, as the
    encoder's inputs."""
    from training.franka_data import load_split

    out: list[dict[str, np.ndarray]] = []
    for folder in folders:
        d = load_split(folder, "train")
        arrays = {"wrist_rgb": d.wrist_rgb, "top_rgb": d.top_rgb, "proprio": d.proprio}
        if set(names) != set(arrays):
            raise ValueError(f"{folder}: Franka episodes give {sorted(arrays)}, the encoder "
                             f"takes {names}")
        for a, n in zip(d.episode_start, d.episode_frames, strict=True):
            out.append({k: arrays[k][a:a + n] for k in names})
    return out


def _episodes(cfg: DistillConfig, names: list[str]) -> list[dict[str, np.ndarray]]:
    found = franka_episodes(cfg.franka_data, names) if cfg.franka_data else []
    if cfg.frames or cfg.data or not found:
        found += load_rows(cfg.frames, cfg.data, names)
    return found


def _teacher_embed(model: bytes, rows: dict[str, np.ndarray], batch: int = 256) -> np.ndarray:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    s = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    n = len(next(iter(rows.values())))
    return np.concatenate([s.run(None, {k: v[i:i + batch] for k, v in rows.items()})[0]
                           for i in range(0, n, batch)])


def _image(rows: dict[str, np.ndarray], cams: list[str], idx: np.ndarray) -> Tensor:
    x = [torch.from_numpy(rows[c][idx]) for c in cams]
    return x[0] if len(x) == 1 else torch.cat(x, dim=-1)


def translate(image: Tensor, by: np.ndarray) -> Tensor:
    """Each channels-last image (N, H, W, C) moved by its (dy, dx) pixels, edges repeated."""
    k = int(np.abs(by).max()) if len(by) else 0
    if not k:
        return image
    h, w = image.shape[1:3]
    padded = torch.nn.functional.pad(image.permute(0, 3, 1, 2).float(), (k, k, k, k),
                                     mode="replicate").permute(0, 2, 3, 1).to(image.dtype)
    return torch.stack([padded[i, k - dy:k - dy + h, k - dx:k - dx + w]
                        for i, (dy, dx) in enumerate(by.tolist())])


def draw_batch(rows: dict[str, np.ndarray], target: Tensor, cams: list[str], proprio: str,
               rng: np.random.Generator, size: int, n_mix: int = 0,
               teacher: Encoder | None = None, shift: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """`size` recorded frames (image, proprio, target), the first `n_mix` of them blended with
    other frames by a uniform weight (and translated by up to `shift` pixels) and their target
    the teacher's embedding of the result."""
    idx = rng.integers(0, len(target), size=size)
    image, prop, y = _image(rows, cams, idx), torch.from_numpy(rows[proprio][idx]), target[idx]
    if n_mix:
        if teacher is None:
            raise ValueError("blended frames need the teacher as a torch module")
        other = _image(rows, cams, rng.integers(0, len(target), size=n_mix)).float()
        lam = torch.from_numpy(rng.uniform(0.0, 1.0, (n_mix, 1, 1, 1)).astype(np.float32))
        blend = (lam * image[:n_mix].float() + (1 - lam) * other).round().to(torch.uint8)
        if shift:
            blend = translate(blend, rng.integers(-shift, shift + 1, size=(n_mix, 2)))
        with torch.no_grad():
            y_blend = teacher(blend, prop[:n_mix])
        image, y = torch.cat([blend, image[n_mix:]]), torch.cat([y_blend, y[n_mix:]])
    return image, prop, y


def fit(student: Encoder, rows: dict[str, np.ndarray], target: np.ndarray, cams: list[str],
        proprio: str, cfg: DistillConfig, teacher: Encoder | None = None) -> None:
    """Adam on the mean squared error to the teacher's embedding, cosine-decayed.

    With `cfg.mix`, that share of each batch is a pixel-wise blend of two recorded frames with a
    uniform weight, and its target is `teacher` (the teacher as a torch module) on the blend:
    matching the teacher's function between frames, not only at them, is what narrows the gap
    on rare held-out frames (a toppling vase) that the training frames alone leave open."""
    from tqdm import tqdm

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    params = [p for p in student.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.steps, 1))
    n = len(target)
    y_all = torch.from_numpy(target)
    student.train()
    bar = tqdm(range(cfg.steps), desc="distil", disable=not cfg.progress, file=sys.stderr)
    b = min(cfg.batch, n)
    n_mix = round(cfg.mix * b) if teacher is not None else 0
    for _ in bar:
        image, prop, y = draw_batch(rows, y_all, cams, proprio, rng, b, n_mix, teacher,
                                    cfg.shift)
        pred = student(image, prop)
        loss = torch.mean((pred - y) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        bar.set_postfix(mse=f"{loss.item():.2e}", refresh=False)
    student.eval()


def _export(student: Encoder, names: list[str], rows: dict[str, np.ndarray]) -> bytes:
    from training.export import export_onnx
    from training.pipeline import CameraEncoder

    examples = tuple(torch.from_numpy(rows[k][:2]) for k in names)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "encoder.onnx"
        export_onnx(CameraEncoder(_Holder(student)), examples, path, names, ["embed"])  # type: ignore[arg-type]
        return path.read_bytes()


def distill_bundle(cfg: DistillConfig) -> DistillReport:
    """Write the distilled bundle to `cfg.out` (which must not exist yet)."""
    if cfg.out.exists():
        raise ValueError(f"{cfg.out} exists; give a new directory")
    if cfg.depth < 1 or cfg.steps < 0 or cfg.batch < 1 or not cfg.lr > 0 or cfg.cnn_pool < 1:
        raise ValueError("depth, batch and cnn_pool must be >= 1, steps >= 0, lr > 0")
    if not 0 <= cfg.mix <= 1:
        raise ValueError(f"mix must be in [0, 1] (got {cfg.mix})")
    if cfg.shift < 0 or (cfg.shift and not cfg.mix):
        raise ValueError(f"shift must be >= 0, and it moves the blends of --mix (got {cfg.shift})")
    torch.set_num_threads(cfg.threads)
    manifest = read_manifest(cfg.bundle)
    doc = json.loads((cfg.bundle / MANIFEST_NAME).read_text())
    rssm = rssm_config(doc)
    enc = manifest.networks["encoder"]
    before = (cfg.bundle / enc.file).read_bytes()
    names = [i.name for i in enc.inputs]
    cams, proprio = names[:-1], names[-1]
    train, held = split_episodes(_episodes(cfg, names), cfg.held_out,
                                 np.random.default_rng(cfg.seed))
    if cfg.extra_data:
        extra = franka_episodes(cfg.extra_data, names)
        train = {k: np.concatenate([v, *(e[k] for e in extra)]) for k, v in train.items()}
    graph = onnx.load_from_string(before)
    student = student_from(graph, rssm, cfg.depth, prune=cfg.prune, cnn_pool=cfg.cnn_pool)
    if cfg.init is not None:
        init = onnx.load(cfg.init / read_manifest(cfg.init).networks["encoder"].file)
        _prune(student, {t.name: numpy_helper.to_array(t) for t in init.graph.initializer})
    start = float(np.median(relative_errors(before, _export(student, names, train), held)))
    teacher = student_from(graph, rssm, rssm.cnn_depth).eval() if cfg.mix > 0 else None
    fit(student, train, _teacher_embed(before, train), cams, proprio, cfg, teacher)
    after = _export(student, names, train)
    err = relative_errors(before, after, held)
    if float(err.max()) > cfg.max_rel_error:
        raise ValueError(f"the student's embedding differs by up to {err.max():.3g} (relative, "
                         f"on {len(err)} held-out frames; p50 {np.median(err):.3g}, "
                         f"{start:.3g} before fitting; limit {cfg.max_rel_error:g}); "
                         "nothing written")
    source = hashlib.sha256((cfg.bundle / MANIFEST_NAME).read_bytes()).hexdigest()
    began = (f"started from {cfg.init.name} and " if cfg.init
             else "pruned and " if cfg.prune else "")
    pooled = f"p{cfg.cnn_pool}" if cfg.cnn_pool > 1 else ""
    doc["name"] = cfg.name or f"{manifest.name}_d{cfg.depth}{pooled}"
    doc["created"] = datetime.now(UTC).isoformat(timespec="seconds")
    doc["description"] = (
        f"{manifest.name} {manifest.version} (manifest sha256 {source[:16]}) with its encoder "
        f"distilled to cnn_depth {cfg.depth} (was {rssm.cnn_depth})"
        f"{f', its CNN on the image pooled {cfg.cnn_pool}x{cfg.cnn_pool}' if pooled else ''}"
        f": the teacher's colour "
        f"detector and output layer, its CNN "
        f"{began}fitted to its embedding on "
        f"{len(next(iter(train.values())))} recorded frames"
        f"{f' ({cfg.mix:g} of each batch blends of two)' if cfg.mix else ''}"
        f"{f', moved up to {cfg.shift} px' if cfg.shift else ''} for {cfg.steps} "
        f"steps; embedding "
        f"relative error p50 {np.median(err):.2g}, max {err.max():.2g} on {len(err)} held-out "
        f"frames. {manifest.description}")
    doc["training"]["metrics"]["rssm"] = {**doc["training"]["metrics"]["rssm"],
                                          "cnn_depth": cfg.depth, "cnn_pool": cfg.cnn_pool}
    write_encoder_variant(cfg.bundle, cfg.out, doc, enc.file, after)
    return DistillReport(
        out=cfg.out, depth=cfg.depth, teacher_depth=rssm.cnn_depth,
        train_rows=len(next(iter(train.values()))), held_out_rows=len(err),
        rel_error_start=start, rel_error_p50=float(np.median(err)),
        rel_error_p99=float(np.quantile(err, 0.99)), rel_error_max=float(err.max()))


def main(argv: list[str] | None = None) -> int:
    d = DistillConfig(Path("."), Path("."))
    p = argparse.ArgumentParser(prog="python -m training.distill", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    variant_arguments(p, "the teacher bundle")
    p.add_argument("--franka-data", type=Path, nargs="*", default=[],
                   help="folders written by python -m training.franka_data (their train split)")
    p.add_argument("--extra-data", type=Path, nargs="*", default=[],
                   help="more such folders, all fitted on, none held out (the held-out frames "
                        "stay those of --franka-data)")
    p.add_argument("--depth", type=int, default=d.depth,
                   help="the student's cnn_depth (default: %(default)s)")
    p.add_argument("--cnn-pool", type=int, default=d.cnn_pool,
                   help="the student's CNN sees the image average-pooled by this factor, the "
                        "centroids the full image (default: %(default)s)")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--held-out", type=float, default=d.held_out)
    p.add_argument("--max-rel-error", type=float, default=d.max_rel_error)
    p.add_argument("--name", default=None, help="the new bundle's name (default: NAME_d<depth>)")
    p.add_argument("--prune", action=argparse.BooleanOptionalAction, default=d.prune,
                   help="start the CNN from the teacher's channels of largest weight norm "
                        "(default: on)")
    p.add_argument("--init", type=Path, default=None,
                   help="start the CNN from this bundle's encoder (a fit this job wrote, "
                        "continued); default: from the teacher's")
    p.add_argument("--mix", type=float, default=d.mix,
                   help="the share of each batch that blends two frames, fitted to the "
                        "teacher's embedding of the blend (default: %(default)s)")
    p.add_argument("--shift", type=int, default=d.shift,
                   help="translate those blends by up to this many pixels (default: "
                        "%(default)s)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if not 0 <= a.held_out < 1:
        p.error(f"--held-out must be in [0, 1) (got {a.held_out})")
    if not 0 <= a.mix <= 1:
        p.error(f"--mix must be in [0, 1] (got {a.mix})")
    if a.shift < 0 or (a.shift and not a.mix):
        p.error(f"--shift must be >= 0 and moves the blends of --mix (got {a.shift})")
    if (a.depth < 1 or a.batch < 1 or a.steps < 0 or not a.lr > 0 or a.threads < 1
            or a.cnn_pool < 1):
        p.error("--depth, --batch, --threads and --cnn-pool must be >= 1, --steps >= 0, "
                "--lr > 0")
    cfg = DistillConfig(bundle=a.bundle, out=a.out, frames=tuple(a.frames), data=tuple(a.data),
                        franka_data=tuple(a.franka_data), extra_data=tuple(a.extra_data),
                        depth=a.depth, cnn_pool=a.cnn_pool, steps=a.steps, batch=a.batch,
                        lr=a.lr,
                        held_out=a.held_out, max_rel_error=a.max_rel_error, name=a.name,
                        prune=a.prune, init=a.init, mix=a.mix, shift=a.shift,
                        seed=a.seed, threads=a.threads, progress=not a.no_progress)
    try:
        r = distill_bundle(cfg)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {r.out}: cnn_depth {r.depth} (teacher {r.teacher_depth}), {r.train_rows} "
          f"training frames; embedding relative error on {r.held_out_rows} held-out frames: "
          f"p50 {r.rel_error_p50:.3g} (before fitting {r.rel_error_start:.3g}), p99 "
          f"{r.rel_error_p99:.3g}, max {r.rel_error_max:.3g}")
    print("check its decisions (python -m benchmarks.bundle_agreement), quantize it "
          "(python -m training.quantize) and sign it (python -m training sign)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
