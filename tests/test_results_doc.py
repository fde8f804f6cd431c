"""docs/results.md's tables are what ``pomona results`` writes from the committed JSON: the document
cannot drift from the figures the evaluations produced."""

from __future__ import annotations

import argparse
import json

import pytest

from services.offline import results


def test_the_committed_tables_are_the_json_s():
    text = results.DOC.read_text()
    assert results.render(text) == text, "docs/results.md differs from the JSON: run `make results`"


def test_a_changed_figure_changes_the_table(tmp_path):
    d = json.loads(results.SIZING_JSON.read_text())
    d["by_visibility"]["all"]["median_abs_mm"] = 9.876
    path = tmp_path / "sizing.json"
    path.write_text(json.dumps(d))
    text = results.DOC.read_text()
    new = results.render(text, {**results.TABLES, "sizing": lambda: results.sizing_table(path)})
    assert new != text
    assert "| all | 186 | 9.88 mm |" in new
    assert "| all | 186 | 9.88 mm |" not in text


def test_every_table_is_marked_once_and_every_marker_known():
    one = "<!-- results:sizing -->\nold\n<!-- /results:sizing -->\n"
    with pytest.raises(results.ResultsError, match="table recognition: marked 0 times"):
        results.render(one)
    with pytest.raises(results.ResultsError, match="marker results:nope: no such table"):
        results.render("<!-- results:nope -->\n<!-- /results:nope -->\n", {})


def test_a_missing_or_foreign_json_is_said_in_one_line(tmp_path):
    with pytest.raises(results.ResultsError, match="cannot read"):
        results.sizing_table(tmp_path / "none.json")
    (tmp_path / "other.json").write_text('{"frames": 40}')
    with pytest.raises(results.ResultsError, match="not an eval sizing result"):
        results.sizing_table(tmp_path / "other.json")


def test_check_says_the_difference_and_exits_1(tmp_path, capsys):
    doc = tmp_path / "results.md"
    text = results.DOC.read_text()
    doc.write_text(text.replace("| all | 186 |", "| all | 185 |"))
    args = argparse.Namespace(doc=doc, check=True)
    assert results.run(args) == 1
    out, err = capsys.readouterr()
    assert "+| all | 186 |" in out and "differ from the JSON" in err
    assert results.run(argparse.Namespace(doc=doc, check=False)) == 0  # rewrites it
    assert doc.read_text() == text
    assert results.run(args) == 0
