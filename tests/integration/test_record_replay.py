"""Record a real 50-frame session, replay it in order at --speed 0, re-process it with the shipped models.

Records and re-processes in one test run, so both runs use the same models. About 60-90 s on 2 cores.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("mcap", reason="the mcap package is needed: pip install -e '.[dev]'")

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.launcher.pipeline import pipeline_running
from services.launcher.processes import PipelineOptions
from services.recorder.mcap_io import read_messages, read_metadata
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from tests.integration.conftest import REPO, child_env, free_metrics_offset, free_port, require_models

pytestmark = [pytest.mark.integration, pytest.mark.slow]

N_FRAMES = 50
RATE_HZ = 3.0  # few stale drops on a loaded 2-core box, so most frames are compared


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", "--log-level", "WARNING", *args]


def wait_accounted(obs, n: int, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while sum(obs.first.ledger.totals().values()) < n and time.monotonic() < deadline:
        time.sleep(0.2)
    obs.first.ledger.expire(final=True)


def start_recorder(endpoint: str, out, summary) -> subprocess.Popen:
    proc = subprocess.Popen(
        cli("record", "--out", str(out), "--connect", endpoint, "--summary-json", str(summary)),
        cwd=REPO,
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    line = proc.stdout.readline()  # "recording ... into ..." once subscribed
    assert line.startswith("recording"), line + proc.stdout.read()
    time.sleep(0.5)  # the subscription reaches the router
    return proc


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    require_models()
    tmp = tmp_path_factory.mktemp("rec")
    opts = PipelineOptions(
        router_port=free_port(),
        metrics_offset=free_metrics_offset(21000),
        log_dir=tmp / "logs",
        sets={"camera_ingest": [f"rate_hz={RATE_HZ}"]},
    )
    out, summary = tmp / "session.mcap", tmp / "record.json"
    with pipeline_running(opts) as (pipe, obs):
        rec = start_recorder(pipe.endpoint, out, summary)
        pipe.start_camera([f"max_frames={N_FRAMES}"])
        wait_accounted(obs, N_FRAMES)
        time.sleep(1.0)  # the arm's last status messages
        rec.send_signal(signal.SIGTERM)
        report = rec.communicate(timeout=30)[0]
        assert rec.returncode == 0, report
        live = {p.header.frame_id: p for p in obs.first.poses}
    return {
        "path": out,
        "summary": json.loads(summary.read_text()),
        "report": report,
        "live": live,
        "tmp": tmp,
    }


def test_record_stores_every_frame_and_a_valid_summary_after_sigterm(session):
    from mcap.reader import make_reader

    s = session["summary"]
    assert s["missed"] == 0, session["report"]
    with open(session["path"], "rb") as fh:
        summary = make_reader(fh).get_summary()  # written on SIGTERM
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert counts == s["channels"]
    frames = sum(n for k, n in counts.items() if keys.topic_for_key(k) is keys.FRAME)
    assert frames == N_FRAMES, session["report"]
    assert any(keys.topic_for_key(k) is keys.GRASPS for k in counts)
    meta = read_metadata(session["path"])
    assert meta["pomona"]["git_revision"] and "recognition" in meta["configs"]
    assert "missed frames harvester1/cam0: 0" in session["report"]


def test_replay_at_speed_0_delivers_every_message_in_order(session, router_endpoint):
    recorded = [(msg.key, msg.payload) for msg in read_messages(session["path"])]
    got: list[tuple[str, bytes]] = []
    done = threading.Event()

    def on_sample(key: str, payload: bytes) -> None:
        got.append((key, payload))
        if len(got) >= len(recorded):
            done.set()

    bus = open_bus(BusConfig(mode="client", connect=[router_endpoint]))
    handle = bus.subscribe("pomona/**", on_sample)
    time.sleep(0.5)
    summary = session["tmp"] / "replay.json"
    try:
        r = subprocess.run(
            cli(
                "replay",
                str(session["path"]),
                "--speed",
                "0",
                "--connect",
                router_endpoint,
                "--summary-json",
                str(summary),
                "--include-arm",  # every message: this test is about order, not the arm
            ),
            cwd=REPO,
            env=child_env(),
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0, r.stderr
        done.wait(20)
        time.sleep(0.5)  # anything extra would show up too
    finally:
        handle.close()
        bus.close()
    assert json.loads(summary.read_text()) == {
        "sent": len(recorded),
        "skipped": 0,
        "passes": 1,
        "arm_left_out": 0,
    }
    assert len(got) == len(recorded)
    assert [k for k, _ in got] == [k for k, _ in recorded]
    assert got == recorded


def test_a_truncated_recording_replays_up_to_the_damage_with_one_error_line(session, router_endpoint):
    data = session["path"].read_bytes()
    cut = session["tmp"] / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    r = subprocess.run(
        cli("replay", str(cut), "--speed", "0", "--connect", router_endpoint, "--include-arm"),
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert str(cut) in lines[0] and "damaged after" in lines[0]
    n_read = int(lines[0].split("damaged after ")[1].split()[0])
    assert n_read > 0 and f"sent {n_read} in 1 pass(es)," in r.stdout


def valid_centres(poses: m.GraspPoses) -> np.ndarray:
    return np.array([g.centre_m for g in poses.grasps if g.valid], float).reshape(-1, 3)


def test_reprocessing_the_recording_reproduces_the_recorded_grasps(session, tmp_path):
    recorded = {}
    for msg in read_messages(session["path"]):
        if keys.topic_for_key(msg.key) is keys.GRASPS:
            p = codec.decode(msg.payload, m.GraspPoses)
            recorded[p.header.frame_id] = p
    assert len(recorded) >= 10, f"only {len(recorded)} of {N_FRAMES} frames got poses while recording"
    assert set(recorded) == set(session["live"])  # the recording holds what the bus carried
    opts = PipelineOptions(
        router_port=free_port(),
        metrics_offset=free_metrics_offset(22000),
        log_dir=tmp_path / "logs",
        sets={"camera_ingest": [f"rate_hz={RATE_HZ}"]},
    )
    with pipeline_running(opts) as (pipe, obs):
        pipe.start_camera(['source="mcap"', f'mcap.path="{session["path"]}"'])
        wait_accounted(obs, N_FRAMES)
        again = {p.header.frame_id: p for p in obs.first.poses}
    both = sorted(set(recorded) & set(again))
    # Frames a busy stage dropped (stale) in one run but not in the other cannot be compared.
    assert len(both) >= max(10, 0.5 * len(recorded)), (
        len(both),
        len(recorded),
        obs.first.ledger.drops_by_reason(),
    )
    worst_mm = 0.0
    for fid in both:
        a, b = valid_centres(recorded[fid]), valid_centres(again[fid])
        assert len(a) == len(b), f"frame {fid}: {len(a)} recorded grasps, {len(b)} re-processed"
        if len(a):
            d = np.linalg.norm(a[:, None] - b[None], axis=2).min(axis=1)
            worst_mm = max(worst_mm, float(d.max()) * 1000)
    print(f"re-processing: {len(both)} of {len(recorded)} recorded poses compared, worst {worst_mm:.4f} mm")
    assert worst_mm <= 1.0, f"a re-processed fruit moved {worst_mm:.2f} mm"


def test_export_foxglove_adds_one_image_per_frame_and_one_scene_per_pose(session):
    from mcap.reader import make_reader

    out = session["tmp"] / "foxglove.mcap"
    r = subprocess.run(
        cli("export-foxglove", str(session["path"]), "--out", str(out)),
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    with open(out, "rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    raw = session["summary"]["channels"]
    assert {k: n for k, n in counts.items() if not k.startswith("/foxglove/")} == raw
    n_frames = sum(n for k, n in raw.items() if keys.topic_for_key(k) is keys.FRAME)
    n_poses = sum(n for k, n in raw.items() if keys.topic_for_key(k) is keys.GRASPS)
    assert counts["/foxglove/harvester1/cam0/image"] == n_frames
    assert counts["/foxglove/harvester1/cam0/scene"] == n_poses
