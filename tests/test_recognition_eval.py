"""Offline recognition tools: large-frame composition for the evaluation, and the bench without real data."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.offline.recognition.data import compose_canvases, parse_sizes
from services.offline.recognition.pictures import GALLERY_COLUMNS, GALLERY_TILE_PX, FalsePositiveGallery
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


def test_fp_gallery_sorts_false_positives_by_kind_and_writes_a_png(tmp_path: Path):
    import cv2

    image = np.zeros((200, 300, 3), np.uint8)
    image[:, :150] = (200, 30, 30)  # the gallery crops the frame's own pixels
    gt = np.array([[10, 10, 60, 60], [100, 100, 140, 140]], np.float32)
    pred = np.array(
        [
            [10, 10, 60, 60],  # true positive: not in the gallery
            [200, 20, 240, 60],  # background: IoU 0 with every label
            [100, 100, 140, 125],  # IoU 0.625 with the second label: a true positive
            [100, 100, 140, 118],  # near miss: IoU 0.45
            [10, 10, 35, 35],  # IoU 0.25 with the first label: neither kind
        ],
        np.float32,
    )
    scores = np.array([0.9, 0.8, 0.85, 0.7, 0.6], np.float32)
    gallery = FalsePositiveGallery()
    gallery.add(image, pred, scores, gt)
    # the 0.625-IoU box takes the second label, so the 0.45 one is the false positive
    assert len(gallery.background) == 1 and len(gallery.near_miss) == 1
    tile, side_px = gallery.background[0]
    assert tile.shape == (GALLERY_TILE_PX, GALLERY_TILE_PX, 3)
    assert side_px == pytest.approx(40.0)
    path = tmp_path / "fp.png"
    gallery.write(path, "test")
    written = cv2.imread(str(path))
    assert written is not None and written.shape[1] == GALLERY_COLUMNS * GALLERY_TILE_PX


@pytest.mark.skipif(not (models_dir() / "dasnet.onnx").is_file(), reason="models/dasnet.onnx not shipped")
def test_bench_runs_without_the_data_folder(tmp_path: Path):
    empty = tmp_path / "no_data"
    empty.mkdir()
    out = tmp_path / "bench.json"
    env = {"POMONA_DATA_DIR": str(empty), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "services.cli", "bench", "recognition", "--runs", "1", "--warmup", "0"]
    cmd += ["--frames", "640x480,1280x720", "--threads", "1", "--model", str(models_dir() / "dasnet.onnx")]
    cmd += ["--paper-dir", str(empty), "--out", str(out), "--batch", "2"]
    p = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "synthetic orchard_sim frames" in p.stdout
    rows = json.loads(out.read_text())["rows"]
    assert [r["frame"] for r in rows] == ["640x480", "1280x720"]
    assert all(r["detect_p50_ms"] > 0 for r in rows)
    # --batch 2: two frames per call timed against two calls, on the shipped file's batch axis
    assert all(r["batch"] == 2 and r["batched_model"] for r in rows)
    assert all(r["batched_per_frame_p50_ms"] > 0 and r["singles_per_frame_p50_ms"] > 0 for r in rows)
