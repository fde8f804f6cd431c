"""The arm, next layer (issue 41), through the service on a FakeBus and the UR adapter on fake RTDE:

- a command fresh at receipt but stale when its motion would start is refused ``stale_at_start``;
- a UR arm with no ``state_dir`` is a configuration error;
- the deadman halts first and persists after (a blocked disk never delays the halt); a failed save
  blocks the next pick; the directory is fsynced after the rename; a truncated temporary file is never
  read; the state on disk says "executing" before the motion starts;
- one halt path, bounded: a halt call that blocks leaves the arm disarmed (``halt_timeout``); a UR halt
  waits for a motion call in flight (never interleaves with it);
- re-arms and heartbeats are aged; a re-arm sent before the disarm it would answer is refused;
- a wall clock that steps back: what is refused, and why nothing runs late.
Each of these failed on the code before issue 41."""

from __future__ import annotations

import json
import os
import stat
import threading
import time

import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm, URArm
from services.arm_controller.commands import CommandGate
from services.arm_controller.config import (
    ArmControllerConfig,
    ArmWorkspace,
    SimArmConfig,
    URArmConfig,
)
from services.arm_controller.service import STATE_FILE, ArmControllerService
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, ConfigError, IdentityConfig
from services.runtime.gripper import ArmSpec
from services.runtime.metrics import BAD_MESSAGES, FRAMES_DROPPED
from tests.test_arm_failsafe import CAMERA, CMD_KEY, EPOCH, HB_KEY, ROBOT, command, pose, wait_for

REARM_KEY = keys.rearm_key(ROBOT, CAMERA)


def beat(stamp_ns: int | None = None, rearm: bool = False, epoch: int = EPOCH) -> bytes:
    stamp_ns = time.time_ns() if stamp_ns is None else stamp_ns
    return codec.encode(
        m.ArmHeartbeat(
            header=m.make_header(m.ArmHeartbeat.SCHEMA, ROBOT, CAMERA, 1, stamp_ns, epoch=epoch),
            sender="test",
            seq=1,
            rearm=rearm,
        )
    )


def cfg(deadman_s: float = 2.0, state_dir: str = "", arm: str = "sim") -> ArmControllerConfig:
    return ArmControllerConfig(
        common=CommonConfig(identity=IdentityConfig(robot=ROBOT, camera=CAMERA, instance="arm-t")),
        deadman_s=deadman_s,
        state_dir=state_dir,
        arm=arm,
    )


def service(deadman_s=2.0, state_dir="", arm=None, bus=None, hub=None, time_scale=1.0, **kw):
    hub = hub or FakeHub()
    statuses: list[m.ArmStatus] = []
    FakeBus(hub).subscribe(
        keys.ARM_STATUS.any_key(ROBOT, "*"), lambda k, p: statuses.append(codec.decode(p, m.ArmStatus))
    )
    arm = arm or SimulatedArm(SimArmConfig(time_scale=time_scale, success_rate=1.0))
    svc = ArmControllerService(cfg(deadman_s, state_dir), bus or FakeBus(hub), arm=arm, **kw)
    svc.start()
    return svc, hub, statuses, arm


def sample(svc, name: str, reason: str) -> float:
    labels = {"service": svc.name, "instance": svc.instance, "reason": reason}
    return svc.metrics.registry.get_sample_value(name, labels) or 0.0


def answers(statuses) -> list[tuple[int, str, str]]:
    return [(s.command_id, s.state, s.reason) for s in statuses]


# -- 1. aged again when the motion starts ----------------------------------------------------------------
class ClockSteppingBus(FakeBus):
    """The ``accepted`` put takes ``delay_s`` of the (test's) wall clock: a stalled status put."""

    def __init__(self, hub: FakeHub, wall: list[int], delay_s: float) -> None:
        super().__init__(hub)
        self.wall, self.delay_s = wall, delay_s

    def put(self, topic, key, payload) -> None:
        if topic is keys.ARM_STATUS and codec.decode(payload, m.ArmStatus).state == "accepted":
            self.wall[0] += int(self.delay_s * 1e9)
        super().put(topic, key, payload)


