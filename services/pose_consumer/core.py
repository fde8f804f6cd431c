"""Pure logic of the pose consumer: validate a grasp, remember fruits, choose the next target."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from proto.v1 import messages as m
from services.pose_consumer.config import PoseChecks, WorkspaceConfig
from services.pose_consumer.occupancy import OccupancyMap, corridor_points_in
from services.runtime.freshness import age_verdict
from services.runtime.gripper import ArmSpec, gripper_intrusion_m

log = logging.getLogger(__name__)


def check_grasp(
    grasp: m.Grasp,
    T_base_grasp: np.ndarray,
    age_s: float,
    checks: PoseChecks,
    workspace: WorkspaceConfig,
    travel_m: np.ndarray | None = None,
) -> str | None:
    """None if the pose may be executed, else the low-cardinality reason it may not. ``travel_m``: how far
    the platform carried the arm's workspace box (``WorkspaceConfig.follow_platform``)."""
    if not grasp.valid:
        return "flagged_invalid"
    if not (np.isfinite(T_base_grasp).all() and math.isfinite(grasp.radius_m)):
        return "non_finite"
    why = age_verdict(age_s, checks.max_age_s, checks.max_clock_skew_s)  # stale, clock_skew
    if why is not None:
        return why
    if not checks.min_radius_m <= grasp.radius_m <= checks.max_radius_m:
        return "radius_out_of_range"
    if abs(grasp.theta_rad) > checks.max_angle_rad + 1e-9 or abs(grasp.phi_rad) > checks.max_angle_rad + 1e-9:
        return "angle_out_of_range"
    p = T_base_grasp[:3, 3] - (0.0 if travel_m is None else travel_m)
    if np.any(p < np.asarray(workspace.min_xyz_m)) or np.any(p > np.asarray(workspace.max_xyz_m)):
        return "outside_workspace"
    return None


def view_pose(grasp: m.Grasp, T_base_grasp: np.ndarray, checks: PoseChecks) -> tuple[np.ndarray, bool]:
    """One frame's pick pose of a fruit, base frame -> (4x4, True when its position was replaced).

    The grasp position is the cloud's mean, the centre of the visible part, so it lies inside the
    fitted sphere (about 2/3 of the radius from the centre for a whole cap, nearer the surface for a
    small patch). A mean further out than ``inside_fraction`` of the radius was pulled towards the
    camera by points in front of the fruit (a leaf or a neighbour inside the mask): that position is
    replaced by the centre of the visible cap of the frame's fitted sphere (``cap_depth_fraction`` of the
    radius from the centre, towards the camera), which the robust sphere fit gets right.
    """
    T = np.asarray(T_base_grasp, np.float64)
    r = float(grasp.radius_m)
    T_cg = np.asarray(grasp.T_camera_grasp, np.float64)
    if not (r > 0 and np.isfinite(T).all() and np.isfinite(T_cg).all()):
        return T, False
    T_base_camera = T @ np.linalg.inv(T_cg)
    c = T_base_camera[:3, :3] @ np.asarray(grasp.centre_m, np.float64) + T_base_camera[:3, 3]
    p = T[:3, 3]
    if np.linalg.norm(p - c) <= checks.inside_fraction * r:
        return T, False
    u = c - T_base_camera[:3, 3]
    u = u / max(float(np.linalg.norm(u)), 1e-9)
    out = T.copy()
    out[:3, 3] = c - checks.cap_depth_fraction * r * u
    return out, True


def base_centre(grasp: m.Grasp, T_base_grasp: np.ndarray) -> np.ndarray | None:
    """The grasp's fitted sphere centre in the base frame (None when the poses are not finite)."""
    T = np.asarray(T_base_grasp, np.float64)
    T_cg = np.asarray(grasp.T_camera_grasp, np.float64)
    if not (np.isfinite(T).all() and np.isfinite(T_cg).all()):
        return None
    T_base_camera = T @ np.linalg.inv(T_cg)
    return T_base_camera[:3, :3] @ np.asarray(grasp.centre_m, np.float64) + T_base_camera[:3, 3]


def _tilts(max_tilt_deg: float, steps: int = 2, azimuths: int = 8) -> list[np.ndarray]:
    """Rotations (3, 3) of the gripper frame about axes normal to its x axis (in its own frame): no tilt
    first, then ``steps`` tilts up to ``max_tilt_deg`` in each of ``azimuths`` directions."""
    import cv2

    out = [np.eye(3)]
    for k in range(1, steps + 1):
        angle = np.deg2rad(max_tilt_deg) * k / steps
        for j in range(azimuths):
            phi = 2 * np.pi * j / azimuths
            axis = np.array([0.0, np.cos(phi), np.sin(phi)])
            out.append(cv2.Rodrigues(axis * angle)[0])
    return out


