"""The observers ``pomona up`` starts beside the stages: the monitor page and the ROS 2 bridge.

Both are started as commands, never imported (they only listen on the bus; the launcher needs none of
their code): the bridge as the description's ``[[observer]]`` module (deploy/pipeline.toml: its module
and /metrics port), the monitor as ``pomona monitor`` (a web page, no /metrics of its own). Neither is
supervised like a stage: if one dies the pipeline goes on and its log says why.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from services.launcher.ports import listening
from services.launcher.processes import REPO, Pipeline
from services.launcher.stages import graph
from services.runtime.ros2_env import default_domain, rclpy_env


def _spawn(args: list[str], log_path: Path, cwd: Path, env: dict) -> subprocess.Popen:
    log_path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(log_path, "w")  # noqa: SIM115 - the child owns it
    return subprocess.Popen(
        args, cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True
    )


def start_monitor(
    endpoint: str,
    port: int,
    log_path: Path,
    cwd: Path,
    env: dict,
    host: str = "127.0.0.1",
    timeout_s: float = 20,
    cameras: tuple[str, ...] | list[str] = (),
) -> tuple[subprocess.Popen | None, str]:
    """(process, message): the process is None (and the message says why) when the port is taken."""
    if listening(port, host):
        return None, f"monitor not started: {host}:{port} is in use (pass --monitor-port or --no-monitor)"
    args = ["monitor", "--connect", endpoint, "--host", host, "--port", str(port)]
    for c in cameras:  # several cameras: one panel each, behind the page's selector
        args += ["--camera", c]
    proc = _spawn([sys.executable, "-m", "services.cli", "--log-level", "WARNING", *args], log_path, cwd, env)
    deadline = time.monotonic() + timeout_s
    while not listening(port, host):
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_child(proc)
            return None, f"monitor did not start; see {log_path}"
        time.sleep(0.05)
    return proc, f"monitor on http://{host}:{port}"


def start_bridge(
    endpoint: str,
    log_path: Path,
    cwd: Path,
    env: dict,
    robot: str,
    camera: str,
    domain_id: int,
    metrics_port: int,
    extra_sets: list[str] | None = None,
    transport: str = "zenoh",
) -> tuple[subprocess.Popen, str]:
    """(process, message): the description's ``ros2_bridge`` observer. ``metrics_port`` 0: no /metrics
    endpoint. ``transport``: ``zenoh`` (rmw_zenoh keys on this router) or ``rclpy`` (a real ROS 2 node,
    DDS; its environment from ``ros2_env.rclpy_env``)."""
    spec = graph().observer("ros2_bridge")
    args = [sys.executable, "-m", spec.module]
    for s in [
        f'common.bus.connect=["{endpoint}"]',
        f'common.identity.instance="{spec.name}-0"',
        f'common.identity.robot="{robot}"',
        f'common.identity.camera="{camera}"',
        f"common.metrics.port={metrics_port}",
        f"domain_id={domain_id}",
        f'transport="{transport}"',
        *(extra_sets or []),
    ]:
        args += ["--set", s]
    if transport == "rclpy":
        env = rclpy_env(env, domain_id)
        where = "a ROS 2 node through rclpy (DDS)"
    else:
        where = "rmw_zenoh keys on this router"
    proc = _spawn(args, log_path, cwd, env)
    return proc, f"ROS 2 bridge on domain {domain_id} ({where}; log {log_path})"


def start_ros2_bridge(
    pipe: Pipeline, domain_id: int | None, transport: str = "zenoh"
) -> tuple[subprocess.Popen, str]:
    """The bridge on ``pomona up``'s router, with its identity, log folder and /metrics port (the
    description's, plus --metrics-offset)."""
    o = pipe.opts
    return start_bridge(
        pipe.endpoint,
        o.log_dir / "ros2_bridge-0.log",
        REPO,
        pipe.env,
        o.robot,
        o.camera,
        default_domain() if domain_id is None else domain_id,
        graph().observer("ros2_bridge").metrics_port + o.metrics_offset,
        transport=transport,
    )


def stop_child(proc: subprocess.Popen | None, timeout_s: float = 5.0) -> None:
    """Stop an observer child of ``pomona up`` (the monitor, the ROS 2 bridge): SIGTERM, then SIGKILL."""
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
