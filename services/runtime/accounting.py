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
from collections.abc import Callable
from dataclasses import dataclass, field

from proto.v1 import messages as m
from services.runtime import metrics as mn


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
    overturned_drop: bool = False  # its poses came after a drop notice for it: the drop was taken back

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
    """The ids of one camera life (one epoch): which are resolved, which are known to exist and since when.

    A life is *confirmed* once its camera spoke for it (its ``CameraStatus``, a frame on its own key, the
    launcher): until then what is said about it (outcomes from any stage, anyone's FrameDropped) is held,
    not counted, and it can never declare a frame lost nor push a confirmed life out."""

    first_id: int
    next_unresolved: int
    max_id: int
    last_active_s: float
    confirmed: bool = True
    camera_high: int = -1  # the highest id its camera said it sent (-1: it said nothing yet)
    done: set[int] = field(default_factory=set)
    # (highest id known at that time, monotonic time): ids up to that high mark were known from then on.
    known: deque = field(default_factory=deque)
    early: set[int] = field(default_factory=set)
    skipped: list = field(default_factory=list)  # [(lo, hi)]: ids no camera sent, never declared lost
    # [(lo, hi)] the newest ranges declared lost: an outcome that still comes for one is taken (bounded)
    lost: deque = field(default_factory=lambda: deque(maxlen=64))
    held: dict = field(default_factory=dict)  # frame id -> (outcome, stage, reason), until confirmed
    # Counted outcomes for ids above the camera's count so far (at most max_ahead): taken back if the
    # camera's final count says it never sent them.
    ahead: dict = field(default_factory=dict)
    final: bool = False  # the camera said its final count: no id above it exists
    # Frames resolved by a drop notice (id -> counted key), the newest ``max_drops_kept``: poses that
    # still come for one overturn it (a drop notice never decides a frame ahead of its poses).
    drops: dict = field(default_factory=dict)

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


OutcomeSink = Callable[[str, str, str, int], None]  # (outcome, stage, reason, n): n frames counted


