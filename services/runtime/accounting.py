"""Frame accounting and latency from the timing trail, shared by the pose consumer and the launcher.

Every camera frame ends as exactly one of: ``processed`` (a GraspPoses arrived), ``dropped`` (a stage
reported a FrameDropped with a reason), or ``lost`` (neither arrived within ``lost_after_s`` of the moment
the frame was known to exist: for example in flight at a worker that died). Frame ids are consecutive per
camera, so an outcome for frame k tells that every id below k exists.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

from proto.v1 import messages as m


@dataclass
class TrailLatency:
    """Latencies of one frame in seconds: end to end (capture to now), per stage, and bus transit total."""

    e2e_s: float
    stages_s: dict[str, float]
    transit_s: float


def trail_latency(header: m.Header, now_ns: int | None = None) -> TrailLatency:
    now_ns = time.time_ns() if now_ns is None else now_ns
    stages: dict[str, float] = {}
    transit_ns = 0
    prev_pub = header.stamp_ns
    for s in header.trail:
        stages[s.stage] = stages.get(s.stage, 0.0) + max(0, s.pub_ns - s.recv_ns) / 1e9
        transit_ns += max(0, s.recv_ns - prev_pub)
        prev_pub = s.pub_ns
    transit_ns += max(0, now_ns - prev_pub)
    return TrailLatency(e2e_s=(now_ns - header.stamp_ns) / 1e9, stages_s=stages, transit_s=transit_ns / 1e9)


@dataclass
class Outcome:
    frame_id: int
    outcome: str  # processed | dropped | lost
    stage: str = ""
    reason: str = ""


@dataclass
class FrameLedger:
    """Tracks each frame id of one camera until its outcome is known. Thread-safe; bounded memory."""

    lost_after_s: float = 3.0
    max_pending: int = 10_000
    outcomes: Counter = field(default_factory=Counter)  # (outcome, stage, reason) -> n
    _done: set[int] = field(default_factory=set)
    _first_id: int | None = None
    _next_unresolved: int = 0
    _max_id: int = -1
    # (highest id known at that time, monotonic time): ids up to that high mark were known from then on.
    _known: deque = field(default_factory=deque)
    # Outcomes arrive slightly out of order (a frame dropped early overtakes one still in flight): ids just
    # below the first one seen are still counted when they come, but never declared lost.
    reorder_window: int = 32
    _early: set[int] = field(default_factory=set)
    _skipped: list = field(default_factory=list)  # [(lo, hi)]: ids no camera sent, never declared lost
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def resolve(self, frame_id: int, outcome: str, stage: str = "", reason: str = "") -> Outcome | None:
        """Record a frame's outcome; returns it, or None for a duplicate or an id already given up on."""
        with self._lock:
            if self._first_id is None or frame_id < self._max_id - 1000:  # first frame, or camera restarted
                self._first_id = frame_id
                self._next_unresolved = frame_id
                self._done.clear()
                self._max_id = frame_id - 1
                self._known.clear()
                self._early.clear()
            if frame_id < self._next_unresolved:
                if (
                    not (self._first_id - self.reorder_window <= frame_id < self._first_id)
                    or frame_id in self._early
                ):
                    return None
                self._early.add(frame_id)
                self.outcomes[(outcome, stage, reason)] += 1
                return Outcome(frame_id, outcome, stage, reason)
            if frame_id in self._done:
                return None
            self._done.add(frame_id)
            self._raise_max(frame_id, time.monotonic())
            key = (outcome, stage, reason)
            self.outcomes[key] += 1
            self._advance()
            return Outcome(frame_id, outcome, stage, reason)

    def _raise_max(self, frame_id: int, now: float) -> None:
        if frame_id > self._max_id:
            self._max_id = frame_id
            self._known.append((frame_id, now))

    def _advance(self) -> None:
        while self._next_unresolved in self._done:
            self._done.discard(self._next_unresolved)
            self._next_unresolved += 1

    def expire(self, now: float | None = None, final: bool = False) -> list[Outcome]:
        """Declare lost every unresolved id known for ``lost_after_s`` or longer (every one, when final)."""
        now = time.monotonic() if now is None else now
        lost: list[Outcome] = []
        with self._lock:
            if self._first_id is None:
                return lost
            if final:
                limit = self._max_id
            else:
                limit = self._next_unresolved - 1
                for high, t in self._known:
                    if now - t < self.lost_after_s:
                        break
                    limit = high
                limit = max(limit, self._max_id - self.max_pending)
            while self._next_unresolved <= limit:
                if self._next_unresolved not in self._done and not self._is_skipped(self._next_unresolved):
                    lost.append(Outcome(self._next_unresolved, "lost", "", "timeout"))
                    self.outcomes[("lost", "", "timeout")] += 1
                self._done.discard(self._next_unresolved)
                self._next_unresolved += 1
            self._advance()
            while self._known and self._known[0][0] < self._next_unresolved:
                self._known.popleft()
            self._skipped = [(lo, hi) for lo, hi in self._skipped if hi >= self._next_unresolved]
        return lost

    def _is_skipped(self, frame_id: int) -> bool:
        return any(lo <= frame_id <= hi for lo, hi in self._skipped)

    def skip(self, lo: int, hi: int) -> None:
        """Ids ``lo..hi`` were never sent (a restarted camera continues after a gap): an outcome for one is
        still counted, but a missing one is not lost."""
        if hi >= lo:
            with self._lock:
                self._skipped.append((lo, hi))

    def expect_from(self, first_frame_id: int) -> None:
        """The camera's first frame will be ``first_frame_id`` (the launcher starts it): count from there."""
        with self._lock:
            if self._first_id is None:
                self._first_id = self._next_unresolved = first_frame_id
                self._max_id = first_frame_id - 1

    def mark_expected(self, last_frame_id: int) -> None:
        """Frames up to ``last_frame_id`` were sent (the launcher knows); unseen ones can then expire."""
        with self._lock:
            if self._first_id is None:
                self._first_id = 0
                self._next_unresolved = 0
            self._raise_max(last_frame_id, time.monotonic())

    def totals(self) -> dict[str, int]:
        with self._lock:
            out: dict[str, int] = Counter()
            for (outcome, _, _), n in self.outcomes.items():
                out[outcome] += n
            return dict(out)

    def drops_by_reason(self) -> dict[str, int]:
        """Dropped frames by ``stage:reason``. Lost frames are not drops (no stage gave a reason): see
        ``totals()["lost"]``."""
        with self._lock:
            out: dict[str, int] = Counter()
            for (outcome, stage, reason), n in self.outcomes.items():
                if outcome == "dropped":
                    out[f"{stage + ':' if stage else ''}{reason}"] += n
            return dict(out)

    def highest_known(self) -> int:
        """The highest frame id known to exist (-1: none)."""
        with self._lock:
            return self._max_id

    def pending(self) -> int:
        with self._lock:
            return max(0, self._max_id - self._next_unresolved + 1 - len(self._done))


class CameraLedgers:
    """One :class:`FrameLedger` per camera (frame ids are per camera)."""

    def __init__(self, lost_after_s: float = 3.0) -> None:
        self.lost_after_s = lost_after_s
        self._ledgers: dict[str, FrameLedger] = {}
        self._lock = threading.Lock()

    def for_camera(self, camera: str) -> FrameLedger:
        with self._lock:
            led = self._ledgers.get(camera)
            if led is None:
                led = self._ledgers[camera] = FrameLedger(lost_after_s=self.lost_after_s)
            return led

    def skip(self, msg: m.FramesSkipped) -> None:
        """A restarted camera's announced gap: those ids were never sent, so none of them is lost."""
        self.for_camera(msg.header.camera).skip(msg.first_skipped_id, msg.last_skipped_id)

    def resolve(self, header: m.Header, outcome: str, stage: str = "", reason: str = "") -> Outcome | None:
        return self.for_camera(header.camera).resolve(header.frame_id, outcome, stage, reason)

    def expire(self, final: bool = False) -> list[Outcome]:
        with self._lock:
            ledgers = list(self._ledgers.values())
        return [o for led in ledgers for o in led.expire(final=final)]
