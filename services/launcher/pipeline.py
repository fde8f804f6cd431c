"""The pipeline as real processes: a Zenoh router, then every service as its own ``python -m`` process.

:class:`Pipeline` starts and stops them; :class:`Observer` watches the bus like an operator would
(liveliness of every instance, the GraspPoses and FrameDropped of every frame) and keeps the same frame
ledger and latency figures as the pose consumer.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime import metrics as mn
from services.runtime.accounting import CameraLedgers, trail_latency
from services.runtime.bounds import MAX_LIVE_TOKENS, MAX_TRAIL_NAMES, bounded_key, header_fault
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from services.runtime.graph import PipelineSpec, load_pipeline
from services.runtime.metrics import BUDGET_S

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[2]

# Every table of the pipeline (stages, start order, /metrics ports) comes from the description
# (deploy/pipeline.toml, services.runtime.graph), read when first needed (not on import: `pomona --help`
# and a test that only imports this module read nothing), once per process (load_pipeline caches it).


def graph() -> PipelineSpec:
    return load_pipeline()


def services() -> tuple[str, ...]:
    """Start order: consumers first, so the camera's first frame finds live workers."""
    return tuple(reversed(graph().names()))


def source() -> str:
    """The stage without inputs (the camera): started last, by start_camera."""
    return graph().stages[0].name


def metrics_ports() -> dict[str, int]:
    """/metrics port of each stage's worker 0 (the Prometheus targets scrape these)."""
    return {s.name: s.metrics_port for s in graph().stages}


# The same tables as module attributes (``from services.launcher.pipeline import SERVICES``), computed on
# first access.
_TABLES = {
    "GRAPH": graph,
    "SERVICES": services,
    "SCALABLE": lambda: tuple(s.name for s in graph().stages if s.scalable),
    "METRICS_PORTS": metrics_ports,
    "SOURCE": source,
}


def __getattr__(name: str):
    if name in _TABLES:
        return _TABLES[name]()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


ROUTER_PORT = 7447
# The Observer keeps this many recent frames' latencies and poses (pomona up's memory stays bounded:
# a GraspPoses is ~10 KiB in memory, so ~20 MiB at most; a 10-min soak grew 29 MiB with 10 000).
OBSERVER_WINDOW = 2_000
MAX_CAMERA_LIVES = 256  # camera lives remembered by an Observer (a run has a handful)


@dataclass
class CameraLife:
    """One camera life (epoch) as the bus told this Observer: the camera's own CameraStatus, and the
    highest frame id an outcome named (a life killed outright sent frames after its last status)."""

    epoch: int
    first_frame_id: int = 0
    next_frame_id: int = 0  # ids first_frame_id..next_frame_id - 1 were sent, by the last status
    frames_sent: int = 0
    final: bool = False  # the life said its last count (it stopped cleanly)
    heard: bool = False  # a CameraStatus came: only the camera's own lives count (not a stray epoch)
    max_seen_id: int = -1
    ended: bool = False  # its end told to the ledger (its ids up to last_id() exist)

    def sent(self) -> int:
        """Frames this life sent: its own count, or for a life killed before its final word, at least up to
        the highest id anyone answered."""
        if self.final:
            return self.frames_sent
        return max(self.frames_sent, self.max_seen_id + 1 - self.first_frame_id)

    def last_id(self) -> int:
        return self.first_frame_id + self.sent() - 1


def metrics_port(service: str, worker: int, base_offset: int = 0) -> int:
    return metrics_ports()[service] + 10 * worker + base_offset