@dataclass
class FrameLedger:
    """Tracks each frame of one camera until its outcome is known. Thread-safe; bounded memory and time
    whatever ids arrive; with ``confirm_lives`` (every service's ledger) forged messages cannot skew it.

    A frame is ``(epoch, frame_id)``: each camera life (epoch, see ``proto.v1.messages.Header``) has its own
    run of ids, kept until its frames are resolved or expired. Lost frames are counted as ranges. An
    outcome that still comes for a frame declared lost is that frame's outcome after all
    (``found_after_lost``). Epoch 0 (a sender that predates epochs) keeps the old rule: an id far below the
    highest one is a restart.

    ``confirm_lives``: a life counts only once its camera confirmed it (:meth:`confirm`, from the camera's
    ``CameraStatus``, or :meth:`mark_expected`); outcomes before that are held (``max_held`` per life) and
    counted when it comes, or dropped uncounted (``refused["unconfirmed_life"]``) when it never does
    (``unconfirmed_s``). At most ``max_unconfirmed`` unconfirmed lives are kept, the oldest going first;
    they never push out a confirmed one (``max_lives``). An id more than ``max_ahead`` above the camera's
    own highest is refused, so a run of drops each a little higher cannot walk the count up. The camera's
    count also makes its frames known: one without an outcome ``lost_after_s`` later is lost, even when
    no later frame came (a dead stage with nothing behind it).

    Without ``confirm_lives`` (an offline tool with no camera to hear): every life counts at once and an
    id more than ``max_jump`` above its life's highest one is refused (``refused["frame_id_jump"]``).
    """

    lost_after_s: float = 3.0
    max_pending: int = 10_000
    max_jump: int = 10_000
    max_lives: int = 4
    confirm_lives: bool = False
    max_unconfirmed: int = 4
    max_held: int = 1024
    max_ahead: int = 1000  # ids a camera may be past its last count (it says it every second)
    unconfirmed_s: float = 30.0
    max_skipped: int = 16  # announced gaps kept per life
    join_window: int = 64  # a first count this short: the life was heard from its start
    on_count: OutcomeSink | None = None  # told of every change of ``outcomes`` (Prometheus counters)
    outcomes: Counter = field(default_factory=Counter)  # (outcome, stage, reason) -> n
    refused: Counter = field(default_factory=Counter)  # reason -> outcomes refused (never counted as frames)
    found_after_lost: int = 0  # frames declared lost whose outcome came after all (counted once, as that)
    # Outcomes arrive slightly out of order (a frame dropped early overtakes one still in flight): ids just
    # below the first one seen are still counted when they come, but never declared lost.
    reorder_window: int = 32
    max_drops_kept: int = 1024  # per life: drop notices that poses arriving later may still overturn
    early_drops: int = 0  # drop notices overturned by the frame's poses (forged, or a stage's bug)
    _lives: dict = field(default_factory=dict)  # epoch -> _Life, oldest activity first
    _newest: object = None  # the epoch of the confirmed life created or confirmed last
    _expect_first: int | None = None
    _closed_lost: list = field(default_factory=list)  # lost ranges of closed lives, for the next expire()
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def _count(self, key: tuple[str, str, str], n: int) -> None:
        self.outcomes[key] += n
        if self.on_count is not None and n:
            self.on_count(*key, n)

    # -- lives ---------------------------------------------------------------------------------------
    def _life(self, epoch, first_id: int, now: float, confirmed: bool = False) -> _Life:
        life = self._lives.get(epoch)
        if life is None:
            unbound = self._lives.pop(None, None)  # a life the launcher announced before its epoch was known
            if unbound is not None and epoch is not None:
                life = unbound
            else:
                first = first_id
                confirmed = confirmed or not self.confirm_lives
                # (the launcher's word is about the camera's life: a forged one does not take it)
                if confirmed:
                    if self._expect_first is not None and self._expect_first <= first_id:
                        first = self._expect_first
                    self._expect_first = None
                life = _Life(first_id=first, next_unresolved=first, max_id=first - 1, last_active_s=now)
                life.confirmed = confirmed
            self._lives[epoch] = life
            if life.confirmed:
                self._newest = epoch
            self._bound()
        else:
            self._lives[epoch] = self._lives.pop(epoch)  # most recently active last
        life.last_active_s = now
        return life

    def _bound(self) -> None:
        """Unconfirmed lives beyond ``max_unconfirmed`` are forgotten (oldest first, uncounted); confirmed
        ones beyond ``max_lives`` are closed (the least recently active; its unresolved ids lost)."""
        unconfirmed = [e for e, life in self._lives.items() if not life.confirmed]
        for epoch in unconfirmed[: max(0, len(unconfirmed) - self.max_unconfirmed)]:
            self._forget(epoch)
        confirmed = [e for e, life in self._lives.items() if life.confirmed]
        for epoch in confirmed[: max(0, len(confirmed) - self.max_lives)]:
            self._close(self._lives.pop(epoch), epoch)

    def _forget(self, epoch) -> None:
        life = self._lives.pop(epoch)
        self.refused[mn.UNCONFIRMED_LIFE] += len(life.held)

    def _close(self, life: _Life, epoch) -> None:
        """Declare every unresolved id of a finished life lost (as ranges; the next ``expire`` returns them)."""
        self._closed_lost += self._expire_to(life, life.max_id, epoch or 0)

    def _ceiling(self, life: _Life) -> int:
        """The highest id an outcome may name in this life."""
        if self.confirm_lives and life.confirmed and life.camera_high >= 0:
            return life.camera_high + (0 if life.final else self.max_ahead)
        return max(life.max_id, life.first_id) + self.max_jump

    # -- outcomes ------------------------------------------------------------------------------------
    def resolve(
        self, frame_id: int, outcome: str, stage: str = "", reason: str = "", epoch: int = 0
    ) -> Outcome | None:
        """Record a frame's outcome; returns it, or None for a duplicate, an id already given up on, or an
        implausible id (``refused``). An outcome of an unconfirmed life is returned but only held."""
        now = time.monotonic()
        # Stage and reason come from the message: counted (and exported) only as known values.
        stage = mn.label(stage, mn.stage_labels()) if stage else ""
        reason = mn.label(reason, mn.DROP_REASONS) if outcome == "dropped" else reason
        key = (outcome, stage, reason)
        with self._lock:
            life = self._lives.get(epoch)
            # (Against the resolved ids when the camera's count raised the highest one.)
            top = -1 if life is None else life.next_unresolved if self.confirm_lives else life.max_id
            if life is not None and epoch == 0 and life.confirmed and frame_id < top - 1000:
                # An epoch-less camera restarted (its ids begin again): close the old run.
                self._close(self._lives.pop(epoch), epoch)
            life = self._life(epoch, frame_id, now)
            if frame_id > self._ceiling(life):
                self.refused[mn.FRAME_ID_JUMP] += 1
                return None
            if not life.confirmed and len(life.held) >= self.max_held:
                self.refused[mn.UNCONFIRMED_LIFE] += 1
                return None
            if outcome == "processed" and frame_id in life.drops:
                return self._overturn(life, frame_id, key, epoch)
            if frame_id < life.next_unresolved:
                if life.take_lost(frame_id):
                    # Declared lost, yet here it is: an outcome for a later id came early (a stage's bug,
                    # or a FrameDropped for a frame never sent). It is this frame's outcome after all.
                    self._count(("lost", "", "timeout"), -1)
                    self._count(key, 1)
                    self.found_after_lost += 1
                    return Outcome(frame_id, outcome, stage, reason, epoch=epoch, found_after_lost=True)
                if (
                    not (life.first_id - self.reorder_window <= frame_id < life.first_id)
                    or frame_id in life.early
                ):
                    return None
                life.early.add(frame_id)
                self._take(life, frame_id, key)
                return Outcome(frame_id, outcome, stage, reason, epoch=epoch)
            if frame_id in life.done:
                return None
            life.done.add(frame_id)
            if not (outcome == "dropped" and self.confirm_lives and frame_id > life.camera_high >= 0):
                life.raise_max(frame_id, now)  # a drop notice above the camera's own count moves nothing
            self._take(life, frame_id, key)
            if outcome == "dropped":
                life.drops[frame_id] = key
                if len(life.drops) > self.max_drops_kept:
                    del life.drops[next(iter(life.drops))]
            life.advance()
            return Outcome(frame_id, outcome, stage, reason, epoch=epoch)

    def _overturn(self, life: _Life, frame_id: int, key: tuple[str, str, str], epoch: int) -> Outcome:
        """The poses of a frame a drop notice resolved first: the frame was processed after all."""
        dropped = life.drops.pop(frame_id)
        if life.confirmed:
            self._count(dropped, -1)
            self._count(key, 1)
            if frame_id in life.ahead:
                life.ahead[frame_id] = key
        else:
            life.held[frame_id] = key
        self.early_drops += 1
        return Outcome(frame_id, key[0], key[1], key[2], epoch=epoch, overturned_drop=True)

    def _take(self, life: _Life, frame_id: int, key: tuple[str, str, str]) -> None:
        if life.confirmed:
            self._count(key, 1)
            if self.confirm_lives and frame_id > life.camera_high >= 0:
                life.ahead[frame_id] = key
        else:
            life.held[frame_id] = key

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
            self._count(("lost", "", "timeout"), sum(o.count for o in lost))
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
        as ranges; a life with nothing pending and no activity for ``lost_after_s`` is forgotten, an
        unconfirmed one after ``unconfirmed_s`` (uncounted: its camera never spoke for it)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            lost, self._closed_lost = self._closed_lost, []
            for epoch, life in list(self._lives.items()):
                if not life.confirmed:
                    if final or now - life.last_active_s > self.unconfirmed_s:
                        self._forget(epoch)
                    continue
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
        """The life a camera-side announcement is about: ``epoch``'s, else the newest confirmed one."""
        if epoch is not None and epoch in self._lives:
            return self._lives[epoch]
        if self._newest in self._lives:
            return self._lives[self._newest]
        return None

    def confirm(
        self,
        epoch: int,
        next_frame_id: int,
        first_frame_id: int | None = None,
        now: float | None = None,
        final: bool = False,
    ) -> bool:
        """The camera itself says life ``epoch`` sent the ids below ``next_frame_id`` (from
        ``first_frame_id``, when it says): the life counts from now on (its held outcomes too, those
        within its count), and its ids up to there are known to exist. A life first heard this way
        with a long count was joined late: counted from here, earlier frames are not ours. Returns
        False for a count implausibly far above the life's own (refused)."""
        now = time.monotonic() if now is None else now
        high = next_frame_id - 1
        with self._lock:
            life = self._lives.get(epoch)
            if life is None:
                if first_frame_id is None:  # a frame on the camera's key: that frame exists
                    start = high
                elif 0 <= high - first_frame_id < self.join_window:  # heard from its start
                    start = first_frame_id
                else:  # joined late: the frames before are not ours to count
                    start = high + 1
                life = self._life(epoch, start, now, confirmed=True)
            elif high > (life.camera_high if life.camera_high >= 0 else max(life.max_id, life.first_id)) + (
                self.max_jump
            ):
                self.refused[mn.FRAME_ID_JUMP] += 1
                return False
            elif not life.confirmed:
                self._confirm_held(life, high, first_frame_id)
                self._newest = epoch
                self._bound()
            life.last_active_s = now
            if high > life.camera_high:
                life.camera_high = high
                life.raise_max(high, now)
            for frame_id in [k for k in life.ahead if k <= life.camera_high]:
                del life.ahead[frame_id]  # the camera did send it
            if final:
                self._take_back_ahead(life)
            return True

    def _take_back_ahead(self, life: _Life) -> None:
        """The camera's final count: outcomes for ids above it named frames never sent. They are taken
        back (uncounted, refused), so that processed + dropped + lost is what the camera sent."""
        life.final = True
        for frame_id, key in life.ahead.items():
            self._count(key, -1)
            self.refused[mn.FRAME_ID_JUMP] += 1
            life.done.discard(frame_id)
            life.early.discard(frame_id)
        life.ahead.clear()
        if life.max_id > life.camera_high:
            life.max_id = max([life.camera_high, life.next_unresolved - 1, *life.done])
            life.known = deque((h, t) for h, t in life.known if h <= life.max_id)

    def _confirm_held(self, life: _Life, high: int, first_frame_id: int | None) -> None:
        """An unconfirmed life's camera spoke: count what was held (within its count), and start the life
        where the camera says it started when that is just below the first outcome heard."""
        life.confirmed = True
        ceiling = high + self.max_ahead
        for frame_id, key in sorted(life.held.items()):
            if frame_id <= ceiling:
                self._count(key, 1)
            else:  # named an id its camera never sent: refused, and forgotten as if never said
                self.refused[mn.FRAME_ID_JUMP] += 1
                life.done.discard(frame_id)
                life.early.discard(frame_id)
        life.held.clear()
        if life.max_id > ceiling:
            life.max_id = max([high, life.next_unresolved - 1, *life.done])
            life.known = deque((h, t) for h, t in life.known if h <= life.max_id)
        if (
            first_frame_id is not None
            and life.first_id - self.reorder_window <= first_frame_id < life.first_id
            and life.next_unresolved - first_frame_id <= self.join_window
        ):
            # Heard from its start after all: its first frames are expected too (those already counted
            # as early, and the contiguous run already resolved, stay resolved).
            resolved = set(range(life.first_id, life.next_unresolved)) | {
                e for e in life.early if e >= first_frame_id
            }
            life.known.appendleft((life.first_id - 1, time.monotonic()))
            life.done |= resolved
            life.first_id = life.next_unresolved = first_frame_id
            life.early = {e for e in life.early if e < first_frame_id}
            life.advance()

    def skip(self, lo: int, hi: int, epoch: int | None = None) -> None:
        """Ids ``lo..hi`` were never sent (a restarted camera continues after a gap): an outcome for one is
        still counted, but a missing one is not lost. At most ``max_skipped`` gaps per life (refused past)."""
        if hi >= lo:
            with self._lock:
                if epoch is not None:  # the life that starts after the gap: its first id is hi + 1
                    life = self._lives.get(epoch) or self._life(epoch, hi + 1, time.monotonic())
                else:
                    life = self._announced(None) or self._life(None, hi + 1, time.monotonic())
                if len(life.skipped) >= self.max_skipped:
                    self.refused[mn.TOO_MANY_GAPS] += 1
                    return
                life.skipped.append((lo, hi))

    def expect_from(self, first_frame_id: int) -> None:
        """The camera's next life starts at ``first_frame_id`` (the launcher starts it): count from there."""
        with self._lock:
            if not self._lives:
                self._expect_first = first_frame_id

    def mark_expected(self, last_frame_id: int, epoch: int | None = None, first_frame_id: int = 0) -> None:
        """Frames up to ``last_frame_id`` of the newest life (or of life ``epoch``, which starts at
        ``first_frame_id`` if it is new: a camera's own CameraStatus) were sent; unseen ones can then
        expire. Camera-side word: it confirms the life."""
        with self._lock:
            now = time.monotonic()
            if epoch is not None:
                life = self._life(epoch, first_frame_id, now, confirmed=True)
            else:
                life = self._announced(None)
            if life is None:
                first = 0 if self._expect_first is None else self._expect_first
                life = self._life(None, first, now, confirmed=True)
            if last_frame_id > life.max_id + self.max_jump:
                self.refused[mn.FRAME_ID_JUMP] += 1
                return
            if not life.confirmed:
                self._confirm_held(life, last_frame_id, None)
                self._newest = epoch
            life.camera_high = max(life.camera_high, last_frame_id)
            life.raise_max(last_frame_id, now)

    # -- figures -------------------------------------------------------------------------------------
    def totals(self) -> dict[str, int]:
        with self._lock:
            out: dict[str, int] = Counter()
            for (outcome, _, _), n in self.outcomes.items():
                out[outcome] += n
            return {k: v for k, v in out.items() if v}  # (a count taken back to 0 is no outcome)

    def drops_by_reason(self) -> dict[str, int]:
        """Dropped frames by ``stage:reason``. Lost frames are not drops (no stage gave a reason): see
        ``totals()["lost"]``."""
        with self._lock:
            out: dict[str, int] = Counter()
            for (outcome, stage, reason), n in self.outcomes.items():
                if outcome == "dropped":
                    out[f"{stage + ':' if stage else ''}{reason}"] += n
            return {k: v for k, v in out.items() if v}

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
