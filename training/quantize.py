"""An int8 variant of a bundle: its encoder's wide convolutions in int8, calibrated on frames.

Why: the encoder is most of a batched step's CPU (on a 2-core host about half of what a Franka
step costs the service), and its time is in onnxruntime's float32 convolutions. On a CPU with
AVX-512 VNNI or AVX-VNNI, onnxruntime's int8 `QLinearConv` runs the convolutions with 32 and 64
input channels about 2.5x faster. The convolutions over the raw colour channels (6 of them for the
Franka encoder) lose in int8 (their arithmetic is too thin to pay for the quantize and dequantize),
so only convolutions with at least `--min-channels` input channels are quantized: static,
per-channel int8 weights, uint8 activations whose ranges are calibrated on recorded observations
(onnxruntime's own `quantize_static`, QDQ format).

    python -m training.quantize --bundle exported_models/franka --out exported_models/franka_int8 \
        --frames FRAMES.npz [--data TRAJ.h5] [--min-channels 16] [--seed 0]

Every other network is copied byte for byte. Int8 changes the embedding slightly, so this is a
different bundle (its own name, its manifest's description says what it derives from), checked
twice: here, the embedding's relative error on held-out frames (refused above
`--max-rel-error`); and in closed loop by `python -m benchmarks.bundle_agreement`, which steps
both bundles' filters over recorded episodes and counts the decisions that differ. Sign the new
bundle afterwards (`python -m training sign`).

Frames: an .npz whose arrays are named, after their last '/', like the encoder's inputs (the cache
`benchmarks.staleness_scores --frames` writes), or a ManiSkill trajectory .h5 with observations
(`--data`, read as `training.graph_passes` reads it).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import onnx

from service.bundle.manifest import read_manifest
from service.bundle.signature import MANIFEST_NAME
from training.graph_passes import recorded_feeds

SIGNATURE_NAME = "manifest.sig"


@dataclass(frozen=True)
class QuantizeConfig:
    bundle: Path
    out: Path
    frames: tuple[Path, ...] = ()
    data: tuple[Path, ...] = ()
    name: str | None = None
    """The new bundle's name (default: the source's with `_int8`)."""
    min_channels: int = 16
    calibration_rows: int = 512
    held_out: float = 0.25
    """Share of the rows (whole episodes where the frames say which) kept out of calibration and
    used to measure the error."""
    max_rel_error: float = 0.05
    seed: int = 0


@dataclass(frozen=True)
class QuantizeReport:
    out: Path
    quantized: tuple[str, ...]
    calibration_rows: int
    held_out_rows: int
    rel_error_p50: float
    rel_error_p99: float
    rel_error_max: float
    float_bytes: int
    int8_bytes: int


def wide_convs(model: onnx.ModelProto, min_channels: int) -> list[str]:
    """Names of the Conv nodes whose weights see at least `min_channels` input channels."""
    inits = {t.name: t for t in model.graph.initializer}
    names = []
    for node in model.graph.node:
        if node.op_type == "Conv" and node.input[1] in inits:
            dims = list(inits[node.input[1]].dims)
            if len(dims) >= 2 and dims[1] >= min_channels:
                names.append(node.name)
    return names


def _npz_episodes(path: Path, names: list[str]) -> list[dict[str, np.ndarray]]:
    """One dict per episode prefix ('3/frame/top_rgb' is episode '3'); a flat file is one."""
    z = np.load(path)
    groups: dict[str, dict[str, np.ndarray]] = {}
    for key in z.files:
        leaf = key.rsplit("/", 1)[-1]
        if leaf in names:
            groups.setdefault(key.split("/", 1)[0] if "/" in key else "", {})[leaf] = z[key]
    return [g for _, g in sorted(groups.items()) if set(g) == set(names)]


def load_rows(frames: tuple[Path, ...], data: tuple[Path, ...],
              names: list[str]) -> list[dict[str, np.ndarray]]:
    """Recorded encoder inputs, one dict of arrays per episode (or per trajectory-file batch)."""
    episodes: list[dict[str, np.ndarray]] = []
    for p in frames:
        found = _npz_episodes(p, names)
        if not found:
            raise ValueError(f"{p}: no arrays named like the encoder's inputs {names}")
        episodes += found
    for p in data:
        found = recorded_feeds(p, names)
        if not found:
            raise ValueError(f"{p}: no obs datasets named like the encoder's inputs {names}")
        episodes += found
    if not episodes:
        raise ValueError("no recorded frames given (--frames or --data)")
    return episodes


def split_episodes(episodes: list[dict[str, np.ndarray]], held_out: float,
                   rng: np.random.Generator
                   ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Rows to fit on and held-out rows, by whole episode so that neighbouring frames do not
    leak (one episode: both are its rows)."""
    order = rng.permutation(len(episodes))
    n_held = max(1, round(held_out * len(episodes))) if len(episodes) > 1 else 0

    def cat(idx: np.ndarray) -> dict[str, np.ndarray]:
        return {k: np.concatenate([episodes[i][k] for i in idx]) for k in episodes[0]}

    fitted = cat(order[n_held:])
    return fitted, (cat(order[:n_held]) if n_held else fitted)


