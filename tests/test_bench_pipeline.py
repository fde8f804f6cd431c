"""The pure parts of ``pomona bench pipeline``: the capacity table and the replay folder round trip."""

from __future__ import annotations

import numpy as np
import pytest

from services.offline.bench.pipeline import capacity_table, load_frames, render_frames


def test_capacity_table_is_cores_over_cpu_seconds_per_frame():
    table = capacity_table({"recognition": 0.05, "cloud_processing": 0.01})
    assert table["2"]["recognition"] == pytest.approx(40.0)
    assert table["8"]["cloud_processing"] == pytest.approx(800.0)
    assert table["4"]["pipeline"] == pytest.approx(4 / 0.06)


def test_rendered_replay_folder_reads_back_the_same_frames(tmp_path):
    rendered = render_frames(2, tmp_path)
    replayed = load_frames(tmp_path)
    assert len(replayed) == 2
    for (c0, d0, i0), (c1, d1, i1) in zip(rendered, replayed):
        assert np.array_equal(c0, c1) and np.array_equal(d0, d1)  # PNG is lossless
        assert (i1.fx, i1.width, i1.height) == (i0.fx, i0.width, i0.height)
