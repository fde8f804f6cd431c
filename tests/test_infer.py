"""``pomona infer``: the whole chain on one frame a user hands over, no bus."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from services.cli import main
from services.runtime.paths import models_dir


def test_infer_on_a_synthetic_frame(tmp_path):
    for name in ("dasnet_int8.onnx", "pointnet.onnx"):
        if not (models_dir() / name).is_file():
            pytest.skip(f"{models_dir() / name} is missing")
    from services.orchard_sim import SceneConfig, render_frame

    # A frame where Dasnet finds apples (its recall is 0.75 on synthetic frames: see models/dasnet.md);
    # what is checked here is the chain from detection to pose, not recall.
    frame = render_frame(SceneConfig(n_apples=(6, 6)), seed=3)
    cv2.imwrite(str(tmp_path / "c.png"), cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "d.png"), frame.depth_mm)
    (tmp_path / "k.json").write_text(json.dumps(frame.camera.as_dict()))
    out = tmp_path / "r.json"
    args = [
        "infer",
        "--color",
        str(tmp_path / "c.png"),
        "--depth",
        str(tmp_path / "d.png"),
        "--intrinsics",
        str(tmp_path / "k.json"),
        "--out",
        str(out),
        "--overlay",
        str(tmp_path / "o.png"),
    ]
    assert main(args) == 0
    result = json.loads(out.read_text())
    posed = [f for f in result["fruits"] if "centre_m" in f and f["valid"]]
    assert posed, result
    truth = np.array([a.centre_m for a in frame.apples])
    errors = [np.linalg.norm(truth - np.array(f["centre_m"]), axis=1).min() for f in posed]
    assert np.median(errors) < 0.015, errors
    assert cv2.imread(str(tmp_path / "o.png")).shape == (480, 640, 3)


def test_infer_names_the_bad_file(tmp_path, capsys):
    (tmp_path / "c.png").write_bytes(b"not an image")
    code = main(
        [
            "infer",
            "--color",
            str(tmp_path / "c.png"),
            "--depth",
            str(tmp_path / "d.png"),
            "--intrinsics",
            str(tmp_path / "k.json"),
        ]
    )
    assert code == 2
    assert "c.png: not a readable image" in capsys.readouterr().err


def test_infer_uses_the_services_conversion_and_clamps_scores():
    """A raw score above 1 reaches the user clamped, exactly as recognition puts it on the wire."""
    from proto.v1 import messages as m
    from services.grasp_estimation.estimators import make_estimator
    from services.infer import infer_frame
    from services.orchard_sim import SceneConfig, render_frame
    from services.recognition.model import BoxMask, RecognitionResult

    frame = render_frame(SceneConfig(n_apples=(6, 6)), seed=3)
    k = int(np.argmax([(frame.instance_ids == i + 1).sum() for i in range(len(frame.apples))]))
    apple, mask = frame.apples[k], frame.instance_ids == k + 1  # the largest visible apple

    class OneApple:
        path = type("P", (), {"name": "fake.onnx"})()

        def detect(self, color):
            return RecognitionResult(
                boxes_xyxy=np.array([apple.box_xyxy], np.float32),
                scores=np.array([1.25], np.float32),
                class_ids=np.zeros(1, np.int32),
                masks=[BoxMask.from_full(mask)],
            )

    cam = frame.camera
    intr = m.CameraIntrinsics(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height)
    result = infer_frame(frame.color, frame.depth_mm, intr, 0.001, OneApple(), make_estimator("ransac"))
    (fruit,) = result["fruits"]
    assert fruit["score"] == 1.0
    assert "centre_m" in fruit, fruit
    assert np.linalg.norm(np.array(fruit["centre_m"]) - apple.centre_m) < 0.02
