"""The deadman under a stalled router (issue 29): a real router process, the arm controller with its own
Zenoh session, heartbeats from another session. The router is SIGSTOPped mid-pick: no heartbeat gets
through, the controller's puts may block, and its deadman thread still halts the arm within deadman_s
+ 0.2 s of the last heartbeat it received."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm
from services.arm_controller.config import ArmControllerConfig, SimArmConfig
from services.arm_controller.service import ArmControllerService
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig, CommonConfig
from tests.integration.conftest import REPO, child_env, free_port, wait_port

pytestmark = pytest.mark.integration

ROBOT, CAMERA = "harvester1", "cam0"


def wait_for(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def test_the_deadman_stops_the_arm_when_the_router_is_sigstopped_mid_pick():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "--log-level", "WARNING", "router", "--listen", endpoint],
        cwd=REPO,
        env=child_env(),
    )
    bus_cfg = BusConfig(mode="client", connect=[endpoint])
    deadman_s = 1.0
    svc = ArmControllerService(
        ArmControllerConfig(common=CommonConfig(bus=bus_cfg), deadman_s=deadman_s),
        arm=SimulatedArm(SimArmConfig(time_scale=1.0, success_rate=1.0)),  # a pick of several seconds
    )
    runner = threading.Thread(target=svc.run)
    stop_beating = threading.Event()
    bus = None
    try:
        wait_port(port)
        runner.start()
        assert wait_for(lambda: svc.ready, 20)
        bus = open_bus(bus_cfg)
        epoch = m.new_epoch()
        statuses: list[m.ArmStatus] = []
        bus.subscribe(keys.ARM_STATUS.any_key(), lambda k, p: statuses.append(codec.decode(p, m.ArmStatus)))

        def beat():
            seq = 0
            while not stop_beating.wait(0.1):
                seq += 1
                hb = m.ArmHeartbeat(
                    header=m.make_header(
                        m.ArmHeartbeat.SCHEMA, ROBOT, CAMERA, seq, time.time_ns(), epoch=epoch
                    ),
                    sender="test",
                    seq=seq,
                )
                bus.put(keys.ARM_HEARTBEAT, keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), codec.encode(hb))

        beater = threading.Thread(target=beat, daemon=True)  # may block in a put to the stopped router
        beater.start()
        time.sleep(0.5)  # the subscriptions reach the router
        T = np.eye(4)
        T[:3, 3] = [1.0, 0.0, 1.0]
        now = time.time_ns()
        cmd = m.ArmCommand(
            header=m.make_header(m.ArmCommand.SCHEMA, ROBOT, CAMERA, 1, now, epoch=epoch),
            command_id=1,
            target_id=1,
            T_base_grasp=T,
            radius_m=0.04,
            sent_ns=now,
        )
        bus.put(keys.ARM_COMMAND, keys.ARM_COMMAND.key(ROBOT, CAMERA), codec.encode(cmd))
        assert wait_for(lambda: any(s.state == "executing" for s in statuses), 10), statuses
        time.sleep(1.5)  # the pick is kept alive by heartbeats past one deadman period
        assert not svc.disarmed
        os.kill(router.pid, signal.SIGSTOP)
        # The stop: at the pick's next safe point, or by the deadman thread's halt if the loop is stuck
        # in a put (either thread that sees the deadman fire records it in deadman_stops).
        assert wait_for(lambda: svc.deadman_stops, 10), "the deadman never stopped the arm"
        waited = svc.deadman_stops[0] - svc.safety.last_heard_s
        assert deadman_s <= waited <= deadman_s + 0.2, waited
        assert svc.disarmed and svc.safety.disarmed_by == "deadman"
    finally:
        stop_beating.set()
        os.kill(router.pid, signal.SIGCONT)
        svc.stop()
        runner.join(15)
        if bus is not None:
            bus.close()
        router.terminate()
        router.wait(10)
