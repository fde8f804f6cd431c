from __future__ import annotations

from dataclasses import dataclass, field

from services.pose_consumer.occupancy import OccupancyConfig
from services.runtime.config import CommonConfig
from services.runtime.gripper import ArmSpec


@dataclass
class WorkspaceConfig:
    """Reachable box in the robot base frame (x forward, y left, z up), metres."""

    min_xyz_m: list[float] = field(default_factory=lambda: [0.2, -0.9, 0.1])
    max_xyz_m: list[float] = field(default_factory=lambda: [1.8, 0.9, 2.0])
    # The box rides on the platform with the arm: shifted by how far the platform has carried the camera
    # from its mounting (each frame's T_base_camera less the default mounting; geometry.platform_travel_m).
    # ``pomona up``'s driving row sets it; a parked camera's travel is 0.
    follow_platform: bool = False


@dataclass
class PoseChecks:
    max_age_s: float = 1.0  # capture-to-decision; older poses describe a scene that may have moved
    # A capture stamp further than this ahead of our clock (a negative age) is a clock step or skew
    # between boxes, not a fresh pose: refused, with pomona_clock_skew_seconds and an alert. NTP keeps
    # boxes within a few ms; PTP within microseconds.
    max_clock_skew_s: float = 0.05
    min_radius_m: float = 0.02  # the paper's failure mode: defective depth gives tiny spheres
    max_radius_m: float = 0.07
    max_angle_rad: float = 0.7853981633974483  # pi/4
    same_fruit_m: float = 0.03  # a new pose this close to a known target is the same fruit
    # How long a picked (or given-up) fruit is remembered: never sent again while the robot works a
    # station (minutes); the base frame is fixed, so positions stay valid.
    remember_s: float = 600.0
    max_attempts: int = 3  # picks of one fruit in all (a failed pick leaves it on the tree)
    # A retry goes out only once the fruit's pick pose has moved this far from every pose that failed
    # (the same estimate misses the same way; a neighbour picked, a new view may change it).
    retry_shift_m: float = 0.01
    # ... except after these: a grasp placed right that did not detach (the stem held) is retried from
    # the same pose. A well-estimated fruit's pose never moves 1 cm, so it would wait on the tree for
    # good (the eval's ``not_sent``).
    retry_same_pose_reasons: list[str] = field(default_factory=lambda: ["detach_failed"])
    # ... and after these the retry may keep its position: the canopy check turns strict for that fruit
    # (occupancy.strict_max_voxels_in), so it goes only along an approach clear of what the camera saw
    # in the corridor that collided, else it waits ``blocked``. Off (empty) by default: on a row of 2
    # the 2 apples retried so collided again, 3 more collisions and no pick (docs/harvest.md); a
    # collided fruit waits for a 1 cm shift.
    strict_after_reasons: list[str] = field(default_factory=list)
    # A picked fruit's neighbours within this (grasp positions; touching apples of up to 5 cm radius)
    # need views captured after the pick: the cluster changed.
    neighbour_m: float = 0.15
    # The pick pose is the median of a fruit's last ``pose_window`` poses; a fruit is picked once seen in
    # ``min_views`` frames whose positions lie within ``max_spread_m`` (median) of it.
    pose_window: int = 8
    min_views: int = 3
    max_spread_m: float = 0.01
    # The crop's smallest fruit less a margin (the simulated orchard's apples are 3-5 cm): a fruit whose
    # median fitted radius is smaller is a fit to a small visible patch, or no apple, and is not picked.
    min_pick_radius_m: float = 0.028
    # A grasp position further than this share of the radius from the fitted centre (outside the
    # sphere) has points of something in front of the fruit in it: the visible cap's centre of the
    # sphere (this share of the radius from the centre, towards the camera) replaces it. Grasp
    # estimation's support check (the mean of the sphere's inliers) puts a small visible patch's
    # position near the surface, 0.9-1.0 r from the centre: that one is right and stays.
    inside_fraction: float = 1.05
    cap_depth_fraction: float = 0.66
    # The gripper's path (the robot's gripper, PoseConsumerConfig.arm): an open gripper of the fruit's
    # radius + finger_clearance_m, from standoff_m in front of the fruit to its centre plane, that
    # would push a known neighbour by more than max_push_m is blocked: that fruit waits while another is
    # ready (its neighbour may be picked first). Below the arm's 15 mm (the fitted centres and
    # radii are a few mm off), above the 10 mm a touching neighbour beside the fruit reaches in. 0: no check.
    max_push_m: float = 0.012
    # A blocked approach may tilt this far (degrees) about the grasp position to clear the neighbour: the
    # arm tolerates 20 degrees from the true approach, the estimate is a few off.
    max_tilt_deg: float = 12.0
    # Known neighbours count this much larger in the clearance check: their fitted centres and radii are
    # a few mm off, and the arm's collisions on a row are 15-35 mm pushes into tracked fruit (docs/harvest.md).
    neighbour_margin_m: float = 0.0
    # Besides the tracker's fruit, the clearance check counts every fitted sphere of this many recent
    # frames that the tracker gave no fruit id (3 s at 3 Hz; 0: tracked fruit only, as before).
    untracked_fit_frames: int = 9
    # A fruit blocked by another queued fruit waits for that one at most this long with nothing else
    # ready (two fruits may block each other).
    blocked_hold_s: float = 2.0
    # A blocked approach is never sent: the fruit waits (counted ``blocked``) for its way to clear. True:
    # the earlier rule, which sent it once nothing clear was ready (and let the arm collide).
    send_blocked: bool = False
    # Failures not worth a retry: the arm found nothing at the pose (the estimate is off the fruit).
    no_retry_reasons: list[str] = field(default_factory=lambda: ["no_fruit"])
    # Refusals of an arm that did not move (disarmed until the operator re-arms, busy with a pick): not an
    # attempt. The fruit is queued again as it was, and no command is sent for refused_backoff_s: a
    # disarmed arm would otherwise be handed, and refuse, every ready fruit in turn.
    refusals_not_attempts: list[str] = field(default_factory=lambda: ["disarmed", "busy"])
    refused_backoff_s: float = 2.0