def clear_approach(
    T_base_grasp: np.ndarray,
    centre_m: np.ndarray,
    radius_m: float,
    centres_m: np.ndarray,
    radii_m: np.ndarray,
    checks: PoseChecks,
    spec: ArmSpec | None = None,
    points_m: np.ndarray | None = None,
    max_points_in: int = 0,
    points_push_m: float | None = None,
) -> tuple[np.ndarray, float]:
    """The approach to a fruit that clears its neighbours best -> (pose, deepest intrusion in m).

    The grasp position stays; the approach may tilt up to ``max_tilt_deg`` from the estimate (inside
    the arm's tolerance of the true approach), the smallest tilt that clears ``max_push_m`` winning,
    else the one with the least intrusion (``gripper_intrusion_m`` of the robot's gripper, ``spec``).
    ``points_m``: occupied voxels of the canopy (``occupancy.OccupancyMap.near``); an approach with
    more than ``max_points_in`` of them deeper than ``points_push_m`` (default ``max_push_m``) inside
    its path is blocked too (reported as intrusion inf)."""
    spec = spec or ArmSpec()
    T0 = np.asarray(T_base_grasp, np.float64)
    best, best_key = T0, (np.inf, np.inf)
    for Rt in _tilts(checks.max_tilt_deg) if checks.max_tilt_deg > 0 else [np.eye(3)]:
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ Rt
        depth = float(
            gripper_intrusion_m(T, centre_m, radius_m, centres_m, radii_m, spec).max(initial=-np.inf)
        )
        n_in = 0
        if points_m is not None and len(points_m):
            push = checks.max_push_m if points_push_m is None else points_push_m
            n_in = corridor_points_in(T, centre_m, radius_m, points_m, spec, push)
        if depth <= checks.max_push_m and n_in <= max_points_in:
            return T, depth
        key = (max(n_in - max_points_in, 0), depth)
        if key < best_key:
            best, best_key = T, key
    return best, (np.inf if best_key[0] > 0 else best_key[1])


@dataclass
class Target:
    target_id: int  # the tracker's fruit id (sent as ArmCommand.target_id)
    T_base_grasp: np.ndarray  # (4, 4) the pick pose: from the recent views (``views``), see ``TargetBook``
    radius_m: float
    seen_s: float  # monotonic time of the latest pose of this fruit
    stamp_ns: int  # capture time of the latest pose
    state: str = "queued"  # queued | sent | done
    attempts: int = 0  # picks sent for this fruit
    picked: bool = False
    blocked: bool = False  # every approach runs into something the camera sees (last time it was asked)
    views: list[tuple[np.ndarray, float]] = field(default_factory=list)  # recent (T_base_grasp, radius)
    spread_m: float = 0.0  # median distance of the views' positions to the pick position
    failed_at: list[np.ndarray] = field(default_factory=list)  # pick positions that failed
    valid_after_ns: int = 0  # views captured earlier do not count (a neighbour was picked since)
    centres: list[np.ndarray] = field(default_factory=list)  # recent sphere centres, base frame
    centre_m: np.ndarray | None = None  # their per-axis median (None: no view gave one)
    T_estimate: np.ndarray | None = None  # the views' pose; T_base_grasp may tilt it to clear neighbours
    strict_canopy: bool = False  # a pick collided: the canopy check is strict for it (see blocked_level)

    def add_view(
        self, T_base_grasp: np.ndarray, radius_m: float, window: int, centre_m: np.ndarray | None = None
    ) -> None:
        """Remember one more frame's pose; the pick pose becomes the views' per-axis median position,
        with the orientation of the view nearest it (a fit that jumps in one frame moves it little)."""
        if centre_m is not None and np.isfinite(centre_m).all():
            self.centres = [*self.centres, np.asarray(centre_m, np.float64)][-window:]
            self.centre_m = np.median(np.stack(self.centres), axis=0)
        self.views = [*self.views, (np.asarray(T_base_grasp, np.float64), float(radius_m))][-window:]
        P = np.stack([T[:3, 3] for T, _ in self.views])
        med = np.median(P, axis=0)
        d = np.linalg.norm(P - med, axis=1)
        T = self.views[int(np.argmin(d))][0].copy()
        T[:3, 3] = med
        self.T_base_grasp = T
        self.T_estimate = T.copy()  # before ``clear_approach`` tilts it
        self.radius_m = float(np.median([r for _, r in self.views]))
        self.spread_m = float(np.median(d))

    def steady(
        self, min_views: int, max_spread_m: float, min_radius_m: float = 0.0, retry_shift_m: float = 0.0
    ) -> bool:
        """Seen in enough frames, with fits that agree and the size of a fruit: a half-visible fruit
        whose fitted centre jumps from frame to frame, or whose sphere comes out smaller than any fruit
        of the crop (a fit to a small patch), waits (it may come into view, or the views settle). After
        a failed pick, the new pose must lie ``retry_shift_m`` from every pose that failed."""
        p = self.T_base_grasp[:3, 3]
        return (
            len(self.views) >= min_views
            and self.spread_m <= max_spread_m
            and self.radius_m >= min_radius_m
            and all(np.linalg.norm(p - q) >= retry_shift_m for q in self.failed_at)
        )


