"""The tiny Dubins pipeline end to end: a bundle the service loads, matching torch, resumable."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from service.bundle import Bundle
from tests.conftest import ROOT
from training.quality import auroc, binary_scores
from training.world_model import load_world_model

pytestmark = pytest.mark.train


def test_tiny_pipeline_makes_a_loadable_bundle(dubins_tiny_bundle: Path) -> None:
    b = Bundle.load(dubins_tiny_bundle)
    m = b.manifest
    assert m.name == "dubins-tiny"
    assert {o.name for o in m.observation} == {"image", "heading"}
    assert set(m.networks) == {"encoder", "dynamics", "posterior", "value", "policy", "margin",
                               "decoder", "critic", "ood", "unisafe_value"}
    assert m.filter.q_max > 0 and np.isfinite(m.filter.q_max)
    assert m.calibration.n_cal == 12 and len(m.calibration.trajectory_quantiles) == 12
    q = m.training.metrics["quality"]
    for key in ("auroc_slip_1.25", "auroc_slip_1.5", "displacement", "value_vs_hj"):
        assert key in q
    assert sum(p.stat().st_size for p in dubins_tiny_bundle.iterdir()) < 20 * 2**20


def test_exported_networks_match_torch(dubins_tiny_bundle: Path) -> None:
    work = dubins_tiny_bundle.parent
    model = load_world_model(work / "world_model.pt")
    from envs.dubins import DubinsConfig, render_batch

    rng = np.random.default_rng(0)
    states = np.stack([rng.uniform(-1.4, 1.4, 5), rng.uniform(-1.4, 1.4, 5),
                       rng.uniform(-3, 3, 5)], 1)
    img = render_batch(states, DubinsConfig())
    head = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], 1).astype(np.float32)
    sess = ort.InferenceSession(str(dubins_tiny_bundle / "encoder.onnx"))
    (embed,) = sess.run(None, {"image": img, "heading": head})
    with torch.no_grad():
        ref = model.encoder(torch.from_numpy(img), torch.from_numpy(head)).numpy()
    np.testing.assert_allclose(embed, ref, rtol=1e-4, atol=1e-4)
    d = model.cfg.deter
    h = rng.normal(size=(5, d)).astype(np.float32)
    s = rng.normal(size=(5, model.cfg.stoch)).astype(np.float32)
    a = rng.uniform(-1.25, 1.25, (5, 1)).astype(np.float32)
    sess = ort.InferenceSession(str(dubins_tiny_bundle / "dynamics.onnx"))
    h2, prior = sess.run(None, {"h": h, "s": s, "action": a})
    with torch.no_grad():
        rh, rp, _ = model.step(torch.from_numpy(h), torch.from_numpy(s), torch.from_numpy(a))
    np.testing.assert_allclose(h2, rh.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(prior, rp.numpy(), rtol=1e-4, atol=1e-5)


def test_rerun_resumes_without_retraining(dubins_tiny_bundle: Path) -> None:
    work = dubins_tiny_bundle.parent
    before = (work / "world_model.jsonl").read_text()
    r = subprocess.run(
        [sys.executable, "-m", "training", "dubins", "--preset", "tiny", "--no-progress",
         "--work", str(work), "--out", str(dubins_tiny_bundle)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert (work / "world_model.jsonl").read_text() == before  # no new training steps
    assert json.loads((dubins_tiny_bundle / "manifest.json").read_text())["name"] == "dubins-tiny"


def test_training_cli_errors() -> None:
    r = subprocess.run([sys.executable, "-m", "training", "dubins", "--preset", "huge"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = subprocess.run([sys.executable, "-m", "training", "nosuch"], capture_output=True,
                       text=True, cwd=ROOT)
    assert r.returncode == 2 and "invalid choice" in r.stderr


def test_auroc_and_binary_scores() -> None:
    assert auroc(np.array([0.0, 1.0]), np.array([2.0, 3.0])) == 1.0
    assert auroc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 0.0
    assert auroc(np.array([1.0, 1.0]), np.array([1.0, 1.0])) == 0.5
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=400), rng.normal(size=300) + 1.0
    ref = float(np.mean(b[:, None] > a[None, :]))
    assert abs(auroc(a, b) - ref) < 1e-12
    s = binary_scores(np.array([True, False, False, True]), np.array([True, False, True, False]))
    assert s["accuracy"] == 0.5 and s["unsafe_precision"] == 0.5 and s["unsafe_recall"] == 0.5
