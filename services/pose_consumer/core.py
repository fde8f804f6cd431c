"""Pure logic of the pose consumer: validate a grasp, remember fruits, choose the next target."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from proto.v1 import messages as m
from services.pose_consumer.config import PoseChecks, WorkspaceConfig


def check_grasp(
    grasp: m.Grasp, T_base_grasp: np.ndarray, age_s: float, checks: PoseChecks, workspace: WorkspaceConfig
) -> str | None:
    """None if the pose may be executed, else the low-cardinality reason it may not."""
    if not grasp.valid:
        return "flagged_invalid"
    if not (np.isfinite(T_base_grasp).all() and math.isfinite(grasp.radius_m)):
        return "non_finite"
    if age_s > checks.max_age_s:
        return "stale"
    if not checks.min_radius_m <= grasp.radius_m <= checks.max_radius_m:
        return "radius_out_of_range"
    if abs(grasp.theta_rad) > checks.max_angle_rad + 1e-9 or abs(grasp.phi_rad) > checks.max_angle_rad + 1e-9:
        return "angle_out_of_range"
    p = T_base_grasp[:3, 3]
    if np.any(p < np.asarray(workspace.min_xyz_m)) or np.any(p > np.asarray(workspace.max_xyz_m)):
        return "outside_workspace"
    return None


@dataclass
class Target:
    target_id: int
    T_base_grasp: np.ndarray  # (4, 4)
    radius_m: float
    seen_s: float  # monotonic time of the latest pose of this fruit
    stamp_ns: int  # capture time of the latest pose
    state: str = "queued"  # queued | sent | done


class TargetBook:
    """Fruits known to the arm side. A pose within ``same_fruit_m`` of a known fruit is that fruit:
    a queued one is refreshed, a sent or picked one is a duplicate and is not sent again."""

    def __init__(self, checks: PoseChecks, max_queue: int) -> None:
        self.checks = checks
        self.max_queue = max_queue
        self.targets: list[Target] = []
        self._next_id = 1

    def offer(self, T_base_grasp: np.ndarray, radius_m: float, now_s: float, stamp_ns: int) -> str | None:
        """Add or refresh a fruit; returns a rejection reason (``duplicate``, ``queue_full``) or None."""
        self.forget(now_s)
        p = T_base_grasp[:3, 3]
        for t in self.targets:
            if np.linalg.norm(t.T_base_grasp[:3, 3] - p) <= self.checks.same_fruit_m:
                if t.state == "queued":
                    t.T_base_grasp, t.radius_m, t.seen_s, t.stamp_ns = T_base_grasp, radius_m, now_s, stamp_ns
                    return None
                return "duplicate"
        if sum(t.state == "queued" for t in self.targets) >= self.max_queue:
            return "queue_full"
        self.targets.append(Target(self._next_id, T_base_grasp, radius_m, now_s, stamp_ns))
        self._next_id += 1
        return None

    def forget(self, now_s: float) -> None:
        self.targets = [
            t
            for t in self.targets
            if (t.state == "sent")
            or (t.state == "queued" and now_s - t.seen_s <= self.checks.max_age_s * 5)
            or (t.state == "done" and now_s - t.seen_s <= self.checks.remember_s)
        ]

    def next_target(self, now_s: float) -> Target | None:
        """The nearest queued fruit to the base origin whose latest pose is still fresh."""
        fresh = [t for t in self.targets if t.state == "queued" and now_s - t.seen_s <= self.checks.max_age_s]
        if not fresh:
            return None
        return min(fresh, key=lambda t: float(np.linalg.norm(t.T_base_grasp[:3, 3])))

    def finish(self, target_id: int, now_s: float) -> None:
        for t in self.targets:
            if t.target_id == target_id:
                t.state, t.seen_s = "done", now_s