class TargetBook:
    """Fruits known to the arm side, by fruit id. A pose of a fruit that is in flight or picked is a
    duplicate and is never sent again, whatever its id: a pose within ``same_fruit_m`` of such a fruit
    is that fruit too. A failed pick leaves the fruit on the tree: it is queued again, up to
    ``max_attempts`` picks in all."""

    def __init__(
        self,
        checks: PoseChecks,
        max_queue: int,
        max_attempts: int = 3,
        spec: ArmSpec | None = None,
        occupancy: OccupancyMap | None = None,
    ) -> None:
        self.checks = checks
        self.occupancy = occupancy  # the canopy as the camera saw it (None: tracked fruit only)
        self.blocked_skips = 0  # fruit found blocked (counted once each time it becomes blocked)
        self.spec = spec or ArmSpec()  # the robot's gripper (services.runtime.gripper)
        self.max_queue = max_queue
        self.max_attempts = max_attempts
        self.targets: list[Target] = []
        # The targets' pick positions and fruit ids, row for row with ``targets``: a pose is matched to
        # the book in one numpy pass (a dense tree holds a hundred targets, a frame fifty poses).
        self._positions = np.zeros((0, 3))
        self._ids = np.zeros(0, np.int64)
        self._forgot_at: float | None = None
        self.replaced_positions = 0  # views whose cloud-mean position was replaced (diagnostics)
        self._hold_since: float | None = None  # since when only fruit blocked by a queued one are ready

    def offer(
        self,
        fruit_id: int,
        T_base_grasp: np.ndarray,
        radius_m: float,
        now_s: float,
        stamp_ns: int,
        grasp: m.Grasp | None = None,
    ) -> str | None:
        """Add or refresh a fruit; returns a rejection reason (``duplicate``, ``queue_full``) or None.
        With the ``grasp`` its pose came from, a position the fruit's own sphere contradicts is
        replaced (``view_pose``)."""
        self.forget(now_s)
        centre = None
        if grasp is not None:
            centre = base_centre(grasp, T_base_grasp)
            T_base_grasp, replaced = view_pose(grasp, T_base_grasp, self.checks)
            self.replaced_positions += replaced
        p = T_base_grasp[:3, 3]
        d2 = np.sum((self._positions - p) ** 2, axis=1)
        rows = [*np.flatnonzero(self._ids == fruit_id), *np.flatnonzero(d2 <= self.checks.same_fruit_m**2)]
        if any(self.targets[i].state != "queued" for i in rows):
            return "duplicate"
        for i in rows:
            t = self.targets[i]
            if stamp_ns < t.valid_after_ns:
                return "before_neighbour_pick"  # captured before a neighbour left the tree
            t.add_view(T_base_grasp, radius_m, self.checks.pose_window, centre)
            t.seen_s, t.stamp_ns = now_s, stamp_ns
            self._positions[i] = t.T_base_grasp[:3, 3]
            return None
        if sum(t.state == "queued" for t in self.targets) >= self.max_queue:
            return "queue_full"
        t = Target(fruit_id, T_base_grasp, radius_m, now_s, stamp_ns)
        t.add_view(T_base_grasp, radius_m, self.checks.pose_window, centre)
        self.targets.append(t)
        self._positions = np.vstack([self._positions, t.T_base_grasp[:3, 3]])
        self._ids = np.append(self._ids, fruit_id)
        return None

    def _reindex(self) -> None:
        self._positions = np.reshape([t.T_base_grasp[:3, 3] for t in self.targets], (-1, 3))
        self._ids = np.array([t.target_id for t in self.targets], np.int64)

    def forget(self, now_s: float) -> None:
        """Drop what is no longer remembered (once per instant: every pose of a frame shares it)."""
        if now_s == self._forgot_at:
            return
        self._forgot_at = now_s
        before = len(self.targets)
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
        if len(self.targets) != before:
            self._reindex()

    def next_target(
        self, now_s: float, obstacles: tuple[np.ndarray, np.ndarray] | None = None
    ) -> Target | None:
        """The nearest queued fruit to the base origin whose latest pose is still fresh and whose views
        agree (``Target.steady``), among those the gripper can reach without hitting a neighbour or the
        canopy (``blocked_level``). A cluster is picked from the outside in: a fruit blocked by another
        queued fruit waits for it. A blocked fruit is never sent (``checks.send_blocked`` False): it is
        counted (``blocked_skips``, ``Target.blocked``) and waits for its way to clear (a neighbour
        picked, a view that moves it). With ``send_blocked`` the old rule: one blocked by a queued fruit
        goes after ``blocked_hold_s`` with nothing else ready, one blocked by anything else when nothing
        clear is ready. ``obstacles``: (centres (K, 3), radii (K,)) of other fruit known on the tree (the
        tracker's), besides the book's own."""
        c = self.checks
        fresh = [
            t
            for t in self.targets
            if t.state == "queued"
            and now_s - t.seen_s <= c.max_age_s
            and t.steady(c.min_views, c.max_spread_m, c.min_pick_radius_m, c.retry_shift_m)
        ]
        if not fresh:
            return None
        known = self.obstacles(obstacles)  # once for every candidate: the same tree for all of them
        fresh.sort(key=lambda t: float(np.linalg.norm(t.T_base_grasp[:3, 3])))
        levels = []
        for i, t in enumerate(fresh):
            level = self.blocked_level(t, obstacles, known)
            self.blocked_skips += level > 0 and not t.blocked
            t.blocked = level > 0
            levels.append((level, i, t))
            if level == 0 and not c.send_blocked:
                break  # the nearest clear one: the farther ones need no approach checked (issue 40)
        best = min(levels)
        if best[0] > 0 and not c.send_blocked:
            return None
        if best[0] == 2:
            if self._hold_since is None:
                self._hold_since = now_s
            if now_s - self._hold_since < c.blocked_hold_s:
                return None
        self._hold_since = None
        return best[2]

    def obstacles(
        self, extra: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fruit on the tree as far as the book knows: its targets not picked, plus ``extra`` (centres,
        radii) not within ``same_fruit_m`` of a picked one -> (centres (K, 3), radii (K,), whether each
        is a queued target (K,) bool)."""
        keep = [t for t in self.targets if not t.picked and t.centre_m is not None]
        C = [t.centre_m for t in keep]
        R = [t.radius_m for t in keep]
        Q = [t.state == "queued" for t in keep]
        if extra is not None and len(extra[0]):
            picked = [t.centre_m for t in self.targets if t.picked and t.centre_m is not None]
            for q, r in zip(np.asarray(extra[0], np.float64), np.asarray(extra[1], np.float64)):
                if all(np.linalg.norm(q - p) > self.checks.same_fruit_m for p in picked):
                    C.append(q)
                    R.append(float(r))
                    Q.append(False)
        return np.reshape(np.asarray(C, np.float64), (-1, 3)), np.asarray(R, np.float64), np.asarray(Q, bool)

    def blocked(self, t: Target, extra: tuple[np.ndarray, np.ndarray] | None = None) -> bool:
        """Whether every approach ``clear_approach`` may take to ``t`` runs into a neighbour (the
        simulated arm's ``collision``: ``gripper_intrusion_m`` beyond ``max_push_m``)."""
        return self.blocked_level(t, extra) > 0

    def blocked_level(
        self,
        t: Target,
        extra: tuple[np.ndarray, np.ndarray] | None = None,
        known: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> int:
        """0: the gripper reaches ``t`` clear of its neighbours and of the canopy's occupied voxels
        (``clear_approach``'s pose becomes ``t.T_base_grasp``); 1: blocked by a fruit the book will not
        pick, or by the canopy; 2: blocked by a queued fruit only (pick that first). ``known``: what
        ``obstacles(extra)`` gives, when the caller already has it."""
        c = self.checks
        if c.max_push_m <= 0 or t.centre_m is None:
            return 0
        C, R, Q = known if known is not None else self.obstacles(extra)
        others = np.linalg.norm(C - t.centre_m, axis=1) > 0.5 * t.radius_m  # not the fruit itself
        pts = None
        if self.occupancy is not None and self.occupancy.cfg.enabled:
            reach = 2 * t.radius_m + self.spec.standoff_m + self.spec.finger_clearance_m
            pts = self.occupancy.near(t.centre_m, t.radius_m, reach)
        if not others.any() and (pts is None or not len(pts)):
            return 0
        occ = self.occupancy.cfg if self.occupancy is not None else None
        max_in = occ.max_voxels_in if occ is not None else 0
        # A voxel's centre is up to half a voxel from the surface it stands for: that much more push.
        push = c.max_push_m + (occ.voxel_m / 2 if occ is not None else 0.0)
        if occ is not None and t.strict_canopy:
            max_in, push = occ.strict_max_voxels_in, c.max_push_m
        T0 = t.T_estimate if t.T_estimate is not None else t.T_base_grasp
        R = R + c.neighbour_margin_m  # the neighbours' fits are a few mm off
        T, depth = clear_approach(
            T0, t.centre_m, t.radius_m, C[others], R[others], c, self.spec, pts, max_in, push
        )
        t.T_base_grasp = T
        if depth <= c.max_push_m:
            return 0
        if pts is not None and corridor_points_in(T, t.centre_m, t.radius_m, pts, self.spec, push) > max_in:
            return 1
        hit = gripper_intrusion_m(T, t.centre_m, t.radius_m, C[others], R[others], self.spec) > c.max_push_m
        return 2 if Q[others][hit].any() else 1

    def send(self, target: Target) -> None:
        target.state = "sent"
        target.attempts += 1
        log.info(
            "pick fruit %d (attempt %d): %d views, spread %.1f mm, radius %.1f mm, at %s",
            target.target_id,
            target.attempts,
            len(target.views),
            1000 * target.spread_m,
            1000 * target.radius_m,
            np.round(target.T_base_grasp[:3, 3], 3).tolist(),
        )

    def refused(self, target_id: int) -> None:
        """The arm refused a fruit's command without moving (``PoseChecks.refusals_not_attempts``): not an
        attempt, and nothing learned about its pose. It is queued again with its views."""
        for t in self.targets:
            if t.target_id == target_id and t.state == "sent":
                t.state, t.attempts = "queued", max(t.attempts - 1, 0)

    def finish(
        self,
        target_id: int,
        now_s: float,
        picked: bool = True,
        retry: bool = True,
        stamp_ns: int = 0,
        reason: str = "",
    ) -> None:
        """The arm is done with a fruit's pick: picked, or failed (queued again while attempts remain
        and ``retry``; it waits for a pose newer than the failure, one that moved ``retry_shift_m`` unless
        the arm's ``reason`` is one of ``checks.retry_same_pose_reasons``, or of
        ``checks.strict_after_reasons``: then the canopy check turns strict for the fruit).

        A picked fruit leaves a gap: its neighbours (within ``neighbour_m``) were seen with it in their
        clouds, or behind it. Their views are dropped, and only views captured after ``stamp_ns`` (the
        arm's report, wall-clock ns) count for them from now on."""
        for t in self.targets:
            if t.target_id == target_id and t.state == "sent":
                if picked and stamp_ns:
                    p = t.T_base_grasp[:3, 3]
                    for n in self.targets:
                        if (
                            n is not t
                            and n.state == "queued"
                            and np.linalg.norm(n.T_base_grasp[:3, 3] - p) <= self.checks.neighbour_m
                        ):
                            n.views, n.valid_after_ns = [], max(n.valid_after_ns, stamp_ns)
                t.picked = picked
                if picked and self.occupancy is not None and t.centre_m is not None:
                    self.occupancy.clear_sphere(t.centre_m, t.radius_m)  # it left the tree
                if picked or not retry or t.attempts >= self.max_attempts:
                    t.state, t.seen_s = "done", now_s
                else:
                    # Retried from new views only: the ones that led to this failure are forgotten, and
                    # the new pick pose must differ from every failed one (the same estimate fails again).
                    if (
                        reason in self.checks.strict_after_reasons
                        and self.occupancy is not None
                        and self.occupancy.cfg.enabled
                    ):
                        t.strict_canopy = True
                    elif reason not in self.checks.retry_same_pose_reasons:
                        t.failed_at.append(t.T_base_grasp[:3, 3].copy())
                    t.state, t.seen_s, t.views = "queued", now_s - self.checks.max_age_s - 1.0, []
