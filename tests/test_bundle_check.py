"""`python -m service.bundle check DIR`: passes on the committed bundles, and on a tampered, broken
or wrong copy names what is wrong (exit code 1)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.bundle.check import check, finite_difference_gradient
from service.bundle.manifest import sha256_file
from tests.conftest import COMMITTED_BUNDLES, ROOT, TOY

KEY = ROOT / "keys" / "skeptic-bundles.pub"


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _failures(bundle: Path, key: Path | None = None) -> dict[str, str]:
    return {c.name: c.detail for c in check(bundle, key).checks if c.status == "FAIL"}


@pytest.mark.parametrize("name", COMMITTED_BUNDLES)
def test_the_committed_bundles_pass_every_check_but_a_weak_ones_quality(name: str) -> None:
    """Every committed bundle passes every check; one whose own quality block says weak (shipped
    to be measured, not served) fails exactly the quality check, naming the metrics it missed."""
    manifest = json.loads((ROOT / "exported_models" / name / "manifest.json").read_text())
    weak = (manifest.get("quality") or {}).get("verdict") == "weak"
    r = subprocess.run(
        [sys.executable, "-c",
         "import sys; from service.bundle.check import main; rc = main(sys.argv[1:]); "
         "assert 'torch' not in sys.modules, 'the checker imported torch'; sys.exit(rc)",
         "check", str(ROOT / "exported_models" / name), "--key", str(KEY)],
        capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == (1 if weak else 0), r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert lines[-1].split(": ", 1)[1].startswith("FAIL (1 check" if weak else "PASS")
    quality = [line for line in lines if "  quality" in line]
    assert len(quality) == 1 and quality[0].startswith("FAIL") == weak
    if weak:
        missed = [m["name"] for m in manifest["quality"]["metrics"]
                  if m["value"] is None or (m["value"] < m["threshold"]
                                            if m["direction"] == "at_least"
                                            else m["value"] > m["threshold"])]
        assert missed and all(name_ in quality[0] for name_ in missed)
    for part in ("manifest", "signature", "files", "signatures", "latent", "run", "gradient",
                 "policy"):
        assert any(line.startswith("PASS") and f"  {part}" in line for line in lines), part
    assert sum(line.startswith("FAIL") for line in lines) == int(weak)


def test_a_tampered_network_fails_with_the_file_named(tmp_path: Path) -> None:
    b = _copy(TOY, tmp_path / "toy")
    raw = bytearray((b / "value.onnx").read_bytes())
    raw[-1] ^= 0xFF
    (b / "value.onnx").write_bytes(bytes(raw))
    fails = _failures(b)
    assert "sha256 of value.onnx" in fails["files"] and "changed after export" in fails["files"]
    r = subprocess.run([sys.executable, "-m", "service.bundle", "check", str(b)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 1
    assert "FAIL  files" in r.stdout and "FAIL (1 check(s) failed" in r.stdout


def test_an_edited_manifest_fails_the_signature(tmp_path: Path) -> None:
    b = _copy(TOY, tmp_path / "toy")
    m = json.loads((b / "manifest.json").read_text())
    m["filter"]["delta"] = -5.0  # a threshold edit: hashes of the networks still match
    (b / "manifest.json").write_text(json.dumps(m, indent=2))
    assert set(_failures(b)) == set()  # without a key nothing says the manifest was edited
    fails = _failures(b, KEY)
    assert set(fails) == {"signature"} and "changed after it was signed" in fails["signature"]


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    b = _copy(TOY, tmp_path / "toy")
    (b / "policy.onnx").unlink()
    assert "file policy.onnx is missing" in _failures(b)["files"]


def test_a_wrong_shape_is_named(tmp_path: Path) -> None:
    b = _copy(TOY, tmp_path / "toy")
    m = json.loads((b / "manifest.json").read_text())
    m["latent"]["embed_size"] = 3  # the encoder writes 2
    (b / "manifest.json").write_text(json.dumps(m, indent=2))
    fails = _failures(b)
    assert "embed" in fails["signatures"] and "expected" in fails["signatures"]


@pytest.mark.train  # writes an ONNX graph with the onnx package (train extra)
def test_a_wrong_gradient_is_caught(tmp_path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    b = _copy(TOY, tmp_path / "toy")
    # V = ||feat|| - 1 as in the toy, but "grad" = feat instead of feat / ||feat||
    nodes = [
        helper.make_node("Mul", ["feat", "feat"], ["sq"]),
        helper.make_node("ReduceSum", ["sq", "axes"], ["ss"], keepdims=0),
        helper.make_node("Sqrt", ["ss"], ["norm"]),
        helper.make_node("Sub", ["norm", "one"], ["value"]),
        helper.make_node("Identity", ["feat"], ["grad"]),
    ]
    graph = helper.make_graph(
        nodes, "wrong_grad",
        [helper.make_tensor_value_info("feat", TensorProto.FLOAT, ["batch", 2])],
        [helper.make_tensor_value_info("value", TensorProto.FLOAT, ["batch"]),
         helper.make_tensor_value_info("grad", TensorProto.FLOAT, ["batch", 2])],
        [helper.make_tensor("axes", TensorProto.INT64, [1], [1]),
         helper.make_tensor("one", TensorProto.FLOAT, [], [1.0])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save_model(model, str(b / "value.onnx"))
    m = json.loads((b / "manifest.json").read_text())
    m["networks"]["value"]["sha256"] = sha256_file(b / "value.onnx")
    (b / "manifest.json").write_text(json.dumps(m, indent=2))
    fails = _failures(b)
    assert set(fails) == {"gradient"}
    assert fails["gradient"].startswith("value:") and "is not dV/dfeat" in fails["gradient"]


def test_finite_differences_of_a_known_function() -> None:
    feat = np.array([[0.3, -0.4], [1.0, 2.0]], dtype=np.float32)

    def v(f: np.ndarray) -> np.ndarray:
        return np.linalg.norm(f, axis=1) - 1

    fd = finite_difference_gradient(v, feat, eps=1e-3)
    np.testing.assert_allclose(fd, feat / np.linalg.norm(feat, axis=1, keepdims=True),
                               atol=1e-3)


@pytest.mark.train  # the script exports torch modules
def test_the_docs_export_script_writes_a_bundle_that_passes(tmp_path: Path) -> None:
    """docs/bundle.md's script (a world model written outside training/) gives a bundle the
    checker passes and the service steps."""
    import re

    from service.core.latent import LatentModel

    doc = (ROOT / "docs" / "bundle.md").read_text()
    section = doc.split("## Exporting a world model trained elsewhere", 1)[1]
    script = re.search(r"```python\n(.*?)```", section, re.S)
    assert script is not None
    (tmp_path / "export_lab.py").write_text(script.group(1))
    out = tmp_path / "lab-arm"
    r = subprocess.run([sys.executable, str(tmp_path / "export_lab.py"), str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    report = check(out)
    assert report.ok, [c.line() for c in report.checks if c.status == "FAIL"]
    from service.bundle.loader import Bundle

    lm = LatentModel(Bundle.load(out))
    obs = {"image": np.zeros((1, 16, 16, 3), np.uint8), "proprio": np.zeros((1, 3), np.float32)}
    s = lm.posterior(lm.initial(1), lm.embed(obs))
    h2, prior = lm.dynamics(lm.initial(1), s, np.zeros((1, 2), np.float32))
    v, g = lm.value_and_grad(np.concatenate([h2, prior], -1))
    assert v.shape == (1,) and g.shape == (1, 20) and np.isfinite(g).all()
