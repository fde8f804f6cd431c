"""Arm safety under faults, through the arm controller service (FakeBus): a stop interrupts a pick at the
next safe point, the deadman stops a moving arm and keeps it disarmed until the operator's re-arm, a
command during a pick is rejected and never runs later, and a real arm (fake RTDE) is braked whole,
releases its gripper on any failure and recovers from a protective stop on re-arm. The state machine
alone: tests/test_arm_safety_machine.py."""

from __future__ import annotations

import threading
import time

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm, URArm
from services.arm_controller.config import ArmControllerConfig, SimArmConfig, URArmConfig
from services.arm_controller.service import COMMAND_INBOX, ArmControllerService
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, IdentityConfig
from services.runtime.metrics import BAD_MESSAGES, FRAMES_DROPPED

ROBOT, CAMERA = "harvester1", "cam0"


def target() -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 1.0]
    return T


EPOCH = m.new_epoch()  # the commander's life (a pose consumer's); commands are refused without one


def command(i: int, epoch: int = EPOCH) -> bytes:
    now = time.time_ns()
    return codec.encode(
        m.ArmCommand(
            header=m.make_header(m.ArmCommand.SCHEMA, ROBOT, CAMERA, i, now, epoch=epoch),
            command_id=i,
            target_id=i,
            T_base_grasp=target(),
            radius_m=0.04,
            sent_ns=now,
        )
    )


def heartbeat(rearm: bool, epoch: int = EPOCH) -> bytes:
    return codec.encode(
        m.ArmHeartbeat(
            header=m.make_header(m.ArmHeartbeat.SCHEMA, ROBOT, CAMERA, 1, time.time_ns(), epoch=epoch),
            sender="test",
            seq=1,
            rearm=rearm,
        )
    )


def service(deadman_s: float, arm=None) -> tuple[ArmControllerService, FakeHub, list]:
    hub = FakeHub()
    statuses: list[m.ArmStatus] = []
    FakeBus(hub).subscribe(
        keys.ARM_STATUS.any_key(ROBOT, "*"), lambda k, p: statuses.append(codec.decode(p, m.ArmStatus))
    )
    cfg = ArmControllerConfig(
        common=CommonConfig(identity=IdentityConfig(robot=ROBOT, camera=CAMERA, instance="arm-t")),
        deadman_s=deadman_s,
    )
    if arm is None:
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
        assert svc.disarmed
        hub.deliver(keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), heartbeat(rearm=False))
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(2))  # a plain heartbeat does not re-arm
        svc.dispatch_inbox(0.0)  # the loop handles what came (no pick runs here)
        assert (statuses[-1].command_id, statuses[-1].state, statuses[-1].reason) == (
            2,
            "rejected",
            "disarmed",
        )
        hub.deliver(keys.rearm_key(ROBOT, CAMERA), heartbeat(rearm=True))
        svc.dispatch_inbox(0.0)
        assert not svc.disarmed
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(3))
        svc.dispatch_inbox(0.0)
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
        svc.dispatch_inbox(0.0)
        assert not svc.disarmed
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
        assert t.is_alive() and not svc.disarmed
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

    def setWatchdog(self, min_frequency):  # ur-rtde RTDEControlInterface.setWatchdog(min_frequency)
        self.watchdog_hz = min_frequency
        self.kicks = 0
        return True

    def kickWatchdog(self):
        self.kicks += 1
        return True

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


def counter(svc, name: str, reason: str) -> float:
    labels = {"service": svc.name, "instance": svc.instance, "reason": reason}
    return svc.metrics.registry.get_sample_value(name, labels) or 0.0


class HookedSleep:
    """The simulated arm's sleep: real time (the deadman runs on the real clock), and a hook per slice."""

    def __init__(self) -> None:
        self.hooks: list = []

    def __call__(self, dt: float) -> None:
        if self.hooks:
            self.hooks.pop(0)()
        time.sleep(dt)


