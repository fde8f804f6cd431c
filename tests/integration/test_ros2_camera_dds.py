"""``pomona up --source ros2-dds`` fed by a real ROS 2 camera: an rclpy publisher in its own process
(``ros2_camera.py``: rclpy's own messages, Fast DDS on the loopback, a domain of its own) of colour
(rgb8 and bgr8 in turn, or CompressedImage jpeg), aligned depth (16UC1 mm and 32FC1 m in turn) and
CameraInfo on realsense2_camera's topic names. Every Pomona frame is one the camera sent (by stamp), with
its pixels, depth, intrinsics and distortion; every frame the camera sent while Pomona ran is a Pomona
frame or counted as superseded; the pipeline accounts for each frame. Skipped in one line without the
wheels."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime.ros2_env import rclpy_missing
from tests.integration.conftest import REPO, free_metrics_offset, free_port, require_models, wait_port
from tests.integration.test_ros2_dds import dds_env, test_domain

pytestmark = [
    pytest.mark.integration,
    pytest.mark.slow,
    pytest.mark.skipif(rclpy_missing() is not None, reason=str(rclpy_missing())),
]


def run_on_a_ros_camera(tmp_path, frames: int, compressed: bool):
    """(pomona up's summary, the Pomona Frames by stamp, the camera's lines, camera_ingest's log)."""
    from tests.integration.ros2_camera import DISTORTION

    require_models()
    domain = test_domain()
    sent_path = tmp_path / "camera_sent.jsonl"
    camera = subprocess.Popen(
        [sys.executable, "-m", "tests.integration.ros2_camera", "--out", str(sent_path)]
        + (["--compressed"] if compressed else []),
        cwd=REPO,
        env=dds_env(domain),
        stdout=subprocess.DEVNULL,
        stderr=open(tmp_path / "camera.log", "w"),  # noqa: SIM115
    )
    port = free_port()
    summary = tmp_path / "summary.json"
    # The camera's stamps are what the frames are matched by: trusted however late a loaded box delivers
    # them (the arrival-time fallback is tests/test_ros2_source.py's).
    sets = [f"camera_ingest.ros2.domain_id={domain}", "camera_ingest.ros2.max_stamp_age_s=600"]
    if compressed:
        sets += [
            "camera_ingest.ros2.color_compressed=true",
            'camera_ingest.ros2.color_topic="/camera/camera/color/image_raw/compressed"',
        ]
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "up",
            "--source",
            "ros2-dds",
            "--frames",
            str(frames),
            "--port",
            str(port),
            "--no-monitor",
            "--metrics-port",
            "0",
            "--metrics-offset",
            str(free_metrics_offset(23000)),
            "--log-dir",
            str(tmp_path / "logs"),
            "--summary",
            str(summary),
            *(x for s in sets for x in ("--set", s)),
        ],
        cwd=REPO,
        env=dds_env(domain),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    session = None
    got: dict[int, m.Frame] = {}
    lock = threading.Lock()
    try:
        wait_port(port, 60)
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(conf)

        def on_frame(sample) -> None:
            f = codec.decode(sample.payload.to_bytes(), m.Frame)
            with lock:
                got[f.header.stamp_ns] = f

        zsub = session.declare_subscriber(keys.FRAME.any_key("harvester1", "cam0"), on_frame)
        out, _ = up.communicate(timeout=400)
        zsub.undeclare()
        assert up.returncode == 0, out[-4000:]
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(10)
        if session is not None:
            session.close()
        camera.terminate()
        camera.wait(15)
    sent = [json.loads(x) for x in sent_path.read_text().splitlines()]
    log = (tmp_path / "logs" / "camera_ingest-0.log").read_text()
    for f in got.values():
        np.testing.assert_allclose(f.intrinsics.distortion, DISTORTION, rtol=0, atol=0)
        assert f.intrinsics.distortion_model == "plumb_bob"
    return json.loads(summary.read_text()), got, sent, log


def check_accounting(s: dict, got: dict, sent: list[dict], log: str, frames: int) -> None:
    assert s["frames_sent"] == frames and s["frames_accounted"] == frames and s["lost"] == 0, s
    assert s["processed"] > 0 and s["grasps_valid"] > 0, s  # the models found the camera's apples
    assert len(got) == frames
    stamps = [x["stamp_ns"] for x in sent]
    mine = sorted(got)
    assert set(mine) <= set(stamps)  # every Pomona frame is one the camera sent, once
    window = [t for t in stamps if mine[0] <= t <= mine[-1]]
    (line,) = re.findall(r"ros2 source: (\d+) frames, (\d+) pairs superseded, (\d+) images unpaired", log)
    n, superseded, _unpaired = map(int, line)
    assert n == frames
    # Each frame the camera sent while Pomona read is a Pomona frame, or a pair a newer one superseded
    # before the camera's loop took it (the camera, 2.5 Hz, is slower than that loop, 5 Hz: rarely).
    # None was lost on the way.
    assert 0 <= len(window) - frames <= superseded, (len(window), frames, log[-2000:])


def test_pomona_up_on_a_real_ros2_camera_over_dds(tmp_path):
    from services.orchard_sim import SceneConfig, render_frame
    from tests.integration.ros2_camera import SEEDS

    frames = 6
    s, got, sent, log = run_on_a_ros_camera(tmp_path, frames, compressed=False)
    check_accounting(s, got, sent, log, frames)
    rendered = {seed: render_frame(SceneConfig(n_apples=(5, 5)), seed=seed) for seed in SEEDS}
    by_stamp = {x["stamp_ns"]: x for x in sent}
    encodings = set()
    for stamp, f in got.items():
        x = by_stamp[stamp]
        r = rendered[x["seed"]]
        np.testing.assert_array_equal(f.color, r.color)  # rgb8 as it is, bgr8 turned back to RGB
        np.testing.assert_array_equal(f.depth, r.depth_mm)  # 16UC1 mm, or 32FC1 m back to mm
        assert f.depth_scale_m == 0.001
        c = r.camera
        k = f.intrinsics
        assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (c.fx, c.fy, c.cx, c.cy, c.width, c.height)
        encodings.add((x["color"], x["depth"]))
    assert {c for c, _ in encodings} == {"rgb8", "bgr8"} and {d for _, d in encodings} == {"16UC1", "32FC1"}


def test_pomona_up_on_a_compressed_ros2_camera(tmp_path):
    import cv2

    from services.orchard_sim import SceneConfig, render_frame
    from tests.integration.ros2_camera import SEEDS

    frames = 4
    s, got, sent, log = run_on_a_ros_camera(tmp_path, frames, compressed=True)
    check_accounting(s, got, sent, log, frames)
    by_stamp = {x["stamp_ns"]: x for x in sent}
    for stamp, f in got.items():
        r = render_frame(SceneConfig(n_apples=(5, 5)), seed=by_stamp[stamp]["seed"])
        _ok, jpeg = cv2.imencode(".jpg", r.color[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        want = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)[:, :, ::-1]
        np.testing.assert_array_equal(f.color, want)  # the camera's jpeg, decoded
        assert by_stamp[stamp]["seed"] in SEEDS and by_stamp[stamp]["color"] == "jpeg"
