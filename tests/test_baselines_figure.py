"""clients.baselines_figure: the baselines' figures come out of real service episodes, their
numbers are saved beside them, and a bundle without the baselines is refused in one line."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from clients.baselines_figure import (
    DEFAULT_BUNDLES,
    ROLLOUT_FILTERS,
    SERIES_KEYS,
    MissingBaselinesError,
    build_parser,
    grid_axis,
    grid_states,
    is_stall,
    main,
    ood_threshold,
    pick_stall,
    require_filters,
)
from clients.records import OUTCOMES, EpisodeResult
from envs.dubins import DubinsConfig

pytestmark = pytest.mark.sim

PNG = b"\x89PNG\r\n\x1a\n"


def _manifest(bundle: Path) -> dict:
    return json.loads((bundle / "manifest.json").read_text())


def test_require_filters_names_what_is_missing() -> None:
    model = {"name": "b", "version": "1", "filters": ["none", "latentsafe", "pessimistic"],
             "filter_defaults": {"ood_threshold": None}}
    with pytest.raises(MissingBaselinesError, match=r"no acofi / unisafe networks.*pessimistic"):
        require_filters(model, ("acofi", "unisafe"))
    with pytest.raises(MissingBaselinesError, match="ood_threshold"):
        ood_threshold(model)
    ok = {**model, "filters": [*model["filters"], "acofi", "unisafe"],
          "filter_defaults": {"ood_threshold": 0.7}}
    require_filters(ok, ("acofi", "unisafe"))
    assert ood_threshold(ok) == 0.7


def test_bundle_without_baselines_is_one_line_and_exit_2(
        toy_bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bundle = tmp_path / "toy-plain"
    shutil.copytree(toy_bundle, bundle)
    m = _manifest(bundle)
    for role in ("critic", "ood", "unisafe_value"):
        del m["networks"][role]
    (bundle / "manifest.json").write_text(json.dumps(m))
    out = tmp_path / "fig.png"
    for figure in ("rollout", "heatmap"):
        assert main([figure, "--bundle", str(bundle), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and err.startswith("error: bundle toy") and "unisafe" in err
        assert "Traceback" not in err
    assert not out.exists()


def test_defaults_and_grid_layout() -> None:
    p = build_parser()
    assert p.parse_args(["rollout"]).bundle == DEFAULT_BUNDLES["dubins"]
    assert p.parse_args(["heatmap"]).headings == [0.0, 90.0, 180.0, 270.0]
    assert p.parse_args(["stall"]).bundle == DEFAULT_BUNDLES["franka"]
    cfg = DubinsConfig()
    xs = grid_axis(cfg, 4)
    assert np.all(np.abs(xs) < cfg.bound) and np.allclose(xs, -xs[::-1])
    st = grid_states(cfg, 4, 0.3).reshape(4, 4, 3)
    # row iy, column ix is the state at (x_ix, y_iy): what imshow(origin="lower") draws there
    assert np.allclose(st[1, 3], [xs[3], xs[1], 0.3])
    with pytest.raises(SystemExit):
        main(["heatmap", "--grid", "1", "--bundle", str(DEFAULT_BUNDLES["dubins"])])


def _ep(seed: int, outcome: str, interventions: int) -> EpisodeResult:
    return EpisodeResult(seed=seed, episode_id=f"e{seed}", outcome=outcome, steps=40,
                         interventions=interventions, first_intervention=None, min_margin=1.0,
                         start=[], records=[])


def test_stall_is_incompletion_with_five_interventions() -> None:
    assert is_stall(_ep(0, "incompletion", 5)) and not is_stall(_ep(0, "incompletion", 4))
    assert not is_stall(_ep(0, "failure", 30))
    ep, ok = pick_stall([_ep(0, "failure", 30), _ep(1, "incompletion", 6),
                         _ep(2, "incompletion", 9)])
    assert ok and ep.seed == 1
    ep, ok = pick_stall([_ep(0, "success", 2), _ep(1, "failure", 7)])
    assert not ok and ep.seed == 1


def test_rollout_writes_figure_and_series(dubins_tiny_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "rollout.png"
    assert main(["rollout", "--bundle", str(dubins_tiny_bundle), "--seed", "2",
                 "--max-steps", "30", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG
    data = json.loads(out.with_suffix(".json").read_text())
    thr = _manifest(dubins_tiny_bundle)["filter"]["ood_threshold"]
    assert data["ood_threshold"] == pytest.approx(thr) and data["slip"]["factor"] == 1.5
    assert list(data["filters"]) == list(ROLLOUT_FILTERS)
    starts = {json.dumps(f["start"]) for f in data["filters"].values()}
    assert len(starts) == 1  # the same start for every filter
    for name, f in data["filters"].items():
        n = f["steps"]
        assert 1 <= n <= 30 and f["outcome"] in OUTCOMES and len(f["t"]) == n
        assert all(len(f["series"][k]) == n for k in SERIES_KEYS)
        assert f["interventions"] == sum(f["intervened"])
        assert f["t"] == list(range(n)), name
    jrd = data["filters"]["unisafe"]["series"]["ood_score"]
    assert all(v is not None and math.isfinite(v) and v >= 0 for v in jrd)
    s = data["filters"]["acofi"]["series"]["acofi_score"]
    assert s[0] is None and all(v is not None and v >= 0 for v in s[1:])
    pe = data["filters"]["pessimistic"]["series"]
    assert all(vb <= v + 1e-6 for v, vb in zip(pe["value"], pe["pessimistic_value"], strict=True))


def test_heatmap_writes_figure_and_grid(dubins_tiny_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "heat.png"
    assert main(["heatmap", "--bundle", str(dubins_tiny_bundle), "--headings", "90",
                 "--grid", "5", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG
    g = np.load(out.with_suffix(".npz"))
    assert g["jrd"].shape == (1, 5, 5) and g["x"].shape == (5,)
    assert np.isfinite(g["jrd"]).all() and (g["jrd"] >= 0).all()
    assert g["jrd"].std() > 0  # the score does depend on the state
    assert float(g["ood_threshold"]) == pytest.approx(
        _manifest(dubins_tiny_bundle)["filter"]["ood_threshold"])
    assert g["in_obstacle"][2, 2] and not g["in_obstacle"][0, 0]
