"""Arm safety as one small state machine: events in, decisions out (no bus, no threads, no clock).

States: ``idle`` (armed, no pick) -> ``executing`` (one pick) -> ``disarmed`` (stopped; only the
operator's re-arm leaves it). The service feeds it every command, heartbeat, safe-point tick and pick
end, with the time of a monotonic clock, and does what the decision says:

- a command starts a pick only from ``idle``; in ``executing`` it is rejected ``busy``, in
  ``disarmed`` rejected ``disarmed``. Nothing is ever queued, so a disarm leaves nothing behind that
  could run later (the bug this replaces: a one-place queue took a second command during a pick and ran
  it after a deadman stop, once heartbeats came back, without a re-arm);
- the deadman: at a safe point of a pick (or a tick of the service's deadman thread), nothing from
  the pose consumer (a command or a plain heartbeat) for more than ``deadman_s`` stops the pick and
  disarms. During a pick only a heartbeat carrying the picking command's epoch (the commander's life)
  counts: another life's or another sender's is refused ``wrong_epoch`` and keeps nothing alive;
- a controller that died mid-pick or disarmed (its persisted state, the service's ``state_dir``)
  starts disarmed (:meth:`ArmSafety.restore`): only the operator's re-arm re-arms it;
- a pick that ended in a safety stop or a driver error disarms too (the arm's state is not known);
- a re-arm counts only from the operator's re-arm key (``keys.rearm_key``) and only in ``disarmed``
  once the stopped pick has returned. It asks the service to ``recover`` the arm (a UR leaves its
  protective stop); only a recovery that worked makes the arm ``idle``. ``rearm`` true on the pose
  consumer's plain heartbeat key is refused (and is no heartbeat either: the deadman then fires
  sooner, the safe side).

Every refusal and rejection has a reason; :attr:`ArmSafety.counts` counts them (the service also
counts them in its metrics).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from enum import StrEnum

from proto.v1 import keys


class State(StrEnum):
    IDLE = "idle"
    EXECUTING = "executing"
    DISARMED = "disarmed"


class Source(StrEnum):
    """Where an ArmHeartbeat came from, by its key (see :func:`heartbeat_source`)."""

    HEARTBEAT = "heartbeat"  # the pose consumer's deadman key, .../arm/heartbeat/v1
    REARM = "rearm"  # the operator's re-arm key, .../arm/heartbeat/v1/rearm
    OTHER = "other"  # anything else under the topic: a wildcard put, an unknown suffix


# Reasons the service gives beyond the state machine's (issue 41), each defined once here:
STALE_AT_START = (
    "stale_at_start"  # fresh at receipt, but stale (or superseded, or disarmed) when it would move
)
STATE_NOT_SAVED = "state_not_saved"  # the safety state could not be made durable: no pick starts
HALT_TIMEOUT = (
    "halt_timeout"  # the arm's halt call did not return in time: disarmed (the arm's state is unknown)
)
STALE_HEARTBEAT = (
    "stale_heartbeat"  # a plain heartbeat sent too long ago (or ahead of our clock): keeps nothing alive
)
STALE_REARM = "stale_rearm"  # a re-arm sent too long ago (a replay) or ahead of our clock
REARM_BEFORE_DISARM = "rearm_before_disarm"  # a re-arm sent before the disarm it would answer

# How a pick may end that leaves the arm in a state nobody vouched for: it stays disarmed.
DISARMING_REASONS = frozenset({"deadman", "protective_stop", "emergency_stop", "driver_error", HALT_TIMEOUT})


@dataclass(frozen=True)
class Decision:
    """``start`` a pick; ``reject`` a command (status rejected, ``reason``); ``stop`` the pick now
    (``reason``); ``recover`` the arm, then report :meth:`ArmSafety.on_recovered`; ``refuse`` a
    heartbeat (counted, ``reason``); ``none``: nothing to do."""

    action: str
    reason: str = ""


NONE = Decision("none")


def heartbeat_source(key: str, robot: str) -> Source:
    """Classify a heartbeat's key exactly: the plain heartbeat key or the re-arm key of ``robot`` and
    one concrete camera name, else OTHER (a key with wildcards is never a heartbeat or a re-arm)."""
    parts = key.split("/")
    if len(parts) < 3 or "*" in key or "$" in key:
        return Source.OTHER
    camera = parts[2]
    if key == keys.ARM_HEARTBEAT.key(robot, camera):
        return Source.HEARTBEAT
    if key == keys.rearm_key(robot, camera):
        return Source.REARM
    return Source.OTHER


class ArmSafety:
    def __init__(self, deadman_s: float, now_s: float) -> None:
        self.deadman_s = deadman_s  # 0: no deadman
        self.state = State.IDLE
        self.picking = False  # a pick has started and not yet returned (also while it brakes, disarmed)
        self.last_heard_s = now_s  # the last command or plain heartbeat
        self.disarmed_by = ""  # why the arm is disarmed
        self._recovering = False  # a ``recover`` decision is out; only its report can re-arm
        self.commander_epoch = 0  # the epoch of the command being picked: only its heartbeats count
        self.counts: Counter[str] = Counter()

    def disarm(self, reason: str) -> None:
        """The service disarms (its halt did not return in time): a pick in flight stops at its next
        safe point, and only a re-arm re-arms."""
        if self.state is not State.DISARMED:
            self._disarm(reason)

    def restore(self, disarmed_by: str) -> None:
        """Start disarmed (a previous life ended mid-pick or disarmed): only a re-arm leaves it."""
        self._disarm(disarmed_by)

    def _no(self, action: str, reason: str) -> Decision:
        self.counts[reason] += 1
        return Decision(action, reason)

    def _disarm(self, reason: str) -> None:
        self.state = State.DISARMED
        self.disarmed_by = reason

    def on_command(self, now_s: float, epoch: int = 0) -> Decision:
        if not self.picking or epoch == self.commander_epoch:
            self.last_heard_s = now_s  # a command is proof of life too (of its commander's pick)
        if self.state is State.DISARMED:
            return self._no("reject", "disarmed")
        if self.picking:
            return self._no("reject", "busy")
        self.state, self.picking, self.commander_epoch = State.EXECUTING, True, epoch
        return Decision("start")

    def on_heartbeat(self, source: Source, rearm: bool, now_s: float, epoch: int = 0) -> Decision:
        if source is Source.OTHER:
            return self._no("refuse", "bad_key")
        if source is Source.HEARTBEAT:
            if rearm:  # only the operator re-arms; a pose consumer that tries is neither obeyed nor heard
                return self._no("refuse", "rearm_not_operator")
            if self.picking and epoch != self.commander_epoch:  # not the commander of this pick
                return self._no("refuse", "wrong_epoch")
            self.last_heard_s = now_s
            return NONE
        if not rearm:
            return self._no("refuse", "not_a_rearm")
        if self.state is not State.DISARMED:
            return self._no("refuse", "not_disarmed")
        if self.picking:  # the stopped pick has not returned yet: re-arm once it has
            return self._no("refuse", "still_stopping")
        self._recovering = True
        return Decision("recover")

    def on_recovered(self, ok: bool, now_s: float) -> Decision:
        """The service's report after a ``recover`` decision: the arm is ready again (or not)."""
        asked, self._recovering = self._recovering, False
        if not asked:
            return self._no("refuse", "recovery_not_asked")
        if not ok:
            return self._no("refuse", "recovery_failed")
        if self.state is State.DISARMED and not self.picking:
            self.state, self.disarmed_by = State.IDLE, ""
            self.last_heard_s = now_s
        return NONE

    def on_tick(self, now_s: float) -> Decision:
        """A safe point of a pick: go on (``none``) or ``stop`` now."""
        if not self.picking:
            return NONE
        if self.state is State.DISARMED:
            return Decision("stop", self.disarmed_by)
        if self.deadman_s and now_s - self.last_heard_s > self.deadman_s:
            self._disarm("deadman")
            self.counts["deadman"] += 1
            return Decision("stop", "deadman")
        return NONE

    def on_pick_done(self, reason: str) -> Decision:
        """The pick returned (``reason`` "" on success, else why it failed)."""
        if not self.picking:
            return NONE
        self.picking = False
        if self.state is State.EXECUTING:
            if reason in DISARMING_REASONS:
                self._disarm(reason)
            else:
                self.state = State.IDLE
        return NONE
