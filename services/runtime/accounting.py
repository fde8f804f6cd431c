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
from services.runtime import metrics as mn
from services.runtime.bounds import MAX_CAMERAS, valid_name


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
    """One frame's outcome, or for ``lost`` a range of consecutive ids ``frame_id..last_frame_id``.

    Lost frames are reported as ranges so that a gap of any size costs one object, never one per id."""

    frame_id: int
    outcome: str  # processed | dropped | lost
    stage: str = ""
    reason: str = ""
    last_frame_id: int = -1  # a lost range's last id (-1: just ``frame_id``)
    epoch: int = 0
    found_after_lost: bool = False  # this frame had been declared lost: its lost count was taken back

    def __post_init__(self) -> None:
        if self.last_frame_id < self.frame_id:
            self.last_frame_id = self.frame_id

    @property
    def count(self) -> int:
        return self.last_frame_id - self.frame_id + 1

    def last_ids(self, n: int) -> range:
        """The last ``n`` ids of the range (all of them when it is shorter): bounded, whatever its size."""
        return range(max(self.frame_id, self.last_frame_id - n + 1), self.last_frame_id + 1)


@dataclass
class _Life:
    """The ids of one camera life (one epoch): which are resolved, which are known to exist and since when."""

    first_id: int
    next_unresolved: int
    max_id: int
    last_active_s: float
    done: set[int] = field(default_factory=set)
    # (highest id known at that time, monotonic time): ids up to that high mark were known from then on.
    known: deque = field(default_factory=deque)
    early: set[int] = field(default_factory=set)
    skipped: list = field(default_factory=list)  # [(lo, hi)]: ids no camera sent, never declared lost
    # [(lo, hi)] the newest ranges declared lost: an outcome that still comes for one is taken (bounded)
    lost: deque = field(default_factory=lambda: deque(maxlen=64))

    def take_lost(self, frame_id: int) -> bool:
        for i, (lo, hi) in enumerate(self.lost):
            if lo <= frame_id <= hi:
                del self.lost[i]
                if frame_id < hi:
                    self.lost.append((frame_id + 1, hi))
                if lo < frame_id:
                    self.lost.append((lo, frame_id - 1))
                return True
        return False

    def raise_max(self, frame_id: int, now: float) -> None:
        if frame_id > self.max_id:
            self.max_id = frame_id
            self.known.append((frame_id, now))

    def advance(self) -> None:
        while self.next_unresolved in self.done:
            self.done.discard(self.next_unresolved)
            self.next_unresolved += 1

    def pending(self) -> int:
        return max(0, self.max_id - self.next_unresolved + 1 - len(self.done))


