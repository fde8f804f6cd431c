"""The pose consumer's frame ledger under a bare router, as under systemd: no launcher (issue 30).

Only the launcher used to read the camera's ``CameraStatus``; the pose consumer's ledger, which feeds
``PomonaFramesLost``, learnt of frames only from later frames' outcomes, so frames in flight at a stage that
stopped, with nothing behind them, were never counted lost. Here a camera, the one recognition worker and the
pose consumer run as plain processes on a router; recognition is frozen (SIGSTOP) with frames in flight and
the camera stops: the pose consumer's own /metrics must count every frame the camera said it sent, the ones
at the frozen stage as lost.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from tests.integration.conftest import REPO, child_env, free_metrics_offset, require_models

pytestmark = pytest.mark.integration

ROBOT, CAMERA = "harvester1", "cam0"


def _accounted(port: int) -> dict[str, float]:
    try:
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    except OSError:
        return {}
    out: dict[str, float] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if s.name == "pomona_frames_accounted_total":
                out[s.labels["outcome"]] = out.get(s.labels["outcome"], 0.0) + s.value
    return out


def _service(module: str, endpoint: str, instance: str, port: int, *sets: str, log) -> subprocess.Popen:
    args = [sys.executable, "-m", module, "--set", f'common.bus.connect=["{endpoint}"]']
    args += ["--set", f'common.identity.instance="{instance}"', "--set", f"common.metrics.port={port}"]
    for s in sets:
        args += ["--set", s]
    return subprocess.Popen(args, cwd=REPO, env=child_env(), stdout=log, stderr=subprocess.STDOUT)


def _wait(cond, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.2)
    raise TimeoutError(what)


def test_a_stopped_recognition_stage_raises_the_lost_count_with_no_launcher(router_endpoint, tmp_path):
    require_models()
    offset = free_metrics_offset(21000)
    pc_port, rec_port, cam_port = 9105 + offset, 9102 + offset, 9101 + offset
    statuses: list[m.CameraStatus] = []
    bus = open_bus(BusConfig(mode="client", connect=[router_endpoint]))
    bus.subscribe(
        keys.CAMERA_STATUS.any_key(ROBOT, CAMERA),
        lambda key, payload: statuses.append(codec.decode(payload, m.CameraStatus)),
    )
    procs: list[subprocess.Popen] = []
    logs = {name: open(tmp_path / f"{name}.log", "wb") for name in ("pose", "rec", "cam")}  # noqa: SIM115
    try:
        procs.append(
            _service(
                "services.pose_consumer", router_endpoint, "pose_consumer-0", pc_port,
                "lost_after_s=1.0", log=logs["pose"],
            )
        )  # fmt: skip
        rec = _service("services.recognition", router_endpoint, "recognition-0", rec_port, log=logs["rec"])
        procs.append(rec)
        cam = _service(
            "services.camera_ingest", router_endpoint, "camera_ingest-0", cam_port,
            "rate_hz=8.0", "first_worker_wait_s=120.0", log=logs["cam"],
        )  # fmt: skip
        procs.append(cam)
        # Frames flow (recognition answers each: no_fruit, or no_worker as no cloud worker runs).
        _wait(lambda: sum(_accounted(pc_port).values()) >= 10, 240, "the pose consumer accounted no frames")
        rec.send_signal(
            signal.SIGSTOP
        )  # frozen, its token still up for the session lease: frames go on to it
        time.sleep(0.5)
        cam.send_signal(signal.SIGTERM)  # the camera stops: no later frame's outcome comes behind them
        cam.wait(20)
        final = _wait(lambda: [s for s in statuses if s.final], 20, "no final CameraStatus")[-1]
        sent = final.frames_sent
        got = _wait(
            lambda: (a := _accounted(pc_port)) and sum(a.values()) >= sent and a,
            30,
            f"the pose consumer did not account all {sent} frames: {_accounted(pc_port)}",
        )
        print("accounted", got, "sent", sent)
        assert sum(got.values()) == sent, (got, sent)
        assert got.get("lost", 0) >= 1, got  # the frames at the frozen stage
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.terminate()
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        bus.close()
        for f in logs.values():
            f.close()
