"""``pomona up`` and ``pomona eval harvest`` leave no process behind, however they end (issue 43, item 4):
SIGTERM or SIGKILL of the launcher ends its router and every service it started. Before, each child ran
in its own session and outlived a killed launcher (an eval stopped so kept six services for an hour)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.integration.conftest import REPO, child_env, free_metrics_offset, free_port, require_models

pytestmark = pytest.mark.integration


def children_of(pid: int) -> list[int]:
    """The launcher's live child processes (the router and the services)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(entry.name))
    return out


def alive(pids: list[int]) -> list[int]:
    """Those of ``pids`` still running (a zombie or a vanished pid is not)."""
    out = []
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            out.append(pid)
    return out


def launch(kind: str, tmp_path: Path) -> subprocess.Popen:
    port, offset = free_port(), free_metrics_offset(14000)
    if kind == "up":
        args = [
            "up",
            "--no-monitor",
            "--port",
            str(port),
            "--metrics-offset",
            str(offset),
            "--metrics-port",
            "0",
        ]
        args += ["--log-dir", str(tmp_path / "logs")]
    else:
        args = ["eval", "harvest", "--trees", "1", "--seconds", "120", "--out", str(tmp_path / "h.json")]
        args += ["--log-dir", str(tmp_path / "logs")]
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "--log-level", "WARNING", *args],
        cwd=REPO,
        env=child_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


@pytest.mark.parametrize("kind", ["up", "eval"])
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_no_child_survives_its_launcher(kind, sig, tmp_path):
    require_models()
    proc = launch(kind, tmp_path)
    started: list[int] = []
    try:
        deadline = time.monotonic() + 90
        while len(children_of(proc.pid)) < 4:  # the router and the first services are up
            assert proc.poll() is None, f"pomona {kind} exited early ({proc.returncode})"
            assert time.monotonic() < deadline, f"pomona {kind} started no services in 90 s"
            time.sleep(0.2)
        time.sleep(2.0)  # the rest of the services too
        started = children_of(proc.pid)
        os.kill(proc.pid, sig)
        proc.wait(30)
        deadline = time.monotonic() + 20
        while alive(started) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = alive(started)
        assert not left, f"{len(left)} of {len(started)} children outlived pomona {kind} ({sig.name})"
    finally:
        for pid in alive(started):
            os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