@dataclass
class FrameLedger:
    """Tracks each frame of one camera until its outcome is known. Thread-safe; bounded memory and time
    whatever ids arrive.

    A frame is ``(epoch, frame_id)``: each camera life (epoch, see ``proto.v1.messages.Header``) has its own
    run of ids, kept until its frames are resolved or expired. An id more than ``max_jump`` above the
    highest one of its life is refused (counted in ``refused``): a buggy or hostile stage cannot make the
    ledger wait for, or declare lost, ids no camera sent. Lost frames are counted as ranges. An outcome
    that still comes for a frame declared lost (an outcome for a later id came early: a FrameDropped for
    a frame never sent, say) is that frame's outcome after all (``found_after_lost``), so such a message
    costs a late correction, never the real frames. Epoch 0 (a
    sender that predates epochs) keeps the old rule: an id far below the highest one is a restart.
    """

    lost_after_s: float = 3.0
    max_pending: int = 10_000
    max_jump: int = 10_000
    max_lives: int = 4
    outcomes: Counter = field(default_factory=Counter)  # (outcome, stage, reason) -> n
    refused: Counter = field(default_factory=Counter)  # reason -> outcomes refused (never counted as frames)
    found_after_lost: int = 0  # frames declared lost whose outcome came after all (counted once, as that)
    # Outcomes arrive slightly out of order (a frame dropped early overtakes one still in flight): ids just
    # below the first one seen are still counted when they come, but never declared lost.
    reorder_window: int = 32
    _lives: dict = field(default_factory=dict)  # epoch -> _Life, oldest activity first
    _newest: object = None  # the epoch of the life created last
    _expect_first: int | None = None
    _closed_lost: list = field(default_factory=list)  # lost ranges of closed lives, for the next expire()
    _lock: threading.Lock = field(default_factory=threading.Lock)

    # -- lives ---------------------------------------------------------------------------------------
    def _life(self, epoch, first_id: int, now: float) -> _Life:
        life = self._lives.get(epoch)
        if life is None:
            unbound = self._lives.pop(None, None)  # a life the launcher announced before its epoch was known
            if unbound is not None and epoch is not None:
                life = unbound
            else:
                first = first_id
                if self._expect_first is not None and self._expect_first <= first_id:
                    first = self._expect_first
                self._expect_first = None
                life = _Life(first_id=first, next_unresolved=first, max_id=first - 1, last_active_s=now)
            self._lives[epoch] = life
            self._newest = epoch
            while len(self._lives) > self.max_lives:  # the least recently active life is closed
                old_epoch = next(iter(self._lives))
                self._close(self._lives.pop(old_epoch), old_epoch)
        else:
            self._lives[epoch] = self._lives.pop(epoch)  # most recently active last
        life.last_active_s = now
        return life

    def _close(self, life: _Life, epoch) -> None:
        """Declare every unresolved id of a finished life lost (as ranges; the next ``expire`` returns them)."""
        self._closed_lost += self._expire_to(life, life.max_id, epoch or 0)

    # -- outcomes ------------------------------------------------------------------------------------
    def resolve(
        self, frame_id: int, outcome: str, stage: str = "", reason: str = "", epoch: int = 0
    ) -> Outcome | None:
        """Record a frame's outcome; returns it, or None for a duplicate, an id already given up on, or an
        implausible id (``refused``)."""
        now = time.monotonic()
        # Stage and reason come from the message: counted (and exported) only as known values.
        stage = mn.label(stage, mn.STAGE_LABELS) if stage else ""
        reason = mn.label(reason, mn.DROP_REASONS) if outcome == "dropped" else reason
        with self._lock:
            life = self._lives.get(epoch)
            if life is not None and epoch == 0 and frame_id < life.max_id - 1000:
                # An epoch-less camera restarted (its ids begin again): close the old run.
                self._close(self._lives.pop(epoch), epoch)
            life = self._life(epoch, frame_id, now)
            if frame_id > life.max_id + self.max_jump and frame_id > life.first_id + self.max_jump:
                self.refused["frame_id_jump"] += 1
                return None
            if frame_id < life.next_unresolved:
                if life.take_lost(frame_id):
                    # Declared lost, yet here it is: an outcome for a later id came early (a stage's bug,
                    # or a FrameDropped for a frame never sent). It is this frame's outcome after all.
                    self.outcomes[("lost", "", "timeout")] -= 1
                    self.outcomes[(outcome, stage, reason)] += 1
                    self.found_after_lost += 1
                    return Outcome(frame_id, outcome, stage, reason, epoch=epoch, found_after_lost=True)
                if (
                    not (life.first_id - self.reorder_window <= frame_id < life.first_id)
                    or frame_id in life.early
                ):
                    return None
                life.early.add(frame_id)
                self.outcomes[(outcome, stage, reason)] += 1
                return Outcome(frame_id, outcome, stage, reason, epoch=epoch)
            if frame_id in life.done:
                return None
            life.done.add(frame_id)
            life.raise_max(frame_id, now)
            self.outcomes[(outcome, stage, reason)] += 1
            life.advance()
            return Outcome(frame_id, outcome, stage, reason, epoch=epoch)

    def _expire_to(self, life: _Life, limit: int, epoch: int) -> list[Outcome]:
        """Resolve every id up to ``limit``: the unresolved, unskipped ones as lost ranges. Costs
        O(k log k) in the resolved ids and skipped ranges below ``limit``, never O(limit - first id)."""
        lost: list[Outcome] = []
        start = life.next_unresolved
        if start <= limit:
            done = sorted(d for d in life.done if start <= d <= limit)
            covered = [(d, d) for d in done]
            covered += [
                (max(lo, start), min(hi, limit)) for lo, hi in life.skipped if hi >= start and lo <= limit
            ]
            cur = start
            for lo, hi in sorted(covered):
                if lo > cur:
                    lost.append(Outcome(cur, "lost", "", "timeout", lo - 1, epoch))
                cur = max(cur, hi + 1)
            if cur <= limit:
                lost.append(Outcome(cur, "lost", "", "timeout", limit, epoch))
            self.outcomes[("lost", "", "timeout")] += sum(o.count for o in lost)
            life.lost.extend((o.frame_id, o.last_frame_id) for o in lost)
            life.done.difference_update(done)
            life.next_unresolved = limit + 1
        life.advance()
        while life.known and life.known[0][0] < life.next_unresolved:
            life.known.popleft()
        life.skipped = [(lo, hi) for lo, hi in life.skipped if hi >= life.next_unresolved]
        return lost

    def expire(self, now: float | None = None, final: bool = False) -> list[Outcome]:
        """Declare lost every unresolved id known for ``lost_after_s`` or longer (every one, when final),
        as ranges; a life with nothing pending and no activity for ``lost_after_s`` is forgotten."""
        now = time.monotonic() if now is None else now
        with self._lock:
            lost, self._closed_lost = self._closed_lost, []
            for epoch, life in list(self._lives.items()):
                if final:
                    limit = life.max_id
                else:
                    limit = life.next_unresolved - 1
                    for high, t in life.known:
                        if now - t < self.lost_after_s:
                            break
                        limit = high
                    limit = max(limit, life.max_id - self.max_pending)
                lost += self._expire_to(life, limit, epoch or 0)
                if (
                    epoch != self._newest
                    and life.pending() == 0
                    and now - life.last_active_s > max(self.lost_after_s, 1.0) * 10
                ):
                    del self._lives[epoch]  # an old life, all accounted: its ids are not needed any more
        return lost

    # -- what the camera (or the launcher) says ----------------------------------------------------
    def _announced(self, epoch) -> _Life | None:
        """The life a camera-side announcement is about: ``epoch``'s, else the newest one."""
        if epoch is not None and epoch in self._lives:
            return self._lives[epoch]
        if self._newest in self._lives:
            return self._lives[self._newest]
        return None

    def skip(self, lo: int, hi: int, epoch: int | None = None) -> None:
        """Ids ``lo..hi`` were never sent (a restarted camera continues after a gap): an outcome for one is
        still counted, but a missing one is not lost."""
        if hi >= lo:
            with self._lock:
                if epoch is not None:  # the life that starts after the gap: its first id is hi + 1
                    life = self._lives.get(epoch) or self._life(epoch, hi + 1, time.monotonic())
                else:
                    life = self._announced(None) or self._life(None, hi + 1, time.monotonic())
                life.skipped.append((lo, hi))

    def expect_from(self, first_frame_id: int) -> None:
        """The camera's next life starts at ``first_frame_id`` (the launcher starts it): count from there."""
        with self._lock:
            if not self._lives:
                self._expect_first = first_frame_id

    def mark_expected(self, last_frame_id: int, epoch: int | None = None, first_frame_id: int = 0) -> None:
        """Frames up to ``last_frame_id`` of the newest life (or of life ``epoch``, which starts at
        ``first_frame_id`` if it is new: a camera's own CameraStatus) were sent; unseen ones can then
        expire."""
        with self._lock:
            now = time.monotonic()
            life = self._life(epoch, first_frame_id, now) if epoch is not None else self._announced(None)
            if life is None:
                first = 0 if self._expect_first is None else self._expect_first
                life = self._life(None, first, now)
            if last_frame_id > life.max_id + self.max_jump:
                self.refused["frame_id_jump"] += 1
                return
            life.raise_max(last_frame_id, now)

    # -- figures -------------------------------------------------------------------------------------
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
        """The highest frame id known to exist in the newest life (-1: none)."""
        with self._lock:
            life = self._announced(None)
            return -1 if life is None else life.max_id

    def pending(self) -> int:
        with self._lock:
            return sum(life.pending() for life in self._lives.values())

    def lives(self) -> int:
        with self._lock:
            return len(self._lives)


