"""What the monitor knows, fed by bus callbacks; :meth:`MonitorState.snapshot` is the page's JSON.

Bounded with no browser polling (under systemd it runs all season): a housekeeping thread expires the
frame ledger and trims the charts' windows every ``housekeep_s``, and every store has a hard cap.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, OrderedDict, deque

import numpy as np

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime import metrics as mn
from services.runtime.accounting import trail_latency
from services.runtime.bounds import MAX_LIVE_TOKENS, header_fault
from services.runtime.bus import Bus
from services.runtime.camera_ledgers import CameraLedgers
from services.runtime.image_transport import decompress
from services.runtime.metrics import BUDGET_S

WINDOW_S = 60.0  # the latency chart's span
FPS_WINDOW_S = 5.0
REPLAY_AFTER_NS = 10 * 10**9  # a pose published this long before it arrived comes from a recording
KEEP_FRAMES = 6  # raw frame payloads kept (bytes only: nothing is decoded until a browser asks)
# The latency chart's points at most: WINDOW_S at 30 frames/s; a faster stream keeps the newest.
MAX_POINTS = int(WINDOW_S * 30)
HOUSEKEEP_S = 1.0


class MonitorState:
    """Subscribes to one robot's camera: frames, detections, grasps, drops, liveliness."""

    def __init__(
        self,
        bus: Bus,
        robot: str = "harvester1",
        camera: str = "cam0",
        lost_after_s: float = 3.0,
        housekeep_s: float = HOUSEKEEP_S,
    ) -> None:
        self.robot, self.camera = robot, camera
        self.ledgers = CameraLedgers(lost_after_s=lost_after_s, cameras=(camera,))
        self.ledger = self.ledgers.for_camera(camera)
        self._lock = threading.Lock()
        # Keyed by (epoch, frame id): a restarted camera's ids start again (under systemd at 0).
        self._frames: OrderedDict[tuple[int, int], bytes] = OrderedDict()
        self._detections: OrderedDict[tuple[int, int], bytes] = OrderedDict()
        self._poses: OrderedDict[tuple[int, int], m.GraspPoses] = OrderedDict()
        self._latency: deque = deque(maxlen=MAX_POINTS)  # (wall time s, e2e s, {stage: s})
        self._processed_at: deque = deque(maxlen=MAX_POINTS)
        self._live_keys: set[str] = set()
        self.n_messages: Counter = Counter()
        self.bad: Counter = Counter()
        self.grasps_valid = 0
        self._overlay: tuple[tuple[int, int], bytes] | None = None
        self._handles = [
            bus.subscribe(keys.FRAME.any_key(robot, camera), self._on_frame),
            bus.subscribe(keys.DETECTIONS.any_key(robot, camera), self._on_detections),
            bus.subscribe(keys.GRASPS.any_key(robot, camera), self._on_grasps),
            bus.subscribe(keys.DROPPED.any_key(robot, camera), self._on_dropped),
            bus.subscribe(keys.FRAMES_SKIPPED.any_key(robot, camera), self._on_skipped),
            bus.subscribe(keys.CAMERA_STATUS.any_key(robot, camera), self._on_camera_status),
            bus.watch_liveliness(keys.liveliness_pattern(robot, "*"), self._on_live),
        ]

        self._stop = threading.Event()
        self._housekeeper = threading.Thread(
            target=self._housekeep_loop, args=(housekeep_s,), name="monitor-housekeeping", daemon=True
        )
        self._housekeeper.start()

    def _housekeep_loop(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            self.housekeep()

    def housekeep(self) -> None:
        """Expire the ledger (frames with no outcome become lost) and trim the windows."""
        self.ledgers.expire()
        with self._lock:
            self._trim()

    # -- bus callbacks: short, no decoding of frames ---------------------------------------------------
    def _frame_key(self, payload: bytes, key: str | None = None) -> tuple[int, int] | None:
        """(epoch, frame id) from the header only (the codec's reader: a frame's arrays stay views). With
        ``key``: a frame on the camera's own key, which confirms its camera life to the ledger."""
        try:
            h = codec.decode_header(payload, m.Header)
        except DecodeError:
            return None
        if key is not None:
            if not self._mine(h, key, "frame"):
                return None
            self.ledgers.frame_seen(h)
        return h.epoch, h.frame_id

    def _keep(self, store: OrderedDict, fid: tuple[int, int], item) -> None:
        store[fid] = item
        store.move_to_end(fid)
        while len(store) > KEEP_FRAMES:
            store.popitem(last=False)

    def _on_frame(self, key: str, payload: bytes) -> None:
        fid = self._frame_key(payload, key)
        with self._lock:
            self.n_messages["frame"] += 1
            if fid is None:
                self.bad["frame"] += 1
                return
            self._keep(self._frames, fid, payload)

    def _on_detections(self, key: str, payload: bytes) -> None:
        fid = self._frame_key(payload)
        with self._lock:
            self.n_messages["detections"] += 1
            if fid is not None:
                self._keep(self._detections, fid, payload)

    def _on_grasps(self, key: str, payload: bytes) -> None:
        now_ns = time.time_ns()
        try:
            msg = codec.decode(payload, m.GraspPoses)
        except DecodeError as exc:
            with self._lock:
                self.bad[f"grasps:{exc.reason}"] += 1
            return
        if not self._mine(msg.header, key, "grasps") or self.ledgers.resolve(msg.header, "processed") is None:
            return
        trail, end_ns = msg.header.trail, now_ns
        if trail and now_ns - trail[-1].pub_ns > REPLAY_AFTER_NS:
            # A replayed recording (pomona replay): its capture stamps are old, so the latency is the
            # recorded one, up to the last stage's publish time, not "now minus capture".
            end_ns = trail[-1].pub_ns
        lat = trail_latency(msg.header, end_ns)
        stages = {mn.label(k, mn.stage_labels()): v for k, v in lat.stages_s.items()}  # the sender's names
        stages["bus"] = lat.transit_s
        with self._lock:
            self.n_messages["grasps"] += 1
            self._latency.append((now_ns / 1e9, lat.e2e_s, stages))
            self._processed_at.append(time.monotonic())
            self.grasps_valid += sum(g.valid for g in msg.grasps)
            self._keep(self._poses, (msg.header.epoch, msg.header.frame_id), msg)

    def _mine(self, header: m.Header, key: str, what: str) -> bool:
        """A header of the watched camera, the key's own (one naming another, or another's key, is counted
        and left out: each camera name would add a ledger)."""
        if header_fault(header, key) is None and (header.robot, header.camera) == (self.robot, self.camera):
            return True
        with self._lock:
            self.bad[f"{what}:{mn.BAD_INPUT}"] += 1
        return False

    def _on_camera_status(self, key: str, payload: bytes) -> None:
        try:
            msg = codec.decode(payload, m.CameraStatus)
        except DecodeError as exc:
            with self._lock:
                self.bad[f"camera_status:{exc.reason}"] += 1
            return
        if self._mine(msg.header, key, "camera_status"):
            self.ledgers.camera_status(msg)

    def _on_skipped(self, key: str, payload: bytes) -> None:
        try:
            msg = codec.decode(payload, m.FramesSkipped)
        except DecodeError as exc:
            with self._lock:
                self.bad[f"frames_skipped:{exc.reason}"] += 1
            return
        if self._mine(msg.header, key, "frames_skipped"):
            self.ledgers.skip(msg)

    def _on_dropped(self, key: str, payload: bytes) -> None:
        try:
            msg = codec.decode(payload, m.FrameDropped)
        except DecodeError as exc:
            with self._lock:
                self.bad[f"dropped:{exc.reason}"] += 1
            return
        with self._lock:
            self.n_messages["dropped"] += 1
        if self._mine(msg.header, key, "dropped"):
            self.ledgers.resolve(msg.header, "dropped", msg.stage, msg.reason)

    def _on_live(self, key: str, alive: bool) -> None:
        with self._lock:
            if alive and key not in self._live_keys and len(self._live_keys) >= MAX_LIVE_TOKENS:
                self.bad[f"alive:{mn.TOO_MANY_TOKENS}"] += 1
                return
            (self._live_keys.add if alive else self._live_keys.discard)(key)

    # -- readers ------------------------------------------------------------------------------------
    def _trim(self) -> None:
        now_wall, now = time.time(), time.monotonic()
        while self._latency and now_wall - self._latency[0][0] > WINDOW_S:
            self._latency.popleft()
        while self._processed_at and now - self._processed_at[0] > FPS_WINDOW_S:
            self._processed_at.popleft()

    def snapshot(self) -> dict:
        self.ledgers.expire()
        totals = self.ledger.totals()
        with self._lock:
            self._trim()
            lat = list(self._latency)
            recent = list(self._processed_at)
            live = Counter(mn.label(k.split("/")[-2], mn.stage_labels()) for k in self._live_keys)
            overlay_key = self._overlay_candidate()
            grasps_valid = self.grasps_valid
            messages = dict(self.n_messages)
        fps = (len(recent) - 1) / max(1e-6, recent[-1] - recent[0]) if len(recent) >= 2 else 0.0
        e2e = np.array([e for _, e, _ in lat])
        stage_names = sorted({s for _, _, st in lat for s in st})
        stages = {s: float(np.median([st[s] for _, _, st in lat if s in st])) for s in stage_names}
        now = time.time()
        return {
            "robot": self.robot,
            "camera": self.camera,
            "budget_s": BUDGET_S,
            "window_s": WINDOW_S,
            "frames": {
                "accounted": sum(totals.values()),
                "processed": totals.get("processed", 0),
                "dropped": totals.get("dropped", 0),
                "lost": totals.get("lost", 0),
            },
            "drops_by_reason": dict(sorted(self.ledger.drops_by_reason().items())),
            "fps": round(fps, 2),
            "e2e_s": (
                {f"p{q}": float(np.percentile(e2e, q)) for q in (50, 95, 99)} | {"n": int(e2e.size)}
                if e2e.size
                else {"n": 0}
            ),
            "over_budget": int((e2e > BUDGET_S).sum()),
            "latency": [[round(t - now, 3), round(e, 4)] for t, e, _ in lat],
            "stages_s": stages,
            "live": dict(sorted(live.items())),
            "grasps_valid": grasps_valid,
            "messages": messages,
            "overlay_frame_id": overlay_key[1] if overlay_key else None,
        }

    def _overlay_candidate(self) -> tuple[int, int] | None:
        """The newest frame that has its frame payload and its outcome (grasps) or at least detections."""
        for store in (self._poses, self._detections):
            for fid in reversed(store):
                if fid in self._frames:
                    return fid
        return next(reversed(self._frames), None)

    def overlay_jpeg(self) -> tuple[int, bytes] | None:
        """(frame id, JPEG) of the newest drawable frame; drawn once per frame, whatever the page rate."""
        out = self._overlay_jpeg()
        return None if out is None else (out[0][1], out[1])

    def _overlay_jpeg(self) -> tuple[tuple[int, int], bytes] | None:
        from services.monitor.draw import draw_overlay, encode_jpeg

        with self._lock:
            fid = self._overlay_candidate()
            if fid is None:
                return None
            if self._overlay is not None and self._overlay[0] == fid:
                return self._overlay
            frame_b = self._frames[fid]
            det_b = self._detections.get(fid)
            poses = self._poses.get(fid)
        try:
            frame = decompress(codec.decode(frame_b, m.Frame))  # raw, or compressed for another box
            det = codec.decode(det_b, m.Detections) if det_b is not None else None
        except DecodeError as exc:
            with self._lock:
                self.bad[f"overlay:{exc.reason}"] += 1
            return None
        jpeg = encode_jpeg(draw_overlay(frame, det, poses))
        with self._lock:
            self._overlay = (fid, jpeg)
        return self._overlay

    def close(self) -> None:
        self._stop.set()
        self._housekeeper.join(2.0)
        for h in self._handles:
            h.close()
