"""Start and stop the ROS 2 bridge as a child process of ``pomona up --ros2`` (an observer: not supervised
like a stage; if it dies the pipeline goes on and its log says why)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def default_domain() -> int:
    """ROS's own variable when set (as a ROS 2 user's shell has it), else domain 0."""
    value = os.environ.get("ROS_DOMAIN_ID", "").strip()
    return int(value) if value.isdigit() else 0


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
    """(process, message). ``metrics_port`` 0: no /metrics endpoint. ``transport``: ``zenoh`` (rmw_zenoh
    keys on this router) or ``rclpy`` (a real ROS 2 node, DDS; its environment from ``dds.rclpy_env``)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    args = [
        sys.executable,
        "-m",
        "services.ros2_bridge",
        "--set",
        f'common.bus.connect=["{endpoint}"]',
        "--set",
        'common.identity.instance="ros2_bridge-0"',
        "--set",
        f'common.identity.robot="{robot}"',
        "--set",
        f'common.identity.camera="{camera}"',
        "--set",
        f"common.metrics.port={metrics_port}",
        "--set",
        f"domain_id={domain_id}",
        "--set",
        f'transport="{transport}"',
    ]
    for s in extra_sets or []:
        args += ["--set", s]
    if transport == "rclpy":
        from services.ros2_bridge.dds import rclpy_env

        env = rclpy_env(env, domain_id)
        where = "a ROS 2 node through rclpy (DDS)"
    else:
        where = "rmw_zenoh keys on this router"
    fh = open(log_path, "w")  # noqa: SIM115 - the child owns it
    proc = subprocess.Popen(
        args, cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True
    )
    return proc, f"ROS 2 bridge on domain {domain_id} ({where}; log {log_path})"
