"""A short closed-loop harvest with real processes on 127.0.0.1 (the shipped models, the simulated arm).

One persistent tree, the arm 10x faster than real time, about 20 s of camera: picks leave the tree,
no apple is attempted twice, and every camera frame is accounted for. About 40 s on 2 busy cores.
"""

from __future__ import annotations

import argparse

import pytest

from services.offline.harvest.evaluate import run_tree
from services.pose_consumer.config import WorkspaceConfig
from tests.integration.conftest import require_models

pytestmark = pytest.mark.integration


def test_short_closed_loop(tmp_path):
    require_models()
    args = argparse.Namespace(
        seed=100,
        rate_hz=3.0,
        time_scale=0.1,
        max_age_s=1.0,
        seconds=20.0,
        idle_s=60.0,
        log_dir=tmp_path / "logs",
    )
    row, frames, log = run_tree(0, args, WorkspaceConfig())
    published = frames["published"]
    assert published >= 20
    # Every frame ends processed or dropped with a reason; none lost.
    assert frames.get("processed", 0) + frames.get("dropped", 0) == published, frames
    assert frames.get("lost", 0) == 0, frames
    # One FruitTracks per processed frame, one SimTruth per frame.
    assert len(log.tracks) == frames.get("processed", 0)
    assert len(log.truths) == published
    # The loop closes: succeeded picks took apples off the tree, failed ones left them.
    assert row["succeeded_reports"] >= 1, row
    assert row["picked_any"] == row["succeeded_reports"], row
    last = log.truths[max(log.truths)]
    assert len(last.apples) == row["apples"] - row["picked_any"], row
    assert row["double_attempts"] == 0, row
    assert row["unresolved_commands"] == 0, row


def test_a_short_row_carries_the_tracker_across_stations(tmp_path):
    """Two overlapping stations in one pipeline: the camera restarted at station 1 continues the frame
    ids, every frame of both is accounted for, the picked apples stay off, the count goes on."""
    from services.offline.harvest.row import run_row

    require_models()
    args = argparse.Namespace(
        seed=100,
        rate_hz=3.0,
        time_scale=0.1,
        max_age_s=3.0,
        seconds=25.0,
        idle_s=60.0,
        log_dir=tmp_path / "logs",
        scene="orchard",
        apples=(20, 30),
        condition="normal",
        row=2,
        row_spacing_m=0.7,
        set=[],
    )
    rows, frames, row_fig = run_row(args, WorkspaceConfig())
    assert [r["station"] for r in rows] == [0, 1]
    for fr in frames:
        assert fr.get("processed", 0) + fr.get("dropped", 0) == fr["published"], frames
        assert fr.get("lost", 0) == 0, frames
    assert frames[1]["published"] >= 20
    assert rows[1]["seen_from_an_earlier_station"] > 0  # the stations overlap
    assert (
        row_fig["counted"] >= rows[0]["counted"] and row_fig["apples"] < rows[0]["apples"] + rows[1]["apples"]
    )
    # The arm's base rode on the platform: a second life for station 1 (its home there:
    # tests/test_harvest_row.py).
    arm_logs = "".join(p.read_text() for p in (tmp_path / "logs").rglob("arm_controller*.log"))
    assert arm_logs.count("starting: services.arm_controller") == 2
    assert row_fig["count_errors"]["count_ids"] >= row_fig["counted"]
