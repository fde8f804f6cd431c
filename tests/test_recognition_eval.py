"""Offline recognition tools: large-frame composition for the evaluation, and the bench without real data."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.offline.eval_recognition import compose_canvases, parse_sizes
from services.runtime.paths import REPO_ROOT, models_dir


def test_parse_sizes():
    assert parse_sizes("1280x720, 1920x1080") == [(1280, 720), (1920, 1080)]
    with pytest.raises(SystemExit, match="1280-720"):
        parse_sizes("1280-720")


def test_canvases_hold_every_image_once_with_shifted_boxes():
    rng = np.random.default_rng(0)
    images = []
    for k in range(7):
        img = rng.integers(0, 256, (640, 640, 3), dtype=np.uint8)
        images.append((img, np.array([[10 + k, 20, 60 + k, 80]], np.float32)))
    frames = compose_canvases(images, 1920, 1080, seed=3)
    assert len(frames) == 3  # 3 images per 1920x1080 frame: 3 + 3 + 1
    assert sum(len(b) for _, b in frames) == 7
    for frame, boxes in frames:
        assert frame.shape == (1080, 1920, 3)
        assert (boxes[:, 2] <= 1920).all() and (boxes[:, 3] <= 1080).all()
    # the pixels under a shifted box are the image's own
    frame, boxes = frames[0]
    x0, y0 = int(boxes[0, 0]) - 10, int(boxes[0, 1]) - 20
    assert np.array_equal(frame[y0 : y0 + 640, x0 : x0 + 640], images[0][0])
    with pytest.raises(SystemExit, match="smaller"):
        compose_canvases(images, 600, 480)


@pytest.mark.skipif(not (models_dir() / "dasnet.onnx").is_file(), reason="models/dasnet.onnx not shipped")
def test_bench_runs_without_the_data_folder(tmp_path: Path):
    empty = tmp_path / "no_data"
    empty.mkdir()
    out = tmp_path / "bench.json"
    env = {"POMONA_DATA_DIR": str(empty), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "services.cli", "bench", "recognition", "--runs", "1", "--warmup", "0"]
    cmd += ["--frames", "640x480,1280x720", "--threads", "1", "--model", str(models_dir() / "dasnet.onnx")]
    cmd += ["--paper-dir", str(empty), "--out", str(out)]
    p = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "synthetic orchard_sim frames" in p.stdout
    rows = json.loads(out.read_text())["rows"]
    assert [r["frame"] for r in rows] == ["640x480", "1280x720"]
    assert all(r["detect_p50_ms"] > 0 for r in rows)
