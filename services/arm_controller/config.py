from __future__ import annotations

from dataclasses import dataclass, field

from services.runtime.config import CommonConfig
from services.runtime.gripper import ArmSpec


@dataclass
class ArmWorkspace:
    """Where the arm may be sent (robot base frame, metres): a command outside is refused
    ``out_of_workspace`` (the pose consumer's workspace check is the same box; this one is the arm's own)."""

    min_xyz_m: list[float] = field(default_factory=lambda: [0.2, -0.9, 0.1])
    max_xyz_m: list[float] = field(default_factory=lambda: [1.8, 0.9, 2.0])
    max_radius_m: float = 0.1  # a fruit radius beyond this (or <= 0) is no fruit: refused ``bad_radius``
    # The simulated arm rides on the platform of the synthetic row: its box and its home move by the
    # platform's travel, learnt from the synthetic camera's truth (its T_base_camera; geometry.
    # platform_travel_m). ``pomona up``'s driving row sets it. A real arm's commands come in its own
    # base frame: refused with ``arm = "ur"``.
    follow_platform: bool = False


@dataclass
class SimArmConfig:
    """The simulated arm: the pick's timing and gripper are the robot's (``ArmControllerConfig.spec``,
    services.runtime.gripper.ArmSpec: the shipped UR's); ``time_scale`` < 1 only sleeps less (the
    reported durations stay the robot's)."""

    # The failure model (judged against the synthetic world's truth; without it only the draw below):
    # - a pose off the fruit: max_position_error_m, max_approach_error_deg, match_m below;
    # - collision (the cause the paper names for its failed UR5 grasps, worst in dense clutter: the
    #   gripper hits a fruit side by side and shifts the target): the open gripper (fruit radius +
    #   finger_clearance_m) swept from the stand-off to the fruit's centre plane reaches more than
    #   max_push_m into a neighbour still on the tree. A touching neighbour beside the fruit reaches in
    #   by the clearance and is brushed aside; one in front of it, on the approach, is hit. 0: off;
    # - detach_failed: a well-placed, collision-free grasp that still does not detach (stem, spur, a
    #   slipping grip), drawn with probability 1 - success_rate. Neither the paper nor our sim measures
    #   it: 0.03 is an assumption, a floor for what the sim does not model (field trials on unthinned
    #   trees report much more: Hohimer et al. 2019, 67 % detached of attempted apples).
    success_rate: float = 0.97
    max_push_m: float = 0.015
    time_scale: float = 1.0  # < 1 runs faster than real time (tests)
    seed: int = 0
    # Judged against the synthetic camera's truth (sim/truth) when it is on the bus:
    max_position_error_m: float = 0.015  # grasp position vs the true visible-surface centre
    max_approach_error_deg: float = 20.0  # approach direction vs the true one
    match_m: float = 0.03  # the target is the apple whose surface is this near the grasp position


@dataclass
class URArmConfig:
    host: str = "192.168.1.10"
    gripper_output: int = 0  # standard digital output driving the end effector
    drop_pose: list[float] = field(default_factory=lambda: [0.3, -0.3, 0.6, 0.0, 3.14159, 0.0])
    stop_decel_m_s2: float = 2.0  # braking of a stop request (stopL); a deadman is a protective stop
    recover_timeout_s: float = 5.0  # on re-arm: wait this long for the unlock and the control script
    # The robot-side watchdog (ur-rtde RTDEControlInterface.setWatchdog): the robot stops its control
    # script when no kick came for 1 / watchdog_hz s, so a controller that died (kill -9, OOM, a hung
    # loop) cannot leave the arm moving. 0: off.
    watchdog_hz: float = 2.0


@dataclass
class ArmControllerConfig:
    common: CommonConfig = field(default_factory=CommonConfig)
    arm: str = "sim"  # sim | ur
    sim: SimArmConfig = field(default_factory=SimArmConfig)
    ur: URArmConfig = field(default_factory=URArmConfig)
    # Deadman: while a pick is moving, a valid ArmCommand or ArmHeartbeat from the pose consumer must come
    # at least this often; else the arm stops and rejects commands ("disarmed") until the operator's
    # re-arm (``pomona arm rearm``, its own key) and the arm's recovery. 0: off. See safety.py.
    deadman_s: float = 2.0
    # A command older than this (its ``sent_ns`` against our clock) is refused ``stale``: the scene may
    # have moved, and a replayed or delayed command is never run. One stamped further ahead of our clock
    # than ``max_clock_skew_s`` is refused ``clock_skew`` (the pose consumer's guard, same figure).
    max_command_age_s: float = 0.5
    max_clock_skew_s: float = 0.05
    workspace: ArmWorkspace = field(default_factory=ArmWorkspace)
    # The robot: gripper geometry and pick timing (shared with the pose consumer's clearance check).
    spec: ArmSpec = field(default_factory=ArmSpec)
    # Where the safety state survives a crash (systemd StateDirectory): a controller that died mid-pick,
    # or disarmed, starts disarmed and says why. "": not kept (tests, a laptop demo).
    state_dir: str = ""

    def __post_init__(self) -> None:
        if self.arm == "ur" and self.workspace.follow_platform:
            raise ValueError(
                "workspace.follow_platform is for the simulated arm on the synthetic row: a UR takes "
                "commands in its own base frame"
            )