def test_a_command_fresh_at_receipt_but_stale_when_its_motion_starts_is_refused():
    hub, wall = FakeHub(), [0]
    bus = ClockSteppingBus(hub, wall, delay_s=0.7)  # past max_command_age_s (0.5 s)
    svc, hub, statuses, arm = service(
        bus=bus, hub=hub, time_scale=0.0, wall_ns=lambda: time.time_ns() + wall[0]
    )
    try:
        hub.deliver(CMD_KEY, command(1))
        svc.step()
        assert answers(statuses) == [
            (1, "accepted", ""),
            (1, "executing", ""),
            (1, "rejected", "stale_at_start"),
        ]
        assert arm.picks == [] and sample(svc, FRAMES_DROPPED, "stale_at_start") == 1
        assert not svc.disarmed  # refused, not a fault: the next fresh command runs
        bus.delay_s, wall[0] = 0.0, 0
        hub.deliver(CMD_KEY, command(2))
        svc.step()
        assert statuses[-1].state == "succeeded" and len(arm.picks) == 1
    finally:
        svc.close()


# -- 2. a real arm always keeps its safety state ---------------------------------------------------------
def test_a_ur_arm_without_a_state_dir_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="state_dir"):
        ArmControllerService(cfg(arm="ur"), FakeBus(FakeHub()), arm=SimulatedArm(SimArmConfig()))
    svc = ArmControllerService(
        cfg(arm="ur", state_dir=str(tmp_path)), FakeBus(FakeHub()), arm=SimulatedArm(SimArmConfig())
    )
    svc.close()


# -- 3. the deadman and the disk --------------------------------------------------------------------------
def test_the_deadman_halts_first_while_the_state_save_is_blocked(tmp_path):
    deadman_s = 0.3
    svc, hub, _statuses, arm = service(deadman_s, state_dir=str(tmp_path))
    release = threading.Event()
    save = svc.state_file.save

    def blocked_save(data):  # the disk stalls for the disarm's save (fsync on a dying card)
        if data["state"] == "disarmed":
            release.wait(10)
        save(data)

    svc.state_file.save = blocked_save
    t = threading.Thread(target=svc.step)
    try:
        t_cmd = time.monotonic()
        hub.deliver(CMD_KEY, command(1))  # then silence: the deadman fires after deadman_s
        t.start()
        assert wait_for(lambda: arm.halts, timeout_s=3.0), "the halt waited for the disk"
        assert arm.halts[0][1] == "deadman" and arm.halts[0][0] - t_cmd < deadman_s + 1.0
        assert json.loads((tmp_path / STATE_FILE).read_text())["state"] == "executing"  # not yet saved
        release.set()
        t.join(10)
        assert json.loads((tmp_path / STATE_FILE).read_text())["state"] == "disarmed"  # persisted after
    finally:
        release.set()
        svc.stop()
        t.join(10)
        svc.close()


def test_a_failed_state_save_blocks_the_next_pick(tmp_path):
    svc, hub, statuses, arm = service(state_dir=str(tmp_path), time_scale=0.0)
    save, failing = svc.state_file.save, [True]

    def flaky_save(data):
        if failing[0]:
            raise OSError(28, "No space left on device")
        save(data)

    svc.state_file.save = flaky_save
    try:
        hub.deliver(CMD_KEY, command(1))
        svc.step()
        assert answers(statuses) == [(1, "rejected", "state_not_saved")] and arm.picks == []
        assert sample(svc, BAD_MESSAGES, "state_not_saved") >= 1
        failing[0] = False  # the disk is back: the next command runs, its "executing" durable first
        hub.deliver(CMD_KEY, command(2))
        svc.step()
        assert statuses[-1].state == "succeeded" and len(arm.picks) == 1
    finally:
        svc.close()


def test_the_state_directory_is_fsynced_after_the_rename(tmp_path, monkeypatch):
    synced: list[bool] = []
    fsync = os.fsync

    def recording_fsync(fd):
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    svc, hub, statuses, _arm = service(state_dir=str(tmp_path), time_scale=0.0)
    try:
        hub.deliver(CMD_KEY, command(1))
        svc.step()
        assert statuses[-1].state == "succeeded"
        assert synced and synced[0] is False and True in synced  # the file, then its directory
        assert synced.count(True) == synced.count(False)  # every rename made durable
    finally:
        svc.close()


