"""An arm controller killed mid-pick (kill -9) under ``pomona up`` comes back disarmed (issue 29).

Real processes: ``pomona up`` with its defaults (the shipped models, the row of trees, the simulated arm
at the shipped UR timing in real time); no ``state_dir`` is given: the launcher keeps the arm's safety
state under its run folder (``<log-dir>/arm-state``, issue 41). Once a pick is executing, the arm
controller is killed with SIGKILL; the launcher restarts it. The new life says why it starts disarmed,
rejects commands ``disarmed``, and takes commands again only after ``pomona arm rearm``.
About 60-120 s on 2 busy cores.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.state_file import STATE_FILE
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from tests.integration.conftest import REPO, child_env, free_metrics_offset, free_port, require_models
from tests.integration.test_chaos import pid_of

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def wait_for(cond, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def logs_say(log_dir: Path, text: str) -> bool:
    return any(text in p.read_text(errors="replace") for p in log_dir.rglob("*") if p.is_file())


def test_an_arm_controller_killed_mid_pick_restarts_disarmed_until_the_operator_rearms():
    require_models()
    tmp = Path(tempfile.mkdtemp(prefix="pomona-armcrash-"))
    port, state_file = free_port(), tmp / "arm-state" / "arm_controller-0" / STATE_FILE
    lines: list[str] = []
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", "--port", str(port),
         "--metrics-offset", str(free_metrics_offset(16000)), "--metrics-port", "0", "--log-dir", str(tmp),
         "--rate-hz", "3", "--no-monitor"],
        cwd=REPO, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    threading.Thread(target=lambda: lines.extend(line.strip() for line in proc.stderr), daemon=True).start()
    said: list[str] = []
    threading.Thread(target=lambda: said.extend(line.strip() for line in proc.stdout), daemon=True).start()
    endpoint = f"tcp/127.0.0.1:{port}"
    statuses: list[tuple[float, m.ArmStatus]] = []
    bus = None
    try:
        bus = wait_for(lambda: _open(endpoint), 60, "the router")
        bus.subscribe(
            keys.ARM_STATUS.any_key(),
            lambda k, p: statuses.append((time.monotonic(), codec.decode(p, m.ArmStatus))),
        )
        wait_for(lambda: any(s.state == "executing" for _, s in statuses), 240, "a pick executing")
        assert any(f"safety state lives in {(tmp / 'arm-state').resolve()}" in line for line in said), said
        assert json.loads(state_file.read_text())["picking"]  # on disk before the motion began
        os.kill(pid_of(port, "arm_controller-0"), signal.SIGKILL)  # mid-pick: the shipped pick takes ~10 s
        t_kill = time.monotonic()
        wait_for(lambda: any("arm_controller-0 restarted" in line for line in lines), 30, "the restart")
        wait_for(lambda: logs_say(tmp, "starting DISARMED"), 30, "the new life saying why it is disarmed")
        assert logs_say(tmp, "restarted_mid_pick")
        # Its commander (the pose consumer) gives up the lost command and sends the next: rejected.
        wait_for(
            lambda: any(t > t_kill and s.reason == "disarmed" for t, s in statuses),
            90,
            "a disarmed rejection",
        )
        assert not any(t > t_kill and s.state in ("accepted", "executing", "succeeded") for t, s in statuses)
        t_rearm = time.monotonic()
        r = subprocess.run(
            [sys.executable, "-m", "services.cli", "arm", "rearm", "--connect", endpoint],
            cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        wait_for(lambda: logs_say(tmp, "re-armed by"), 30, "the re-arm")
        wait_for(
            lambda: any(t > t_rearm and s.state == "executing" for t, s in statuses),
            120,
            "a pick after re-arm",
        )
    finally:
        if bus is not None:
            bus.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()


def _open(endpoint: str):
    try:
        return open_bus(BusConfig(mode="client", connect=[endpoint], open_timeout_s=1.0))
    except ConnectionError:
        return None
