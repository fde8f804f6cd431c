"""The pipeline as real processes: a Zenoh router, then every service as its own ``python -m`` process.

:class:`Pipeline` starts and stops them (each with its instance name, /metrics port and log file);
:func:`instances` says how many of each stage a box runs.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.launcher.ports import listening
from services.launcher.stages import graph, metrics_port, per_camera, services, source
from services.runtime.parent import child_env

REPO = Path(__file__).resolve().parents[2]

ROUTER_PORT = 7447
# The stage whose safety state must survive a crash (services/arm_controller, ``state_dir``), and where
# under the log folder it is kept when no ``state_dir`` is given.
ARM_STAGE = "arm_controller"
ARM_STATE_FOLDER = "arm-state"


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
    # Where each arm controller keeps its safety state (a folder per instance), so one killed mid-pick
    # and restarted by the supervisor starts disarmed. None: ``<log_dir>/arm-state``.
    state_dir: Path | None = None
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

    def arm_state_root(self) -> Path:
        return self.state_dir if self.state_dir is not None else self.log_dir / ARM_STATE_FOLDER


class Pipeline:
    def __init__(self, opts: PipelineOptions) -> None:
        self.opts = opts
        self.endpoint = f"tcp/127.0.0.1:{opts.router_port}"
        self.router: subprocess.Popen | None = None
        self.procs: list[ServiceProcess] = []
        # Every child ends with this launcher, however it ends (services.runtime.parent).
        self.env = child_env(dict(os.environ, PYTHONUNBUFFERED="1"))
        self.env["PYTHONPATH"] = str(REPO) + os.pathsep + self.env.get("PYTHONPATH", "")
        # A ROS 2 node a stage starts (the DDS camera, the bridge) discovers this box's nodes only,
        # unless the deployment says otherwise (its environment, or the camera's ros2.discovery_range).
        self.env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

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
        if wait and listening(self.opts.router_port):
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
        while wait and not listening(self.opts.router_port):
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
        if service == ARM_STAGE:  # after the config file (its "" is the laptop default), before --set
            state = (self.opts.arm_state_root() / instance).resolve()
            args += ["--set", f'state_dir="{state}"']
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