class CameraLedgers:
    """One :class:`FrameLedger` per camera (frame ids are per camera): only for ``cameras`` when given
    (the deployment's), else for at most ``max_cameras`` valid names; a message about any other camera
    is refused and counted in ``refused`` (a publisher inventing names costs nothing)."""

    def __init__(
        self,
        lost_after_s: float = 3.0,
        cameras: tuple[str, ...] | list[str] | None = None,
        max_cameras: int = MAX_CAMERAS,
    ) -> None:
        self.lost_after_s = lost_after_s
        self.cameras = None if cameras is None else frozenset(cameras)
        self.max_cameras = max_cameras
        self._ledgers: dict[str, FrameLedger] = {}
        self.refused: Counter = Counter()  # reason -> messages about a camera not taken
        self._lock = threading.Lock()

    def for_camera(self, camera: str) -> FrameLedger:
        led = self.get(camera)
        if led is None:
            raise KeyError(f"camera {camera!r} is not accounted here ({self.refused})")
        return led

    def get(self, camera: str) -> FrameLedger | None:
        """The camera's ledger (made on first use), or None for a camera not taken (counted)."""
        with self._lock:
            led = self._ledgers.get(camera)
            if led is None:
                if self.cameras is not None and camera not in self.cameras:
                    self.refused[mn.BAD_INPUT] += 1
                    return None
                if not valid_name(camera):
                    self.refused[mn.BAD_INPUT] += 1
                    return None
                if len(self._ledgers) >= self.max_cameras:
                    self.refused[mn.TOO_MANY_CAMERAS] += 1
                    return None
                led = self._ledgers[camera] = FrameLedger(lost_after_s=self.lost_after_s)
            return led

    def skip(self, msg: m.FramesSkipped) -> None:
        """A restarted camera's announced gap: those ids were never sent, so none of them is lost."""
        led = self.get(msg.header.camera)
        if led is not None:
            led.skip(msg.first_skipped_id, msg.last_skipped_id, msg.header.epoch or None)

    def resolve(self, header: m.Header, outcome: str, stage: str = "", reason: str = "") -> Outcome | None:
        led = self.get(header.camera)
        if led is None:
            return None
        return led.resolve(header.frame_id, outcome, stage, reason, epoch=header.epoch)

    def expire(self, final: bool = False) -> list[Outcome]:
        with self._lock:
            ledgers = list(self._ledgers.values())
        return [o for led in ledgers for o in led.expire(final=final)]
