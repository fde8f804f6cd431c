"""The whole pipeline as real processes on 127.0.0.1: poses, accuracy, accounting, bad input, clean stop.

Uses the shipped models in models/ (or $POMONA_MODELS_DIR). About 30-40 s on 2 cores.
"""

from __future__ import annotations

import signal
import time
import urllib.request

import msgpack
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.camera_ingest.config import SyntheticSourceConfig
from services.camera_ingest.sources import synthetic_scene
from services.launcher.pipeline import pipeline_running
from services.launcher.processes import PipelineOptions, expected_instances
from services.launcher.stages import metrics_port
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from tests.integration.conftest import free_metrics_offset, free_port, require_models

pytestmark = pytest.mark.integration

N_FRAMES = 20
RATE_HZ = 4.0


def scrape(port: int) -> dict[tuple[str, tuple], float]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def total(metrics: dict, name: str, **labels) -> float:
    return sum(
        v
        for (n, lab), v in metrics.items()
        if n == name and all(dict(lab).get(k) == x for k, x in labels.items())
    )


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    require_models()
    opts = PipelineOptions(
        router_port=free_port(),
        metrics_offset=free_metrics_offset(20000),
        log_dir=tmp_path_factory.mktemp("logs"),
        sets={"camera_ingest": [f"rate_hz={RATE_HZ}"]},
    )
    with pipeline_running(opts) as (pipe, obs):
        pipe.start_camera([f"max_frames={N_FRAMES}"])
        deadline = time.monotonic() + 90
        while sum(obs.first.ledger.totals().values()) < N_FRAMES and time.monotonic() < deadline:
            time.sleep(0.2)
        yield pipe, obs, opts


def test_every_frame_is_accounted_for(pipeline):
    _, obs, _ = pipeline
    totals = obs.first.ledger.totals()
    assert sum(totals.values()) == N_FRAMES, (
        f"accounted {totals} of {N_FRAMES}: {obs.first.ledger.drops_by_reason()}"
    )
    assert totals.get("lost", 0) == 0, obs.first.ledger.drops_by_reason()
    assert totals.get("processed", 0) >= N_FRAMES // 2, obs.first.ledger.drops_by_reason()


def test_poses_match_the_generator_truth(pipeline):
    from services.orchard_sim import render_frame

    _, obs, _ = pipeline
    scene = synthetic_scene(SyntheticSourceConfig())
    errors, clear, matched = [], 0, 0
    assert obs.first.poses, "no GraspPoses arrived"
    for msg in obs.first.poses:
        truth = render_frame(scene, msg.header.frame_id)  # the camera renders frame k with seed 0 + k
        predicted = np.array([g.centre_m for g in msg.grasps if g.valid]).reshape(-1, 3)
        for apple in truth.apples:
            x0, y0, x1, y1 = apple.box_xyxy
            on_border = x0 <= 1 or y0 <= 1 or x1 >= scene.camera.width - 1 or y1 >= scene.camera.height - 1
            if apple.visible_fraction < 0.8 or on_border:
                continue  # only clearly visible apples
            clear += 1
            if len(predicted) == 0:
                continue
            d = np.linalg.norm(predicted - apple.centre_m, axis=1).min()
            if d < 0.05:  # this apple was detected and estimated (else: a recognition miss)
                matched += 1
                errors.append(d)
    assert clear > 0
    assert matched >= 0.7 * clear, f"only {matched} of {clear} clearly visible apples got a pose"
    errors_mm = np.array(errors) * 1000
    assert np.mean(errors_mm <= 15.0) >= 0.9, (
        f"centre errors (mm): median {np.median(errors_mm):.1f}, {np.sort(errors_mm)[-5:]}"
    )


