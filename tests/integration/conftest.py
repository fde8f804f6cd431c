"""Fixtures for integration tests: a real Zenoh router in its own process on a free 127.0.0.1 port."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A free 127.0.0.1 port below the kernel's ephemeral range (services/launcher/ports.py says why)."""
    from services.launcher.ports import free_port as pick

    return pick()


def wait_port(port: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
def router_endpoint():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "--log-level", "WARNING", "router", "--listen", endpoint],
        cwd=REPO,
        env=child_env(),
    )
    try:
        wait_port(port)
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(10)


def require_models() -> None:
    from services.runtime.paths import models_dir

    for name in ("dasnet.onnx", "dasnet_int8.onnx", "pointnet.onnx"):
        if not (models_dir() / name).is_file():
            pytest.skip(f"{models_dir() / name} is missing: the shipped models are needed")


def ephemeral_port_floor() -> int:
    """The lowest port the kernel hands to client sockets (Linux: ip_local_port_range)."""
    from services.launcher.ports import ephemeral_range

    return ephemeral_range()[0]


def free_metrics_offset(start: int) -> int:
    """An offset that moves every service's /metrics port (9101-9139) onto free ports.

    The ports stay below the ephemeral range: there, a Zenoh client connection of the pipeline's own
    services could take one of them between this check and the service's bind ("Address already in use",
    about one run in a few dozen)."""
    from services.launcher.ports import port_free

    offsets = range(start, ephemeral_port_floor() - 9140, 500)
    for o in offsets:
        if all(port_free(p + o) for p in range(9101, 9140)):
            return o
    raise RuntimeError(f"no free /metrics offset from {start} below the ephemeral port range")
