"""Which ArmCommands the arm may run at all: fresh, unique, addressed to this arm, and geometrically sane.

Pure (no bus, no threads; the clock comes in): :meth:`CommandGate.check` says why a command is refused,
before the safety state machine (``safety.ArmSafety``) is asked whether the arm is free. Reasons, each
counted by the service (``pomona_frames_dropped_total{reason}``) and answered ``rejected``:

- ``foreign``: the header's robot/camera, or the key, is not this controller's;
- ``unknown_commander``: no commander life (epoch 0) or one that has not started yet (an epoch ahead of
  our clock): nothing to tell a repeat from a new command by;
- ``stale``: sent more than ``max_command_age_s`` ago (a replay, a command held up on the way);
  ``clock_skew``: sent further in the future than ``max_clock_skew_s`` (the pose consumer's guard);
- ``duplicate``: a ``command_id`` not above the newest taken from its commander life (``epoch``: a
  command put twice), or a life older than every one kept (an earlier life's command);
- ``command_id_jump``: a ``command_id`` more than :data:`MAX_COMMAND_ID_STEP` above its life's newest
  (a commander's ids go up by one): a forged id of 2**62 never makes the real commander's "duplicate".
  The gate keeps the newest id per commander life (at most :data:`MAX_COMMANDER_LIVES`, the one with the
  fewest commands taken forgotten first), so a forged newer epoch does not lock out the real one either;
- ``bad_rotation``: ``T_base_grasp`` is not a rigid transform (never re-normalised);
- ``out_of_workspace``: the target outside the arm's box; ``bad_radius``: no fruit's radius;
  ``bad_speed``: an approach speed that is not positive or above the arm's.
"""

from __future__ import annotations

import math

import numpy as np

from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.config import ArmWorkspace
from services.runtime.freshness import age_verdict
from services.runtime.gripper import ArmSpec, is_rigid_transform

# Every reason check() may give (metric label values: a closed set).
REFUSALS = (
    "foreign",
    "unknown_commander",
    "stale",
    "clock_skew",
    "duplicate",
    "command_id_jump",
    "bad_rotation",
    "out_of_workspace",
    "bad_radius",
    "bad_speed",
)


MAX_COMMAND_ID_STEP = 1000  # ids a commander life may skip (refused commands leave gaps)
MAX_COMMANDER_LIVES = 8  # commander lives (epochs) whose newest id is kept


def command_sent_ns(cmd: m.ArmCommand) -> int:
    """When the commander sent it; a sender without ``sent_ns`` gives the pose's capture stamp, older
    still (the safe side: such a command is refused stale sooner, never later)."""
    return cmd.sent_ns or cmd.header.stamp_ns


class CommandGate:
    def __init__(
        self,
        robot: str,
        camera: str,
        max_age_s: float,
        max_skew_s: float,
        workspace: ArmWorkspace,
        spec: ArmSpec,
    ) -> None:
        self.robot, self.camera = robot, camera
        self.max_age_s, self.max_skew_s = max_age_s, max_skew_s
        self.workspace, self.spec = workspace, spec
        self.newest: tuple[int, int] = (0, 0)  # the (epoch, command_id) last taken
        self.travel_m = np.zeros(3)  # how far the platform carried the box (ArmWorkspace.follow_platform)
        self._lives: dict[int, list[int]] = {}  # epoch -> [newest command_id, commands taken]
        self._floor = 0  # lives at or below this epoch are earlier ones: refused

    def restore(self, newest: tuple[int, int]) -> None:
        """The last life's newest command (the state file): it and every earlier command are duplicates."""
        self.newest = newest
        self._lives = {newest[0]: [newest[1], 1]}
        self._floor = newest[0] - 1

    def _verdict(self, epoch: int, command_id: int) -> str | None:
        life = self._lives.get(epoch)
        if life is None:
            if epoch <= self._floor or (self._lives and epoch < min(self._lives)):
                return "duplicate"
            return "command_id_jump" if command_id > MAX_COMMAND_ID_STEP else None
        if command_id <= life[0]:
            return "duplicate"
        return "command_id_jump" if command_id > life[0] + MAX_COMMAND_ID_STEP else None

    def _take(self, epoch: int, command_id: int) -> None:
        life = self._lives.get(epoch)
        if life is None:
            if len(self._lives) >= MAX_COMMANDER_LIVES:  # forget the life with the fewest commands taken
                gone = min(self._lives, key=lambda e: (self._lives[e][1], e))
                del self._lives[gone]
            life = self._lives[epoch] = [command_id, 0]
        life[0] = command_id
        life[1] += 1
        self.newest = (epoch, command_id)

    def check(self, cmd: m.ArmCommand, key: str, now_ns: int) -> str | None:
        """None: the command may go to the safety state machine (and is now the newest); else why not."""
        h = cmd.header
        if (
            h.robot != self.robot
            or h.camera != self.camera
            or key != keys.ARM_COMMAND.key(self.robot, self.camera)
        ):
            return "foreign"
        if h.epoch <= 0 or h.epoch > now_ns + self.max_skew_s * 1e9:
            return "unknown_commander"
        why = age_verdict((now_ns - command_sent_ns(cmd)) / 1e9, self.max_age_s, self.max_skew_s)
        if why is not None:
            return why
        why = self._verdict(h.epoch, cmd.command_id)
        if why is not None:
            return why
        why = self.check_target(cmd)
        if why is not None:
            return why
        self._take(h.epoch, cmd.command_id)
        return None

    def check_target(self, cmd: m.ArmCommand) -> str | None:
        T = np.asarray(cmd.T_base_grasp, np.float64)
        if not is_rigid_transform(T):
            return "bad_rotation"
        p, ws = T[:3, 3] - self.travel_m, self.workspace
        if np.any(p < np.asarray(ws.min_xyz_m)) or np.any(p > np.asarray(ws.max_xyz_m)):
            return "out_of_workspace"
        if not (math.isfinite(cmd.radius_m) and 0 < cmd.radius_m <= ws.max_radius_m):
            return "bad_radius"
        v = cmd.approach_speed_m_s
        if not (math.isfinite(v) and 0 < v <= self.spec.approach_speed_m_s + 1e-9):
            return "bad_speed"
        return None
