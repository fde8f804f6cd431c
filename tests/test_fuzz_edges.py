"""`pomona bench fuzz --edges` (issue 45): a short run reaches every edge, through the services' code, and
reports inputs, crashes and peak RSS in the documented JSON keys; the issue's inputs are no crash."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("hypothesis")

from services.offline.bench import fuzz_edges


def test_a_short_run_reaches_every_edge_without_a_crash(tmp_path):
    """As a user runs it, in a process of its own: its peak RSS is the fuzzer's, not the test run's."""
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "edges.json"
    argv = ["bench", "fuzz", "--edges", "--minutes", "0.1", "--out", str(out)]
    repo = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", *argv], cwd=repo, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    stats = json.loads(out.read_text())
    assert set(stats["edges"]) == set(fuzz_edges.EDGES) and stats["crashes"] == 0
    assert all(v["inputs"] > 0 and v["crashes"] == 0 for v in stats["edges"].values())
    assert 0 < stats["peak_rss_mb"] <= 400
