"""The latent-geometry diagnostic: nearest-failure distances and its CLI's errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from training.analysis.latent_geometry import main, nearest

pytestmark = pytest.mark.train


def test_nearest_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    q, r = rng.normal(size=(300, 5)), rng.normal(size=(40, 5))
    brute = np.linalg.norm(q[:, None] - r[None], axis=-1).min(1)
    np.testing.assert_allclose(nearest(q, r, chunk=64), brute, rtol=1e-9, atol=1e-9)
    assert nearest(r[:3], r)[0] == pytest.approx(0.0, abs=1e-6)


def test_cli_refuses_a_work_folder_without_a_trained_model(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--work", str(tmp_path)])
    assert e.value.code == 2