def test_bad_input_is_counted_and_every_service_stays_up(pipeline):
    pipe, obs, opts = pipeline
    bus = open_bus(BusConfig(mode="client", connect=[pipe.endpoint]))
    r, c = opts.robot, opts.camera
    try:
        time.sleep(0.5)
        garbage = b"\x93\x01garbage\xff"
        targets = [
            (keys.FRAME, keys.FRAME.worker_key(r, c, "recognition-0")),
            (keys.DETECTIONS, keys.DETECTIONS.worker_key(r, c, "cloud_processing-0")),
            (keys.CLOUDS, keys.CLOUDS.worker_key(r, c, "grasp_estimation-0")),
            (keys.GRASPS, keys.GRASPS.key(r, c)),
            (keys.DROPPED, keys.DROPPED.key(r, c)),
            (keys.ARM_COMMAND, keys.ARM_COMMAND.key(r, c)),
            (keys.ARM_STATUS, keys.ARM_STATUS.key(r, c)),
        ]
        for topic, key in targets:
            bus.put(topic, key, garbage)
        # Injected frames carry their own camera name, so the main camera's accounting is not disturbed.
        # They are small and paced: the frame topics are latest-value with congestion control DROP, so a
        # burst of full-size frames on a loaded box may be dropped by Zenoh before any service sees it.
        h, w = 48, 64
        intr = m.CameraIntrinsics(fx=61.5, fy=61.5, cx=32.0, cy=24.0, width=w, height=h)
        color = np.full((h, w, 3), 90, np.uint8)

        def frame(seq: int) -> dict:
            header = m.make_header(m.Frame.SCHEMA, r, "cam-bad", seq, time.time_ns())
            return codec._encode_value(
                m.Frame(header=header, color=color, depth=np.zeros((h, w), np.uint16), intrinsics=intr)
            )

        bad = frame(1)
        bad["depth"]["shape"] = [h, w + 1]  # arrays that do not match their shapes
        nan_depth = frame(2)
        nan_depth["depth"] = {
            "dtype": "<f4",
            "shape": [h, w],
            "data": np.full((h, w), np.nan, np.float32).tobytes(),
        }
        for payload in (bad, nan_depth):
            time.sleep(0.1)
            bus.put(keys.FRAME, keys.FRAME.worker_key(r, c, "recognition-0"), msgpack.packb(payload))
        full_h, full_w = (
            480,
            640,
        )  # the camera's size: a detection whose mask is empty (a packed mask is small)
        empty = m.Detections(
            header=m.make_header(m.Detections.SCHEMA, r, c, 10_000, time.time_ns()),
            image_width=full_w,
            image_height=full_h,
            instances=[
                m.Instance(
                    box_xyxy=np.zeros(4, np.float32),
                    score=0.5,
                    mask=m.PackedMask.from_full(np.zeros((full_h, full_w), bool)),
                )
            ],
            intrinsics=m.CameraIntrinsics(
                fx=615.0, fy=615.0, cx=320.0, cy=240.0, width=full_w, height=full_h
            ),
        )
        time.sleep(0.1)
        bus.put(keys.DETECTIONS, keys.DETECTIONS.worker_key(r, c, "cloud_processing-0"), codec.encode(empty))
        off = opts.metrics_offset

        def counts() -> tuple[dict, float]:
            bad_counts = {
                s: total(scrape(metrics_port(s, 0, off)), "pomona_bad_messages_total")
                for s in (
                    "recognition",
                    "cloud_processing",
                    "grasp_estimation",
                    "pose_consumer",
                    "arm_controller",
                )
            }
            cloud = scrape(metrics_port("cloud_processing", 0, off))
            return bad_counts, total(cloud, "pomona_fruits_rejected_total", reason="empty_mask")

        # Counted on arrival; poll (not a fixed sleep) so a loaded box only takes longer.
        deadline = time.monotonic() + 20.0
        while True:
            bad_counts, empty_masks = counts()
            done = all(v >= 1 for v in bad_counts.values()) and bad_counts["recognition"] >= 3
            if (done and empty_masks >= 1) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
    finally:
        bus.close()
    assert all(v >= 1 for v in bad_counts.values()), bad_counts
    assert bad_counts["recognition"] >= 3, bad_counts  # garbage, wrong shape, NaN/float depth
    assert empty_masks >= 1
    assert not pipe.dead(), [p.instance for p in pipe.dead()]
    assert all(obs.live.get(s, 0) >= 1 for s in expected_instances(opts)), dict(obs.live)


def test_sigterm_stops_every_process_cleanly(pipeline):
    pipe, _, _ = pipeline
    t0 = time.monotonic()
    codes = pipe.stop(timeout_s=5.0)
    assert time.monotonic() - t0 < 6.0
    assert all(code in (0, -signal.SIGTERM) for code in codes.values()), codes
    assert all(code == 0 for code in codes.values()), f"not a clean exit: {codes}"


def test_a_second_pomona_up_in_the_same_folder_counts_only_its_own_frames():
    """Logs are appended across runs; the summary's "frames sent" is this run's camera lives only."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from tests.integration.conftest import REPO, child_env

    require_models()
    outputs = []
    # Not pytest's tmp_path: a pytest session running beside this one may prune older numbered basetemps
    # (it keeps the last 3), and this test needs its folder to survive between the two runs.
    with tempfile.TemporaryDirectory(prefix="pomona-up-twice-") as tmp:
        log_dir = Path(tmp)
        for _ in range(2):
            r = subprocess.run(
                [sys.executable, "-m", "services.cli", "up", "--frames", "5", "--port", str(free_port()),
                 "--metrics-offset", str(free_metrics_offset(22500)), "--metrics-port", "0", "--no-monitor",
                 "--log-dir", str(log_dir), "--rate-hz", "5"],
                cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=240,
            )  # fmt: skip
            assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
            outputs.append(r.stdout)
        log = (log_dir / "camera_ingest-0.log").read_text()
    assert "frames sent 5, accounted 5" in outputs[0], outputs[0][-1500:]
    assert "frames sent 5, accounted 5" in outputs[1], outputs[1][-1500:]
    assert log.count("camera_ingest sent 5 frames") == 2, log  # the log does hold both runs
