"""The ArmController interface and its two implementations: a simulated arm and a Universal Robots arm."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.arm_controller.config import SimArmConfig, URArmConfig


@dataclass
class PickResult:
    success: bool
    reason: str  # "" on success, else low-cardinality (detach_failed, unreachable, protective_stop, ...)
    duration_s: float


class ArmController(Protocol):
    def pick(self, T_base_grasp: np.ndarray, radius_m: float) -> PickResult:
        """Approach along the grasp's x axis to ``T_base_grasp`` (4x4, base frame), detach, drop. Blocks."""
        ...

    def close(self) -> None: ...


class SimulatedArm:
    """Executes picks with realistic timing (travel at a set speed, grasp/detach, retreat) and a seeded
    success rate; sleeps ``time_scale`` times the simulated duration. With the synthetic world's truth
    (``observe_truth``) a pick also fails when its pose is off the real apple (``judge.judge_pick``)."""

    def __init__(self, cfg: SimArmConfig, sleep=time.sleep) -> None:
        self.cfg = cfg
        self._rng = np.random.default_rng(cfg.seed)
        self._sleep = sleep
        self.picks: list[np.ndarray] = []
        self.truth: list | None = None  # the latest SimTruth's apples, base frame

    def observe_truth(self, apples: list) -> None:
        self.truth = list(apples)

    def _judge(self, T_base_grasp: np.ndarray) -> str | None:
        if self.truth is None:
            return None
        from services.arm_controller.judge import judge_pick

        reason, _ = judge_pick(
            T_base_grasp,
            self.truth,
            self.cfg.max_position_error_m,
            np.deg2rad(self.cfg.max_approach_error_deg),
            self.cfg.match_m,
        )
        return reason

    def pick(self, T_base_grasp: np.ndarray, radius_m: float) -> PickResult:
        target = np.asarray(T_base_grasp, float)[:3, 3]
        travel_s = 2 * float(np.linalg.norm(target - np.asarray(self.cfg.home_xyz_m))) / self.cfg.speed_m_s
        duration_s = travel_s + self.cfg.grasp_detach_s + self.cfg.retreat_drop_s
        self._sleep(duration_s * self.cfg.time_scale)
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
    """A Universal Robots arm through ur-rtde (optional extra ``ur``). The RTDE objects can be injected
    (tests use fakes); otherwise they are created from ``cfg.host``."""

    def __init__(self, cfg: URArmConfig, control=None, receive=None, io=None) -> None:
        self.cfg = cfg
        if control is None:
            import rtde_control
            import rtde_io
            import rtde_receive

            control = rtde_control.RTDEControlInterface(cfg.host)
            receive = rtde_receive.RTDEReceiveInterface(cfg.host)
            io = rtde_io.RTDEIOInterface(cfg.host)
        self.control, self.receive, self.io = control, receive, io

    def pick(self, T_base_grasp: np.ndarray, radius_m: float) -> PickResult:
        t0 = time.monotonic()
        T = np.asarray(T_base_grasp, float)
        approach = T[:3, 0]  # the gripper moves in along its x axis
        pre = T.copy()
        pre[:3, 3] = T[:3, 3] - approach * (radius_m + 0.10)  # stand off 10 cm beyond the fruit's surface
        s, a = self.cfg.speed_m_s, self.cfg.accel_m_s2
        if not self.control.moveL(pose_vector(pre), s, a):
            return PickResult(False, "unreachable", time.monotonic() - t0)
        if not self.control.moveL(pose_vector(T), s / 2, a):
            return PickResult(False, "approach_failed", time.monotonic() - t0)
        self.io.setStandardDigitalOut(self.cfg.gripper_output, True)
        self.control.moveL(pose_vector(pre), s, a)  # pull back: detaches the fruit
        if self.receive.isProtectiveStopped():
            return PickResult(False, "protective_stop", time.monotonic() - t0)
        self.control.moveL(list(self.cfg.drop_pose), s, a)
        self.io.setStandardDigitalOut(self.cfg.gripper_output, False)
        return PickResult(True, "", time.monotonic() - t0)

    def close(self) -> None:
        self.control.stopScript()
        self.control.disconnect()


def make_arm(kind: str, sim: SimArmConfig, ur: URArmConfig) -> ArmController:
    if kind == "sim":
        return SimulatedArm(sim)
    if kind == "ur":
        return URArm(ur)
    raise ValueError(f"arm: unknown kind {kind!r} (sim or ur)")
