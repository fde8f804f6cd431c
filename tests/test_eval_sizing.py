"""pomona eval sizing: the chain's radius error against the synthetic orchard's true spheres."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.offline.grasp.sizing import band_stats, main


def test_band_stats_split_by_visibility():
    err = np.array([1.0, -1.0, 3.0, 5.0])
    vis = np.array([0.2, 0.5, 0.9, 0.95])
    s = band_stats(err, vis)
    assert s["0.0-0.4"]["n"] == 1 and s["0.0-0.4"]["bias_median_mm"] == 1.0
    assert s["0.7-1.0"]["n"] == 2 and s["0.7-1.0"]["bias_median_mm"] == 4.0
    assert s["all"]["n"] == 4 and s["all"]["median_abs_mm"] == 2.0


def test_true_masks_size_apples_within_a_few_mm(tmp_path: Path):
    out = tmp_path / "sizing.json"
    assert main(["--frames", "3", "--mask", "true", "--method", "ransac", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["sized"] >= 5
    assert abs(rep["by_visibility"]["all"]["bias_median_mm"]) < 3.0