def _split(episodes: list[dict[str, np.ndarray]], cfg: QuantizeConfig
           ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Calibration rows (at most `calibration_rows`, drawn from the first episodes) and held-out
    rows (the remaining episodes)."""
    rng = np.random.default_rng(cfg.seed)
    calib, held = split_episodes(episodes, cfg.held_out, rng)
    n = len(next(iter(calib.values())))
    pick = np.sort(rng.choice(n, size=min(n, cfg.calibration_rows), replace=False))
    return {k: v[pick] for k, v in calib.items()}, held


def quantize_encoder(model_bytes: bytes, calib: dict[str, np.ndarray], nodes: list[str],
                     batch: int = 32) -> bytes:
    """onnxruntime's static QDQ quantization of `nodes`, calibrated (min/max) on `calib`."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    n = len(next(iter(calib.values())))

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter([{k: v[i:i + batch] for k, v in calib.items()}
                             for i in range(0, n, batch)])

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self._it, None)

    with tempfile.TemporaryDirectory() as tmp:
        src, pre, out = (Path(tmp) / f for f in ("src.onnx", "pre.onnx", "out.onnx"))
        src.write_bytes(model_bytes)
        quant_pre_process(str(src), str(pre))
        quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, nodes_to_quantize=nodes,
                        extra_options={"CalibTensorRangeSymmetric": False})
        return out.read_bytes()