def port_free(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


@dataclass
class ServiceProcess:
    service: str
    worker: int
    instance: str
    metrics_port: int
    proc: subprocess.Popen
    log_path: Path
    args: list[str] = field(default_factory=list)
    camera: str = ""  # the camera it is configured for (a shared worker serves every camera)


@dataclass
class PipelineOptions:
    router_port: int = ROUTER_PORT
    metrics_offset: int = 0
    workers: dict[str, int] = field(default_factory=dict)
    sets: dict[str, list[str]] = field(default_factory=dict)  # service -> ["key=value", ...]
    configs: dict[str, str] = field(default_factory=dict)  # service -> TOML path
    log_dir: Path = Path("runs/logs")
    robot: str = "harvester1"
    camera: str = "cam0"
    # Issue 21: camera/arm pairs on this box (empty: ``camera`` alone). Every non-scalable stage (camera,
    # pose consumer, arm controller) runs once per camera; the scalable stages' workers serve them all.
    cameras: tuple[str, ...] = ()
    # A box of a several-box harvester (``pomona up --box``, services/launcher/boxes.py): only these
    # stages run here (stage -> instances; None: every stage), instance names carry the box's name (two
    # boxes' ``recognition-0`` would share one liveliness key), and the router also listens and connects
    # where the box file says (router-to-router links).
    box: str = ""
    box_stages: dict[str, int] | None = None
    router_listen: list[str] = field(default_factory=list)  # beyond tcp/127.0.0.1:<router_port>
    router_connect: list[str] = field(default_factory=list)

    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.cameras) or (self.camera,)


def camera_names(n: int) -> tuple[str, ...]:
    """The cameras of ``pomona up --cameras N``: cam0 .. cam{N-1}."""
    return tuple(f"cam{k}" for k in range(n))


def box_of_instance(service: str, instance: str) -> str:
    """The box of ``<service>-<box>-<k>`` ("" for a one-box name ``<service>-<k>`` or another form)."""
    rest = instance[len(service) + 1 :] if instance.startswith(service + "-") else ""
    box, _, k = rest.rpartition("-")
    return box if box and k.isdigit() else ""


def per_camera(service: str) -> bool:
    """A stage that runs once per camera/arm pair (not a shared, scalable worker stage)."""
    return not graph().stage(service).scalable


