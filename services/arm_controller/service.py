from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SAFE_POINT_S, ArmController, make_arm
from services.arm_controller.commands import CommandGate, command_sent_ns
from services.arm_controller.config import ArmControllerConfig
from services.arm_controller.safety import (
    HALT_TIMEOUT,
    REARM_BEFORE_DISARM,
    STALE_AT_START,
    STALE_HEARTBEAT,
    STALE_REARM,
    STATE_NOT_SAVED,
    ArmSafety,
    Source,
    State,
    heartbeat_source,
)
from services.arm_controller.state_file import STATE_FILE, SafetyStateFile
from services.runtime.bus import Bus
from services.runtime.config import ConfigError
from services.runtime.freshness import age_verdict
from services.runtime.geometry import platform_travel_m
from services.runtime.service import Incoming, Service

log = logging.getLogger(__name__)

__all__ = ["COMMAND_INBOX", "HALT_TIMEOUT_S", "STATE_FILE", "ArmControllerService"]

# Commands waiting for the loop: more than this while the loop is busy means a runaway sender; the
# oldest are pushed out and answered ``rejected``/``inbox_full`` (never run late).
COMMAND_INBOX = 16
# The longest the service waits for the arm's halt call (it runs on a worker thread): past it the arm is
# marked disarmed (``halt_timeout``) and the robot-side watchdog is what stops it.
HALT_TIMEOUT_S = 0.2