def relative_errors(before: bytes, after: bytes, rows: dict[str, np.ndarray],
                    batch: int = 64) -> np.ndarray:
    """||e_int8 - e_float|| / ||e_float|| per row."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    a = ort.InferenceSession(before, so, providers=["CPUExecutionProvider"])
    b = ort.InferenceSession(after, so, providers=["CPUExecutionProvider"])
    n = len(next(iter(rows.values())))
    out = []
    for i in range(0, n, batch):
        feed = {k: v[i:i + batch] for k, v in rows.items()}
        x, y = a.run(None, feed)[0].astype(np.float64), b.run(None, feed)[0].astype(np.float64)
        out.append(np.linalg.norm(y - x, axis=1) / np.maximum(np.linalg.norm(x, axis=1), 1e-9))
    return np.concatenate(out)


def write_encoder_variant(source: Path, out: Path, doc: dict, encoder_file: str,
                          encoder: bytes) -> None:
    """`source`'s files with another encoder and manifest `doc` (its hash set here), written to
    `out` whole or not at all (a temporary folder moved into place; the signature is not
    copied: the manifest changed)."""
    doc["networks"]["encoder"]["sha256"] = hashlib.sha256(encoder).hexdigest()
    tmp = Path(tempfile.mkdtemp(dir=out.parent if out.parent.exists() else None))
    try:
        for f in source.iterdir():
            if f.is_file() and f.name not in (MANIFEST_NAME, SIGNATURE_NAME):
                shutil.copy2(f, tmp / f.name)
        (tmp / encoder_file).write_bytes(encoder)
        (tmp / MANIFEST_NAME).write_text(json.dumps(doc, indent=2) + "\n")
        read_manifest(tmp)  # the schema still holds
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def quantize_bundle(cfg: QuantizeConfig) -> QuantizeReport:
    """Write the int8 variant of `cfg.bundle` to `cfg.out` (which must not exist yet)."""
    manifest = read_manifest(cfg.bundle)
    if cfg.out.exists():
        raise ValueError(f"{cfg.out} exists; give a new directory")
    enc = manifest.networks["encoder"]
    before = (cfg.bundle / enc.file).read_bytes()
    model = onnx.load_from_string(before)
    nodes = wide_convs(model, cfg.min_channels)
    if not nodes:
        raise ValueError(f"the encoder has no convolution with >= {cfg.min_channels} input "
                         "channels: nothing to quantize")
    names = [i.name for i in enc.inputs]
    calib, held = _split(load_rows(cfg.frames, cfg.data, names), cfg)
    after = quantize_encoder(before, calib, nodes)
    err = relative_errors(before, after, held)
    if float(err.max()) > cfg.max_rel_error:
        raise ValueError(f"the int8 encoder's embedding differs by up to {err.max():.3g} "
                         f"(relative; limit {cfg.max_rel_error:g}); nothing written")
    source_digest = hashlib.sha256((cfg.bundle / MANIFEST_NAME).read_bytes()).hexdigest()
    name = cfg.name or f"{manifest.name}_int8"
    doc = json.loads((cfg.bundle / MANIFEST_NAME).read_text())
    doc["name"] = name
    doc["created"] = datetime.now(UTC).isoformat(timespec="seconds")
    doc["description"] = (
        f"{manifest.name} {manifest.version} (manifest sha256 {source_digest[:16]}) with its "
        f"encoder's convolutions {', '.join(nodes)} in int8 (static, per-channel weights, uint8 "
        f"activations calibrated on {len(next(iter(calib.values())))} recorded frames; "
        f"embedding relative error p50 {np.median(err):.2g}, max {err.max():.2g} on "
        f"{len(err)} held-out frames). {manifest.description}")
    write_encoder_variant(cfg.bundle, cfg.out, doc, enc.file, after)
    return QuantizeReport(
        out=cfg.out, quantized=tuple(nodes), calibration_rows=len(next(iter(calib.values()))),
        held_out_rows=len(err), rel_error_p50=float(np.median(err)),
        rel_error_p99=float(np.quantile(err, 0.99)), rel_error_max=float(err.max()),
        float_bytes=len(before), int8_bytes=len(after))


def variant_arguments(p: argparse.ArgumentParser, source: str) -> None:
    """The options every encoder variant's job takes: its source bundle, where it goes, and the
    recorded observations it is fitted or checked on."""
    p.add_argument("--bundle", type=Path, required=True, help=source)
    p.add_argument("--out", type=Path, required=True, help="the new bundle's directory")
    p.add_argument("--frames", type=Path, nargs="*", default=[],
                   help="recorded frames (.npz, arrays named like the encoder's inputs)")
    p.add_argument("--data", type=Path, nargs="*", default=[],
                   help="ManiSkill trajectory files (.h5) with observations")


def main(argv: list[str] | None = None) -> int:
    d = QuantizeConfig(Path("."), Path("."))
    p = argparse.ArgumentParser(prog="python -m training.quantize", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    variant_arguments(p, "the float bundle")
    p.add_argument("--name", default=None, help="the new bundle's name (default: NAME_int8)")
    p.add_argument("--min-channels", type=int, default=d.min_channels,
                   help="quantize convolutions with at least this many input channels "
                        "(default: %(default)s)")
    p.add_argument("--calibration-rows", type=int, default=d.calibration_rows)
    p.add_argument("--held-out", type=float, default=d.held_out)
    p.add_argument("--max-rel-error", type=float, default=d.max_rel_error)
    p.add_argument("--seed", type=int, default=d.seed)
    a = p.parse_args(argv)
    if not 0 <= a.held_out < 1:
        p.error(f"--held-out must be in [0, 1) (got {a.held_out})")
    if a.calibration_rows < 1 or a.min_channels < 1:
        p.error("--calibration-rows and --min-channels must be >= 1")
    cfg = QuantizeConfig(bundle=a.bundle, out=a.out, frames=tuple(a.frames), data=tuple(a.data),
                         name=a.name, min_channels=a.min_channels,
                         calibration_rows=a.calibration_rows, held_out=a.held_out,
                         max_rel_error=a.max_rel_error, seed=a.seed)
    try:
        r = quantize_bundle(cfg)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{r.out}: {', '.join(r.quantized)} in int8 (encoder {r.float_bytes:,} -> "
          f"{r.int8_bytes:,} bytes), calibrated on {r.calibration_rows} "
          f"frames; embedding relative error on {r.held_out_rows} held-out frames: p50 "
          f"{r.rel_error_p50:.3g}, p99 {r.rel_error_p99:.3g}, max {r.rel_error_max:.3g}")
    print("check its decisions (python -m benchmarks.bundle_agreement) and sign it "
          "(python -m training sign --bundle ... --key ...)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
