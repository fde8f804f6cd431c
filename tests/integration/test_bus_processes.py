"""Two processes, real Zenoh sessions on 127.0.0.1 through a router process."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from tests.integration.conftest import REPO, child_env

pytestmark = pytest.mark.integration


def frame(i: int) -> m.Frame:
    rng = np.random.default_rng(i)
    return m.Frame(
        header=m.make_header(m.Frame.SCHEMA, "it", "cam0", i, time.time_ns()),
        color=rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
        depth=rng.integers(0, 65536, (480, 640), dtype=np.uint16),
        intrinsics=m.CameraIntrinsics(fx=615.0, fy=615.0, cx=320.0, cy=240.0, width=640, height=480),
    )


def test_frames_cross_processes_bit_exact_and_slow_consumer_skips_stale(router_endpoint):
    consumer = subprocess.Popen(
        [sys.executable, "-m", "tests.integration.frame_consumer", router_endpoint, "0.25"],
        cwd=REPO,
        env=child_env(),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert consumer.stdout.readline().strip() == "READY"
    bus = open_bus(BusConfig(mode="client", connect=[router_endpoint]))
    sent = {}
    try:
        time.sleep(1.0)  # subscription propagates through the router
        key = keys.FRAME.key("it", "cam0")
        for i in range(40):
            f = frame(i)
            sent[i] = hashlib.sha256(f.color.tobytes() + f.depth.tobytes()).hexdigest()
            bus.put(keys.FRAME, key, codec.encode(f))
            time.sleep(0.02)  # 50 Hz, far faster than the consumer's 4 Hz
        time.sleep(1.0)
    finally:
        bus.close()
        out, _ = consumer.communicate("", timeout=20)
    lines = out.strip().splitlines()
    processed = [ln.split() for ln in lines if not ln.startswith("STALE")]
    stale = int(lines[-1].split()[1])
    ids = [int(i) for i, _ in processed]
    assert processed, "the consumer received nothing"
    for i, digest in processed:
        assert digest == sent[int(i)], f"frame {i} not bit-exact"
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    # Latest-value: the slow consumer skipped most frames instead of queueing them, and saw the newest.
    assert len(ids) < 20, f"processed {len(ids)} of 40: frames were queued, not skipped"
    assert ids[-1] >= 37, f"last processed frame {ids[-1]}: the newest frame should win"
    assert stale > 0


@pytest.mark.parametrize(
    ("bus_cfg", "via_shm"),
    [({}, True), ({"shm_threshold_bytes": 0}, False), ({"shm_pool_bytes": 1024 * 1024}, False)],
    ids=["shared_memory", "shm_off", "pool_too_small_falls_back"],
)
def test_frames_bit_exact_with_and_without_shared_memory(router_endpoint, bus_cfg, via_shm):
    consumer = subprocess.Popen(
        [sys.executable, "-m", "tests.integration.frame_consumer", router_endpoint, "0.0"],
        cwd=REPO,
        env=child_env(),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert consumer.stdout.readline().strip() == "READY"
    bus = open_bus(BusConfig(mode="client", connect=[router_endpoint], **bus_cfg))
    sent = {}
    try:
        time.sleep(1.0)
        key = keys.FRAME.key("it", "cam0")
        for i in range(8):
            f = frame(i)
            sent[i] = hashlib.sha256(f.color.tobytes() + f.depth.tobytes()).hexdigest()
            bus.put(keys.FRAME, key, codec.encode(f))
            time.sleep(0.1)
        time.sleep(1.0)
        shm_puts, fallbacks = bus.shm_puts, bus.shm_fallbacks
    finally:
        bus.close()
        out, _ = consumer.communicate("", timeout=20)
    processed = [ln.split() for ln in out.strip().splitlines() if not ln.startswith("STALE")]
    assert len(processed) >= 6, f"only {len(processed)} of 8 frames arrived"
    for i, digest in processed:
        assert digest == sent[int(i)], f"frame {i} not bit-exact"
    assert shm_puts == (8 if via_shm else 0)
    assert fallbacks == (8 if "shm_pool_bytes" in bus_cfg else 0)
