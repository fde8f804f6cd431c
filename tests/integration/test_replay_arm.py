"""A replay never moves an arm (issue 29): record a live harvest with picks (real processes, the shipped
models, one tree), then replay the recording beside a fresh arm controller (its own Zenoh session on a
fresh router): without ``--include-arm`` no arm command or heartbeat goes out; with it every command is
refused (stale): 0 executed picks. About 60-120 s on 2 busy cores."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
from collections import Counter

import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm
from services.arm_controller.config import ArmControllerConfig, SimArmConfig
from services.arm_controller.safety import REARM_BEFORE_DISARM, STALE_REARM
from services.arm_controller.service import STATE_FILE, ArmControllerService
from services.launcher.pipeline import pipeline_running
from services.launcher.processes import PipelineOptions
from services.runtime.config import BusConfig, CommonConfig
from services.runtime.metrics import BAD_MESSAGES
from tests.integration.conftest import REPO, child_env, free_metrics_offset, free_port, require_models

pytest.importorskip("mcap", reason="the mcap package is needed: pip install -e '.[dev]'")

from services.recorder.mcap_io import read_messages
from tests.integration.test_record_replay import cli, start_recorder

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def wait_for(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.1)
    return cond()


@pytest.fixture(scope="module")
def harvest(tmp_path_factory):
    """A live recording with at least one executed pick."""
    require_models()
    tmp = tmp_path_factory.mktemp("harvest")
    opts = PipelineOptions(
        router_port=free_port(),
        metrics_offset=free_metrics_offset(23000),
        log_dir=tmp / "logs",
        sets={
            "camera_ingest": ['synthetic.mode="tree"', "synthetic.seed=100", "rate_hz=3.0"],
            "arm_controller": ["sim.time_scale=0.1", "sim.success_rate=1.0"],
        },
    )
    out, summary = tmp / "harvest.mcap", tmp / "record.json"
    live: list[m.ArmStatus] = []
    with pipeline_running(opts) as (pipe, obs):
        handle = obs.bus.subscribe(
            keys.ARM_STATUS.any_key(), lambda k, p: live.append(codec.decode(p, m.ArmStatus))
        )
        rec = start_recorder(pipe.endpoint, out, summary)
        pipe.start_camera()
        picked = wait_for(lambda: any(s.state == "succeeded" for s in live), timeout_s=150)
        # The operator re-arms during the recording (the live arm is armed: a no-op there); replayed
        # with --include-arm beside a disarmed arm it must not re-arm it (issue 41).
        obs.bus.put(keys.ARM_HEARTBEAT, keys.rearm_key("harvester1", "cam0"), rearm_payload())
        time.sleep(1.0)  # the recorder has it
        rec.send_signal(signal.SIGTERM)
        report = rec.communicate(timeout=30)[0]
        handle.close()
        assert rec.returncode == 0, report
    assert picked, f"no pick in the live harvest: {Counter((s.state, s.reason) for s in live)}"
    return {"path": out, "tmp": tmp, "live": live}


def rearm_payload() -> bytes:
    hb = m.ArmHeartbeat(
        header=m.make_header(m.ArmHeartbeat.SCHEMA, "harvester1", "cam0", 1, time.time_ns()),
        sender="operator-test",
        seq=1,
        rearm=True,
    )
    return codec.encode(hb)


def test_a_recorded_harvest_replayed_beside_a_fresh_arm_executes_no_pick(harvest, router_endpoint):
    recorded = [msg.key for msg in read_messages(harvest["path"])]
    assert keys.rearm_key("harvester1", "cam0") in recorded
    arm_keys = [k for k in recorded if keys.topic_for_key(k) in (keys.ARM_COMMAND, keys.ARM_HEARTBEAT)]
    n_commands = sum(1 for k in arm_keys if keys.topic_for_key(k) is keys.ARM_COMMAND)
    assert n_commands >= 1 and any(k.endswith("/arm/heartbeat/v1") for k in arm_keys)
    bus_cfg = BusConfig(mode="client", connect=[router_endpoint])
    arm = SimulatedArm(SimArmConfig(time_scale=0.0, success_rate=1.0))
    # The fresh arm starts disarmed (a deadman, now: after the recording), so a replayed re-arm that
    # were obeyed would show: it must stay disarmed.
    state_dir = harvest["tmp"] / "arm-state"
    state_dir.mkdir(exist_ok=True)
    (state_dir / STATE_FILE).write_text(
        json.dumps({"state": "disarmed", "disarmed_by": "deadman", "disarmed_at_ns": time.time_ns()})
    )
    arm_cfg = ArmControllerConfig(common=CommonConfig(bus=bus_cfg), state_dir=str(state_dir))
    svc = ArmControllerService(arm_cfg, arm=arm)
    assert svc.disarmed
    runner = threading.Thread(target=svc.run)
    runner.start()
    # What this controller answers (the recording's own arm statuses are replayed on the same keys).
    answers: list[tuple[int, str, str]] = []
    answer = svc._status

    def recording_status(cmd, state, reason="", duration_s=0.0):
        answers.append((cmd.command_id, state, reason))
        answer(cmd, state, reason, duration_s)

    svc._status = recording_status
    try:
        assert wait_for(lambda: svc.ready, timeout_s=20)
        time.sleep(0.5)  # the subscriptions reach the router
        for extra in ([], ["--include-arm"]):
            summary = harvest["tmp"] / f"replay{len(extra)}.json"
            r = subprocess.run(
                cli(
                    "replay",
                    str(harvest["path"]),
                    "--speed",
                    "0",
                    "--connect",
                    router_endpoint,
                    "--summary-json",
                    str(summary),
                    *extra,
                ),
                cwd=REPO,
                env=child_env(),
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert r.returncode == 0, r.stderr
            assert json.loads(summary.read_text())["arm_left_out"] == (0 if extra else len(arm_keys))
            if not extra:
                time.sleep(1.0)  # an arm command that slipped through would be answered by now
                assert answers == [], "a default replay put arm commands on the bus"
        assert wait_for(lambda: len(answers) >= n_commands, timeout_s=30), len(answers)
        time.sleep(0.5)  # anything extra would show up too
    finally:
        svc.stop()
        runner.join(10)
    assert arm.picks == [], "a replayed command moved the arm"
    assert len(answers) == n_commands  # one answer per replayed command
    assert all(state == "rejected" for _, state, _ in answers), Counter(a[1] for a in answers)
    reasons = Counter(reason for _, _, reason in answers)
    assert set(reasons) <= {"stale", "duplicate"} and reasons["stale"] >= 1, reasons
    assert svc.disarmed, (
        "a replayed re-arm re-armed the arm"
    )  # the replayed heartbeats and re-arms changed nothing
    refused = {
        r: svc.metrics.registry.get_sample_value(
            BAD_MESSAGES, {"service": svc.name, "instance": svc.instance, "reason": r}
        )
        or 0.0
        for r in (STALE_REARM, REARM_BEFORE_DISARM)
    }
    assert sum(refused.values()) >= 1, refused  # the replayed re-arm was heard, refused and counted