def test_a_command_that_came_during_a_pick_never_runs_after_a_deadman_stop():
    """The one-place queue's bug: a second command arrives while the first pick moves; the deadman fires
    during that pick; heartbeats come back. The second command must never run (it was rejected busy),
    and nothing runs until the operator re-arms."""
    sleep = HookedSleep()
    arm = SimulatedArm(SimArmConfig(time_scale=1.0, success_rate=1.0), sleep=sleep)
    svc, hub, statuses = service(deadman_s=0.2, arm=arm)
    try:
        sleep.hooks.append(lambda: hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(2)))
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(1))
        svc.step()  # pick 1; command 2 comes at its first safe point; no heartbeat: the deadman fires
        assert (statuses[-1].command_id, statuses[-1].state, statuses[-1].reason) == (1, "failed", "deadman")
        arm.cfg.time_scale = 0.0  # a pick from here on would finish at once
        hub.deliver(keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), heartbeat(rearm=False))
        svc.step()
        svc.step()
        two = [(s.state, s.reason) for s in statuses if s.command_id == 2]
        assert two == [("rejected", "busy")], two
        assert arm.picks == [], "a pick ran without a re-arm"
        hub.deliver(keys.rearm_key(ROBOT, CAMERA), heartbeat(rearm=True))
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(3))
        svc.step()
        assert [(s.state, s.reason) for s in statuses if s.command_id == 3][-1] == ("succeeded", "")
        assert len(arm.picks) == 1
    finally:
        svc.close()


def test_rearm_true_on_the_plain_heartbeat_key_is_refused_and_counted():
    svc, hub, statuses = service(deadman_s=0.2)
    try:
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(1))
        svc.step()  # the deadman stops it
        assert svc.disarmed
        for _ in range(3):
            hub.deliver(keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), heartbeat(rearm=True))
        # A wildcard put reaches the subscription too (where a router allowed it): never a re-arm.
        hub.deliver(keys.ARM_HEARTBEAT.key(ROBOT, CAMERA) + "/*", heartbeat(rearm=True))
        svc.dispatch_inbox(0.0)
        assert svc.disarmed
        assert counter(svc, BAD_MESSAGES, "rearm_not_operator") == 3
        assert counter(svc, BAD_MESSAGES, "bad_key") == 1
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(2))
        svc.dispatch_inbox(0.0)
        assert (statuses[-1].command_id, statuses[-1].reason) == (2, "disarmed")
        assert counter(svc, FRAMES_DROPPED, "disarmed") == 1
    finally:
        svc.close()


def test_statuses_echo_the_commands_epoch_and_id():
    arm = SimulatedArm(SimArmConfig(time_scale=0.0, success_rate=1.0))
    svc, hub, statuses = service(deadman_s=2.0, arm=arm)
    try:
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(5, epoch=EPOCH + 77))
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(6, epoch=EPOCH + 78))  # busy
        svc.step()
        got = [(s.header.epoch, s.command_id, s.state) for s in statuses]
        e5, e6 = EPOCH + 77, EPOCH + 78
        assert got == [(e5, 5, "accepted"), (e6, 6, "rejected"), (e5, 5, "executing"), (e5, 5, "succeeded")]
    finally:
        svc.close()


class StoppingFakeRTDE(AsyncFakeRTDE):
    """A UR with a dashboard: a protective stop can be set and unlocked, the control script re-uploaded."""

    def __init__(self, polls: int = 3) -> None:
        super().__init__(polls)
        self.protective = False
        self.emergency = False
        self.running = True
        self.unlock_refusals = 0  # the controller refuses an unlock in the first 5 s
        self.fail_move: int | None = None  # the n-th moveL raises (a lost link)
        self.stop_on_move: int | None = None  # the n-th move ends in a protective stop

    def moveL(self, pose, speed, accel, asynchronous=False):
        n = self.calls.count("moveL") + 1
        if n == self.fail_move:
            raise RuntimeError("RTDE link lost")
        super().moveL(pose, speed, accel, asynchronous)
        if n == self.stop_on_move:
            self.protective = True
        return True

    def isProtectiveStopped(self):
        return self.protective

    def isEmergencyStopped(self):
        return self.emergency

    def triggerProtectiveStop(self):
        super().triggerProtectiveStop()
        self.protective = True

    def stopScript(self):
        super().stopScript()
        self.running = False

    def isProgramRunning(self):
        return self.running

    def reuploadScript(self):
        self.calls.append("reuploadScript")
        self.running = True
        return True

    # The dashboard client (ur-rtde's dashboard_client.DashboardClient).
    def isConnected(self):
        return True

    def connect(self, timeout_ms=2000):
        pass

    def closeSafetyPopup(self):
        self.calls.append("closeSafetyPopup")

    def unlockProtectiveStop(self):
        if self.unlock_refusals:
            self.unlock_refusals -= 1
            raise RuntimeError("Unlock protective stop failure: Cannot unlock protective stop until 5s")
        self.calls.append("unlockProtectiveStop")
        self.protective = False


def ur(fake: StoppingFakeRTDE) -> URArm:
    return URArm(URArmConfig(), control=fake, receive=fake, io=fake, dashboard=fake, sleep=lambda _s: None)


