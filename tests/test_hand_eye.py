"""pomona calibrate hand-eye: the synthetic criterion (1 mm, 0.1 degree), both set-ups, both OpenCV
solvers, the sample files, the camera config it writes, and bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from services.offline.hand_eye import data, solver

SPEC = solver.BoardSpec()


def test_synthetic_command_meets_1_mm_and_0_1_degree(tmp_path):
    from services.cli import main

    out = tmp_path / "he.json"
    cfg = tmp_path / "camera.toml"
    assert main(["calibrate", "hand-eye", "--synthetic", "--out", str(out), "--write-config", str(cfg)]) == 0
    rep = json.loads(out.read_text())
    assert rep["mode"] == "eye-to-hand" and rep["used_views"] == rep["views"] == 20
    assert rep["translation_error_mm"] < 1.0
    assert rep["rotation_error_deg"] < 0.1
    r = rep["residuals"]
    assert len(r["per_view"]) == 20 and r["reprojection_rms_px"] < 0.5
    # The written file is a camera_ingest config whose T_base_camera is the estimate.
    from services.camera_ingest.config import CameraIngestConfig
    from services.runtime.config import load_config

    loaded = load_config(CameraIngestConfig, cfg)
    np.testing.assert_allclose(loaded.T_base_camera, rep["T_base_camera"], atol=1e-8)
    err_mm, err_deg = solver.transform_error(
        np.array(loaded.T_base_camera), np.array(rep["truth"]["T_base_camera"])
    )
    assert err_mm < 1.0 and err_deg < 0.1


@pytest.mark.parametrize(("mode", "method"), [("eye-in-hand", "daniilidis"), ("eye-to-hand", "shah")])
def test_both_setups_and_both_opencv_solvers(mode, method):
    intr = data.orchard_intrinsics()
    s = data.synthetic_set(
        mode, 12, seed=5, spec=SPEC, intr=intr, noise_sigma=0.015, arm_noise_mm=0.05, arm_noise_deg=0.005
    )
    res = solver.solve(mode, s.T_base_gripper, s.images, SPEC, intr, method=method)
    dt, dr = solver.transform_error(res.X, s.X_true)
    assert dt < 1.0 and dr < 0.1, (dt, dr)
    dt0, dr0 = solver.transform_error(res.X_closed_form, s.X_true)
    assert dt0 < 2.0 and dr0 < 0.2, (dt0, dr0)  # OpenCV's closed form alone is near already
    assert solver.transform_error(res.Y, s.Y_true)[0] < 1.0


def test_a_wrong_arm_pose_shows_in_the_residuals():
    intr = data.orchard_intrinsics()
    s = data.synthetic_set("eye-to-hand", 10, seed=2, spec=SPEC, intr=intr, noise_sigma=0.015)
    good = solver.solve("eye-to-hand", s.T_base_gripper, s.images, SPEC, intr)
    poses = list(s.T_base_gripper)
    poses[3] = solver.make_T(np.eye(3), [0.01, 0, 0]) @ poses[3]  # a 1 cm error in one recorded pose
    bad = solver.solve("eye-to-hand", poses, s.images, SPEC, intr)
    worst = int(np.argmax([v["pose_translation_mm"] for v in bad.residuals["per_view"]]))
    assert worst == 3
    assert bad.residuals["reprojection_rms_px"] > 5 * good.residuals["reprojection_rms_px"]


def test_views_without_the_board_are_counted_and_too_few_is_a_clear_error():
    intr = data.orchard_intrinsics()
    s = data.synthetic_set("eye-to-hand", 4, seed=1, spec=SPEC, intr=intr, noise_sigma=0.015)
    blank = np.full((intr.height, intr.width), 110, np.uint8)
    images = [s.images[0], blank, s.images[2], None, s.images[3]]
    poses = [
        s.T_base_gripper[0],
        s.T_base_gripper[1],
        s.T_base_gripper[2],
        s.T_base_gripper[1],
        s.T_base_gripper[3],
    ]
    res = solver.solve("eye-to-hand", poses, images, SPEC, intr)
    assert res.rejected_views == {"no_board": [1], "unreadable_image": [3]}
    assert res.used_views == [0, 2, 4]
    with pytest.raises(ValueError, match="found in 2 of 3 views"):
        solver.solve("eye-to-hand", poses[:3], images[:3], SPEC, intr)


def test_sample_files_csv_and_json_and_the_cli_on_real_files(tmp_path):
    intr = data.orchard_intrinsics()
    s = data.synthetic_set("eye-to-hand", 8, seed=4, spec=SPEC, intr=intr, noise_sigma=0.015)
    rows, samples = [], []
    for i, (T, img) in enumerate(zip(s.T_base_gripper, s.images)):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), img)
        pose = [*T[:3, 3], *solver.rotvec_of(T)]
        data.append_ur_sample(tmp_path / "poses.csv", f"v{i}.png", pose)
        samples.append(
            {"image": f"v{i}.png", "T_base_gripper": T.tolist()}
            if i % 2
            else {"image": f"v{i}.png", "tcp_pose": pose}
        )
        rows.append(pose)
    (tmp_path / "poses.json").write_text(json.dumps({"samples": samples}))
    (tmp_path / "k.json").write_text(
        json.dumps(
            {
                "fx": intr.fx,
                "fy": intr.fy,
                "cx": intr.cx,
                "cy": intr.cy,
                "width": intr.width,
                "height": intr.height,
            }
        )
    )
    for name in ("poses.csv", "poses.json"):
        poses, paths = data.load_samples(tmp_path / name)
        assert [p.name for p in paths] == [f"v{i}.png" for i in range(8)]
        for a, b in zip(poses, s.T_base_gripper):
            np.testing.assert_allclose(a, b, atol=1e-7)
    from services.cli import main

    out = tmp_path / "r.json"
    argv = [
        "calibrate",
        "hand-eye",
        "--samples",
        str(tmp_path / "poses.csv"),
        "--intrinsics",
        str(tmp_path / "k.json"),
    ]
    assert main([*argv, "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert "translation_error_mm" not in rep  # no truth for real files
    dt, dr = solver.transform_error(np.array(rep["T_base_camera"]), s.X_true)
    assert dt < 1.0 and dr < 0.1


def test_bad_sample_files_say_what_is_wrong(tmp_path, capsys):
    from services.cli import main

    bad = tmp_path / "p.csv"
    bad.write_text("image,x,y,z,rx,ry\nv0.png,0,0,0,0,0\n")
    (tmp_path / "k.json").write_text(
        json.dumps({"fx": 600, "fy": 600, "cx": 320, "cy": 240, "width": 640, "height": 480})
    )
    assert (
        main(["calibrate", "hand-eye", "--samples", str(bad), "--intrinsics", str(tmp_path / "k.json")]) == 2
    )
    assert "row 1: need image,x,y,z,rx,ry,rz" in capsys.readouterr().err
    js = tmp_path / "p.json"
    js.write_text(json.dumps({"samples": [{"image": "a.png", "T_base_gripper": (2 * np.eye(4)).tolist()}]}))
    with pytest.raises(ValueError, match="not a rotation"):
        data.load_samples(js)
    assert main(["calibrate", "hand-eye"]) == 2  # neither --samples nor --synthetic


def test_ur_rtde_pose_is_read_and_appended(tmp_path):
    class FakeReceive:
        def __init__(self, host):
            assert host == "10.0.0.2"

        def getActualTCPPose(self):
            return [0.4, -0.1, 0.3, 0.0, 3.1, 0.0]

        def disconnect(self):
            pass

    pose = data.read_ur_tcp_pose("10.0.0.2", receive_factory=FakeReceive)
    data.append_ur_sample(tmp_path / "s.csv", "img0.png", pose)
    data.append_ur_sample(tmp_path / "s.csv", "img1.png", pose)
    text = (tmp_path / "s.csv").read_text().splitlines()
    assert text[0] == "image,x,y,z,rx,ry,rz" and len(text) == 3
    poses, _ = data.load_samples(tmp_path / "s.csv")
    np.testing.assert_allclose(poses[1], solver.T_from_ur_pose(pose))