class Pipeline:
    def __init__(self, opts: PipelineOptions) -> None:
        self.opts = opts
        self.endpoint = f"tcp/127.0.0.1:{opts.router_port}"
        self.router: subprocess.Popen | None = None
        self.procs: list[ServiceProcess] = []
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.env["PYTHONPATH"] = str(REPO) + os.pathsep + self.env.get("PYTHONPATH", "")

    def _spawn(self, args: list[str], log_path: Path) -> subprocess.Popen:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        # Appended: a restarted instance keeps its previous life's log (the reason it died) above.
        with open(log_path, "a") as fh:
            fh.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} starting: {' '.join(args[2:4])}\n")
            fh.flush()
            return subprocess.Popen(
                args, cwd=REPO, env=self.env, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True
            )

    def start_router(self, wait: bool = True) -> subprocess.Popen:
        if wait and not port_free(self.opts.router_port):
            raise RuntimeError(
                f"127.0.0.1:{self.opts.router_port} is in use: another pipeline or router is running "
                "(stop it, or pass --port)"
            )
        self.router = self._spawn(
            [
                sys.executable,
                "-m",
                "services.cli",
                "--log-level",
                "WARNING",
                "router",
                "--listen",
                self.endpoint,
                *[a for ep in self.opts.router_listen if ep != self.endpoint for a in ("--listen", ep)],
                *[a for ep in self.opts.router_connect for a in ("--connect", ep)],
            ],
            self.opts.log_dir / "router.log",
        )
        deadline = time.monotonic() + 15
        while wait and port_free(self.opts.router_port):
            if self.router.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the zenoh router did not start; see {self.opts.log_dir / 'router.log'}")
            time.sleep(0.05)
        return self.router

    def start_service(
        self, service: str, worker: int = 0, extra_sets: list[str] | None = None, camera: str | None = None
    ) -> ServiceProcess:
        """Worker ``worker`` of ``service``; a per-camera stage's k-th camera runs as its worker k (its own
        instance name and /metrics port)."""
        camera = camera or self.opts.camera
        instance = f"{service}-{self.opts.box}-{worker}" if self.opts.box else f"{service}-{worker}"
        port = metrics_port(service, worker, self.opts.metrics_offset)
        args = [
            sys.executable,
            "-m",
            graph().stage(service).module,
            "--set",
            f'common.bus.connect=["{self.endpoint}"]',
            "--set",
            f'common.identity.instance="{instance}"',
            "--set",
            f'common.identity.robot="{self.opts.robot}"',
            "--set",
            f'common.identity.camera="{camera}"',
            "--set",
            f"common.metrics.port={port}",
        ]
        if service in self.opts.configs:
            args += ["--config", self.opts.configs[service]]
        for s in [*self.opts.sets.get(service, []), *(extra_sets or [])]:
            args += ["--set", s]
        log_path = self.opts.log_dir / f"{instance}.log"
        sp = ServiceProcess(
            service, worker, instance, port, self._spawn(args, log_path), log_path, args, camera
        )
        self.procs.append(sp)
        return sp

    def respawn(self, sp: ServiceProcess, extra_sets: list[str] | None = None) -> subprocess.Popen:
        """Start ``sp`` again with the same command line (plus ``extra_sets``, which win)."""
        args = list(sp.args)
        for s in extra_sets or []:
            args += ["--set", s]
        sp.proc = self._spawn(args, sp.log_path)
        return sp.proc

    def start_all(self) -> None:
        """The router and every service but the camera (started by :meth:`start_camera`)."""
        self.start_router()
        cams = self.opts.camera_names()
        for service in services():
            if service == source():
                continue
            for k in range(instances(self.opts, service)):
                self.start_service(service, k, camera=cams[k] if per_camera(service) else None)

    def start_camera(self, camera_sets: list[str] | None = None, camera: str | None = None) -> ServiceProcess:
        """One camera (default the first of the options' cameras)."""
        cams = self.opts.camera_names()
        camera = camera or cams[0]
        return self.start_service(source(), cams.index(camera), camera_sets, camera=camera)

    def start_cameras(self, camera_sets: list[str] | None = None) -> list[ServiceProcess]:
        """Every camera of the options, in order."""
        return [self.start_camera(camera_sets, c) for c in self.opts.camera_names()]

    def dead(self) -> list[ServiceProcess]:
        return [p for p in self.procs if p.proc.poll() is not None]

    def stop_camera(self, timeout_s: float = 5.0) -> None:
        """Stop the camera first, so the frames still in flight can reach their outcome before the rest."""
        for p in self.procs:
            if p.service == source() and p.proc.poll() is None:
                p.proc.send_signal(signal.SIGTERM)
                try:
                    p.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    pass

    def stop(self, timeout_s: float = 5.0) -> dict[str, int | None]:
        """SIGTERM every service, then the router; SIGKILL what is still up after ``timeout_s``.
        Returns each instance's exit code; None means it had to be SIGKILLed."""
        for p in self.procs:
            if p.proc.poll() is None:
                p.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int | None] = {}
        for p in self.procs:
            try:
                codes[p.instance] = p.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.proc.kill()
                p.proc.wait()
                codes[p.instance] = None
        if self.router is not None and self.router.poll() is None:
            self.router.send_signal(signal.SIGTERM)
            try:
                self.router.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.router.kill()
        return codes


def tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


class CameraView:
    """What an :class:`Observer` knows of one camera: its ledger, its lives, its latencies and counts."""

    def __init__(self, ledgers: CameraLedgers, camera: str, window: int) -> None:
        self.camera = camera
        self.ledger = ledgers.for_camera(camera)
        self.e2e_s: deque[float] = deque(maxlen=window)
        self.stage_s: dict[str, deque[float]] = {}
        self.processed_at: deque[float] = deque(maxlen=window)
        self.poses: deque[m.GraspPoses] = deque(maxlen=window)
        self.lost_ids: deque[int] = deque(maxlen=window)  # frames declared lost, latest last
        self.n_processed = 0
        self.over_budget = 0
        self.n_grasps = 0
        self.duplicates = 0  # outcomes for a frame already resolved: a frame processed twice would show here
        self.arm: Counter = Counter()
        self.by_instance: Counter = Counter()  # processed frames per stage instance (from their trails)
        self.last_id_by_instance: dict[str, int] = {}  # the newest processed frame id each instance took
        self.first_processed_s: float | None = None  # monotonic times of the first and last processed frame
        self.last_processed_s: float | None = None
        # The camera's lives this Observer heard of, first heard first (its count, per life, on the bus).
        self.lives: OrderedDict[int, CameraLife] = OrderedDict()