def test_a_real_arm_releases_its_gripper_on_any_failure():
    fake = StoppingFakeRTDE()
    fake.stop_on_move = 3  # the pull-back, with the fruit gripped
    r = ur(fake).pick(target(), 0.04)
    assert (r.success, r.reason) == (False, "protective_stop")
    assert fake.calls == ["moveL", "moveL", "out1", "moveL", "out0"]

    fake = StoppingFakeRTDE()
    fake.fail_move = 4  # the move to the drop pose raises
    try:
        ur(fake).pick(target(), 0.04)
        raise AssertionError("the driver error was swallowed")
    except RuntimeError:
        pass
    assert fake.calls[-4:] == ["moveL", "stopL", "stopScript", "out0"]  # braked, then released

    fake = StoppingFakeRTDE()
    asked = {"n": 0}

    def deadman_while_pulling_back():
        asked["n"] += 1
        # 3 safe points per move, 8 while the gripper closes (ArmSpec.grasp_s): during the 3rd move
        return "deadman" if asked["n"] > 6 + 8 + 1 else None

    r = ur(fake).pick(target(), 0.04, deadman_while_pulling_back)
    assert r.reason == "deadman"
    assert fake.calls[-4:] == ["moveL", "protective_stop", "stopScript", "out0"]


def test_a_real_arm_recovers_from_a_protective_stop_on_rearm():
    fake = StoppingFakeRTDE()
    arm = ur(fake)
    arm.halt("deadman")  # what the deadman did: protective stop, script ended
    assert fake.protective and not fake.running
    fake.unlock_refusals = 1
    assert arm.recover() == "protective_stop"  # within 5 s of the stop: the controller refuses
    assert fake.protective
    assert arm.recover() is None
    assert fake.calls[-4:] == ["out0", "closeSafetyPopup", "unlockProtectiveStop", "reuploadScript"]
    assert not fake.protective and fake.running
    fake.emergency = True
    assert arm.recover() == "emergency_stop"  # a person must release it at the robot


def test_the_service_rearms_a_real_arm_only_once_it_recovered():
    fake = StoppingFakeRTDE(polls=10**9)  # moves never finish by themselves
    arm = ur(fake)
    svc, hub, statuses = service(deadman_s=0.2, arm=arm)
    try:
        arm._sleep = lambda s: time.sleep(0.01)  # polls in real time: the deadman runs on the real clock
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(1))
        svc.step()
        assert (statuses[-1].state, statuses[-1].reason) == ("failed", "deadman") and svc.disarmed
        assert fake.protective and not fake.running
        fake.unlock_refusals = 1
        hub.deliver(keys.rearm_key(ROBOT, CAMERA), heartbeat(rearm=True))
        svc.dispatch_inbox(0.0)
        assert svc.disarmed, "re-armed while the arm was still protective-stopped"
        assert counter(svc, FRAMES_DROPPED, "recovery_failed") == 1
        hub.deliver(keys.rearm_key(ROBOT, CAMERA), heartbeat(rearm=True))
        hub.deliver(keys.rearm_key(ROBOT, CAMERA), heartbeat(rearm=True))  # pomona arm rearm repeats
        svc.dispatch_inbox(0.0)
        assert not svc.disarmed and not fake.protective and fake.running
        assert counter(svc, BAD_MESSAGES, "not_disarmed") == 0  # a repeated re-arm is no bad message
    finally:
        svc.close()


def test_every_command_gets_an_answer_even_past_a_full_inbox():
    """A burst of commands while the loop is busy: the inbox keeps the newest few; each pushed-out one is
    answered rejected/inbox_full on the loop, the first runs, the rest are rejected busy."""
    arm = SimulatedArm(SimArmConfig(time_scale=0.0, success_rate=1.0))
    svc, hub, statuses = service(deadman_s=2.0, arm=arm)
    try:
        n = COMMAND_INBOX + 4
        for i in range(1, n + 1):
            hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), command(i))
        svc.step()
        first = {}
        for s in statuses:
            first.setdefault(s.command_id, (s.state, s.reason))
        assert sorted(first) == list(range(1, n + 1)), "a command got no status"
        assert [first[i] for i in range(1, 5)] == [("rejected", "inbox_full")] * 4  # the oldest went
        assert first[5] == ("accepted", "") and len(arm.picks) == 1
        assert {first[i] for i in range(6, n + 1)} == {("rejected", "busy")}
        assert counter(svc, FRAMES_DROPPED, "inbox_full") == 4
    finally:
        svc.close()
