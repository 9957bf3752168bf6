"""EKF localization on a known map: consistent against truth, by ids or by maximum likelihood."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from backends.config import EkfConfig
from backends.ekf_localization import EkfLocalizationBackend, read_landmark_map
from pipeline.errors import BadConfigError
from tests.backends.landmark_sim import circle_world, feed, scored


def true_map(world: np.ndarray, variance: float = 1e-6) -> list[dict]:
    return [{"id": j, "log_id": j, "x": float(x), "y": float(y), "cov_xx": variance, "cov_xy": 0.0, "cov_yy": variance}
            for j, (x, y) in enumerate(world)]


@pytest.mark.parametrize("known", [True, False])
def test_localization_on_the_true_map_is_consistent(known: bool) -> None:
    frames, world = circle_world(600, seed=3)
    backend = EkfLocalizationBackend(EkfConfig(), true_map(world), known_correspondence=known)
    estimate = feed(backend, frames, hide=not known)
    m = {**estimate.metrics, **scored(frames, estimate)["consistency"]}
    assert m["association"] == ("known" if known else "maximum_likelihood")
    assert m["rejected_observations"] <= 0.01 * m["corrections"]
    assert m["nees_in_95_band"] >= 0.9 and 2.0 < m["nees_mean"] < 4.0, m
    assert abs(m["nis_mean"] - 2.0) < 0.2
    errors = np.array([np.linalg.norm(r.pose[:2] - f.ground_truth[:2]) for r, f in zip(estimate.trajectory, frames)])
    assert errors.max() < 0.3


def test_a_wrong_map_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(BadConfigError, match="not found"):
        read_landmark_map(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text(json.dumps({"landmarks": [{"x": 1}]}))
    with pytest.raises(BadConfigError, match="not a slamkit landmarks.json"):
        read_landmark_map(tmp_path / "bad.json")