def test_a_truncated_temporary_state_file_is_never_read(tmp_path):
    (tmp_path / STATE_FILE).write_text(json.dumps({"state": "executing", "picking": True, "command": [1, 7]}))
    (tmp_path / STATE_FILE).with_suffix(".tmp").write_text('{"state": "idle", "pick')  # killed mid-write
    svc, hub, _statuses, _arm = service(state_dir=str(tmp_path), time_scale=0.0)
    try:
        assert svc.disarmed and svc.restored_disarmed == "restarted_mid_pick"
        hub.deliver(REARM_KEY, beat(rearm=True))
        svc.step()
        assert not svc.disarmed
        assert json.loads((tmp_path / STATE_FILE).read_text())["state"] == "idle"
    finally:
        svc.close()
    (tmp_path / STATE_FILE).write_text('{"state": "idle", "pick')  # the state file itself truncated
    svc, *_ = service(state_dir=str(tmp_path), time_scale=0.0)
    assert svc.disarmed and svc.restored_disarmed == "state_unreadable"
    svc.close()


class DiskReadingArm(SimulatedArm):
    """Reads the state file at the moment its motion starts: what a kill -9 right then would leave."""

    def __init__(self, path) -> None:
        super().__init__(SimArmConfig(time_scale=0.0, success_rate=1.0))
        self.path, self.on_disk = path, []

    def pick(self, *args, **kw):
        self.on_disk.append(json.loads(self.path.read_text()))
        return super().pick(*args, **kw)


def test_a_kill_between_the_motion_start_and_the_persist_restarts_disarmed(tmp_path):
    arm = DiskReadingArm(tmp_path / STATE_FILE)
    svc, hub, _statuses, _ = service(state_dir=str(tmp_path), arm=arm)
    try:
        hub.deliver(CMD_KEY, command(1))
        svc.step()
        assert arm.on_disk and arm.on_disk[0]["picking"] and arm.on_disk[0]["command"] == [EPOCH, 1]
    finally:
        svc.close()
    (tmp_path / STATE_FILE).write_text(json.dumps(arm.on_disk[0]))  # killed right at the motion start
    second, *_ = service(state_dir=str(tmp_path), time_scale=0.0)
    assert second.disarmed and second.restored_disarmed == "restarted_mid_pick"
    second.close()


# -- 4. one halt path, bounded ----------------------------------------------------------------------------
class HangingHaltArm(SimulatedArm):
    def __init__(self) -> None:
        super().__init__(SimArmConfig(time_scale=1.0, success_rate=1.0))
        self.release = threading.Event()
        self.halt_calls = 0

    def halt(self, reason: str) -> None:  # a driver call that never comes back
        self.halt_calls += 1
        self.release.wait(30)
        super().halt(reason)


def test_a_halt_call_that_blocks_leaves_the_arm_disarmed_within_its_bound():
    arm = HangingHaltArm()
    svc, hub, statuses, _ = service(deadman_s=0.3, arm=arm, halt_timeout_s=0.2)
    t = threading.Thread(target=svc.step)
    try:
        hub.deliver(CMD_KEY, command(1))
        t.start()
        assert wait_for(lambda: sample(svc, FRAMES_DROPPED, "halt_timeout") == 1, timeout_s=3.0)
        assert svc.disarmed
        t.join(5)  # the pick stopped at its next safe point though the halt never returned
        assert not t.is_alive() and statuses[-1].state == "failed"
        assert arm.halt_calls == 1  # one halt path: the safe point never piled a second one behind it
        done = threading.Thread(target=svc._halt, args=("deadman",))
        done.start()
        done.join(1.0)
        assert not done.is_alive()  # a later halt never waits on the stuck one either
    finally:
        arm.release.set()
        svc.close()


class BlockingMoveRTDE:
    """A fake ur-rtde control interface whose moveL is held until ``go`` is set."""

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.go = threading.Event()
        self._left = 0

    def setWatchdog(self, hz):
        return True

    def kickWatchdog(self):
        return True

    def moveL(self, pose, speed, accel, asynchronous=False):
        self.calls.append("moveL")
        self.go.wait(10)
        self.calls.append("moveL_sent")
        self._left = 2
        return True

    def getAsyncOperationProgress(self):
        self._left -= 1
        return 1 if self._left > 0 else -1

    def triggerProtectiveStop(self):
        self.calls.append("protective_stop")

    def stopL(self, decel):
        self.calls.append("stopL")

    def stopScript(self):
        self.calls.append("stopScript")

    def setStandardDigitalOut(self, n, value):
        self.calls.append(f"out{int(value)}")

    def isProtectiveStopped(self):
        return False


