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
    target_id: int  # the tracker's fruit id (sent as ArmCommand.target_id)
    T_base_grasp: np.ndarray  # (4, 4)
    radius_m: float
    seen_s: float  # monotonic time of the latest pose of this fruit
    stamp_ns: int  # capture time of the latest pose
    state: str = "queued"  # queued | sent | done
    attempts: int = 0  # picks sent for this fruit
    picked: bool = False


class TargetBook:
    """Fruits known to the arm side, by fruit id. A pose of a fruit that is in flight or picked is a
    duplicate and is never sent again, whatever its id: a pose within ``same_fruit_m`` of such a fruit
    is that fruit too. A failed pick leaves the fruit on the tree: it is queued again, up to
    ``max_attempts`` picks in all."""

    def __init__(self, checks: PoseChecks, max_queue: int, max_attempts: int = 3) -> None:
        self.checks = checks
        self.max_queue = max_queue
        self.max_attempts = max_attempts
        self.targets: list[Target] = []

    def offer(
        self, fruit_id: int, T_base_grasp: np.ndarray, radius_m: float, now_s: float, stamp_ns: int
    ) -> str | None:
        """Add or refresh a fruit; returns a rejection reason (``duplicate``, ``queue_full``) or None."""
        self.forget(now_s)
        p = T_base_grasp[:3, 3]
        near = [
            t for t in self.targets if np.linalg.norm(t.T_base_grasp[:3, 3] - p) <= self.checks.same_fruit_m
        ]
        same = [t for t in self.targets if t.target_id == fruit_id]
        if any(t.state != "queued" for t in (*same, *near)):
            return "duplicate"
        for t in (*same, *near):
            t.T_base_grasp, t.radius_m, t.seen_s, t.stamp_ns = T_base_grasp, radius_m, now_s, stamp_ns
            return None
        if sum(t.state == "queued" for t in self.targets) >= self.max_queue:
            return "queue_full"
        self.targets.append(Target(fruit_id, T_base_grasp, radius_m, now_s, stamp_ns))
        return None

    def forget(self, now_s: float) -> None:
        self.targets = [
            t
            for t in self.targets
            if (t.state == "sent")
            # A fruit that failed a pick keeps its attempt count while it is remembered.
            or (
                t.state == "queued"
                and now_s - t.seen_s <= (self.checks.remember_s if t.attempts else self.checks.max_age_s * 5)
            )
            or (t.state == "done" and now_s - t.seen_s <= self.checks.remember_s)
        ]

    def next_target(self, now_s: float) -> Target | None:
        """The nearest queued fruit to the base origin whose latest pose is still fresh."""
        fresh = [t for t in self.targets if t.state == "queued" and now_s - t.seen_s <= self.checks.max_age_s]
        if not fresh:
            return None
        return min(fresh, key=lambda t: float(np.linalg.norm(t.T_base_grasp[:3, 3])))

    def send(self, target: Target) -> None:
        target.state = "sent"
        target.attempts += 1

    def finish(self, target_id: int, now_s: float, picked: bool = True, retry: bool = True) -> None:
        """The arm is done with a fruit's pick: picked, or failed (queued again while attempts remain
        and ``retry``; it waits for a pose newer than the failure)."""
        for t in self.targets:
            if t.target_id == target_id and t.state == "sent":
                t.picked = picked
                if picked or not retry or t.attempts >= self.max_attempts:
                    t.state, t.seen_s = "done", now_s
                else:
                    t.state, t.seen_s = "queued", now_s - self.checks.max_age_s - 1.0
