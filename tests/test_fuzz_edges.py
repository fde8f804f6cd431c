"""`pomona bench fuzz --edges` (issue 45): a short run reaches every edge, through the services' code, and
reports inputs, crashes and peak RSS in the documented JSON keys; the issue's inputs are no crash."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("hypothesis")

from services.offline.bench import fuzz_edges


def test_a_short_run_reaches_every_edge_without_a_crash(tmp_path):
    from services.cli import build_parser

    out = tmp_path / "edges.json"
    argv = ["bench", "fuzz", "--edges", "--minutes", "0.1", "--out", str(out)]
    args = build_parser(argv).parse_args(argv)
    assert fuzz_edges.run(args) == 0
    stats = json.loads(out.read_text())
    assert set(stats["edges"]) == set(fuzz_edges.EDGES) and stats["crashes"] == 0
    assert all(v["inputs"] > 0 and v["crashes"] == 0 for v in stats["edges"].values())
    assert 0 < stats["peak_rss_mb"] <= 400
