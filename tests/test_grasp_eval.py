"""`pomona eval grasp` and `pomona bench grasp` end to end (small n), outside clouds, the Kinect check."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.cli import main as pomona
from services.offline.grasp.evaluate import load_clouds
from services.runtime import geometry
from services.runtime.paths import data_dir, models_dir
from tests.clouds import sphere_cap


def write_clouds(path, n=4, seed=0, counts=True):
    rng = np.random.default_rng(seed)
    c = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.5, 0.8, n)], 1)
    r = rng.uniform(0.035, 0.05, n)
    real = [sphere_cap(ci, ri, 2500, rng) for ci, ri in zip(c, r)]
    P = max(len(p) for p in real)
    pts = np.stack([np.concatenate([p, p[np.arange(P - len(p)) % len(p)]]) for p in real])
    th, ph = geometry.approach_angles(np.stack([p.mean(axis=0) for p in real]), c)
    arrays = {"points": pts, "centre": c, "radius": r, "theta": th, "phi": ph}
    if counts:
        arrays["counts"] = np.array([len(p) for p in real])
    np.savez(path, **arrays)
    return arrays


def test_eval_outside_clouds(tmp_path):
    write_clouds(tmp_path / "caps.npz")
    out = tmp_path / "r.json"
    rc = pomona(
        ["eval", "grasp", "--out", str(out), "--clouds", str(tmp_path / "caps.npz"), "--methods", "ransac"]
    )
    assert rc == 0
    rep = json.loads(out.read_text())
    r = rep["results"]["ransac"]["caps"]
    # The baselines' orientation runs from the fitted centre to the mean of the 200 picked points, whose
    # sampling scatter (~1.4 mm on a cap) alone costs a few degrees against the true visible centre.
    assert r["n"] == 4 and r["iou3d"] > 0.9 and r["orientation_error_deg"] < 8.0
    assert (tmp_path / "r.md").read_text().count("RANSAC") >= 1


def test_load_clouds_names_the_missing_field(tmp_path):
    arrays = write_clouds(tmp_path / "a.npz", n=2)
    del arrays["phi"]
    np.savez(tmp_path / "b.npz", **arrays)
    with pytest.raises(ValueError, match="'phi' is missing"):
        load_clouds(tmp_path / "b.npz")
    arrays["phi"] = np.zeros(3)
    np.savez(tmp_path / "c.npz", **arrays)
    with pytest.raises(ValueError, match="'phi' has 3 rows"):
        load_clouds(tmp_path / "c.npz")


def test_eval_generator_small(tmp_path):
    out = tmp_path / "g.json"
    rc = pomona(
        ["eval", "grasp", "--out", str(out), "--n", "6", "--methods", "ransac,hough", "--sweep-mm", "5"]
    )
    assert rc == 0
    rep = json.loads(out.read_text())
    for m in ("ransac", "hough"):
        assert set(rep["results"][m]) == {"normal", "noise", "outlier", "clutter", "combined", "noise_5mm"}
        for v in rep["results"][m].values():
            assert {"iou3d", "orientation_error_deg", "n"} <= set(v) and 0.0 <= v["iou3d"] <= 1.0
    assert (tmp_path / "g.png").stat().st_size > 1000
    assert "(0.82)" in (tmp_path / "g.md").read_text()  # the paper's RANSAC normal figure beside ours


def test_bench_runs(tmp_path):
    out = tmp_path / "b.json"
    assert pomona(["bench", "grasp", "--out", str(out), "--repeats", "3"]) == 0
    rep = json.loads(out.read_text())
    assert rep["results"]["preprocess"]["median_ms"] > 0 and "ransac" in rep["results"]


KINECT = data_dir() / "rgbd" / "kinect-spheres"


@pytest.mark.skipif(not KINECT.is_dir(), reason=f"real data absent: {KINECT}")
@pytest.mark.skipif(not (models_dir() / "pointnet.onnx").is_file(), reason="models/pointnet.onnx not present")
def test_kinect_spheres_are_found_and_fit_consistently():
    from services.offline.grasp.kinect_check import kinect_check, kinect_markdown

    rep = kinect_check()
    assert [f["n_spheres"] for f in rep["frames"]] == [4, 4]
    for s in rep["spheres"]:
        r = s["ransac"]
        assert r["radius_diff_mm"] < 3.0 and max(r["residual_rms_mm"]) < 3.0, s
    assert "RANSAC" in kinect_markdown(rep)
