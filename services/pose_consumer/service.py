from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.pose_consumer.config import PoseConsumerConfig
from services.pose_consumer.core import TargetBook, check_grasp
from services.pose_consumer.occupancy import OccupancyMap
from services.pose_consumer.tracking import FruitTracker
from services.runtime import metrics as mn
from services.runtime.accounting import trail_latency
from services.runtime.bounds import MAX_LIVE_TOKENS, valid_name
from services.runtime.bus import Bus
from services.runtime.camera_ledgers import CameraLedgers
from services.runtime.geometry import platform_travel_m
from services.runtime.metrics import BUDGET_S, pipeline_metrics
from services.runtime.service import Service

log = logging.getLogger(__name__)

DECIDE_EVERY_S = 0.5  # the next target is chosen again at least this often with nothing new


class PoseConsumer(Service):
    name = "pose_consumer"

    def __init__(self, cfg: PoseConsumerConfig, bus: Bus | None = None) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.pipeline = pipeline_metrics(self.metrics.registry)
        # The one ledger (services/runtime/accounting.py), fed by the camera's own CameraStatus as well:
        # every frame it counts reaches pomona_frames_accounted_total (PomonaFramesLost) through _counted.
        self.ledgers = CameraLedgers(
            lost_after_s=cfg.lost_after_s, cameras=(self.camera,), on_count=self._counted
        )
        self.occupancy = OccupancyMap(cfg.occupancy)
        self.book = TargetBook(cfg.checks, cfg.max_queue, cfg.checks.max_attempts, cfg.arm, self.occupancy)
        self._blocked_counted = 0
        tc = cfg.tracking
        self.tracker = FruitTracker(tc.gate_m, tc.max_missed, tc.confirm_hits, count_hits=tc.count_hits)
        # The recent frames' fitted spheres the tracker gave no fruit id (centres (K, 3), radii (K,)): a
        # neighbour the camera sees is something the gripper can hit, known to the tracker or not.
        self._untracked_fits: deque[tuple[np.ndarray, np.ndarray]] = deque(
            maxlen=max(cfg.checks.untracked_fit_frames, 1)
        )
        self.pipeline.arm_picks.labels("succeeded")  # exported from the start: picks per minute reads 0
        self._lock = threading.Lock()
        # (command_id, target_id, give-up monotonic s): accept_timeout_s after sending, then the arm's own
        # estimate of the pick plus command_margin_s once it accepted.
        self._in_flight: tuple[int, int, float] | None = None
        self._send_after_s = 0.0  # monotonic: no command before this (after an arm's refusal)
        # The next target is chosen when something changed (new poses, an arm's answer), not on every
        # turn of the loop: a dense tree's choice checks every ready fruit's approach. At the latest
        # every DECIDE_EVERY_S (a blocked fruit's hold, a refusal's back-off run out).
        self._decide = True
        self._next_decision_s = 0.0
        self._next_command = 1
        # Command ids start at 1 in every life: statuses are matched on (this life's epoch, id), so an
        # earlier life's "succeeded" can never close a new command.
        self.epoch = m.new_epoch()
        self._last_budget_warning = 0.0
        self.arm_results: dict[str, int] = {}
        self._arm_reasons: set[str] = set()

    def setup(self) -> None:
        # Every frame's poses, in order (a FIFO, not the newest value): each is a view for the tracker and
        # the end of its frame's ledger, which observers (pomona up, the eval) keep too, and a frame the
        # pose consumer skipped would be processed in theirs and dropped in its own. The stages before it
        # shed (one latest-value slot each), so poses come no faster than they are made, and one costs
        # a few ms here (issue 40: the book matched in one numpy pass, the next target chosen on change).
        self.subscribe(keys.GRASPS, keys.GRASPS.any_key(self.robot, self.camera), self._on_grasps)
        self.subscribe(keys.DROPPED, keys.DROPPED.any_key(self.robot, self.camera), self._on_dropped)
        self.subscribe(keys.ARM_STATUS, keys.ARM_STATUS.any_key(self.robot, self.camera), self._on_status)
        self.subscribe(
            keys.FRAMES_SKIPPED,
            keys.FRAMES_SKIPPED.any_key(self.robot, self.camera),
            lambda msg, key, recv_ns: self.ledgers.skip(msg),
            count_in=False,
        )
        self.subscribe(
            keys.CAMERA_STATUS,
            keys.CAMERA_STATUS.any_key(self.robot, self.camera),
            self._on_camera_status,
            count_in=False,
        )
        self._live: set[str] = set()
        self._handles.append(
            self.bus.watch_liveliness(keys.liveliness_pattern(self.robot, "*"), self._on_live)
        )

    def _on_live(self, key: str, alive: bool) -> None:
        """Keep ``pomona_live_instances{stage}`` = live instances of each service seen on the bus (at most
        ``bounds.MAX_LIVE_TOKENS`` tokens; a service name not of the pipeline counts as "other")."""
        service = mn.label(key.split("/")[-2], mn.stage_labels())
        with self._lock:
            if alive and key not in self._live and len(self._live) >= MAX_LIVE_TOKENS:
                self.metrics.bad(mn.TOO_MANY_TOKENS)
                return
            (self._live.add if alive else self._live.discard)(key)
            n = sum(1 for k in self._live if mn.label(k.split("/")[-2], mn.stage_labels()) == service)
        self.pipeline.live_instances.labels(service).set(n)

    # -- frame accounting and latency ------------------------------------------------------------
    def _counted(self, camera: str, outcome: str, stage: str, reason: str, n: int) -> None:
        """The ledger counted ``n`` frames (its labels: known stage and reason names, else "other"). A
        frame declared lost whose outcome came after all is -1 lost: a counter only goes up, so that
        shows as ``frame_found_after_lost`` instead."""
        if n > 0:
            self.pipeline.accounted.labels(outcome, stage, reason).inc(n)

    def _on_camera_status(self, msg: m.CameraStatus, key: str, recv_ns: int) -> None:
        self.ledgers.camera_status(msg)  # one that is refused is counted from the ledger's refusals

    def _on_dropped(self, msg: m.FrameDropped, key: str, recv_ns: int) -> None:
        outcome = self.ledgers.resolve(msg.header, "dropped", msg.stage, msg.reason)
        if outcome is not None and outcome.found_after_lost:
            self.metrics.bad("frame_found_after_lost")

    def _on_grasps(self, msg: m.GraspPoses, key: str, recv_ns: int) -> None:
        t0 = time.perf_counter()
        now_ns = time.time_ns()
        outcome = self.ledgers.resolve(msg.header, "processed")
        if outcome is None:
            return  # a duplicate delivery: already accounted for
        if outcome.found_after_lost:  # counted lost before: an earlier outcome claimed a later id
            self.metrics.bad("frame_found_after_lost")
        if outcome.overturned_drop:  # a drop notice came first (forged, early): the poses are used
            self.metrics.bad(mn.EARLY_DROP)
        lat = trail_latency(msg.header, now_ns)
        self.pipeline.clock_skew.set(max(0.0, -lat.e2e_s))
        self.pipeline.e2e.observe(max(0.0, lat.e2e_s))
        for stage, seconds in lat.stages_s.items():  # trail names are the sender's: only known ones
            self.pipeline.stage.labels(mn.label(stage, mn.stage_labels())).observe(seconds)
        self.pipeline.stage.labels("bus").observe(lat.transit_s)
        if lat.e2e_s > BUDGET_S:
            self.pipeline.over_budget.inc()
            if time.monotonic() - self._last_budget_warning > self.cfg.budget_warn_every_s:
                self._last_budget_warning = time.monotonic()
                worst = max(lat.stages_s.items(), key=lambda kv: kv[1], default=("?", 0.0))
                log.warning(
                    "frame %d over the %.2f s budget: %.3f s capture-to-pose (slowest stage %s %.3f s)",
                    msg.header.frame_id,
                    BUDGET_S,
                    lat.e2e_s,
                    worst[0],
                    worst[1],
                )
        self._take_poses(msg, lat.e2e_s)
        self.metrics.observe_processing(time.perf_counter() - t0)

    def _track(self, msg: m.GraspPoses) -> tuple[list[int], list[np.ndarray | None], m.FruitTracks]:
        """Base-frame poses of the message's grasps (None: no mounting known) and their fruit ids (0: not
        a trackable fruit)."""
        tc = self.cfg.tracking
        poses, centres, radii, rows = [], [], [], []
        for g in msg.grasps:
            T = g.T_base_grasp  # the camera's mounting came with the frame
            poses.append(T)
            if T is None:
                continue
            # The sphere centre in the base frame: the grasp's camera pose gives the camera's.
            c = np.full(3, np.nan)
            if np.isfinite(T).all() and np.isfinite(g.T_camera_grasp).all():
                R_cg, t_cg = g.T_camera_grasp[:3, :3], g.T_camera_grasp[:3, 3]
                # centre in the grasp frame, then in the base frame (rigid transforms: R^-1 = R^T)
                c_grasp = R_cg.T @ (g.centre_m.astype(np.float64) - t_cg)
                c = T[:3, :3] @ c_grasp + T[:3, 3]
            if np.isfinite(c).all() and tc.min_radius_m <= g.radius_m <= tc.max_radius_m:
                centres.append(c)
                radii.append(g.radius_m)
                rows.append(len(poses) - 1)
        before = self.tracker.n_counted
        ids = self.tracker.update(np.reshape(centres, (-1, 3)), np.asarray(radii, np.float64))
        if self.tracker.n_counted > before:
            self.pipeline.fruits_counted.inc(self.tracker.n_counted - before)
        if self.cfg.checks.untracked_fit_frames > 0:
            loose = np.asarray(ids) == 0
            self._untracked_fits.append(
                (np.reshape(centres, (-1, 3))[loose], np.asarray(radii, np.float64)[loose])
            )
        fruit_ids = [0] * len(poses)
        for row, fid in zip(rows, ids):
            fruit_ids[row] = int(fid)
        tracks = m.FruitTracks(
            header=m.reply_header(msg.header, m.FruitTracks.SCHEMA, trail=[]),
            fruits=[
                m.TrackedFruit(
                    detection_index=msg.grasps[row].detection_index,
                    fruit_id=int(fid),
                    position_m=c,
                    count_id=int(cid),
                )
                # the fruit's filtered centre (its track's state), not this frame's fit
                for row, fid, c, cid in zip(
                    rows, ids, self.tracker.last_positions_m, self.tracker.last_count_ids
                )
            ],
            n_counted=self.tracker.n_counted,
            merged_count_ids=list(self.tracker.merged_count_ids),
        )
        return fruit_ids, poses, tracks

    def _observe_canopy(self, msg: m.GraspPoses) -> None:
        """The frame's obstacle points into the occupancy map, in the base frame (its camera mounting)."""
        T = msg.T_base_camera
        if not self.cfg.occupancy.enabled or T is None or not np.isfinite(T).all():
            return
        pts = msg.obstacle_points_m.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        self.occupancy.add(pts, T[:3, 3])

    def _take_poses(self, msg: m.GraspPoses, age_s: float) -> None:
        now = time.monotonic()
        travel = None
        if self.cfg.workspace.follow_platform and msg.T_base_camera is not None:
            travel = platform_travel_m(msg.T_base_camera)
        with self._lock:
            self._observe_canopy(msg)
            fruit_ids, poses, tracks = self._track(msg)
            tracks.blocked_ids = [t.target_id for t in self.book.targets if t.blocked and t.state == "queued"]
            for g, T, fruit_id in zip(msg.grasps, poses, fruit_ids):
                if T is None:  # no camera mounting came with the frame: no base-frame pose
                    reason = "no_mounting"
                else:
                    reason = check_grasp(g, T, age_s, self.cfg.checks, self.cfg.workspace, travel)
                if reason is None and fruit_id == 0:
                    reason = "not_tracked"
                if reason is None:
                    reason = self.book.offer(fruit_id, T, g.radius_m, now, msg.header.stamp_ns, grasp=g)
                if reason is not None:
                    self.pipeline.poses_rejected.labels(reason).inc()
            self._decide = True
        self.bus.put(
            keys.FRUIT_TRACKS,
            keys.FRUIT_TRACKS.key(self.robot, self.camera),
            codec.encode(tracks),
        )

    # -- the arm ---------------------------------------------------------------------------------
    def _on_status(self, msg: m.ArmStatus, key: str, recv_ns: int) -> None:
        self._decide = True
        if msg.header.epoch != self.epoch or not 0 < msg.command_id < self._next_command:
            self.metrics.bad("unknown_command")  # another life's status, or one for a command never sent
            return
        if msg.state not in m.ARM_TERMINAL_STATES:
            if msg.state == "accepted":
                with self._lock:
                    if self._in_flight and self._in_flight[0] == msg.command_id:
                        wait_s = (
                            msg.duration_s + self.cfg.command_margin_s
                            if msg.duration_s > 0
                            else self.cfg.command_timeout_s
                        )
                        self._in_flight = (*self._in_flight[:2], time.monotonic() + wait_s)
            return
        with self._lock:
            if (
                self._in_flight
                and self._in_flight[0] == msg.command_id
                and msg.state == "rejected"
                and msg.reason in self.cfg.checks.refusals_not_attempts
            ):
                self.book.refused(self._in_flight[1])
                self._in_flight = None
                self._send_after_s = time.monotonic() + self.cfg.checks.refused_backoff_s
            elif self._in_flight and self._in_flight[0] == msg.command_id:
                self.book.finish(
                    self._in_flight[1],
                    time.monotonic(),
                    picked=msg.state == "succeeded",
                    retry=msg.reason not in self.cfg.checks.no_retry_reasons,
                    stamp_ns=msg.header.stamp_ns,
                    reason=msg.reason,
                )
                self._in_flight = None
        self.pipeline.arm_picks.labels(
            msg.state if msg.state != "failed" else f"failed_{self._arm_reason(msg.reason or 'unknown')}"
        ).inc()
        self.arm_results[msg.state] = self.arm_results.get(msg.state, 0) + 1

    def _arm_reason(self, reason: str) -> str:
        """An arm's failure reason as a label: the first ``MAX_ARM_REASONS`` valid names, else "other"."""
        if reason in self._arm_reasons:
            return reason
        if not valid_name(reason) or len(self._arm_reasons) >= mn.MAX_ARM_REASONS:
            return mn.OTHER
        self._arm_reasons.add(reason)
        return reason

    def _maybe_send(self) -> None:
        now = time.monotonic()
        with self._lock:
            if self._in_flight is not None:
                if now < self._in_flight[2]:
                    return
                log.warning("arm command %d timed out (no answer from the arm in time)", self._in_flight[0])
                self.pipeline.arm_picks.labels("timeout").inc()
                self.book.finish(self._in_flight[1], now, picked=False)
                self._in_flight = None
                self._decide = True
            if now < self._send_after_s:
                return
            if not self._decide and now < self._next_decision_s:
                return
            self._decide, self._next_decision_s = False, now + DECIDE_EVERY_S
            target = self.book.next_target(now, self._obstacles())
            if self.book.blocked_skips > self._blocked_counted:  # never sent: counted by reason
                self.pipeline.poses_rejected.labels("blocked").inc(
                    self.book.blocked_skips - self._blocked_counted
                )
                self._blocked_counted = self.book.blocked_skips
            if target is None:
                return
            self.book.send(target)
            command_id = self._next_command
            self._next_command += 1
            self._in_flight = (command_id, target.target_id, now + self.cfg.accept_timeout_s)
        cmd = m.ArmCommand(
            header=m.make_header(
                m.ArmCommand.SCHEMA, self.robot, self.camera, command_id, target.stamp_ns, epoch=self.epoch
            ),
            command_id=command_id,
            target_id=target.target_id,
            T_base_grasp=target.T_base_grasp,
            radius_m=float(target.radius_m),
            approach_speed_m_s=self.cfg.arm.approach_speed_m_s,
            sent_ns=time.time_ns(),  # the arm refuses it once older than its max_command_age_s
        )
        self.bus.put(keys.ARM_COMMAND, keys.ARM_COMMAND.key(self.robot, self.camera), codec.encode(cmd))
        self.metrics.count_out()

    def _obstacles(self) -> tuple[np.ndarray, np.ndarray]:
        """What the gripper may hit (centres (K, 3), radii (K,)): the tracker's fruit seen in its last few
        frames, and every sphere of the last ``untracked_fit_frames`` frames it gave no fruit id. The
        tracker leaves a neighbour's fit without an id when it falls in a known fruit's gate (a smaller
        apple touching a larger one), or while it is tentative: the collisions on a row were shallow
        hits on such neighbours, fully visible and fitted to a few mm, which the check never saw."""
        live = [tr for tr in self.tracker.tracks if tr.confirmed and tr.missed <= 3]
        C = [np.reshape([tr.x for tr in live], (-1, 3))] + [c for c, _ in self._untracked_fits]
        R = [np.array([tr.radius_m for tr in live], np.float64)] + [r for _, r in self._untracked_fits]
        return np.concatenate(C), np.concatenate(R)

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if not self.cfg.heartbeat_s or now - getattr(self, "_last_heartbeat", 0.0) < self.cfg.heartbeat_s:
            return
        self._last_heartbeat = now
        self._heartbeat_seq = getattr(self, "_heartbeat_seq", 0) + 1
        hb = m.ArmHeartbeat(
            header=m.make_header(
                m.ArmHeartbeat.SCHEMA,
                self.robot,
                self.camera,
                self._heartbeat_seq,
                time.time_ns(),
                epoch=self.epoch,  # keeps alive only this life's command
            ),
            sender=self.instance,
            seq=self._heartbeat_seq,
        )
        self.bus.put(keys.ARM_HEARTBEAT, keys.ARM_HEARTBEAT.key(self.robot, self.camera), codec.encode(hb))

    def step(self) -> None:
        self.dispatch_inbox(0.02)
        self.ledgers.expire()  # lost ranges reach the counter through _counted
        for reason, n in self.ledgers.take_refused().items():  # forged or implausible: PomonaBadMessages
            self.metrics.bad_messages.labels(self.name, self.instance, reason).inc(n)
        self._maybe_send()
        self._heartbeat()