def test_a_ur_halt_waits_for_the_motion_call_in_flight():
    fake = BlockingMoveRTDE()
    arm = URArm(URArmConfig(watchdog_hz=0.0), control=fake, receive=fake, io=fake, sleep=lambda _s: None)
    picker = threading.Thread(target=arm.pick, args=(pose(), 0.04, lambda: None))
    halter = threading.Thread(target=arm.halt, args=("deadman",))
    try:
        picker.start()
        assert wait_for(lambda: "moveL" in fake.calls)
        halter.start()
        halter.join(0.3)
        assert "protective_stop" not in fake.calls  # never in the middle of sending a move
        fake.go.set()
        halter.join(5)
        assert fake.calls.index("protective_stop") > fake.calls.index("moveL_sent")
    finally:
        fake.go.set()
        picker.join(5)
        halter.join(5)


# -- 5. re-arms and heartbeats are aged ---------------------------------------------------------------------
def test_a_stale_rearm_or_one_sent_before_the_disarm_is_refused(tmp_path):
    disarmed_at = time.time_ns()
    (tmp_path / STATE_FILE).write_text(
        json.dumps({"state": "disarmed", "disarmed_by": "deadman", "disarmed_at_ns": disarmed_at})
    )
    svc, hub, _statuses, _arm = service(state_dir=str(tmp_path), time_scale=0.0)
    try:
        assert svc.disarmed
        hub.deliver(REARM_KEY, beat(time.time_ns() - 5_000_000_000, rearm=True))  # a replayed re-arm
        svc.step()
        assert svc.disarmed and sample(svc, BAD_MESSAGES, "stale_rearm") == 1
        hub.deliver(REARM_KEY, beat(disarmed_at - 100_000_000, rearm=True))  # fresh, but before the disarm
        svc.step()
        assert svc.disarmed and sample(svc, BAD_MESSAGES, "rearm_before_disarm") == 1
        hub.deliver(REARM_KEY, beat(rearm=True))  # the operator, now
        svc.step()
        assert not svc.disarmed
    finally:
        svc.close()


def test_stale_heartbeats_keep_no_pick_alive():
    svc, hub, statuses, _arm = service(deadman_s=0.4)
    stop = threading.Event()

    def beat_late():  # a sender whose clock stepped 10 s back, or heartbeats held up and replayed
        while not stop.wait(0.05):
            hub.deliver(HB_KEY, beat(time.time_ns() - 10_000_000_000))

    beater = threading.Thread(target=beat_late)
    try:
        hub.deliver(CMD_KEY, command(1))
        beater.start()
        t0 = time.monotonic()
        svc.step()
        assert statuses[-1].reason == "deadman" and time.monotonic() - t0 < 3.0
        assert sample(svc, BAD_MESSAGES, "stale_heartbeat") > 0
    finally:
        stop.set()
        beater.join()
        svc.close()


# -- 6. a wall clock that steps back --------------------------------------------------------------------------
def gate_command(command_id: int, epoch: int, sent_ns: int) -> m.ArmCommand:
    cmd = codec.decode(command(command_id), m.ArmCommand)
    cmd.header.epoch, cmd.sent_ns = epoch, sent_ns
    return cmd


def test_a_backward_clock_step_refuses_commands_and_never_runs_one_late():
    """Which side stepped decides the reason; no step makes a command run that should not."""
    gate = CommandGate(ROBOT, CAMERA, 0.5, 0.05, ArmWorkspace(), ArmSpec())
    now, s = time.time_ns(), 1_000_000_000
    epoch = now - 60 * s  # the commander started a minute ago
    cmd = gate_command(5, epoch, now)
    # The arm's clock stepped back: the command comes from the future; stepped back further than the
    # commander's age, the commander's life has not begun yet by our clock.
    assert gate.check(cmd, CMD_KEY, now - 10 * s) == "clock_skew"
    assert gate.check(cmd, CMD_KEY, now - 120 * s) == "unknown_commander"
    assert gate.check(cmd, CMD_KEY, now + 10 * s) == "stale"  # the sender's clock stepped back
    assert gate.check(cmd, CMD_KEY, now) is None and gate.newest == (epoch, 5)
    # A commander restarted after its clock stepped back: its new epoch is below the old one's, so its
    # commands are duplicates (refused) until its clock passes the old epoch again.
    assert gate.check(gate_command(1, epoch - 10 * s, now), CMD_KEY, now) == "duplicate"
