"""A narrower encoder fitted to a bundle's embedding (training/distill.py), on the tiny Franka
pipeline's bundle and the episodes it recorded."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from service.bundle.loader import Bundle
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings
from training.distill import (
    DistillConfig,
    distill_bundle,
    draw_batch,
    franka_episodes,
    main,
    rssm_config,
    student_from,
    translate,
)
from training.quantize import relative_errors

pytestmark = [pytest.mark.train, pytest.mark.sim]

REPO = Path(__file__).resolve().parents[1]


def _data(bundle: Path) -> tuple[Path, ...]:
    """The tiny pipeline's recorded episodes (`training.franka_data`'s folder)."""
    folder = bundle.parent / "data"
    assert any((folder / "train").glob("shard_*.meta.json")), "no recorded episodes kept"
    return (folder,)


def _rows(bundle: Path) -> dict[str, np.ndarray]:
    """A few recorded frames as the encoder's inputs."""
    eps = franka_episodes(_data(bundle), _names(bundle))
    return {k: np.concatenate([e[k] for e in eps[:3]]) for k in eps[0]}


def _names(bundle: Path) -> list[str]:
    return [i.name for i in Bundle.load(bundle).manifest.networks["encoder"].inputs]


def test_the_teachers_own_weights_at_its_own_depth_give_its_embedding(
    franka_tiny_bundle: Path,
) -> None:
    """The copied parts are copied right: the detector unfolded from the rewritten graph, the
    output layer and, pruned to the teacher's own depth (nothing removed), the CNN reproduce the
    teacher; pruned narrower it starts nearer than a fresh CNN does."""
    from training.distill import _export

    doc = json.loads((franka_tiny_bundle / "manifest.json").read_text())
    cfg = rssm_config(doc)
    before = (franka_tiny_bundle / "encoder.onnx").read_bytes()
    teacher = onnx.load_from_string(before)
    names = _names(franka_tiny_bundle)
    rows = _rows(franka_tiny_bundle)

    def error(depth: int, prune: bool) -> np.ndarray:
        student = student_from(teacher, cfg, depth, prune=prune)
        return relative_errors(before, _export(student, names, rows), rows)

    assert float(error(cfg.cnn_depth, prune=True).max()) < 1e-4
    fresh = float(np.median(error(cfg.cnn_depth, prune=False)))
    assert fresh > 1e-2  # without the teacher's CNN the same student is far off
    assert float(np.median(error(cfg.cnn_depth // 2, prune=True))) < fresh


def test_a_pooled_cnn_keeps_the_centroids_and_starts_from_the_projections_block_sums(
    franka_tiny_bundle: Path,
) -> None:
    """`cnn_pool`: the CNN reads the image pooled, the centroids the full image (the
    teacher's, unchanged), and the projection of each coarser cell starts as the sum of the
    teacher's weights over the block of cells it stands for."""
    import torch

    from training.distill import _export

    doc = json.loads((franka_tiny_bundle / "manifest.json").read_text())
    cfg = rssm_config(doc)
    before = (franka_tiny_bundle / "encoder.onnx").read_bytes()
    teacher_graph = onnx.load_from_string(before)
    same = student_from(teacher_graph, cfg, cfg.cnn_depth)  # the teacher itself
    pooled = student_from(teacher_graph, cfg, cfg.cnn_depth, cnn_pool=2)
    assert same.pool == 1 and pooled.pool == 2
    rows = _rows(franka_tiny_bundle)
    cams = _names(franka_tiny_bundle)[:-1]
    image = torch.from_numpy(np.concatenate([rows[c][:4] for c in cams], axis=-1))
    x = image.float().permute(0, 3, 1, 2) / 255.0 - 0.5
    with torch.no_grad():
        assert torch.equal(same.centroids(x), pooled.centroids(x))
    gw = same.glob.weight.detach().numpy()
    channels, side = same.conv3.out_channels, cfg.image_size // 8
    blocks = gw.reshape(len(gw), channels, side // 2, 2, side // 2, 2).sum(axis=(3, 5))
    np.testing.assert_allclose(pooled.glob.weight.detach().numpy(),
                               blocks.reshape(len(gw), -1), rtol=1e-6, atol=1e-7)
    exported = _export(pooled, _names(franka_tiny_bundle), rows)
    assert "AveragePool" in {n.op_type for n in onnx.load_from_string(exported).graph.node}
    err = relative_errors(before, exported, rows)
    assert np.isfinite(err).all() and float(np.median(err)) < 1.0  # a start, not a copy
    with pytest.raises(ValueError, match="cnn_pool"):
        student_from(teacher_graph, cfg, cfg.cnn_depth, cnn_pool=3)


def test_a_distilled_bundle_fits_its_teacher_and_serves(franka_tiny_bundle: Path,
                                                         tmp_path: Path) -> None:
    out = tmp_path / "small"
    r = distill_bundle(DistillConfig(bundle=franka_tiny_bundle, out=out,
                                     franka_data=_data(franka_tiny_bundle), depth=4, steps=200,
                                     batch=32, max_rel_error=1.0, progress=False, threads=1))
    assert r.depth == 4 and r.teacher_depth == 8 and r.held_out_rows > 0
    assert r.rel_error_p50 < 0.7 * r.rel_error_start  # the fit gained
    teacher, small = Bundle.load(franka_tiny_bundle), Bundle.load(out)  # hashes verified
    assert small.manifest.name == f"{teacher.manifest.name}_d4"
    assert small.manifest.networks["encoder"].inputs == teacher.manifest.networks["encoder"].inputs
    for role, net in teacher.manifest.networks.items():
        same = (out / net.file).read_bytes() == (franka_tiny_bundle / net.file).read_bytes()
        assert same == (role != "encoder"), role
    doc = json.loads((out / "manifest.json").read_text())
    assert doc["training"]["metrics"]["rssm"]["cnn_depth"] == 4
    assert "distilled to cnn_depth 4 (was 8)" in doc["description"]
    graph = onnx.load(out / "encoder.onnx").graph
    w = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    assert w["m.encoder.conv1.weight"].shape[0] == 4  # narrower
    # the service's filter steps with it
    safety = SafetyFilter(LatentModel(small), FilterSettings.from_defaults(small.manifest.filter))
    rows = _rows(franka_tiny_bundle)
    obs = {k: v[0] for k, v in rows.items()}
    a = np.zeros(small.manifest.action.shape, dtype=np.float32)
    d, _ = safety.step(None, obs, a, "pessimistic", anchor=True)
    assert np.isfinite(d.value)


def test_blended_frames_are_fitted_to_the_teachers_embedding_of_the_blend(
    franka_tiny_bundle: Path,
) -> None:
    """A batch's first n_mix frames are blends of two recorded frames, their targets the ONNX
    teacher's embedding of the blend (the torch teacher reproduces it); the rest are recorded
    frames with their recorded targets."""
    import torch

    from training.distill import _teacher_embed

    doc = json.loads((franka_tiny_bundle / "manifest.json").read_text())
    cfg = rssm_config(doc)
    before = (franka_tiny_bundle / "encoder.onnx").read_bytes()
    names = _names(franka_tiny_bundle)
    cams, proprio = names[:-1], names[-1]
    rows = _rows(franka_tiny_bundle)
    target = torch.from_numpy(_teacher_embed(before, rows))
    teacher = student_from(onnx.load_from_string(before), cfg, cfg.cnn_depth).eval()
    image, prop, y = draw_batch(rows, target, cams, proprio, np.random.default_rng(3), 12,
                                n_mix=5, teacher=teacher)
    assert image.shape[0] == prop.shape[0] == y.shape[0] == 12
    recorded = np.concatenate([rows[c] for c in cams], axis=-1).reshape(len(target), -1)
    flat = image.numpy().reshape(12, -1)
    is_recorded = [bool((recorded == f).all(axis=1).any()) for f in flat]
    assert not any(is_recorded[:5]) and all(is_recorded[5:])
    feed = {c: image.numpy()[..., 3 * i:3 * i + 3] for i, c in enumerate(cams)}
    expect = _teacher_embed(before, {**feed, proprio: prop.numpy()})
    np.testing.assert_allclose(y.numpy(), expect, atol=1e-4)
    moved, _, y_moved = draw_batch(rows, target, cams, proprio, np.random.default_rng(3), 12,
                                   n_mix=5, teacher=teacher, shift=3)
    assert not torch.equal(moved[:5], image[:5]) and torch.equal(moved[5:], image[5:])
    feed = {c: moved.numpy()[..., 3 * i:3 * i + 3] for i, c in enumerate(cams)}
    np.testing.assert_allclose(y_moved.numpy(), _teacher_embed(before, {**feed, proprio:
                                                                    prop.numpy()}), atol=1e-4)
    with pytest.raises(ValueError, match="teacher"):
        draw_batch(rows, target, cams, proprio, np.random.default_rng(3), 4, n_mix=2)
    r = np.random.default_rng(3)
    _, _, plain = draw_batch(rows, target, cams, proprio, r, 4)
    assert all(bool((target.numpy() == row).all(axis=1).any()) for row in plain.numpy())


def test_translate_moves_each_image_by_its_own_offset() -> None:
    import torch

    x = torch.arange(2 * 5 * 6 * 2, dtype=torch.int64).reshape(2, 5, 6, 2).to(torch.uint8)
    y = translate(x, np.array([[2, 0], [0, -1]]))
    assert y.shape == x.shape and y.dtype == x.dtype
    assert torch.equal(y[0, 2:], x[0, :-2]) and torch.equal(y[0, 0], x[0, 0])  # down 2, top kept
    assert torch.equal(y[1, :, :-1], x[1, :, 1:]) and torch.equal(y[1, :, -1], x[1, :, -1])
    assert torch.equal(translate(x, np.zeros((2, 2), dtype=int)), x)


def test_a_fit_continues_from_a_distilled_bundle(franka_tiny_bundle: Path,
                                                 tmp_path: Path) -> None:
    """--init starts the student from another distilled bundle's CNN: with no steps the new
    encoder computes what that one does, not what the pruned teacher does."""
    common = {"bundle": franka_tiny_bundle, "franka_data": _data(franka_tiny_bundle), "depth": 4,
              "batch": 32, "max_rel_error": 10.0, "progress": False, "threads": 1}
    first = tmp_path / "first"
    distill_bundle(DistillConfig(out=first, steps=60, **common))  # type: ignore[arg-type]
    again = tmp_path / "again"
    distill_bundle(DistillConfig(out=again, steps=0, init=first, **common))  # type: ignore[arg-type]
    pruned = tmp_path / "pruned"
    distill_bundle(DistillConfig(out=pruned, steps=0, **common))  # type: ignore[arg-type]
    rows = _rows(franka_tiny_bundle)
    same = relative_errors((first / "encoder.onnx").read_bytes(),
                           (again / "encoder.onnx").read_bytes(), rows)
    other = relative_errors((first / "encoder.onnx").read_bytes(),
                            (pruned / "encoder.onnx").read_bytes(), rows)
    assert float(same.max()) < 1e-5 < float(np.median(other))
    assert "started from first" in json.loads((again / "manifest.json").read_text())["description"]


def test_extra_data_is_fitted_on_and_never_held_out(franka_tiny_bundle: Path,
                                                     tmp_path: Path) -> None:
    """--extra-data adds every frame of its folders to the fitted rows and none to the held-out
    ones, which stay those of --franka-data (so a continued fit is measured on the same frames)."""
    data = _data(franka_tiny_bundle)
    common = {"bundle": franka_tiny_bundle, "franka_data": data, "depth": 4, "steps": 0,
              "max_rel_error": 10.0, "progress": False, "threads": 1}
    plain = distill_bundle(DistillConfig(out=tmp_path / "plain", **common))  # type: ignore[arg-type]
    more = distill_bundle(DistillConfig(out=tmp_path / "more", extra_data=data,  # type: ignore[arg-type]
                                        **common))
    recorded = sum(len(e["proprio"]) for e in franka_episodes(data, _names(franka_tiny_bundle)))
    assert more.held_out_rows == plain.held_out_rows > 0
    assert more.train_rows == plain.train_rows + recorded
    assert more.rel_error_p50 == pytest.approx(plain.rel_error_p50)


def test_refusals_leave_nothing_behind(franka_tiny_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "refused"
    with pytest.raises(ValueError, match="differs by up to"):
        distill_bundle(DistillConfig(bundle=franka_tiny_bundle, out=out,
                                     franka_data=_data(franka_tiny_bundle), depth=2, steps=2,
                                     batch=8, max_rel_error=1e-6, progress=False, threads=1))
    assert not out.exists() and not any(tmp_path.iterdir())
    with pytest.raises(ValueError, match="no RSSM configuration"):  # not training.rssm's encoder
        distill_bundle(DistillConfig(bundle=REPO / "exported_models" / "dubins", out=out,
                                     franka_data=_data(franka_tiny_bundle), progress=False))
    out.mkdir()
    with pytest.raises(ValueError, match="exists"):
        distill_bundle(DistillConfig(bundle=franka_tiny_bundle, out=out, progress=False))


def test_the_command_line(franka_tiny_bundle: Path, tmp_path: Path,
                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    data = [str(p) for p in _data(franka_tiny_bundle)]
    assert main(["--bundle", str(franka_tiny_bundle), "--out", str(out), "--franka-data",
                 *data, "--depth", "4", "--steps", "5", "--batch", "16", "--max-rel-error", "10",
                 "--mix", "0.5", "--shift", "2", "--extra-data", *data, "--threads", "1",
                 "--no-progress"]) == 0
    assert "held-out frames" in capsys.readouterr().out and Bundle.load(out)
    assert "(0.5 of each batch blends of two), moved up to 2 px" in json.loads(
        (out / "manifest.json").read_text())["description"]
    coarse = tmp_path / "coarse"
    assert main(["--bundle", str(franka_tiny_bundle), "--out", str(coarse), "--franka-data",
                 *data, "--depth", "4", "--cnn-pool", "2", "--steps", "5", "--batch", "16",
                 "--max-rel-error", "10", "--threads", "1", "--no-progress"]) == 0
    doc = json.loads((coarse / "manifest.json").read_text())
    teacher_name = Bundle.load(franka_tiny_bundle).manifest.name
    assert Bundle.load(coarse).manifest.name == f"{teacher_name}_d4p2"
    assert doc["training"]["metrics"]["rssm"]["cnn_pool"] == 2
    assert "its CNN on the image pooled 2x2" in doc["description"]
    assert main(["--bundle", str(franka_tiny_bundle), "--out", str(out), "--franka-data",
                 *data, "--no-progress"]) == 1  # exists
    for bad in (["--depth", "0"], ["--held-out", "1"], ["--lr", "0"], ["--mix", "1.5"],
                ["--shift", "-1"], ["--cnn-pool", "0"]):
        with pytest.raises(SystemExit):
            main(["--bundle", str(franka_tiny_bundle), "--out", str(tmp_path / "x"), *bad])
