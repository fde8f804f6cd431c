"""The Observer: watches the bus like an operator would (liveliness of every instance, the GraspPoses and
FrameDropped of every frame) and keeps the same frame ledger and latency figures as the pose consumer."""

from __future__ import annotations

import threading
import time
from collections import Counter, deque

import numpy as np

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m
from services.launcher.camera_view import MAX_CAMERA_LIVES, CameraLife, CameraView
from services.launcher.stages import box_of_instance
from services.launcher.stations import Stations
from services.runtime import metrics as mn
from services.runtime.accounting import trail_latency
from services.runtime.bounds import MAX_LIVE_TOKENS, MAX_TRAIL_NAMES, bounded_key, header_fault
from services.runtime.bus import open_bus
from services.runtime.camera_ledgers import CameraLedgers
from services.runtime.config import BusConfig
from services.runtime.metrics import BUDGET_S

# The Observer keeps this many recent frames' latencies and poses (pomona up's memory stays bounded:
# a GraspPoses is ~10 KiB in memory, so ~20 MiB at most; a 10-min soak grew 29 MiB with 10 000).
OBSERVER_WINDOW = 2_000


class Observer:
    """Watches the bus: live instances, and each frame's outcome and latency (like the pose consumer).

    Every camera of ``cameras`` (default: ``camera`` alone) has its own :class:`CameraView` (ledger,
    lives, latencies: issue 21), ``obs.view("cam1")``; ``camera`` is the first (``obs.first``), and the
    methods without a ``camera`` argument speak of it, as with one camera.

    Latencies, poses and processing times are kept for the last ``window`` frames only (ring buffers), so
    a long run does not grow; counts (``n_processed``, ``over_budget``, the ledger) cover the whole run.
    A background thread declares frames lost (``lost_after_s`` without an outcome)."""

    def __init__(
        self,
        endpoint: str,
        robot: str,
        camera: str,
        lost_after_s: float = 3.0,
        window: int = OBSERVER_WINDOW,
        cameras: tuple[str, ...] | list[str] = (),
        bus_config: BusConfig | None = None,
    ) -> None:
        self.bus = open_bus(bus_config or BusConfig(mode="client", connect=[endpoint]))
        self.camera = camera
        self.cameras = tuple(dict.fromkeys((camera, *cameras)))
        self.ledgers = CameraLedgers(lost_after_s=lost_after_s, cameras=self.cameras)
        self.bad: Counter = Counter()  # reason -> messages not taken (names not the key's, a bound)
        self.window = window
        self.views = {c: CameraView(self.ledgers, c, window) for c in self.cameras}
        self.live: Counter = Counter()
        self._live_keys: set[str] = set()
        self._boxes_seen: set[str] = set()
        self._lock = threading.Lock()
        self.stations = Stations()  # the first camera's figures per platform station
        self._handles = [
            self.bus.subscribe(keys.SIM_TRUTH.any_key(robot, camera), self._on_truth),
            self.bus.subscribe(keys.ARM_COMMAND.any_key(robot, camera), self._on_command),
            self.bus.subscribe(keys.CAMERA_STATUS.any_key(robot, "*"), self._on_camera_status),
            self.bus.watch_liveliness(keys.liveliness_pattern(robot, "*"), self._on_live),
            self.bus.subscribe(keys.GRASPS.any_key(robot, "*"), self._on_grasps),
            self.bus.subscribe(keys.DROPPED.any_key(robot, "*"), self._on_dropped),
            self.bus.subscribe(keys.ARM_STATUS.any_key(robot, "*"), self._on_arm),
            self.bus.subscribe(keys.FRAMES_SKIPPED.any_key(robot, "*"), self._on_skipped),
        ]
        self._stop = threading.Event()
        self._expirer = threading.Thread(target=self._expire_loop, name="observer-expiry", daemon=True)
        self._expirer.start()

    @property
    def first(self) -> CameraView:
        """The first camera's view (``obs.first.ledger``, ``obs.first.e2e_s``): the one camera of a
        one-camera run."""
        return self.views[self.camera]

    def view(self, camera: str | None = None) -> CameraView:
        return self.views[camera or self.camera]

    def _expire_loop(self) -> None:
        while not self._stop.wait(0.2):
            self.expire()

    def expire(self, final: bool = False) -> None:
        for v in self.views.values():
            for o in v.ledger.expire(final=final):  # lost ranges: only the last ids fit the window
                v.lost_ids.extend(o.last_ids(v.lost_ids.maxlen or o.count))

    def _life(self, v: CameraView, epoch: int) -> CameraLife:
        life = v.lives.get(epoch)
        if life is None:
            life = v.lives[epoch] = CameraLife(epoch)
            while len(v.lives) > MAX_CAMERA_LIVES:
                v.lives.popitem(last=False)
        return life

    def _on_camera_status(self, key: str, payload: bytes) -> None:
        try:
            msg = codec.decode(payload, m.CameraStatus)
        except DecodeError:
            return
        h = msg.header
        v = self._view_of(h, key)
        if v is None:
            return
        # The one ledger hears the camera's count as the pose consumer's and the monitor's do (it confirms
        # the life: what only a forged message said is never counted); a count that does not add up stops
        # here.
        if not self.ledgers.camera_status(msg):
            return
        with self._lock:
            life = self._life(v, h.epoch)
            if msg.frames_sent < life.frames_sent or life.final:
                return  # an older status overtaken by a newer one
            if not life.heard:  # a new life: the camera's earlier ones are over (one life at a time)
                ended = [old for old in v.lives.values() if old.heard and not old.ended]
            else:
                ended = []
            life.first_frame_id, life.next_frame_id = msg.first_frame_id, h.frame_id
            life.frames_sent, life.final, life.heard = msg.frames_sent, msg.final, True
            if life.final:
                ended.append(life)
        # While frames flow the ledger learns of ids from the outcomes (a frame is known once a later one's
        # outcome came: "lost" means here what it means at the pose consumer). When a life ends (its final
        # count, or a newer life's first word for one killed outright), its ids up to its count exist.
        self._end(v, ended)

    def _end(self, v: CameraView, lives: list[CameraLife]) -> None:
        for life in lives:
            if not life.ended and life.sent() > 0:
                life.ended = True
                v.ledger.mark_expected(life.last_id(), epoch=life.epoch, first_frame_id=life.first_frame_id)

    def _seen(self, v: CameraView, header: m.Header) -> None:
        with self._lock:
            life = self._life(v, header.epoch)
            life.max_seen_id = max(life.max_seen_id, header.frame_id)

    def _heard(self, v: CameraView) -> list[CameraLife]:
        return [life for life in v.lives.values() if life.heard]

    def camera_sent(self, camera: str | None = None) -> int | None:
        """Frames the camera sent in the lives this Observer heard of (its own count per life, this run
        only); None when no life said anything."""
        with self._lock:
            lives = self._heard(self.view(camera))
            return sum(life.sent() for life in lives) if lives else None

    def camera_lives(self, camera: str | None = None) -> list[CameraLife]:
        with self._lock:
            return [CameraLife(**vars(life)) for life in self.view(camera).lives.values()]

    def newest_life(self, camera: str | None = None) -> CameraLife | None:
        """The camera life that spoke last (a copy), or None."""
        with self._lock:
            heard = self._heard(self.view(camera))
            return CameraLife(**vars(heard[-1])) if heard else None

    def expect_sent(self, camera: str | None = None) -> None:
        """The newest camera life's frames up to its last count exist (the camera said so): those without
        an outcome can expire as lost. Never a guess from the clock of what the camera may have sent."""
        life = self.newest_life(camera)
        if life is not None and life.sent() > 0:
            self.view(camera).ledger.mark_expected(
                life.last_id(), epoch=life.epoch, first_frame_id=life.first_frame_id
            )

    def wait_final_status(self, timeout_s: float) -> bool:
        """Wait (bounded) until the newest life of every camera that spoke said its final count; True
        when they did."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                newest = [h[-1] for h in (self._heard(v) for v in self.views.values()) if h]
                if newest and all(life.final for life in newest):
                    return True
            time.sleep(0.05)
        return False

    def drain(self, timeout_s: float) -> None:
        """Each camera's newest life's frames up to its own count (or, killed, its highest id answered)
        exist; wait (bounded) until every known frame has an outcome, then declare the rest lost."""
        for v in self.views.values():
            with self._lock:
                heard = self._heard(v)
            self._end(v, heard[-1:])  # the newest life (the earlier ones ended when the next one spoke)
        deadline = time.monotonic() + timeout_s
        while sum(v.ledger.pending() for v in self.views.values()) > 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        self.expire(final=True)

    def _on_live(self, key: str, alive: bool) -> None:
        with self._lock:
            if alive and key not in self._live_keys:
                if len(self._live_keys) >= MAX_LIVE_TOKENS:
                    self.bad[mn.TOO_MANY_TOKENS] += 1
                    return
                self._live_keys.add(key)
            elif not alive:
                self._live_keys.discard(key)
            self.live = Counter(k.split("/")[-2] for k in self._live_keys)

    def boxes(self) -> dict[str, int]:
        """Live instances per box, for every box seen since this Observer started (0: the box is gone).
        A box's instances are named ``<service>-<box>-<k>`` (``pomona up --box``)."""
        with self._lock:
            live: Counter = Counter()
            for k in self._live_keys:
                service, instance = k.split("/")[-2:]
                box = box_of_instance(service, instance)
                if box:
                    live[box] += 1
                    self._boxes_seen.add(box)
            return {b: live.get(b, 0) for b in sorted(self._boxes_seen)}

    def processed_fps(self, camera: str | None = None) -> float:
        """Frames processed per second between this camera's first and last processed frame."""
        v = self.view(camera)
        with self._lock:
            if v.first_processed_s is None or v.n_processed < 2:
                return 0.0
            return (v.n_processed - 1) / max(1e-6, v.last_processed_s - v.first_processed_s)

    def live_instances(self) -> list[str]:
        """The instances whose liveliness tokens are up now (``<service>/<instance>``)."""
        with self._lock:
            return sorted("/".join(k.split("/")[-2:]) for k in self._live_keys)

    # Only the launcher's cameras are accounted: a header naming any other camera (a test's injected
    # frame, a stray publisher inventing names) would each add a ledger.
    def _view_of(self, header: m.Header, key: str) -> CameraView | None:
        """The view of one of this run's cameras the header names, if it is the key's own; else None."""
        v = self.views.get(header.camera)
        if v is None or header_fault(header, key) is not None:
            with self._lock:
                self.bad[mn.BAD_INPUT] += 1
            return None
        return v

    def _on_skipped(self, key: str, payload: bytes) -> None:
        try:
            msg = codec.decode(payload, m.FramesSkipped)
        except DecodeError:
            return
        if self._view_of(msg.header, key) is not None:
            self.ledgers.skip(msg)

    def _on_grasps(self, key: str, payload: bytes) -> None:
        try:
            msg = codec.decode(payload, m.GraspPoses)
        except DecodeError:
            return
        v = self._view_of(msg.header, key)
        if v is None:
            return
        now_ns = time.time_ns()
        if self.ledgers.resolve(msg.header, "processed") is None:
            with self._lock:
                v.duplicates += 1
            return
        self._seen(v, msg.header)
        lat = trail_latency(msg.header, now_ns)
        with self._lock:
            v.e2e_s.append(lat.e2e_s)
            v.n_processed += 1
            v.over_budget += lat.e2e_s > BUDGET_S
            for stage, s in lat.stages_s.items():  # the sender's names: known ones only
                v.stage_s.setdefault(mn.label(stage, mn.stage_labels()), deque(maxlen=self.window)).append(s)
            v.stage_s.setdefault("bus", deque(maxlen=self.window)).append(lat.transit_s)
            v.processed_at.append(time.monotonic())
            v.last_processed_s = v.processed_at[-1]
            if v.first_processed_s is None:
                v.first_processed_s = v.last_processed_s
            for st in msg.header.trail:  # instance names from the trail: MAX_TRAIL_NAMES, then "other"
                name = bounded_key(v.last_id_by_instance, st.instance, MAX_TRAIL_NAMES, mn.OTHER)
                v.by_instance[name] += 1
                v.last_id_by_instance[name] = max(v.last_id_by_instance.get(name, -1), msg.header.frame_id)
            v.poses.append(msg)
            v.n_grasps += sum(g.valid for g in msg.grasps)
        if v.camera == self.camera:
            self.stations.on_poses(msg, lat.e2e_s, time.monotonic())

    def _on_truth(self, key: str, payload: bytes) -> None:
        try:
            self.stations.on_truth(codec.decode(payload, m.SimTruth))
        except DecodeError:
            return

    def _on_command(self, key: str, payload: bytes) -> None:
        try:
            self.stations.on_command(codec.decode(payload, m.ArmCommand))
        except DecodeError:
            return

    def _on_dropped(self, key: str, payload: bytes) -> None:
        try:
            msg = codec.decode(payload, m.FrameDropped)
        except DecodeError:
            return
        v = self._view_of(msg.header, key)
        if v is None:
            return
        if self.ledgers.resolve(msg.header, "dropped", msg.stage, msg.reason) is not None:
            self._seen(v, msg.header)  # an id the ledger took (a refused jump does not count as sent)

    def _on_arm(self, key: str, payload: bytes) -> None:
        try:
            msg = codec.decode(payload, m.ArmStatus)
        except DecodeError:
            return
        v = self._view_of(msg.header, key)
        if v is not None and msg.state in m.ARM_TERMINAL_STATES:
            with self._lock:
                v.arm[msg.state] += 1
        if v is not None and v.camera == self.camera:
            self.stations.on_status(msg)

    def fps(self, window_s: float = 5.0, camera: str | None = None) -> float:
        now = time.monotonic()
        with self._lock:
            recent = [t for t in self.view(camera).processed_at if now - t <= window_s]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(1e-6, recent[-1] - recent[0])

    def e2e_percentiles(self, last: int = 0, camera: str | None = None, skip: int = 0) -> dict[str, float]:
        """p50/p95/p99 of the last ``last`` frames (0: the window); ``skip``: leave out the run's first
        ``skip`` processed frames (model warm-up; only while they are still in the window)."""
        with self._lock:
            v = self.view(camera)
            data = list(v.e2e_s)
            if skip:
                data = data[max(0, skip - (v.n_processed - len(data))) :]
            data = np.array(data[-last:] if last else data)
        if data.size == 0:
            return {}
        return {f"p{q}": float(np.percentile(data, q)) for q in (50, 95, 99)}

    def camera_status(self, camera: str | None = None) -> str:
        """One camera's part of the status line: fps, latency, frames, drops by reason, lost."""
        v = self.view(camera)
        totals = v.ledger.totals()
        drops = v.ledger.drops_by_reason()
        pct = self.e2e_percentiles(last=100, camera=camera)
        lat = f"e2e p50 {pct['p50']:.3f}s p95 {pct['p95']:.3f}s" if pct else "e2e -"
        drop_txt = ", ".join(f"{k} {v}" for k, v in sorted(drops.items())) or "none"
        return (
            f"{self.fps(camera=camera):4.1f} fps | {lat} | frames {sum(totals.values())} processed "
            f"{totals.get('processed', 0)} grasps {v.n_grasps} picks {v.arm.get('succeeded', 0)} | "
            f"drops: {drop_txt} | lost {totals.get('lost', 0)}"
        )

    def boxes_status(self) -> str:
        """`` | boxes sensor:6 compute:3`` with a gone box said as such (empty with no boxes)."""
        boxes = self.boxes()
        if not boxes:
            return ""
        gone = [b for b, n in boxes.items() if n == 0]
        txt = " | boxes " + " ".join(f"{b}:{n}" for b, n in boxes.items() if n)
        return txt + "".join(f" | box {b} gone" for b in gone)

    def status_line(self) -> str:
        """One line: per camera fps, latency, frames, drops by reason, lost; then the live instances
        (and, with boxes, the live instances per box: a box whose instances all went is said gone)."""
        up = " ".join(f"{s.split('_')[0]}:{n}" for s, n in sorted(self.live.items()))
        if len(self.cameras) == 1:
            return f"{self.camera_status()} | up {up}{self.boxes_status()}"
        cams = " || ".join(f"{c}: {self.camera_status(c)}" for c in self.cameras)
        return f"{cams} || up {up}{self.boxes_status()}"

    def close(self) -> None:
        self._stop.set()
        self._expirer.join(1.0)
        for h in self._handles:
            h.close()
        self.bus.close()


def scrape_accounted(port: int, timeout_s: float = 2.0) -> dict[str, int] | None:
    """A pose consumer's own frame ledger, from its /metrics: frames accounted per outcome (None: the
    endpoint could not be read)."""
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    from services.runtime.metrics import FRAMES_ACCOUNTED

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=timeout_s) as r:
            text = r.read().decode()
    except OSError:
        return None
    out: Counter = Counter()
    for fam in text_string_to_metric_families(text):
        for sample in fam.samples:
            if sample.name == FRAMES_ACCOUNTED:
                out[sample.labels.get("outcome", "")] += int(sample.value)
    return dict(out)
