"""The ArmController interface and its two implementations: a simulated arm and a Universal Robots arm."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from services.arm_controller.config import SimArmConfig, URArmConfig
from services.runtime.gripper import ArmSpec, is_rigid_transform, pick_duration_s, standoff_pose

log = logging.getLogger(__name__)


@dataclass
class PickResult:
    success: bool
    reason: str  # "" on success, else low-cardinality (detach_failed, unreachable, protective_stop, ...)
    duration_s: float


# Asked at every safe point of a pick: None to go on, else the reason to stop now ("stopped": the service
# is stopping; "deadman": the pose consumer went silent).
ShouldStop = Callable[[], str | None]
# How often a moving arm checks ShouldStop: a stop takes effect within this (plus the arm's own braking).
SAFE_POINT_S = 0.05


def _never() -> str | None:
    return None


class ArmController(Protocol):
    def pick(
        self,
        T_base_grasp: np.ndarray,
        radius_m: float,
        should_stop: ShouldStop = _never,
        approach_speed_m_s: float | None = None,
    ) -> PickResult:
        """Approach along the grasp's x axis to ``T_base_grasp`` (4x4, base frame) at
        ``approach_speed_m_s`` (None: the spec's), detach, drop. Blocks; returns early
        (``PickResult(False, <reason>)``) when ``should_stop`` says so."""
        ...

    def estimate_s(
        self, T_base_grasp: np.ndarray, radius_m: float, approach_speed_m_s: float | None
    ) -> float:
        """Wall-clock seconds this pick is expected to take (the pose consumer's command timeout)."""
        ...

    def close(self) -> None: ...

    # An arm that a stop can leave stopped (a UR's protective stop) also has ``recover() -> str | None``:
    # run on the operator's re-arm, None when the arm is ready again, else why not (it stays disarmed).


class SimulatedArm:
    """Executes picks with a UR5-class arm's timing (``cycle_s``); sleeps ``time_scale`` times the
    simulated duration. With the synthetic world's truth (``observe_truth``) a pick fails when its pose is
    off the real apple (``judge.judge_pick``: no_fruit, position_off, approach_off) or when the open
    gripper's path runs into a neighbour (``judge.collision_depth``: collision). A pick that passes
    both detaches with probability ``success_rate`` (seeded; the rest: detach_failed). See SimArmConfig
    for what each figure stands for."""

    def __init__(self, cfg: SimArmConfig, spec: ArmSpec | None = None, sleep=time.sleep) -> None:
        self.cfg = cfg
        self.spec = spec or ArmSpec()
        self._rng = np.random.default_rng(cfg.seed)
        self._sleep = sleep
        self.picks: list[np.ndarray] = []
        self.truth: list | None = None  # the latest SimTruth's apples, base frame
        self.travel_m = np.zeros(3)  # how far the platform carried the arm (ArmWorkspace.follow_platform)
        self.halts: list[tuple[float, str]] = []  # (monotonic s, reason) of each halt: where a UR brakes
        self._halted: str | None = None

    def halt(self, reason: str) -> None:
        """Brake now, from any thread (the service's deadman thread): the pick ends at its next slice."""
        self.halts.append((time.monotonic(), reason))
        self._halted = reason

    def observe_truth(self, apples: list) -> None:
        self.truth = list(apples)

    def _judge(self, T_base_grasp: np.ndarray) -> str | None:
        """Against the world's truth (when known): the pose's error (``judge_pick``), then the gripper's
        path through the target's neighbours (``collision_depth``)."""
        if self.truth is None:
            return None
        from services.arm_controller.judge import collision_depth, judge_pick

        c = self.cfg
        reason, apple_id = judge_pick(
            T_base_grasp, self.truth, c.max_position_error_m, np.deg2rad(c.max_approach_error_deg), c.match_m
        )
        if reason is None and c.max_push_m > 0:
            target = next(a for a in self.truth if a.apple_id == apple_id)
            depth, _ = collision_depth(T_base_grasp, target, self.truth, self.spec)
            if depth > c.max_push_m:
                return "collision"
        return reason

    def cycle_s(
        self, T_base_grasp: np.ndarray, radius_m: float, approach_speed_m_s: float | None = None
    ) -> float:
        """Seconds of one pick at this pose with the robot's timing (``ArmSpec``): home -> stand-off,
        approach, grasp, detach, back out, home, drop."""
        spec = self.spec
        if self.travel_m.any():  # the arm's home rides on the platform
            spec = replace(spec, home_xyz_m=list(np.asarray(spec.home_xyz_m) + self.travel_m))
        return pick_duration_s(T_base_grasp, radius_m, spec, approach_speed_m_s)

    def estimate_s(
        self, T_base_grasp: np.ndarray, radius_m: float, approach_speed_m_s: float | None
    ) -> float:
        return self.cycle_s(T_base_grasp, radius_m, approach_speed_m_s) * self.cfg.time_scale

    def pick(
        self,
        T_base_grasp: np.ndarray,
        radius_m: float,
        should_stop: ShouldStop = _never,
        approach_speed_m_s: float | None = None,
    ) -> PickResult:
        target = np.asarray(T_base_grasp, float)[:3, 3]
        duration_s = self.cycle_s(T_base_grasp, radius_m, approach_speed_m_s)
        # The motion in slices of SAFE_POINT_S: between two slices the arm may stop (and holds there).
        left_s, done_s = duration_s * self.cfg.time_scale, 0.0
        self._halted = None
        while True:
            reason = should_stop() or self._halted
            if reason is not None:
                return PickResult(False, reason, done_s / max(self.cfg.time_scale, 1e-9))
            if left_s <= 0:
                break
            dt = min(SAFE_POINT_S, left_s)
            self._sleep(dt)
            left_s -= dt
            done_s += dt
        self.picks.append(target)
        mechanical_ok = bool(self._rng.random() < self.cfg.success_rate)  # drawn always: seeded sequence
        reason = self._judge(T_base_grasp)
        if reason is not None:
            return PickResult(False, reason, duration_s)
        return PickResult(mechanical_ok, "" if mechanical_ok else "detach_failed", duration_s)

    def close(self) -> None:
        pass


def pose_vector(T: np.ndarray) -> list[float]:
    """4x4 -> UR pose [x, y, z, rx, ry, rz] (metres, rotation vector in radians)."""
    import cv2

    rvec, _ = cv2.Rodrigues(np.asarray(T, float)[:3, :3])
    return [float(v) for v in (*T[:3, 3], *rvec.ravel())]


class URArm:
    """A Universal Robots arm through ur-rtde (optional extra ``ur``). The RTDE objects and the dashboard
    client can be injected (tests use fakes); otherwise they are created from ``cfg.host``.

    On any failed pick the gripper is released (once it was closed), whatever failed. After a stop the
    control script has ended and the arm may be in a protective stop: :meth:`recover`, run on the
    operator's re-arm, leaves both (ur-rtde: ``DashboardClient.unlockProtectiveStop``,
    ``RTDEControlInterface.reuploadScript``).

    The pick's geometry and timing are the robot's ``ArmSpec`` (the pose consumer checks the same
    gripper); a pose that is not a rigid transform is refused, never re-normalised. The robot-side
    watchdog (``setWatchdog(watchdog_hz)``) stops the control script when :meth:`keepalive` stops
    coming: the controller kicks it at every safe point and every loop turn, so a dead controller leaves
    the arm stopped."""

    def __init__(
        self,
        cfg: URArmConfig,
        control=None,
        receive=None,
        io=None,
        dashboard=None,
        sleep=time.sleep,
        spec: ArmSpec | None = None,
    ):
        self.cfg = cfg
        self.spec = spec or ArmSpec()
        if control is None:
            import dashboard_client
            import rtde_control
            import rtde_io
            import rtde_receive

            control = rtde_control.RTDEControlInterface(cfg.host)
            receive = rtde_receive.RTDEReceiveInterface(cfg.host)
            io = rtde_io.RTDEIOInterface(cfg.host)
            dashboard = dashboard_client.DashboardClient(cfg.host)
        self.control, self.receive, self.io, self.dashboard = control, receive, io, dashboard
        self._sleep = sleep
        # Motion calls and the halt, one at a time: a halt from the deadman thread never interleaves with a
        # moveL being sent. The service bounds how long it waits for a halt (service.HALT_TIMEOUT_S).
        self._rtde = threading.Lock()
        self._braked = False  # halted since the last moveL: a second halt (the service's) sends nothing
        self._arm_watchdog()

    def _arm_watchdog(self) -> None:
        """Set the robot-side watchdog (again after a script re-upload: a new script has none)."""
        if self.cfg.watchdog_hz > 0:
            if not self.control.setWatchdog(self.cfg.watchdog_hz):
                raise RuntimeError("UR: setWatchdog refused by the controller")
            self.control.kickWatchdog()

    def keepalive(self) -> None:
        """Kick the robot-side watchdog (called from the controller's loop and every safe point)."""
        if self.cfg.watchdog_hz > 0:
            with self._rtde:
                self.control.kickWatchdog()

    def estimate_s(
        self, T_base_grasp: np.ndarray, radius_m: float, approach_speed_m_s: float | None
    ) -> float:
        return pick_duration_s(T_base_grasp, radius_m, self.spec, approach_speed_m_s)

    def _move(self, pose: list[float], speed: float, should_stop: ShouldStop) -> str | None:
        """One whole moveL, sent asynchronously and watched: None when it arrived, else why it did not.
        A stop brakes the arm (stopL) and ends the script; a deadman stop is a protective stop. A command
        is always sent whole (one RTDE call) or not at all: stops happen between or during moves, never
        inside a send."""
        reason = should_stop()
        if reason is not None:
            return reason
        with self._rtde:
            if not self.control.moveL(pose, speed, self.spec.accel_m_s2, True):
                return "rejected_by_controller"
            self._braked = False
        while self._progress() >= 0:  # < 0: the move has finished
            self.keepalive()
            reason = should_stop()
            if reason is not None:
                self.halt(reason)
                return reason
            if self.receive.isProtectiveStopped():
                return "protective_stop"
            self._sleep(SAFE_POINT_S / 5)
        return None

    def _progress(self) -> float:
        with self._rtde:
            return self.control.getAsyncOperationProgress()

    def halt(self, reason: str) -> None:
        """Brake and end the control script: serialised with the motion calls (``_rtde``); once per
        move (the pick's own safe point and the service's deadman thread may both ask)."""
        with self._rtde:
            if self._braked:
                return
            self._braked = True
            if reason == "deadman" and hasattr(self.control, "triggerProtectiveStop"):
                self.control.triggerProtectiveStop()
            else:
                self.control.stopL(self.cfg.stop_decel_m_s2)
            self.control.stopScript()

    def _grip(self, on: bool) -> None:
        self.io.setStandardDigitalOut(self.cfg.gripper_output, on)

    def _release_after_failure(self) -> None:
        try:
            self._grip(False)
        except Exception:  # the link may be what failed: say so, the failure itself is reported anyway
            log.exception("UR: could not release the gripper after a failed pick")

    def _dwell(self, seconds: float, should_stop: ShouldStop) -> str | None:
        """Wait for the gripper (closing, opening) in safe-point slices."""
        slices = math.ceil(seconds / SAFE_POINT_S - 1e-9)
        for _ in range(slices):
            self.keepalive()
            reason = should_stop()
            if reason is not None:
                return reason
            self._sleep(seconds / slices)
        return None

    def pick(
        self,
        T_base_grasp: np.ndarray,
        radius_m: float,
        should_stop: ShouldStop = _never,
        approach_speed_m_s: float | None = None,
    ) -> PickResult:
        t0 = time.monotonic()
        if not is_rigid_transform(T_base_grasp):  # the service refuses these first; never re-normalised
            return PickResult(False, "bad_rotation", 0.0)
        gripping = False
        result = None
        try:
            result, gripping = self._pick(T_base_grasp, radius_m, should_stop, t0, approach_speed_m_s)
            return result
        except Exception:
            try:  # the driver failed mid-pick: brake what may still move
                self.halt("driver_error")
            except Exception:
                log.exception("UR: could not halt after a driver error")
            gripping = True  # whether the gripper closed is not known: release it
            raise
        finally:
            if gripping and (result is None or not result.success):
                self._release_after_failure()

    def _pick(self, T_base_grasp, radius_m, should_stop, t0, approach_speed_m_s) -> tuple[PickResult, bool]:
        """The pick's moves: (result, whether the gripper was closed when it ended)."""
        T = np.asarray(T_base_grasp, float)
        pre = standoff_pose(T, radius_m, self.spec)  # the gripper moves in along its x axis from here
        s = self.spec.speed_m_s
        v_in = approach_speed_m_s or self.spec.approach_speed_m_s

        def failed(why: str, gripping: bool) -> tuple[PickResult, bool]:
            return PickResult(False, why, time.monotonic() - t0), gripping

        why = self._move(pose_vector(pre), s, should_stop)
        if why is not None:
            return failed("unreachable" if why == "rejected_by_controller" else why, False)
        why = self._move(pose_vector(T), v_in, should_stop)
        if why is not None:
            return failed("approach_failed" if why == "rejected_by_controller" else why, False)
        self._grip(True)
        why = self._dwell(self.spec.grasp_s, should_stop)
        if why is not None:
            return failed(why, True)
        why = self._move(pose_vector(pre), v_in, should_stop)  # pull back: detaches the fruit
        if why is not None:
            return failed(why, True)
        why = self._move(list(self.cfg.drop_pose), s, should_stop)
        if why is not None:
            return failed(why, True)
        self._grip(False)
        why = self._dwell(self.spec.drop_s, should_stop)
        if why is not None:
            return failed(why, False)
        return PickResult(True, "", time.monotonic() - t0), False

    def _wait_for(self, ready: Callable[[], bool]) -> bool:
        deadline = time.monotonic() + self.cfg.recover_timeout_s
        while not ready():
            if time.monotonic() >= deadline:
                return False
            self._sleep(SAFE_POINT_S)
        return True

    def recover(self) -> str | None:
        """Ready the arm after a stop, on the operator's re-arm: None when it is, else why not (the arm
        then stays disarmed; re-arm again). An emergency stop is left to a person at the robot. The
        controller refuses to unlock a protective stop in its first 5 s (ur-rtde raises): re-arm later."""
        self._release_after_failure()  # nothing stays gripped across a stop
        if self.receive.isEmergencyStopped():
            return "emergency_stop"
        if self.receive.isProtectiveStopped():
            try:
                if not self.dashboard.isConnected():
                    self.dashboard.connect()
                self.dashboard.closeSafetyPopup()
                self.dashboard.unlockProtectiveStop()
            except Exception as exc:  # RuntimeError("Unlock protective stop failure: ...") in ur-rtde
                log.error("UR: protective stop not unlocked: %s", exc)
                return "protective_stop"
            if not self._wait_for(lambda: not self.receive.isProtectiveStopped()):
                return "protective_stop"
        if not self.control.isProgramRunning():  # a stop ended the control script (stopScript)
            if not self.control.reuploadScript() or not self._wait_for(self.control.isProgramRunning):
                return "script_not_running"
            self._arm_watchdog()
        return None

    def close(self) -> None:
        self.control.stopScript()
        self.control.disconnect()
        if self.dashboard is not None:
            self.dashboard.disconnect()


def make_arm(kind: str, sim: SimArmConfig, ur: URArmConfig, spec: ArmSpec | None = None) -> ArmController:
    if kind == "sim":
        return SimulatedArm(sim, spec)
    if kind == "ur":
        return URArm(ur, spec=spec)
    raise ValueError(f"arm: unknown kind {kind!r} (sim or ur)")
