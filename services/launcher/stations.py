"""``pomona up``'s figures per platform station (issue 40): frames, grasps per frame, capture-to-pose
latency, picks, and the time the arm stood idle while fruit hung in reach; and the camera's CPU share.

The station of a frame comes from the synthetic camera's truth (``SimTruth.station``, published right
after its frame); a camera without truth has no stations. "In reach": a valid grasp inside the pose
consumer's default workspace box, moved with the platform (``geometry.platform_travel_m``). The arm is
idle from one processed frame to the next when no command is in flight; a gap of more than ``MAX_GAP_S``
between frames counts as that much (the camera was quiet, not the arm).
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from proto.v1 import messages as m
from services.pose_consumer.config import WorkspaceConfig
from services.runtime.geometry import platform_travel_m

MAX_GAP_S = 1.0
MAX_STATIONS = 1000  # a row's stations kept (oldest forgotten): a long run does not grow
E2E_WINDOW = 5000  # latencies kept per station for its percentiles
FRAME_STATIONS = 512  # recent frame id -> station, to place each frame's poses


@dataclass
class StationTally:
    station: int
    frames: int = 0
    grasps: int = 0
    e2e_s: deque = field(default_factory=lambda: deque(maxlen=E2E_WINDOW))
    picks_ok: int = 0
    picks_failed: int = 0
    idle_in_reach_s: float = 0.0

    def as_dict(self) -> dict:
        e = np.asarray(self.e2e_s, np.float64)
        return {
            "station": self.station,
            "frames": self.frames,
            "grasps_per_frame": round(self.grasps / self.frames, 2) if self.frames else 0.0,
            "e2e_p50_s": round(float(np.percentile(e, 50)), 4) if len(e) else None,
            "e2e_p99_s": round(float(np.percentile(e, 99)), 4) if len(e) else None,
            "picks_ok": self.picks_ok,
            "picks_failed": self.picks_failed,
            "idle_in_reach_s": round(self.idle_in_reach_s, 1),
        }


DEFAULT_BOX = WorkspaceConfig()


def in_reach(msg: m.GraspPoses, box: WorkspaceConfig = DEFAULT_BOX) -> bool:
    """Whether any valid grasp of the frame lies in the arm's box, moved with the platform."""
    travel = platform_travel_m(msg.T_base_camera) if msg.T_base_camera is not None else np.zeros(3)
    lo, hi = np.asarray(box.min_xyz_m) + travel, np.asarray(box.max_xyz_m) + travel
    for g in msg.grasps:
        if g.valid and g.T_base_grasp is not None:
            p = np.asarray(g.T_base_grasp)[:3, 3]
            if np.all(p >= lo) and np.all(p <= hi):
                return True
    return False


class Stations:
    """Fed by the Observer's subscriptions (any thread); ``summary()`` gives the per-station list."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._of_frame: OrderedDict[tuple[int, int], int] = OrderedDict()  # (epoch, frame id) -> station
        self._tallies: OrderedDict[int, StationTally] = OrderedDict()
        self._current: int | None = None
        self._in_flight: set[tuple[int, int]] = set()  # (epoch, command id) sent, not yet ended
        self._last_frame_s: float | None = None
        self._last_in_reach = False

    def _tally(self, station: int) -> StationTally:
        if station not in self._tallies:
            self._tallies[station] = StationTally(station)
            while len(self._tallies) > MAX_STATIONS:
                self._tallies.popitem(last=False)
        return self._tallies[station]

    def on_truth(self, truth: m.SimTruth) -> None:
        with self._lock:
            self._of_frame[(truth.header.epoch, truth.header.frame_id)] = int(truth.station)
            while len(self._of_frame) > FRAME_STATIONS:
                self._of_frame.popitem(last=False)

    def on_poses(self, msg: m.GraspPoses, e2e_s: float, now_s: float) -> None:
        with self._lock:
            station = self._of_frame.get((msg.header.epoch, msg.header.frame_id))
            if station is None:
                return
            if station != self._current:
                self._current, self._last_frame_s = station, None
            t = self._tally(station)
            t.frames += 1
            t.grasps += sum(g.valid for g in msg.grasps)
            t.e2e_s.append(e2e_s)
            if self._last_frame_s is not None and self._last_in_reach and not self._in_flight:
                t.idle_in_reach_s += min(now_s - self._last_frame_s, MAX_GAP_S)
            self._last_frame_s, self._last_in_reach = now_s, in_reach(msg)

    def on_command(self, cmd: m.ArmCommand) -> None:
        with self._lock:
            self._in_flight.add((cmd.header.epoch, cmd.command_id))

    def on_status(self, status: m.ArmStatus) -> None:
        if status.state not in m.ARM_TERMINAL_STATES:
            return
        with self._lock:
            self._in_flight.discard((status.header.epoch, status.command_id))
            if self._current is not None:
                t = self._tally(self._current)
                t.picks_ok += status.state == "succeeded"
                t.picks_failed += status.state == "failed"

    def summary(self) -> list[dict]:
        with self._lock:
            return [t.as_dict() for t in self._tallies.values()]


def cpu_share(pid: int) -> float | None:
    """A process's CPU seconds per wall second of its life so far (None: gone or unreadable)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open("/proc/uptime") as f:
            uptime_s = float(f.read().split()[0])
    except (OSError, IndexError, ValueError):
        return None
    tick = os.sysconf("SC_CLK_TCK")
    cpu_s = (int(fields[11]) + int(fields[12])) / tick  # utime + stime
    alive_s = uptime_s - int(fields[19]) / tick  # starttime
    return round(cpu_s / alive_s, 3) if alive_s > 0 else None
