"""Benchmarks run end to end on a tiny synthetic bundle: structure and invariants, never timings."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from benchmarks.pgd_gap import (
    REFERENCE,
    load_centres,
    parse_setting,
    render_markdown,
    run_pgd_gap,
)
from benchmarks.step_latency import (
    MODES,
    cpu_info,
    measure_in_process,
    random_action,
    random_observation,
)
from service.bundle.loader import Bundle
from service.wire.validation import check_step
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def small_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic Franka-sized bundle (built with torch: its tests are `train` tests)."""
    from benchmarks.synthetic_bundle import build_synthetic

    out = tmp_path_factory.mktemp("synthetic") / "small"
    build_synthetic(out, "small", seed=0)
    return out


@pytest.mark.train
def test_small_synthetic_bundle_loads_with_the_declared_layout(small_bundle: Path) -> None:
    from benchmarks.synthetic_bundle import PRESETS

    b = Bundle.load(small_bundle)
    m, p = b.manifest, PRESETS["small"]
    assert [o.name for o in m.observation] == ["wrist_rgb", "top_rgb", "proprio"]
    assert m.observation[0].dtype == "uint8" and m.observation[0].shape == [p.image, p.image, 3]
    assert m.latent.feat_size == p.deter + p.stoch and m.latent.stoch_kind == "gaussian"
    assert m.action.shape == [p.action] and m.filter.q_max == p.q_max
    assert math.isfinite(m.filter.delta)
    assert p.max_bytes is not None
    assert sum(f.stat().st_size for f in small_bundle.iterdir()) < p.max_bytes


@pytest.mark.train
def test_random_inputs_are_valid_requests_for_the_manifest(small_bundle: Path) -> None:
    """What the benchmarks send must pass the service's own validation."""
    from service.wire.schema import encode_array
    from service.wire.step_codec import StepRequest

    m = Bundle.load(small_bundle).manifest
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs = random_observation(m, rng)
        req = StepRequest(episode_id="x", t=0,
                          observation={k: encode_array(v) for k, v in obs.items()},
                          nominal_action=random_action(m, rng).tolist())
        check_step(req, m)


@pytest.mark.train
def test_in_process_latency_has_finite_positive_numbers_for_every_filter(
    small_bundle: Path,
) -> None:
    res = measure_in_process(small_bundle, steps=8, warmup=2, episode_len=4, seed=0)
    assert set(res) == {"none", "latentsafe", "pessimistic"}  # no baselines in a synthetic one
    assert set(res) <= set(MODES)
    for stats in res.values():
        assert stats["n"] == 8
        for key in ("p50", "p99", "mean", "min", "max"):
            assert math.isfinite(stats[key]) and stats[key] > 0
        assert 0.0 <= stats["intervention_rate"] <= 1.0
    assert res["none"]["intervention_rate"] == 0.0


@pytest.mark.train
def test_pgd_gap_never_reports_a_value_above_v(small_bundle: Path) -> None:
    res = run_pgd_gap(small_bundle, steps=6, episode_len=3, seed=0)
    assert set(res["sets"]) == {"aci", "uniform"}
    for s in res["sets"].values():
        per = s["per_step"]
        v = np.asarray(per["value"])
        assert REFERENCE.name in per["pessimistic"]
        for name, vb in per["pessimistic"].items():
            vb, own = np.asarray(vb), np.asarray(per["center_value"][name])
            # Exact by construction against the centre value the same solve computed ...
            assert np.all(vb <= own), name
            # ... and up to float32 rounding against V from a batch-1 call.
            assert np.all(vb <= v + 1e-5), name
        for row in s["settings"].values():
            assert 0.0 <= row["decision_differs"] <= 1.0
            assert all(math.isfinite(x) for x in row["gap"].values())
    assert "reference" in render_markdown(res)


