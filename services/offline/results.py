"""``pomona results``: docs/results.md's tables rewritten from the JSON the evaluations wrote.

Each table sits between ``<!-- results:NAME -->`` and ``<!-- /results:NAME -->`` in the document; the
text around them is left as it is. The JSON is the committed output of the command named above each
table (``docs/recognition/leg6_int8/*.json``: ``models/dasnet_figures.sh``; ``docs/bench/eval_sizing.json``:
``pomona eval sizing``; ``docs/bench/density.json``: ``pomona bench density``), so a figure in the table is always one a command produced; ``--check`` (and
``tests/test_results_doc.py``) fails when the document and the JSON disagree.
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "results.md"
RECOGNITION_DIR = REPO / "docs" / "recognition" / "leg6_int8"
SIZING_JSON = REPO / "docs" / "bench" / "eval_sizing.json"
DENSITY_JSON = REPO / "docs" / "bench" / "density.json"


class ResultsError(ValueError):
    """A marked table or its JSON is missing or malformed: the one line says which."""


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ResultsError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None


def _rel(path: Path) -> str:
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def markdown_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def _row(path: Path, what: str, make: Callable[..., tuple[str, ...]], *args) -> tuple[str, ...]:
    """``make(*args)``'s cells; a missing or malformed field names the file and what it should have been."""
    try:
        return make(*args)
    except (KeyError, TypeError, ValueError) as exc:
        raise ResultsError(f"{path}: not {what} ({exc!r})") from None


# (file stem, row label) in table order: the photo sets and splits of models/dasnet_figures.sh.
RECOGNITION_ROWS = (
    ("red_val", "red, validation"),
    ("red_test", "red, test"),
    ("green_val", "green, validation"),
    ("green_test", "green, test"),
)


def _recognition_row(label: str, d: dict) -> tuple[str, ...]:
    by_photo = d["by_photo"]
    lo, hi = by_photo["f1_interval_90_by_photo"]
    small = d["breakdown_at_threshold"]["recall_by_size_px"]["30-45"]["recall"]
    return (
        f"{label} ({by_photo['photos']} photos, {d['images']} crops)",
        f"{d['instances']:,}",
        *(f"{d[k]:.3f}" for k in ("precision", "recall", "f1")),
        f"{lo:.3f}-{hi:.3f}",
        f"{small:.3f}",
    )


def recognition_table(folder: Path = RECOGNITION_DIR) -> list[str]:
    """One row per photo set and split of ``pomona eval recognition``'s JSON."""
    rows = []
    for stem, label in RECOGNITION_ROWS:
        path = folder / f"{stem}.json"
        d = _read(path)
        rows.append(_row(path, "an eval recognition result with by_photo", _recognition_row, label, d))
    header = ("photos", "apples", "P", "R", "F1", "F1, 90 % interval by photo", "recall 30-45 px")
    return markdown_table(header, rows)


# ``pomona eval sizing``'s visibility bands, as the table names them.
SIZING_BANDS = (
    ("0.0-0.4", "below 0.4"),
    ("0.4-0.7", "0.4-0.7"),
    ("0.7-1.0", "0.7 and above"),
    ("all", "all"),
)


def _sizing_row(label: str, d: dict, band: str) -> tuple[str, ...]:
    b = d["by_visibility"][band]
    mm = (b["median_abs_mm"], b["bias_median_mm"], b["bias_mean_mm"])
    return (label, str(b["n"]), *(f"{v:.2f} mm" for v in mm))


def sizing_table(path: Path = SIZING_JSON) -> list[str]:
    """One row per visibility band of ``pomona eval sizing``'s JSON."""
    d = _read(path)
    what = "an eval sizing result by visibility"
    rows = [_row(path, what, _sizing_row, label, d, band) for band, label in SIZING_BANDS]
    header = ("visible share of the apple", "apples", "median abs error", "bias (median)", "bias (mean)")
    return markdown_table(header, rows)


def _density_row(r: dict) -> tuple[str, ...]:
    e, st = r["e2e_s"], r["stages_s"]
    stage_ms = " / ".join(f"{1000 * st[s]['p99']:.0f}" if st.get(s) else "-" for s in DENSITY_STAGES)
    cpu = sum(r["cpu_s_per_frame"].values())
    return (
        str(r["n_apples"]),
        f"{r['grasps_per_frame']:.1f}",
        *(f"{e[q]:.3f} s" for q in ("p50", "p95", "p99")),
        stage_ms,
        f"{cpu:.3f} s",
        f"{r['over_budget']} of {r['processed']}",
    )


DENSITY_STAGES = ("recognition", "cloud_processing", "grasp_estimation", "pose_consumer", "bus")


def density_table(path: Path = DENSITY_JSON) -> list[str]:
    """One row per tree size of ``pomona bench density``'s JSON."""
    d = _read(path)
    rows = [_row(path, "a bench density run", _density_row, r) for r in d.get("runs", [])]
    if not rows:
        raise ResultsError(f"{path}: not a bench density result (no runs)")
    header = (
        "apples on the tree",
        "grasps per frame",
        "e2e p50",
        "p95",
        "p99",
        "stage p99 ms: recognition / cloud / grasp / pose / bus",
        "CPU per frame, all services",
        "over 0.32 s",
    )
    return markdown_table(header, rows)


TABLES: dict[str, Callable[[], list[str]]] = {
    "recognition": recognition_table,
    "sizing": sizing_table,
    "density": density_table,
}


def render(text: str, tables: dict[str, Callable[[], list[str]]] | None = None) -> str:
    """``text`` with every marked table replaced by its JSON's; every table of ``tables`` must be marked
    once, and every marker must name one of them."""
    tables = TABLES if tables is None else tables
    marker = re.compile(r"^<!-- results:([a-z_]+) -->\n.*?^<!-- /results:\1 -->$", re.M | re.S)
    found = [mt.group(1) for mt in marker.finditer(text)]
    for name in found:
        if name not in tables:
            raise ResultsError(f"marker results:{name}: no such table (known: {', '.join(tables)})")
    for name in tables:
        if found.count(name) != 1:
            raise ResultsError(f"table {name}: marked {found.count(name)} times (expected once)")

    def table(mt: re.Match) -> str:
        name = mt.group(1)
        # Blank lines around the table: the markers are HTML blocks of their own, never table rows.
        return "\n".join([f"<!-- results:{name} -->", "", *tables[name](), "", f"<!-- /results:{name} -->"])

    return marker.sub(table, text)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--doc", type=Path, default=DOC, help=f"the document (default {_rel(DOC)})")
    p.add_argument(
        "--check",
        action="store_true",
        help="change nothing; exit 1 (with the difference) when the document's tables differ from the JSON",
    )


def run(args: argparse.Namespace) -> int:
    try:
        old = args.doc.read_text()
    except OSError as exc:
        print(f"pomona results: {args.doc}: {exc.strerror}", file=sys.stderr)
        return 2
    try:
        new = render(old)
    except ResultsError as exc:
        print(f"pomona results: {exc}", file=sys.stderr)
        return 2
    if args.check:
        if new == old:
            print(f"{args.doc}: the tables match the JSON")
            return 0
        diff = difflib.unified_diff(
            old.splitlines(), new.splitlines(), "committed", "from the JSON", lineterm=""
        )
        print("\n".join(diff))
        print(f"{args.doc}: the tables differ from the JSON (run pomona results)", file=sys.stderr)
        return 1
    if new != old:
        args.doc.write_text(new)
    print(f"{args.doc}: {len(TABLES)} tables {'rewritten' if new != old else 'already match the JSON'}")
    return 0