@dataclass
class TrackingConfig:
    """Fruit tracking in the base frame (services.pose_consumer.tracking)."""

    # Never associate a fit this far from a fruit's centre; below it the Kalman state's Mahalanobis gate
    # decides (about 2.5 cm for a good fit, wider for a fit whose radius is off).
    gate_m: float = 0.08
    # Processed frames a fruit may go unseen (occlusion, a missed detection) before its track ends: the
    # base frame is fixed and fruit do not move, so a long memory costs nothing and avoids new ids.
    max_missed: int = 60
    confirm_hits: int = 2  # frames a fruit must be seen in to get a fruit id (to be picked)
    # Frames a fruit must be seen in to be counted (the yield, from every view: tracking.py).
    count_hits: int = 2
    min_radius_m: float = 0.015  # spheres outside these bounds are not fruit (not tracked, not counted)
    max_radius_m: float = 0.08


@dataclass
class PoseConsumerConfig:
    common: CommonConfig = field(default_factory=CommonConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    checks: PoseChecks = field(default_factory=PoseChecks)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    # Fruit waiting to be picked at once: a real tree's face shows 30-100 apples, a dense cluster's
    # blocked ones wait beside the free ones (32 filled with blocked fruit and refused the rest as
    # queue_full on the row's orchard trees).
    max_queue: int = 128
    # The canopy in front of the arm, from the obstacle points that come with the grasps (occupancy.py).
    occupancy: OccupancyConfig = field(default_factory=OccupancyConfig)
    # The robot's arm and gripper (services.runtime.gripper.ArmSpec; the arm controller's ``spec`` is the
    # same description): the clearance check's gripper, the approach speed commands ask for.
    arm: ArmSpec = field(default_factory=ArmSpec)
    # A command the arm has not accepted within this is given up (a lost command, a dead arm) ...
    accept_timeout_s: float = 5.0
    # ... and an accepted one once the arm's own estimate of the pick (ArmStatus.duration_s of
    # "accepted") plus this margin has passed. An arm that sends no estimate: command_timeout_s.
    command_margin_s: float = 10.0
    command_timeout_s: float = 15.0
    lost_after_s: float = 3.0
    budget_warn_every_s: float = 5.0  # at most one budget warning per this interval in the log
    heartbeat_s: float = 0.5  # ArmHeartbeat period: the arm's deadman (arm_controller deadman_s) needs it