def test_pgd_gap_on_recorded_centres_matches_the_toy_closed_form(tmp_path: Path) -> None:
    # the toy's V_bar = ||s'|| - r - 1: recorded centres and radii must be used as given
    rng = np.random.default_rng(0)
    centres = rng.uniform(-3, 3, (12, 2)).astype(np.float32)
    centres *= (2.0 / np.linalg.norm(centres, axis=1, keepdims=True)).astype(np.float32)
    radii = np.linspace(0.05, 0.5, 12)
    np.savez(tmp_path / "c.npz", center=centres, radius=radii,
             episode_start=np.arange(12) % 4 == 0)
    recs = load_centres(tmp_path / "c.npz")
    assert [r.episode_start for r in recs][:5] == [True, False, False, False, True]
    res = run_pgd_gap(ROOT / "exported_models" / "toy", centres=recs,
                      settings=[parse_setting("5x4"), parse_setting("5x4w")])
    rec = res["sets"]["recorded"]
    np.testing.assert_allclose(rec["per_step"]["radius"], radii)
    assert rec["reference_vs_exact_max_abs"] < 1e-3
    vb = np.asarray(rec["per_step"]["pessimistic"]["5 steps, 4 restarts"])
    np.testing.assert_allclose(vb, 2.0 - radii - 1.0, atol=2e-3)
    assert res["config"]["centres"] == "recorded"
    assert len(load_centres(tmp_path / "c.npz", limit=5)) == 5


def test_load_centres_whole_episodes_keeps_episodes_whole_and_in_order(tmp_path: Path) -> None:
    """Subsampling by episode keeps each episode's steps contiguous with its start flag, so a
    warm start carries across steps; single-state sampling marks every state a start."""
    lengths = [3, 5, 2, 4, 6]
    start = np.concatenate([np.eye(1, n, 0, dtype=bool)[0] for n in lengths])
    n = len(start)
    centres = np.arange(n, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)
    np.savez(tmp_path / "c.npz", center=centres, radius=np.ones(n), episode_start=start)
    recs = load_centres(tmp_path / "c.npz", limit=7, seed=3, whole_episodes=True)
    idx = [int(r.center[0]) for r in recs]
    assert len(idx) >= 7 and idx == sorted(idx)
    bounds = np.r_[0, np.cumsum(lengths)]
    episodes = {int(np.searchsorted(bounds, i, side="right")) - 1 for i in idx}
    kept = sorted(i for e in episodes for i in range(bounds[e], bounds[e + 1]))
    assert idx == kept  # whole episodes only
    assert [r.episode_start for r in recs] == [bool(start[i]) for i in idx]
    single = load_centres(tmp_path / "c.npz", limit=7, seed=3)
    assert len(single) == 7 and all(r.episode_start for r in single)


def test_pgd_gap_settings_parse_and_reject() -> None:
    s = parse_setting("10x2w")
    assert (s.steps, s.restarts, s.warm_start, s.value_calls) == (10, 2, True, 11)
    with pytest.raises(ValueError, match="STEPSxRESTARTS"):
        parse_setting("ten")


def test_step_latency_report_covers_every_filter_of_the_toy_bundle(tmp_path: Path) -> None:
    """The markdown report and JSON for a bundle with the baselines (toy has all five)."""
    import json
    import subprocess
    import sys


    out = tmp_path / "lat.json"
    r = subprocess.run([sys.executable, "-m", "benchmarks.step_latency", "--bundle",
                        str(ROOT / "exported_models" / "toy"), "--steps", "5", "--warmup", "1",
                        "--no-http", "--json", str(out)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert set(res["filters"]) == {"none", "latentsafe", "pessimistic", "acofi", "unisafe"}
    for mode in res["filters"]:
        assert f"| {mode} |" in r.stdout


def test_cpu_info_tells_hosts_with_one_model_name_apart_by_family_and_vector_unit() -> None:
    """Two "AMD EPYC" hosts an encoder runs twofold apart on: the result must say which."""
    zen3 = ("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n"
            "model name\t: AMD EPYC\nflags\t\t: fpu sse4_2 avx avx2 fma\n\n"
            "processor\t: 1\ncpu family\t: 99\nflags\t\t: avx512f\n")
    zen5 = zen3.replace("25", "26", 1).replace("avx2 fma", "avx2 fma avx512f avx512_bf16", 1)
    assert cpu_info(zen3) == {"cpu": "AMD EPYC", "cpu_family": 25, "cpu_model": 1, "simd": "avx2"}
    assert cpu_info(zen5) == {"cpu": "AMD EPYC", "cpu_family": 26, "cpu_model": 1,
                              "simd": "avx512"}
    assert cpu_info("flags : sse4_2 amx_tile avx512f\n")["simd"] == "amx"
    assert cpu_info("") == {"cpu": "unknown", "cpu_family": None, "cpu_model": None, "simd": None}