class Observer:
    """Watches the bus: live instances, and each frame's outcome and latency (like the pose consumer).

    Every camera of ``cameras`` (default: ``camera`` alone) has its own :class:`CameraView` (ledger,
    lives, latencies: issue 21); ``camera`` is the first, and the attributes and methods without a
    ``camera`` argument speak of it (``obs.ledger``, ``obs.e2e_s``, ...), as with one camera.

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
        self._handles = [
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

    def __getattr__(self, name: str):
        # The first camera's figures, as attributes of the Observer (the one-camera interface).
        if name in {"ledger", "e2e_s", "stage_s", "processed_at", "poses", "lost_ids", "n_processed",
                    "over_budget", "n_grasps", "duplicates", "arm", "lives"}:  # fmt: skip
            return getattr(self.__dict__["views"][self.__dict__["camera"]], name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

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


class StartupError(RuntimeError):
    """A service refused to start because of its configuration (exit 2): one line says why."""


def wait_live(pipe: Pipeline, obs: Observer, expected: dict[str, int], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        missing = {s: n for s, n in expected.items() if obs.live.get(s, 0) < n}
        if not missing:
            return
        dead = pipe.dead()
        if dead:
            p = dead[0]
            if p.proc.returncode == 2:  # the service said what is wrong in one line: pass it on
                said = [
                    ln for ln in tail(p.log_path, 50).splitlines() if "cannot start:" in ln or "error:" in ln
                ]
                if said:
                    reason = said[-1].split("cannot start:", 1)[-1].strip()
                    raise StartupError(f"{p.instance} cannot start: {reason} (log: {p.log_path})")
            raise RuntimeError(f"{p.instance} exited with code {p.proc.returncode}:\n{tail(p.log_path)}")
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"services not up after {timeout_s:.0f} s: {missing}; logs in {pipe.opts.log_dir}"
            )
        time.sleep(0.1)


def instances(opts: PipelineOptions, service: str) -> int:
    """Workers of ``service`` to start: ``opts.workers`` for a scalable stage, else the description's
    (once per camera)."""
    spec = graph().stage(service)
    if opts.box_stages is not None and service not in opts.box_stages:
        return 0  # runs on another box
    if spec.scalable:
        default = spec.instances if opts.box_stages is None else opts.box_stages[service]
        return opts.workers.get(service, default)
    return spec.instances * len(opts.camera_names())


def expected_instances(opts: PipelineOptions, local_only: bool = False) -> dict[str, int]:
    """Instances of each stage (the camera's aside) that must be live before the camera starts: this
    box's own; a stage that runs only on other boxes needs at least one live instance there (none with
    ``local_only``: a box without a camera waits for its own services only)."""
    out = {s: instances(opts, s) for s in services() if s != source()}
    if local_only:
        return {s: n for s, n in out.items() if n}
    return {s: n or 1 for s, n in out.items()}


@contextmanager
def pipeline_running(
    opts: PipelineOptions, live_timeout_s: float = 120.0
) -> Iterator[tuple[Pipeline, Observer]]:
    """Router and every service but the camera up and live, an Observer counting from frame 0; then the
    caller starts the camera. Everything is stopped on exit."""
    pipe = Pipeline(opts)
    obs = None
    try:
        pipe.start_all()
        obs = Observer(pipe.endpoint, opts.robot, opts.camera_names()[0], cameras=opts.camera_names())
        wait_live(pipe, obs, expected_instances(opts), timeout_s=live_timeout_s)
        for v in obs.views.values():
            v.ledger.expect_from(0)
        yield pipe, obs
    finally:
        if obs is not None:
            obs.close()
        pipe.stop()