class ArmControllerService(Service):
    """One pick at a time, under the safety state machine (``safety.ArmSafety``).

    Subscriptions only enqueue (``Service.subscribe``); every handler, and every status put, runs on
    the service loop: in :meth:`step`, and during a pick at each of its safe points
    (:meth:`should_stop`), so commands and re-arms that come while the arm moves are handled then
    (plain heartbeats are taken at receipt, below).
    A command while the arm is busy is rejected ``busy`` and a command while it is disarmed ``disarmed``:
    none is ever queued to run later. The deadman stops a pick and disarms; only the operator's re-arm
    key re-arms, after the arm recovered (a UR leaves its protective stop). Statuses echo the command's
    ``header.epoch`` and ``command_id`` (the pose consumer matches them on both).

    Before the state machine, :class:`commands.CommandGate` refuses what no arm should run (stale,
    duplicate, foreign, out of the workspace, not a rotation). The deadman never waits for the bus: plain
    heartbeats are taken at receipt on Zenoh's thread (``on_receipt``), and a deadman thread ticks the
    state machine and halts the arm itself, so a put blocked by a stalled router cannot keep a pick
    moving. The systemd watchdog and the arm's own (a UR's RTDE watchdog) are kicked at every safe point
    of a pick. With ``state_dir`` the safety state survives the process: killed mid-pick, it starts
    disarmed.
    """

    name = "arm_controller"

    def __init__(
        self,
        cfg: ArmControllerConfig,
        bus: Bus | None = None,
        arm: ArmController | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
        halt_timeout_s: float = HALT_TIMEOUT_S,
    ) -> None:
        if cfg.arm == "ur" and not cfg.state_dir:
            raise ConfigError(
                'arm_controller: arm = "ur" needs state_dir (where the safety state survives a crash, '
                "e.g. /var/lib/pomona/arm_controller): without it a controller killed mid-pick restarts armed"
            )
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.arm = arm
        self._clock = clock
        self._wall_ns = wall_ns  # the wall clock commands are aged against (tests step it)
        self.halt_timeout_s = halt_timeout_s
        self.safety = ArmSafety(cfg.deadman_s, clock())
        # The state machine is shared by the loop, Zenoh's thread (heartbeats) and the deadman thread.
        self._lock = threading.RLock()
        # State saves, one at a time, each of a snapshot taken under ``_lock`` (never held while writing):
        # order ``_save_lock`` then ``_lock``, never the other way round.
        self._save_lock = threading.Lock()
        self.save_failed = False  # the last save failed: no pick starts until one succeeds
        self.disarmed_at_ns = 0  # wall clock of the current disarm (0: armed); a re-arm must be later
        self._halt_worker: threading.Thread | None = None
        self._halted_this_pick = False
        self.gate = CommandGate(
            self.robot, self.camera, cfg.max_command_age_s, cfg.max_clock_skew_s, cfg.workspace, cfg.spec
        )
        self._started: m.ArmCommand | None = None  # accepted by the state machine; step() runs it
        self._picking: m.ArmCommand | None = None
        self._deadman_thread: threading.Thread | None = None
        self.deadman_stops: list[float] = []  # clock() of each deadman stop (tests, diagnostics)
        self.state_file = SafetyStateFile(cfg.state_dir) if cfg.state_dir else None
        self.restored_disarmed = ""  # why this life started disarmed ("": it did not)
        self._restore()

    def _restore(self) -> None:
        if self.state_file is None:
            return
        data = self.state_file.load()
        if data is None:
            return
        newest = data.get("newest_command")
        if isinstance(newest, list) and len(newest) == 2 and all(isinstance(v, int) for v in newest):
            self.gate.restore((newest[0], newest[1]))  # a command seen by the last life is a duplicate now
        if data.get("picking") or data.get("state") == State.EXECUTING:
            why = "restarted_mid_pick"
        elif data.get("state") == State.DISARMED:
            why = str(data.get("disarmed_by") or "disarmed")
        else:
            return
        self.safety.restore(why)
        self.restored_disarmed = why
        at = data.get("disarmed_at_ns")
        # Not known (an older file, a pick cut short): the restart itself; a re-arm sent before it is refused.
        self.disarmed_at_ns = at if isinstance(at, int) and why != "restarted_mid_pick" else self._wall_ns()
        last = (
            f"ended mid-pick (command {data.get('command')})"
            if why == "restarted_mid_pick"
            else "was disarmed"
        )
        log.error(
            "starting DISARMED: the last life %s (%s); check the arm, then `pomona arm rearm`", last, why
        )

    def _snapshot(self) -> dict:
        """The state to save (under ``_lock``); notes when a disarm began."""
        if self.safety.state is State.DISARMED:
            self.disarmed_at_ns = self.disarmed_at_ns or self._wall_ns()
        else:
            self.disarmed_at_ns = 0
        cmd = self._picking or self._started
        return {
            "state": str(self.safety.state),
            "picking": self.safety.picking,
            "disarmed_by": self.safety.disarmed_by,
            "disarmed_at_ns": self.disarmed_at_ns,
            "command": [cmd.header.epoch, cmd.command_id] if cmd is not None else None,
            "newest_command": list(self.gate.newest),
        }

    def _persist(self) -> bool:
        """Save the safety state (a file, never the bus); True when it is durable. Never under ``_lock``:
        a slow disk holds only other saves, never a heartbeat, a safe point or a halt."""
        with self._save_lock:
            with self._lock:
                data = self._snapshot()
            if self.state_file is None:
                return True
            try:
                self.state_file.save(data)
            except OSError:  # a full or read-only disk: no pick starts until a save works again
                self.save_failed = True
                self.metrics.bad(STATE_NOT_SAVED)
                log.exception("could not save the safety state to %s", self.state_file.path)
                return False
            self.save_failed = False
            return True

    @property
    def disarmed(self) -> bool:
        return self.safety.state is State.DISARMED

    def setup(self) -> None:
        if self.arm is None:
            self.arm = make_arm(self.cfg.arm, self.cfg.sim, self.cfg.ur, self.cfg.spec)
        self.subscribe(
            keys.ARM_COMMAND,
            keys.ARM_COMMAND.any_key(self.robot, self.camera),
            self._on_command,
            capacity=COMMAND_INBOX,
            on_evicted=self._on_command_evicted,
        )
        self.subscribe(
            keys.ARM_HEARTBEAT,
            keys.ARM_HEARTBEAT.any_key(self.robot, self.camera),
            self._on_heartbeat,
            count_in=False,
            on_receipt=self._heartbeat_at_receipt,
        )
        if hasattr(self.arm, "observe_truth"):  # the simulated arm judges picks against the synthetic world
            self.subscribe(
                keys.SIM_TRUTH,
                keys.SIM_TRUTH.any_key(self.robot, self.camera),
                self._on_truth,
                count_in=False,
                latest=True,  # only the newest truth matters
                on_evicted=lambda _item: None,
            )

    def start(self) -> None:
        super().start()
        if self.cfg.deadman_s > 0:
            self._deadman_thread = threading.Thread(target=self._deadman_loop, name="deadman", daemon=True)
            self._deadman_thread.start()

    def _deadman_loop(self) -> None:
        """Tick the state machine between the loop's safe points; on a deadman stop, halt the arm from
        here (never behind a put: this thread publishes nothing)."""
        while not self.stop_event.wait(SAFE_POINT_S / 2):
            self._tick()

    def _halt(self, reason: str) -> None:
        """The one halt path (the deadman thread's and every safe point's): once per pick, the arm's
        ``halt`` on a worker thread, waited for at most ``halt_timeout_s``. A halt that does not return
        in time (a hung driver, a motion call holding the arm's lock) leaves the arm disarmed
        (``halt_timeout``); the robot-side watchdog stops it when the kicks stop."""
        halt = getattr(self.arm, "halt", None)
        with self._lock:  # the deadman thread and a safe point may both get here: one halts
            if halt is None or self._halted_this_pick:
                return
            self._halted_this_pick = True

        def run() -> None:
            try:
                halt(reason)
            except Exception:  # the pick's own safe point stops it too; a robot-side watchdog backs both
                log.exception("halting the arm (%s) failed", reason)

        worker = self._halt_worker
        if worker is None or not worker.is_alive():  # never a second one behind a halt still stuck
            worker = self._halt_worker = threading.Thread(target=run, name="halt", daemon=True)
            worker.start()
            worker.join(self.halt_timeout_s)
        if worker.is_alive():
            with self._lock:
                self.safety.disarm(HALT_TIMEOUT)
            self.metrics.drop(HALT_TIMEOUT)
            log.error(
                "halting the arm (%s) did not return within %.2f s: disarmed; the robot-side watchdog "
                "stops it", reason, self.halt_timeout_s,
            )  # fmt: skip
            self._persist()

    def _tick(self) -> str | None:
        """Ask the state machine at a safe point (either thread): None to go on, else why to stop, after
        halting the arm. The deadman is counted and logged once, by the thread that saw it fire: it
        halts first and persists after (a slow disk never delays the halt)."""
        with self._lock:
            was = self.safety.state
            d = self.safety.on_tick(self._clock())
            fired = d.action == "stop" and was is State.EXECUTING and d.reason == "deadman"
            if fired:
                self.deadman_stops.append(self._clock())
        if d.action != "stop":
            return None
        self._halt(d.reason)
        if fired:
            self.metrics.drop("deadman")
            log.error(
                "deadman: nothing from the pose consumer for %.1f s while moving: arm stopped and "
                "disarmed until `pomona arm rearm`",
                self._clock() - self.safety.last_heard_s,
            )
            self._persist()
        return d.reason

    def _heartbeat_at_receipt(self, hb: m.ArmHeartbeat, key: str, recv_ns: int) -> bool:
        """On Zenoh's thread: a plain heartbeat is timed here, at receipt, and never queued behind the
        loop. Anything else under the topic (re-arms, bad keys) goes to the loop."""
        if hb.rearm or heartbeat_source(key, self.robot) is not Source.HEARTBEAT:
            return False
        age_s = (recv_ns - hb.header.stamp_ns) / 1e9
        if age_verdict(age_s, self.cfg.max_command_age_s, self.cfg.max_clock_skew_s) is not None:
            self.metrics.bad(STALE_HEARTBEAT)  # a replayed or held-up heartbeat is no proof of life
            return True
        with self._lock:
            d = self.safety.on_heartbeat(Source.HEARTBEAT, False, self._clock(), hb.header.epoch)
        if d.action == "refuse":
            self.metrics.bad(d.reason)  # wrong_epoch: another commander's heartbeat during a pick
        return True

    def _on_truth(self, truth: m.SimTruth, key: str, recv_ns: int) -> None:
        self.arm.observe_truth(truth.apples)
        if self.cfg.workspace.follow_platform and truth.T_base_camera is not None:
            travel = platform_travel_m(truth.T_base_camera)
            self.gate.travel_m = self.arm.travel_m = travel

    def _status(self, cmd: m.ArmCommand, state: str, reason: str = "", duration_s: float = 0.0) -> None:
        """Answer a command (on the loop's thread; a reliable put may block on a stalled router, which
        is why nothing safety-critical waits for it)."""
        status = m.ArmStatus(
            header=m.make_header(
                m.ArmStatus.SCHEMA,
                cmd.header.robot,
                cmd.header.camera,
                cmd.header.frame_id,
                time.time_ns(),
                epoch=cmd.header.epoch,  # statuses are matched on (epoch, command_id)
            ),
            command_id=cmd.command_id,
            state=state,
            reason=reason,
            duration_s=duration_s,
        )
        self.bus.put(
            keys.ARM_STATUS, keys.ARM_STATUS.key(cmd.header.robot, cmd.header.camera), codec.encode(status)
        )
        self.metrics.count_out()

    # -- handlers (on the loop thread) -----------------------------------------------------------
    def _on_command(self, cmd: m.ArmCommand, key: str, recv_ns: int) -> None:
        with self._lock:
            # Aged at receipt (Zenoh's thread): the time it waited in our own inbox is ours, not the
            # commander's; a replayed or held-up command is as old at receipt.
            why = self.gate.check(cmd, key, recv_ns)
            d = self.safety.on_command(self._clock(), cmd.header.epoch) if why is None else None
            if d is not None and d.action == "start":
                self._started = cmd
        # The pick starts only once "executing" is durable: a crash after the motion began finds it.
        if not self._persist() and d is not None and d.action == "start":
            with self._lock:
                self._started = None
                self.safety.on_pick_done(STATE_NOT_SAVED)
            self._persist()
            why = STATE_NOT_SAVED
        if why is not None:
            self.metrics.drop(why)
            age_s = (recv_ns - command_sent_ns(cmd)) / 1e9
            log.warning(
                "command %d (epoch %d) on %s refused: %s (sent %.3f s before it came)",
                *(cmd.command_id, cmd.header.epoch, key, why, age_s),
            )
            self._status(cmd, "rejected", why)
            return
        if d.action == "start":
            # The arm's own estimate of this pick: the pose consumer's deadline for the answer.
            estimate = getattr(self.arm, "estimate_s", None)
            est_s = estimate(cmd.T_base_grasp, cmd.radius_m, cmd.approach_speed_m_s) if estimate else 0.0
            self._status(cmd, "accepted", duration_s=est_s)
            return
        self.metrics.drop(d.reason)
        self._status(cmd, "rejected", d.reason)

    def _on_command_evicted(self, item: Incoming) -> None:
        self.metrics.drop("inbox_full")
        log.warning("command %d pushed out of a full inbox unhandled: rejected", item.message.command_id)
        self._status(item.message, "rejected", "inbox_full")

    def _on_heartbeat(self, hb: m.ArmHeartbeat, key: str, recv_ns: int) -> None:
        """Re-arms and refused heartbeats, on the loop (plain ones: :meth:`_heartbeat_at_receipt`)."""
        source = heartbeat_source(key, self.robot)
        if source is Source.REARM and hb.rearm:
            why = self._rearm_verdict(hb, recv_ns)
            if why is not None:
                self.metrics.bad(why)
                log.warning("re-arm by %s refused: %s", hb.sender, why)
                return
        with self._lock:
            d = self.safety.on_heartbeat(source, hb.rearm, self._clock(), hb.header.epoch)
        if d.action == "recover":
            self._recover(hb.sender)
        elif d.action == "refuse":
            if d.reason == "not_disarmed":  # `pomona arm rearm` repeats itself: the later ones find it armed
                log.debug("re-arm by %s: the arm is not disarmed", hb.sender)
                return
            self.metrics.bad(d.reason)  # a heartbeat nobody should send: PomonaBadMessages
            log.warning("heartbeat from %s on %s refused: %s", hb.sender, key, d.reason)

    def _rearm_verdict(self, hb: m.ArmHeartbeat, recv_ns: int) -> str | None:
        """A re-arm is aged like a command, and answers one disarm: it must be sent after it began
        (``disarmed_at_ns``). A replayed or held-up re-arm is refused, never obeyed."""
        age_s = (recv_ns - hb.header.stamp_ns) / 1e9
        if age_verdict(age_s, self.cfg.max_command_age_s, self.cfg.max_clock_skew_s) is not None:
            return STALE_REARM
        with self._lock:
            if self.safety.state is State.DISARMED and hb.header.stamp_ns <= self.disarmed_at_ns:
                return REARM_BEFORE_DISARM
        return None

    def _recover(self, sender: str) -> None:
        """The operator re-armed: make the arm ready (an arm without ``recover``, the simulated one, is)."""
        recover = getattr(self.arm, "recover", None)
        why = None
        if recover is not None:
            try:
                why = recover()
            except Exception as exc:  # the driver failed: the arm stays disarmed, the operator may retry
                log.exception("re-arm by %s: recovering the arm failed", sender)
                why = type(exc).__name__
        with self._lock:
            d = self.safety.on_recovered(why is None, self._clock())
        self._persist()
        if why is None:
            log.warning("re-armed by %s", sender)
        else:
            self.metrics.drop(d.reason)
            log.error("re-arm by %s: the arm did not recover (%s); still disarmed, re-arm again", sender, why)

    # -- the pick ----------------------------------------------------------------------------------
    def _keepalive(self) -> None:
        """The loop is alive: the systemd watchdog and the arm's own (a UR's RTDE watchdog)."""
        self._watchdog.kick()
        keepalive = getattr(self.arm, "keepalive", None)
        if keepalive is not None:
            keepalive()

    def should_stop(self) -> str | None:
        """Asked by the arm at every safe point of a pick (services.arm_controller.arm.ShouldStop)."""
        self._keepalive()  # a pick is many safe points: the watchdog sees the loop alive throughout
        self.drain_inbox()  # commands (rejected busy) and re-arms that came during the pick
        if self.stop_event.is_set():
            self._halt("stopped")
            return "stopped"
        return self._tick()

    def step(self) -> None:
        self.dispatch_inbox(0.1)
        self._keepalive()
        cmd, self._started = self._started, None
        if cmd is not None:
            self._pick(cmd)

    def _stale_at_start(self, cmd: m.ArmCommand) -> bool:
        """Checked again when the motion would start (after the inbox and the status puts): the command
        is still fresh, its commander's life (epoch) the picking one and not ahead of our clock, the arm
        still executing it, and its state durable. (A later command, rejected ``busy`` meanwhile, does
        not cancel it.)"""
        now_ns = self._wall_ns()
        age_s = (now_ns - command_sent_ns(cmd)) / 1e9
        with self._lock:
            current = (
                self.safety.state is State.EXECUTING
                and self.safety.commander_epoch == cmd.header.epoch
                and 0 < cmd.header.epoch <= now_ns + self.cfg.max_clock_skew_s * 1e9
            )
        fresh = age_verdict(age_s, self.cfg.max_command_age_s, self.cfg.max_clock_skew_s) is None
        return not (fresh and current and not self.save_failed)

    def _pick(self, cmd: m.ArmCommand) -> None:
        self.metrics.in_progress.labels(self.name, self.instance).inc()
        t0 = time.perf_counter()
        reason = "driver_error"
        self._picking = cmd
        self._halted_this_pick = False
        try:
            self._status(cmd, "executing")
            if self._stale_at_start(cmd):
                reason = STALE_AT_START
                self.metrics.drop(STALE_AT_START)
                log.warning("command %d refused at its start: %s", cmd.command_id, STALE_AT_START)
                self._status(cmd, "rejected", STALE_AT_START)
                return
            result = self.arm.pick(cmd.T_base_grasp, cmd.radius_m, self.should_stop, cmd.approach_speed_m_s)
            reason = "" if result.success else result.reason
            self._status(cmd, "succeeded" if result.success else "failed", result.reason, result.duration_s)
        except Exception as exc:  # the driver failed: report it, disarm (the arm's state is unknown)
            log.exception("pick %d failed", cmd.command_id)
            self._status(cmd, "failed", type(exc).__name__)
        finally:
            with self._lock:
                self.safety.on_pick_done(reason)
                self._picking = None
            self._persist()
            if self.disarmed and self.safety.disarmed_by != "deadman":
                log.error("pick %d ended in %s: disarmed until `pomona arm rearm`", cmd.command_id, reason)
            self.metrics.in_progress.labels(self.name, self.instance).dec()
            self.metrics.observe_processing(time.perf_counter() - t0)

    def teardown(self) -> None:
        if self._deadman_thread is not None:
            self.stop_event.set()
            self._deadman_thread.join(timeout=2.0)
        if self.arm is not None:
            self.arm.close()
