"""``pomona infer``: the whole chain on one frame a user hands over, no bus."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from services.cli import main
from services.runtime.paths import models_dir


def test_infer_on_a_synthetic_frame(tmp_path):
    for name in ("dasnet.onnx", "pointnet.onnx"):
        if not (models_dir() / name).is_file():
            pytest.skip(f"{models_dir() / name} is missing")
    from services.orchard_sim import SceneConfig, render_frame

    # A frame where Dasnet finds apples (its recall is 0.62 on synthetic frames: see models/dasnet.md);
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
