"""What ``pomona eval harvest`` hears on the bus about one station: the log, its listener, the
definitions every figure is scored by (see ``eval_harvest``'s docstring)."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

VISIBLE_FRACTION = 0.5  # "visible" for picking: half the apple in view in some frame
COUNTABLE_FRACTION = 0.15  # the yield truth: apples at least this much in view in some frame
MATCH_SURFACE_M = 0.03  # a command / track belongs to the apple whose surface is this near
# The paper's Table 5 (UR5, pick success per attempt) and its conditions as orchard_sim renders them.
CONDITIONS = ("normal", "noise", "outlier", "clutter", "combined")
PAPER_SUCCESS = {"normal": 0.91, "noise": 0.87, "outlier": 0.90, "clutter": 0.84, "combined": 0.837}
# Issue 20's goals (the figures a grower and the field trials judge by).
GOALS = {
    "share_picked": 0.95,  # per station
    "double_attempts": 0,
    "yield_count_error": 0.03,  # per tree
    "id_switches_per_100": 1.0,
    "idf1": 0.95,
    "seconds_per_fruit": 6.0,  # Silwal et al. 2017
}
GOAL_SUCCESS = {"normal": 0.93, "combined": 0.88}  # pick success per attempt (paper: 0.91, 0.837)


@dataclass
class TreeLog:
    """Everything the bus told about one tree's run (decoded messages, in arrival order)."""

    truths: dict[int, object] = field(default_factory=dict)  # frame id -> SimTruth
    truth_t: dict[int, float] = field(default_factory=dict)  # frame id -> monotonic s it arrived
    tracks: dict[int, object] = field(default_factory=dict)  # frame id -> FruitTracks
    commands: list[tuple[float, object]] = field(default_factory=list)  # (monotonic s, ArmCommand)
    statuses: list[tuple[float, object]] = field(default_factory=list)  # (monotonic s, terminal ArmStatus)
    n_counted: int = 0
    t_start: float = 0.0  # monotonic s the station started watching, and when it moved on
    t_end: float = 0.0
    payload_bytes: dict[str, list[int]] = field(default_factory=dict)  # topic -> each message's size
    lock: threading.Lock = field(default_factory=threading.Lock)


class Listener:
    """Decodes the loop's topics into a TreeLog (bus callbacks)."""

    def __init__(self, bus, robot: str, log: TreeLog) -> None:
        from proto import codec
        from proto.errors import DecodeError
        from proto.v1 import keys
        from proto.v1 import messages as m

        self.log = log
        self.bad = 0

        def on(cls, store):
            def cb(key: str, payload: bytes) -> None:
                try:
                    msg = codec.decode(payload, cls)
                except DecodeError:
                    self.bad += 1
                    return
                with log.lock:
                    store(msg)

            return cb

        def status(s):
            if s.state in ("succeeded", "failed", "rejected"):
                log.statuses.append((time.monotonic(), s))

        def truth(t):
            log.truths[t.header.frame_id] = t
            log.truth_t[t.header.frame_id] = time.monotonic()

        def tracks(t):
            log.tracks[t.header.frame_id] = t
            log.n_counted = max(log.n_counted, t.n_counted)

        self.handles = [
            bus.subscribe(
                keys.SIM_TRUTH.any_key(robot, "*"),
                on(m.SimTruth, truth),
            ),
            bus.subscribe(keys.FRUIT_TRACKS.any_key(robot, "*"), on(m.FruitTracks, tracks)),
            bus.subscribe(
                keys.ARM_COMMAND.any_key(robot, "*"),
                on(m.ArmCommand, lambda c: log.commands.append((time.monotonic(), c))),
            ),
            bus.subscribe(keys.ARM_STATUS.any_key(robot, "*"), on(m.ArmStatus, status)),
        ]
        # What each frame costs on the bus after recognition (sizes only: nothing decoded).
        for topic in (keys.DETECTIONS, keys.CLOUDS, keys.GRASPS):

            def size(key: str, payload: bytes, name: str = topic.name) -> None:
                with log.lock:
                    log.payload_bytes.setdefault(name, []).append(len(payload))

            self.handles.append(bus.subscribe(topic.any_key(robot, "*"), size))

    def close(self) -> None:
        for h in self.handles:
            h.close()
