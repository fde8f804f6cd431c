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
    from services.recognition.postprocess import BoxMask, RecognitionResult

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
    from services.recognition.config import ScalePolicy

    fixed = ScalePolicy(policy="fixed")  # the stand-in model has no detect_scaled
    result = infer_frame(
        frame.color, frame.depth_mm, intr, 0.001, OneApple(), make_estimator("ransac"), 0, fixed
    )
    (fruit,) = result["fruits"]
    assert fruit["score"] == 1.0
    assert "centre_m" in fruit, fruit
    assert np.linalg.norm(np.array(fruit["centre_m"]) - apple.centre_m) < 0.02


def test_infer_finds_near_apples_on_a_1080p_frame_at_06_m_with_the_depth_guided_scale(tmp_path):
    """Issue #19: at the arm's working distance (canopy 0.6 m, 1920x1080, apples 120-260 px) the depth-guided
    scale boxes every near apple whole. (Leg 3 at the fixed training scale boxed the lit top of some of them,
    IoU < 0.5; leg 6, trained with the size-balanced zoom, no longer does, so that is not asserted.)"""
    for name in ("dasnet_int8.onnx", "pointnet.onnx"):
        if not (models_dir() / name).is_file():
            pytest.skip(f"{models_dir() / name} is missing")
    from services.offline.recognition.scoring import box_iou
    from services.orchard_sim import CameraConfig, SceneConfig, render_frame

    W, H, f = 1920, 1080, 1380.0
    cam = CameraConfig(width=W, height=H, fx=f, fy=f, cx=(W - 1) / 2, cy=(H - 1) / 2)
    frame = render_frame(SceneConfig(camera=cam, canopy_distance_m=(0.525, 0.675)), seed=2)
    cv2.imwrite(str(tmp_path / "c.png"), cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "d.png"), frame.depth_mm)
    (tmp_path / "k.json").write_text(json.dumps(frame.camera.as_dict()))
    gt = np.array([a.box_xyxy for a in frame.apples], np.float32)
    area = (gt[:, 2] - gt[:, 0]) * (gt[:, 3] - gt[:, 1])
    visible = np.array([(frame.instance_ids == i + 1).sum() for i in range(len(gt))]) / (np.pi / 4 * area)
    near = (np.sqrt(area) >= 100) & (visible >= 0.6)  # near, and mostly in view
    assert near.sum() >= 5
    ious = {}
    for scale in ("depth",):
        out = tmp_path / f"{scale}.json"
        base = ["infer", "--color", str(tmp_path / "c.png"), "--depth", str(tmp_path / "d.png")]
        args = [*base, "--intrinsics", str(tmp_path / "k.json"), "--method", "ransac", "--scale", scale]
        assert main([*args, "--out", str(out)]) == 0
        result = json.loads(out.read_text())
        boxes = np.array([fr["box_xyxy"] for fr in result["fruits"]], np.float32).reshape(-1, 4)
        ious[scale] = box_iou(gt[near], boxes).max(1) if len(boxes) else np.zeros(int(near.sum()))
    assert result["scale"]["chosen"] == "depth", result["scale"]
    # the median valid depth: the apples at 0.6 m and the leaves behind them
    assert 0.5 < result["scale"]["canopy_depth_m"] < 1.0, result["scale"]
    assert (ious["depth"] >= 0.7).all(), ious
