"""The arm fails safe through stalls, watchdogs and crashes (issue 29), through the service on a FakeBus:

- the deadman runs on its own thread: with the loop blocked in a status put (a stalled router), it still
  halts the arm within deadman_s + 0.2 s of the last heartbeat;
- during a pick only heartbeats of the picking command's epoch (its commander's life) keep it alive;
- the systemd watchdog is kicked throughout a pick far longer than WATCHDOG_USEC (a real NOTIFY_SOCKET);
- the safety state persists (``state_dir``): a controller that died mid-pick starts disarmed, says why,
  and only the operator's re-arm re-arms it; a command the dead life saw is a duplicate now;
- a UR's robot-side watchdog (ur-rtde setWatchdog / kickWatchdog) is set and kicked during a pick.
The same with real processes and kill -9: tests/integration/test_arm_crash.py."""

from __future__ import annotations

import json
import os
import shutil
import socket
import tempfile
import threading
import time

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm, URArm
from services.arm_controller.config import ArmControllerConfig, SimArmConfig, URArmConfig
from services.arm_controller.service import STATE_FILE, ArmControllerService
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, IdentityConfig
from services.runtime.metrics import BAD_MESSAGES

ROBOT, CAMERA = "harvester1", "cam0"
EPOCH = m.new_epoch()
CMD_KEY, HB_KEY = keys.ARM_COMMAND.key(ROBOT, CAMERA), keys.ARM_HEARTBEAT.key(ROBOT, CAMERA)


