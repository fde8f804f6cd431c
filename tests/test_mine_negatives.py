"""exporters.dasnet.mine_negatives on a tiny photo set: synthetic frames whose labels leave out apples."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from exporters.dasnet import mine_negatives
from services.offline.recognition.scoring import box_iou
from services.orchard_sim import CameraConfig, SceneConfig, render_frame
from services.runtime.paths import models_dir


def test_unlabelled_apples_of_training_photos_are_mined_and_validation_photos_are_not(tmp_path: Path):
    if not (models_dir() / "dasnet_int8.onnx").is_file():
        pytest.skip("no shipped Dasnet model")
    root = tmp_path / "data" / "applebbch81"
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    cam = CameraConfig(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5)
    left_out = {}
    for k in range(3):
        f = render_frame(SceneConfig(camera=cam), 100000 + k)
        name = f"P_{k}_crop"
        cv2.imwrite(str(root / "images" / f"{name}.jpg"), f.color[..., ::-1])
        boxes = np.asarray([a.box_xyxy for a in f.apples], np.float32).reshape(-1, 4)
        kept, left_out[name] = boxes[:1], boxes[1:]  # label only the first apple
        rows = [
            f"0 {(b[0] + b[2]) / 1280:.6f} {(b[1] + b[3]) / 960:.6f} {(b[2] - b[0]) / 640:.6f} {(b[3] - b[1]) / 480:.6f}"
            for b in kept
        ]
        (root / "labels" / f"{name}.txt").write_text("\n".join(rows) + "\n")
    cfg = tmp_path / "tiny.toml"
    cfg.write_text('name = "tiny"\n[train]\nval_photos = 1\n')
    out = tmp_path / "mined"
    assert (
        mine_negatives.main(
            ["--config", str(cfg), "--data-dir", str(tmp_path / "data"), "--out", str(out), "--threads", "1"]
        )
        == 0
    )
    index = json.loads((out / "index.json").read_text())["patches"]
    assert index, "the left-out apples were detected and kept"
    assert (out / "sheet.jpg").is_file()
    crops = {p["crop"] for p in index}
    assert len(crops) <= 2  # one of the three photos is the validation photo: never mined
    for p in index:
        assert p["best_iou"] < 0.1 and (out / p["file"]).is_file()
    hits = [
        box_iou(np.asarray([p["box_xyxy"]], np.float32), left_out[Path(p["crop"]).stem]).max()
        for p in index
        if len(left_out[Path(p["crop"]).stem])
    ]
    assert max(hits) >= 0.5  # what was mined is an apple the labels left out
