"""One service process on real Zenoh: /metrics, liveliness, clean SIGTERM stop, echo, start-up refusal."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from tests.integration.conftest import REPO, child_env, free_port, wait_port

pytestmark = pytest.mark.integration


def service(module: str, endpoint: str, *sets: str) -> subprocess.Popen:
    args = [
        sys.executable,
        "-m",
        module,
        "--set",
        f'common.bus.connect=["{endpoint}"]',
        "--set",
        'common.identity.instance="it-1"',
    ]
    for s in sets:
        args += ["--set", s]
    return subprocess.Popen(
        args, cwd=REPO, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def test_service_serves_metrics_announces_itself_and_stops_on_sigterm(router_endpoint):
    port = free_port()
    proc = service(
        "services.arm_controller", router_endpoint, f"common.metrics.port={port}", "sim.time_scale=0.0"
    )
    bus = open_bus(BusConfig(connect=[router_endpoint]))
    seen: list[tuple[str, bool]] = []
    try:
        bus.watch_liveliness(
            keys.liveliness_pattern("harvester1", "arm_controller"), lambda k, alive: seen.append((k, alive))
        )
        wait_port(port, 20)
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        assert 'pomona_service_info{instance="it-1",service="arm_controller"} 1.0' in text
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:
            time.sleep(0.05)
        assert seen and seen[0] == (keys.liveliness_key("harvester1", "arm_controller", "it-1"), True)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(5)
        assert code == 0 and time.monotonic() - t0 < 2.0, f"exit {code} after {time.monotonic() - t0:.2f} s"
        deadline = time.monotonic() + 5
        while seen[-1][1] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert seen[-1][1] is False  # the token went with the process
    finally:
        if proc.poll() is None:
            proc.kill()
        bus.close()


def test_echo_prints_decoded_messages(router_endpoint):
    echo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "echo",
            "pomona/**",
            "--connect",
            router_endpoint,
            "--count",
            "1",
            "--timeout-s",
            "20",
        ],
        cwd=REPO,
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    bus = open_bus(BusConfig(connect=[router_endpoint]))
    try:
        time.sleep(2.0)
        frame = m.Frame(
            header=m.make_header(m.Frame.SCHEMA, "r", "c", 77, time.time_ns()),
            color=np.zeros((48, 64, 3), np.uint8),
            depth=np.zeros((48, 64), np.uint16),
            intrinsics=m.CameraIntrinsics(fx=50.0, fy=50.0, cx=32.0, cy=24.0, width=64, height=48),
        )
        for _ in range(10):
            bus.put(keys.FRAME, keys.FRAME.key("r", "c"), codec.encode(frame))
            if echo.poll() is not None:
                break
            time.sleep(0.3)
        out, _ = echo.communicate(timeout=20)
    finally:
        bus.close()
    assert "pomona/r/c/frame/v1: Frame frame_id=77" in out, out
    assert "color=uint8[48, 64, 3]" in out and "depth=uint16[48, 64]" in out


def test_recognition_refuses_a_model_with_wrong_metadata(router_endpoint, tmp_path):
    bogus = tmp_path / "not-dasnet.onnx"
    bogus.write_bytes(b"this is not an onnx file")
    proc = service("services.recognition", router_endpoint, f'model_path="{bogus}"')
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "cannot start" in out and str(bogus) in out and "not a loadable ONNX model" in out
