"""Arm safety under faults: a stop interrupts a pick at the next safe point, a real arm is braked whole
(fake RTDE), and the deadman stops a moving arm and keeps it disarmed until an explicit re-arm."""

from __future__ import annotations

import threading
import time

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm, URArm
from services.arm_controller.config import ArmControllerConfig, SimArmConfig, URArmConfig
from services.arm_controller.service import ArmControllerService
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, IdentityConfig

ROBOT, CAMERA = "harvester1", "cam0"


def target() -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 1.0]
    return T


def command(i: int) -> bytes:
    return codec.encode(
        m.ArmCommand(
            header=m.make_header(m.ArmCommand.SCHEMA, ROBOT, CAMERA, i, time.time_ns()),
            command_id=i,
            target_id=i,
            T_base_grasp=target(),
            radius_m=0.04,
        )
    )


def heartbeat(rearm: bool) -> bytes:
    return codec.encode(
        m.ArmHeartbeat(
            header=m.make_header(m.ArmHeartbeat.SCHEMA, ROBOT, CAMERA, 1, time.time_ns()),
            sender="test",
            seq=1,
            rearm=rearm,
        )
    )


def service(deadman_s: float) -> tuple[ArmControllerService, FakeHub, list]:
    hub = FakeHub()
    statuses: list[m.ArmStatus] = []
    FakeBus(hub).subscribe(
        keys.ARM_STATUS.any_key(ROBOT, "*"), lambda k, p: statuses.append(codec.decode(p, m.ArmStatus))
    )
    cfg = ArmControllerConfig(
        common=CommonConfig(identity=IdentityConfig(robot=ROBOT, camera=CAMERA, instance="arm-t")),
        deadman_s=deadman_s,
    )
    arm = SimulatedArm(SimArmConfig(time_scale=1.0, success_rate=1.0))  # a real-time pick: about 4.5 s
    svc = ArmControllerService(cfg, FakeBus(hub), arm=arm)
    svc.start()
    return svc, hub, statuses


def run_step(svc) -> threading.Thread:
    t = threading.Thread(target=svc.step)
    t.start()
    return t


def test_a_stop_request_interrupts_a_simulated_pick_within_1_s():
    svc, hub, statuses = service(deadman_s=0.0)
    try:
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(1))
        t = run_step(svc)
        time.sleep(0.3)  # the arm is moving
        t_stop = time.monotonic()
        svc.stop_event.set()  # what SIGTERM does
        t.join(5)
        assert not t.is_alive() and time.monotonic() - t_stop < 1.0
        last = statuses[-1]
        assert (last.state, last.reason) == ("failed", "stopped")
        assert svc.arm.picks == []  # the pick did not complete
    finally:
        svc.close()


def test_deadman_stops_a_moving_arm_and_it_stays_disarmed_until_rearmed():
    svc, hub, statuses = service(deadman_s=0.4)
    try:
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(1))
        t0 = time.monotonic()
        t = run_step(svc)
        t.join(5)  # no heartbeat: the deadman fires after 0.4 s
        assert time.monotonic() - t0 < 1.5
        assert (statuses[-1].state, statuses[-1].reason) == ("failed", "deadman")
        assert svc.disarmed.is_set()
        hub.deliver(keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), heartbeat(rearm=False))
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(2))  # a plain heartbeat does not re-arm
        assert (statuses[-1].command_id, statuses[-1].state, statuses[-1].reason) == (
            2,
            "rejected",
            "disarmed",
        )
        hub.deliver(keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), heartbeat(rearm=True))
        assert not svc.disarmed.is_set()
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(3))
        assert (statuses[-1].command_id, statuses[-1].state) == (3, "accepted")
    finally:
        svc.stop_event.set()
        svc.close()


def test_the_operator_rearm_key_rearms_but_is_no_heartbeat():
    """``pomona arm rearm`` puts on keys.rearm_key (what a hardened router lets the operator put): it
    re-arms a disarmed arm, but never keeps the deadman quiet."""
    svc, hub, statuses = service(deadman_s=0.4)
    stop = threading.Event()

    def beat():  # the operator's key only: the deadman must still fire
        while not stop.wait(0.1):
            hub.deliver(keys.rearm_key(ROBOT, CAMERA), heartbeat(rearm=False))

    beater = threading.Thread(target=beat)
    beater.start()
    try:
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(1))
        run_step(svc).join(5)
        assert (statuses[-1].state, statuses[-1].reason) == ("failed", "deadman")
        stop.set()
        beater.join()
        hub.deliver(keys.rearm_key(ROBOT, CAMERA), heartbeat(rearm=True))
        assert not svc.disarmed.is_set()
    finally:
        stop.set()
        svc.stop_event.set()
        svc.close()


def test_heartbeats_keep_the_deadman_quiet():
    svc, hub, _ = service(deadman_s=0.4)
    stop = threading.Event()

    def beat():
        while not stop.wait(0.1):
            hub.deliver(keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), heartbeat(rearm=False))

    beater = threading.Thread(target=beat)
    beater.start()
    try:
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(1))
        t = run_step(svc)
        time.sleep(1.2)  # three deadlines long: still moving
        assert t.is_alive() and not svc.disarmed.is_set()
        svc.stop_event.set()
        t.join(5)
    finally:
        stop.set()
        beater.join()
        svc.close()


class AsyncFakeRTDE:
    """Moves take ``polls`` progress polls; records every call in order."""

    def __init__(self, polls: int = 1000) -> None:
        self.calls: list[str] = []
        self.polls = polls
        self._left = 0

    def moveL(self, pose, speed, accel, asynchronous=False):
        assert asynchronous, "a watched move must be asynchronous"
        self.calls.append("moveL")
        self._left = self.polls
        return True

    def getAsyncOperationProgress(self):
        self._left -= 1
        return 1 if self._left > 0 else -1

    def setStandardDigitalOut(self, n, value):
        self.calls.append(f"out{int(value)}")

    def isProtectiveStopped(self):
        return False

    def stopL(self, decel):
        self.calls.append("stopL")

    def triggerProtectiveStop(self):
        self.calls.append("protective_stop")

    def stopScript(self):
        self.calls.append("stopScript")

    def disconnect(self):
        pass


def test_a_real_arm_is_braked_between_whole_commands():
    fake = AsyncFakeRTDE()
    arm = URArm(URArmConfig(), control=fake, receive=fake, io=fake)
    asked = {"n": 0}

    def stop_during_the_first_move():
        asked["n"] += 1
        return "stopped" if asked["n"] > 3 else None

    r = arm.pick(target(), 0.04, stop_during_the_first_move)
    assert (r.success, r.reason) == (False, "stopped")
    assert fake.calls == ["moveL", "stopL", "stopScript"]  # no further command, gripper untouched

    fake = AsyncFakeRTDE()
    r = URArm(URArmConfig(), control=fake, receive=fake, io=fake).pick(target(), 0.04, lambda: "deadman")
    assert r.reason == "deadman" and fake.calls == []  # never started: nothing sent at all

    fake = AsyncFakeRTDE()
    asked["n"] = 0
    r = URArm(URArmConfig(), control=fake, receive=fake, io=fake).pick(
        target(),
        0.04,
        lambda: "deadman" if (asked.__setitem__("n", asked["n"] + 1) or asked["n"] > 3) else None,
    )
    assert fake.calls == ["moveL", "protective_stop", "stopScript"]