def pose(xyz=(1.0, 0.0, 1.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def command(i: int, T=None, radius_m: float = 0.04, approach_speed_m_s: float = 0.1) -> bytes:
    now = time.time_ns()
    return codec.encode(
        m.ArmCommand(
            header=m.make_header(m.ArmCommand.SCHEMA, ROBOT, CAMERA, i, now, epoch=EPOCH),
            command_id=i,
            target_id=i,
            T_base_grasp=pose() if T is None else T,
            radius_m=radius_m,
            approach_speed_m_s=approach_speed_m_s,
            sent_ns=now,
        )
    )


def heartbeat(epoch: int = EPOCH, rearm: bool = False) -> bytes:
    return codec.encode(
        m.ArmHeartbeat(
            header=m.make_header(m.ArmHeartbeat.SCHEMA, ROBOT, CAMERA, 1, time.time_ns(), epoch=epoch),
            sender="test",
            seq=1,
            rearm=rearm,
        )
    )


class StallingBus(FakeBus):
    """A FakeBus whose status puts block while ``stalled`` is set: a router that stopped taking them
    (reliable, congestion BLOCK)."""

    def __init__(self, hub: FakeHub) -> None:
        super().__init__(hub)
        self.stalled = threading.Event()
        self.released = threading.Event()
        self.blocked_puts = 0

    def put(self, topic, key, payload) -> None:
        if topic is keys.ARM_STATUS and self.stalled.is_set():
            self.blocked_puts += 1
            self.released.wait(30)
        super().put(topic, key, payload)


def make(deadman_s: float, time_scale: float = 1.0, state_dir: str = "", bus=None, hub=None):
    hub = hub or FakeHub()
    statuses: list[m.ArmStatus] = []
    FakeBus(hub).subscribe(
        keys.ARM_STATUS.any_key(ROBOT, "*"), lambda k, p: statuses.append(codec.decode(p, m.ArmStatus))
    )
    cfg = ArmControllerConfig(
        common=CommonConfig(identity=IdentityConfig(robot=ROBOT, camera=CAMERA, instance="arm-t")),
        deadman_s=deadman_s,
        state_dir=state_dir,
    )
    arm = SimulatedArm(SimArmConfig(time_scale=time_scale, success_rate=1.0))
    svc = ArmControllerService(cfg, bus or FakeBus(hub), arm=arm)
    svc.start()
    return svc, hub, statuses, arm


def wait_for(cond, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def bad(svc, reason: str) -> float:
    v = svc.metrics.registry.get_sample_value(
        BAD_MESSAGES, {"service": svc.name, "instance": svc.instance, "reason": reason}
    )
    return v or 0.0


def test_the_deadman_halts_the_arm_while_the_loop_is_blocked_in_a_put():
    hub = FakeHub()
    bus = StallingBus(hub)
    deadman_s = 0.5
    svc, hub, statuses, arm = make(deadman_s, bus=bus, hub=hub)
    try:
        hub.deliver(CMD_KEY, command(1))
        t = threading.Thread(target=svc.step)
        t.start()
        assert wait_for(lambda: any(s.state == "executing" for s in statuses))
        for _ in range(5):  # the pick is alive on heartbeats
            hub.deliver(HB_KEY, heartbeat())
            time.sleep(0.1)
        bus.stalled.set()
        hub.deliver(CMD_KEY, command(2))  # answered "busy" at the next safe point: that put blocks
        assert wait_for(lambda: bus.blocked_puts == 1)
        hub.deliver(HB_KEY, heartbeat())  # the last heartbeat, timed at receipt though the loop is stuck
        t_last = time.monotonic()
        assert wait_for(lambda: arm.halts, timeout_s=5.0), "the deadman never halted the arm"
        halted_at, reason = arm.halts[0]
        assert reason == "deadman"
        assert deadman_s <= halted_at - t_last <= deadman_s + 0.2
        assert svc.disarmed and t.is_alive()  # the loop is still stuck in its put
        bus.released.set()
        t.join(5)
        assert statuses[-1].state == "failed" and statuses[-1].reason == "deadman"
    finally:
        bus.released.set()
        svc.stop()
        svc.close()


def test_only_the_picking_commanders_heartbeats_keep_a_pick_alive():
    svc, hub, statuses, _arm = make(deadman_s=0.4)
    stop = threading.Event()

    def beat():  # another life (a second pose consumer, an earlier one) beating on the same key
        while not stop.wait(0.05):
            hub.deliver(HB_KEY, heartbeat(epoch=EPOCH + 1))

    beater = threading.Thread(target=beat)
    try:
        hub.deliver(CMD_KEY, command(1))
        beater.start()
        t0 = time.monotonic()
        svc.step()  # the pick: ends in the deadman despite the other life's heartbeats
        assert statuses[-1].reason == "deadman" and time.monotonic() - t0 < 2.0
        assert bad(svc, "wrong_epoch") > 0
    finally:
        stop.set()
        if beater.is_alive():
            beater.join()
        svc.close()


def test_the_systemd_watchdog_is_kicked_throughout_a_long_pick(monkeypatch):
    """A pick of over 25 simulated s (the shipped UR timing, far target, slow approach), run at a time
    scale that takes about 4 s of wall clock, under WATCHDOG_USEC = 1 s: the gaps between keep-alives
    stay under 1 s (kicked only after step(), as before issue 29, the gap is the whole pick)."""
    d = tempfile.mkdtemp(prefix="wd", dir="/tmp")  # short: AF_UNIX paths are limited to 108 bytes
    path = os.path.join(d, "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.2)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    got: list[tuple[float, str]] = []
    done = threading.Event()

    def listen():
        while not done.is_set():
            try:
                got.append((time.monotonic(), sock.recv(256).decode()))
            except TimeoutError:
                pass

    listener = threading.Thread(target=listen)
    listener.start()
    T, radius, v_in = pose((1.8, 0.9, 2.0)), 0.09, 0.05
    T[:3, :3] = np.diag([-1.0, -1.0, 1.0])  # approached from beyond, away from home: the longest path
    sim_s = SimulatedArm(SimArmConfig()).cycle_s(T, radius, v_in)
    assert sim_s >= 25.0
    scale = 4.0 / sim_s
    svc, hub, statuses, _arm = make(deadman_s=0.0, time_scale=scale)
    runner = threading.Thread(target=svc.run)
    try:
        runner.start()
        hub.deliver(CMD_KEY, command(1, T, radius, v_in))
        assert wait_for(lambda: any(s.state == "executing" for s in statuses))
        t_exec = time.monotonic()
        assert wait_for(lambda: statuses[-1].state == "succeeded", timeout_s=20.0), statuses[-1]
        t_done = time.monotonic()
        assert t_done - t_exec >= 3.5  # the pick really ran ~4 s: four watchdog periods
        kicks = [t for t, msg in got if msg == "WATCHDOG=1" and t_exec - 1.0 <= t <= t_done]
        gaps = np.diff([t_exec, *kicks, t_done])
        assert gaps.max() < 1.0, f"a {gaps.max():.2f} s gap without WATCHDOG=1: systemd would kill"
        assert any(msg == "READY=1" for _, msg in got)
    finally:
        svc.stop()
        runner.join(10)
        done.set()
        listener.join()
        sock.close()
        shutil.rmtree(d, ignore_errors=True)


def test_a_controller_that_died_mid_pick_restarts_disarmed_until_the_operator_rearms(tmp_path):
    state_dir = str(tmp_path / "state")
    first, hub, statuses, _arm = make(deadman_s=0.0, time_scale=1.0, state_dir=state_dir)
    t = threading.Thread(target=first.step)
    try:
        hub.deliver(CMD_KEY, command(1))
        t.start()
        assert wait_for(lambda: any(s.state == "executing" for s in statuses))
        saved = json.loads((tmp_path / "state" / STATE_FILE).read_text())
        assert saved["picking"] and saved["state"] == "executing" and saved["command"] == [EPOCH, 1]
        # The process dies here (kill -9 writes nothing more): a new life reads what is on disk.
        hub2 = FakeHub()
        second, _, statuses2, arm2 = make(deadman_s=0.0, time_scale=0.0, state_dir=state_dir, hub=hub2)
        try:
            assert second.disarmed and second.restored_disarmed == "restarted_mid_pick"
            hub2.deliver(CMD_KEY, command(1))  # the dead life's command, again: a duplicate now
            hub2.deliver(CMD_KEY, command(2))
            second.step()
            assert [(s.command_id, s.reason) for s in statuses2] == [(1, "duplicate"), (2, "disarmed")]
            hub2.deliver(HB_KEY, heartbeat(rearm=True))  # rearm on the plain key: refused
            hub2.deliver(HB_KEY, heartbeat())  # a heartbeat is no re-arm
            second.step()
            assert second.disarmed
            hub2.deliver(keys.rearm_key(ROBOT, CAMERA), heartbeat(rearm=True))  # the operator
            second.step()
            assert not second.disarmed
            hub2.deliver(CMD_KEY, command(3))
            second.step()
            assert statuses2[-1].state == "succeeded" and len(arm2.picks) == 1
            assert json.loads((tmp_path / "state" / STATE_FILE).read_text())["state"] == "idle"
        finally:
            second.close()
    finally:
        first.stop()
        t.join(10)
        first.close()


def test_a_disarmed_controller_stays_disarmed_across_a_restart_and_an_unreadable_state_disarms(tmp_path):
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    (state_dir / STATE_FILE).write_text(json.dumps({"state": "disarmed", "disarmed_by": "deadman"}))
    svc, *_ = make(deadman_s=2.0, time_scale=0.0, state_dir=str(state_dir))
    assert svc.disarmed and svc.restored_disarmed == "deadman"
    svc.close()
    (state_dir / STATE_FILE).write_text("{not json")
    svc, *_ = make(deadman_s=2.0, time_scale=0.0, state_dir=str(state_dir))
    assert svc.disarmed and svc.restored_disarmed == "state_unreadable"
    svc.close()
    (state_dir / STATE_FILE).write_text(json.dumps({"state": "idle", "picking": False}))
    svc, *_ = make(deadman_s=2.0, time_scale=0.0, state_dir=str(state_dir))
    assert not svc.disarmed  # a clean end: armed
    svc.close()


class WatchdogFakeRTDE:
    """Just enough of ur-rtde's RTDEControlInterface for a pick, recording the watchdog calls."""

    def __init__(self) -> None:
        self.watchdog_hz = 0.0
        self.kicks = 0
        self._left = 0

    def setWatchdog(self, min_frequency):
        self.watchdog_hz = min_frequency
        return True

    def kickWatchdog(self):
        self.kicks += 1
        return True

    def moveL(self, pose, speed, accel, asynchronous=False):
        self._left = 3
        return True

    def getAsyncOperationProgress(self):
        self._left -= 1
        return 1 if self._left > 0 else -1

    def setStandardDigitalOut(self, n, value):
        pass

    def isProtectiveStopped(self):
        return False


def test_the_ur_robot_side_watchdog_is_set_and_kicked_during_a_pick():
    fake = WatchdogFakeRTDE()
    arm = URArm(URArmConfig(watchdog_hz=2.0), control=fake, receive=fake, io=fake, sleep=lambda _s: None)
    assert fake.watchdog_hz == 2.0  # set on connect: the robot stops if the controller dies
    before = fake.kicks
    assert arm.pick(pose(), 0.04).success
    assert fake.kicks - before >= 4 * 2  # kicked within every move and gripper wait
    off = WatchdogFakeRTDE()
    URArm(URArmConfig(watchdog_hz=0.0), control=off, receive=off, io=off)
    assert off.watchdog_hz == 0.0 and off.kicks == 0
