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

from benchmarks.pgd_gap import load_centres, parse_setting, run_pgd_gap
from envs.dubins import DubinsConfig, DubinsEnv, in_slip_zone, nominal_action
from service.bundle.loader import Bundle
from service.bundle.manifest import read_manifest
from service.core.latent import LatentModel
from tests.conftest import ROOT
from training.analysis.pgd_states import main as pgd_states
from training.quality import auroc, binary_scores
from training.tasks import dubins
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
    preset = dubins.PRESETS["tiny"]
    assert (m.filter.pgd_steps, m.filter.pgd_restarts, m.filter.pgd_warm_start) == (
        preset.pgd_steps, preset.pgd_restarts, preset.pgd_warm_start)


def test_the_shipped_bundle_has_the_full_presets_pgd_defaults() -> None:
    """A retrain with the full preset writes the filter defaults the committed bundle ships."""
    f = read_manifest(ROOT / "exported_models" / "dubins").filter
    p = dubins.PRESETS["full"]
    assert (f.pgd_steps, f.pgd_restarts, f.pgd_warm_start) == (
        p.pgd_steps, p.pgd_restarts, p.pgd_warm_start)


def _start_near_the_zone() -> int:
    """A seed whose start heads into the slippery zone from close by (so a short episode
    crosses it whatever the filter does)."""
    cfg = DubinsConfig()
    for seed in range(1000):
        s = DubinsEnv(cfg).reset(seed=seed)[1]["state"]
        ahead = s[:2] + 0.15 * np.array([np.cos(s[2]), np.sin(s[2])])
        if bool(in_slip_zone(ahead, cfg)):
            return seed
    raise AssertionError("no start near the zone")


def test_pgd_states_drive_dubins_episodes_through_the_bundles_filter(
    dubins_tiny_bundle: Path, tmp_path: Path
) -> None:
    seed, out = _start_near_the_zone(), tmp_path / "states.npz"
    assert pgd_states(["--env", "dubins", "--bundle", str(dubins_tiny_bundle), "--episodes", "2",
                       "--seed", str(seed), "--max-steps", "15", "--out", str(out)]) == 0
    m = Bundle.load(dubins_tiny_bundle)
    q_max = m.manifest.filter.q_max
    with np.load(out) as z:
        d = {k: z[k] for k in z.files}
    c, r, start, slip = d["center"], d["radius"], d["episode_start"], d["slip_factor"]
    assert c.shape == (len(r), m.manifest.latent.feat_size)
    assert int(start.sum()) == 4 and start[0]  # 2 seeds x (no zone, zone), in order
    ep = np.cumsum(start) - 1
    assert [float(slip[ep == i][0]) for i in range(4)] == [1.0, 1.0, 1.5, 1.5]
    assert all(np.all(slip[ep == i] == slip[ep == i][0]) for i in range(4))
    assert all(np.all(d["episode_seed"][ep == i] == seed + i % 2) for i in range(4))
    assert np.all(np.bincount(ep) <= 15)
    assert np.all(r[start] == q_max)  # an anchor: ACI has no score yet
    assert np.all((r >= 0) & (r <= q_max))
    assert not d["in_zone"][slip == 1.0].any() and d["in_zone"][ep == 2].any()
    # the first centre is the filter's own prediction from the start, under the nominal action
    lm = LatentModel(m)
    obs, info = DubinsEnv(DubinsConfig().no_slip()).reset(seed=seed)
    h0 = lm.initial(1)  # the model's calls are batched: one episode is a batch of one
    s0 = lm.posterior(h0, lm.embed({k: np.asarray(v)[None] for k, v in obs.items()}))
    nominal = np.array([[nominal_action(info["state"], DubinsConfig())]], dtype=np.float32)
    np.testing.assert_allclose(c[0], lm.feat(*lm.dynamics(h0, s0, nominal))[0], atol=1e-6)
    # the same start with the zone: identical until the car has taken a step in the zone
    a, b = c[ep == 0], c[ep == 2]
    k = int(np.argmax(d["in_zone"][ep == 2]))
    np.testing.assert_array_equal(a[: k + 1], b[: k + 1])
    res = run_pgd_gap(dubins_tiny_bundle, centres=load_centres(out),
                      settings=[parse_setting("2x2w")])
    per = res["sets"]["recorded"]["per_step"]
    np.testing.assert_allclose(per["radius"], r)
    assert np.all(np.asarray(per["pessimistic"]["2 steps, 2 restarts + warm start"])
                  <= np.asarray(per["value"]) + 1e-5)


def test_pgd_states_cli_errors(tmp_path: Path) -> None:
    for args, msg in (
        (["--env", "dubins", "--bundle", str(tmp_path)], "manifest.json"),
        (["--env", "dubins", "--episodes", "0"], "--episodes"),
        (["--env", "franka", "--work", str(tmp_path)], "world_model.pt"),
    ):
        r = subprocess.run([sys.executable, "-m", "training.analysis.pgd_states", *args, "--out",
                            str(tmp_path / "x.npz")], capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 2 and msg in r.stderr, (args, r.stderr)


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
