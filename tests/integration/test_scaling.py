"""Two recognition workers share the frames; when one dies the other carries on within 2 s.

Real processes, real Zenoh, the shipped models. About 30 s on 2 cores.
"""

from __future__ import annotations

import signal
import time

import pytest

from services.launcher.pipeline import pipeline_running
from services.launcher.processes import PipelineOptions
from tests.integration.conftest import free_metrics_offset, free_port, require_models

pytestmark = pytest.mark.integration

RATE_HZ = 5.0
N_FRAMES = 40
KILL_AFTER = 15


def test_workers_share_frames_and_fail_over(tmp_path):
    require_models()
    opts = PipelineOptions(
        router_port=free_port(),
        metrics_offset=free_metrics_offset(20500),
        log_dir=tmp_path,
        workers={"recognition": 2},
        sets={"camera_ingest": [f"rate_hz={RATE_HZ}"], "recognition": ["intra_op_threads=1"]},
    )
    with pipeline_running(opts) as (pipe, obs):
        pipe.start_camera([f"max_frames={N_FRAMES}"])
        deadline = time.monotonic() + 60
        while sum(obs.first.ledger.totals().values()) < KILL_AFTER and time.monotonic() < deadline:
            time.sleep(0.05)
        victim = next(p for p in pipe.procs if p.instance == "recognition-1")
        kill_ns = time.time_ns()
        victim.proc.send_signal(signal.SIGKILL)
        t_sent = time.monotonic() + (N_FRAMES - KILL_AFTER) / RATE_HZ + 2
        while sum(obs.first.ledger.totals().values()) < N_FRAMES and time.monotonic() < deadline + 60:
            if time.monotonic() > t_sent:
                obs.first.ledger.mark_expected(N_FRAMES - 1)
            time.sleep(0.1)
        lost_ids = list(obs.first.lost_ids)  # the Observer declares them lost in the background
        totals = obs.first.ledger.totals()
        assert sum(totals.values()) == N_FRAMES, (totals, obs.first.ledger.drops_by_reason())
        assert obs.first.duplicates == 0, "a frame was processed twice"
        # Both workers took frames before the kill (the trail names the instance of each stage).
        workers = {
            s.instance for msg in obs.first.poses for s in msg.header.trail if s.stage == "recognition"
        }
        assert workers == {"recognition-0", "recognition-1"}, workers
        # Within 2 s of the kill the survivor has all the frames: nothing captured later is lost.
        late = [msg for msg in obs.first.poses if msg.header.stamp_ns > kill_ns + 2_000_000_000]
        assert late, "no frame captured 2 s after the kill was processed"
        assert all(
            s.instance == "recognition-0"
            for msg in late
            for s in msg.header.trail
            if s.stage == "recognition"
        )
        # Frames in flight at the dead worker are counted as lost, and only those: every lost frame was
        # captured before kill + 2 s (capture time of frame k from the camera's fixed rate).
        t0_ns = min(msg.header.stamp_ns - int(msg.header.frame_id / RATE_HZ * 1e9) for msg in obs.first.poses)
        for k in lost_ids:
            assert t0_ns + k / RATE_HZ * 1e9 <= kill_ns + 2_000_000_000, (k, lost_ids)
        assert totals.get("lost", 0) == len(lost_ids)
