"""The int8 variant of a bundle (training/quantize.py) and the decision check that goes with it
(benchmarks/bundle_agreement.py), on the committed Dubins bundle and a few simulated episodes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from benchmarks.bundle_agreement import compare, dubins_episodes
from benchmarks.bundle_agreement import main as agreement_main
from benchmarks.staleness_scores import load_frames, save_frames
from service.bundle.loader import Bundle
from training.quantize import QuantizeConfig, quantize_bundle, wide_convs
from training.quantize import main as quantize_main

pytestmark = [pytest.mark.train, pytest.mark.sim]  # onnx's quantizer; the Dubins simulator

REPO = Path(__file__).resolve().parents[1]
DUBINS = REPO / "exported_models" / "dubins"


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("frames") / "dubins.npz"
    save_frames(path, dubins_episodes(6, seed=0))
    return path


@pytest.fixture(scope="module")
def int8(frames: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("q") / "dubins_int8"
    quantize_bundle(QuantizeConfig(bundle=DUBINS, out=out, frames=(frames,)))
    return out


def test_only_the_wide_convolutions_are_chosen() -> None:
    model = onnx.load(str(DUBINS / "encoder.onnx"))
    assert wide_convs(model, 16) == ["/encoder/conv2/Conv", "/encoder/conv3/Conv"]
    assert len(wide_convs(model, 1)) == 3  # conv1 has 3 inputs (the centroid detector is a Gemm)
    assert wide_convs(model, 65) == []


def test_the_int8_bundle_loads_and_differs_only_in_its_encoder(int8: Path) -> None:
    b = Bundle.load(int8)  # every network's hash checked against the new manifest
    assert b.manifest.name == "dubins_int8"
    assert f"dubins {json.loads((DUBINS / 'manifest.json').read_text())['version']}" in (
        b.manifest.description)
    assert not (int8 / "manifest.sig").exists()  # signed afterwards, by its owner
    for f in DUBINS.iterdir():
        if f.suffix == ".onnx" and f.name != "encoder.onnx":
            assert (int8 / f.name).read_bytes() == f.read_bytes(), f.name
    graph = onnx.load(str(int8 / "encoder.onnx")).graph
    dequantized = {n.output[0] for n in graph.node if n.op_type == "DequantizeLinear"}
    quantized_convs = {n.name for n in graph.node
                       if n.op_type == "Conv" and n.input[0] in dequantized}
    assert quantized_convs == {"/encoder/conv2/Conv", "/encoder/conv3/Conv"}


def test_the_int8_encoder_stays_close_and_decides_alike(int8: Path, frames: Path) -> None:
    episodes = load_frames(frames)
    ref, cand = Bundle.load(DUBINS), Bundle.load(int8)
    x = ref.run("encoder", episodes[0]["frames"])[0]
    y = cand.run("encoder", episodes[0]["frames"])[0]
    assert not np.array_equal(x, y)  # it is a different network...
    rel = np.linalg.norm(y - x, axis=1) / np.linalg.norm(x, axis=1)
    assert rel.max() < 0.05  # ...that computes nearly the same embedding
    r = compare(DUBINS, int8, episodes, "pessimistic", seed=0, lead=3)
    assert r["steps"] == sum(len(ep["actions"]) for ep in episodes)
    assert r["decisions_differ_pct"] < 1.0
    assert r["reference"]["failures"] == 3 and r["reference"]["successes"] == 3


def test_refusals_leave_nothing_behind(frames: Path, tmp_path: Path) -> None:
    out = tmp_path / "q"
    with pytest.raises(ValueError, match="differs by up to"):
        quantize_bundle(QuantizeConfig(bundle=DUBINS, out=out, frames=(frames,),
                                       max_rel_error=1e-9))
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="no convolution"):
        quantize_bundle(QuantizeConfig(bundle=DUBINS, out=out, frames=(frames,),
                                       min_channels=1000))
    other = tmp_path / "other.npz"
    np.savez(other, pixels=np.zeros((4, 64, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="named like the encoder's inputs"):
        quantize_bundle(QuantizeConfig(bundle=DUBINS, out=out, frames=(other,)))
    with pytest.raises(ValueError, match="no recorded frames"):
        quantize_bundle(QuantizeConfig(bundle=DUBINS, out=out))
    out.mkdir()
    with pytest.raises(ValueError, match="exists"):
        quantize_bundle(QuantizeConfig(bundle=DUBINS, out=out, frames=(frames,)))


def test_the_command_lines(frames: Path, int8: Path, tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    assert quantize_main(["--bundle", str(DUBINS), "--out", str(tmp_path / "x"),
                          "--frames", str(frames), "--max-rel-error", "1e-9"]) == 1
    assert "nothing written" in capsys.readouterr().err
    # a bundle against itself agrees everywhere; with a lower threshold it intervenes less
    lax = tmp_path / "lax"
    shutil.copytree(DUBINS, lax)
    (lax / "manifest.sig").unlink()
    m = json.loads((lax / "manifest.json").read_text())
    m["filter"]["delta"] = -1.0
    (lax / "manifest.json").write_text(json.dumps(m))
    out = tmp_path / "agree.json"
    assert agreement_main(["--env", "dubins", "--reference", str(DUBINS), "--candidate",
                           str(lax), "--frames", str(frames), "--filters", "latentsafe",
                           "--json", str(out)]) == 0
    r = json.loads(out.read_text())["filters"][0]
    assert r["interventions"]["reference"] > 0 and r["interventions"]["candidate"] == 0
    assert r["decisions_differ"] == r["interventions"]["reference"]
    assert agreement_main(["--env", "dubins", "--reference", str(DUBINS), "--candidate",
                           str(DUBINS), "--frames", str(frames), "--filters", "pessimistic",
                           "--json", str(out)]) == 0
    r = json.loads(out.read_text())["filters"][0]
    assert r["decisions_differ"] == 0 and r["value_abs_diff"]["max"] == 0.0
    assert "0/" in capsys.readouterr().out
