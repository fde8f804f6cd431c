"""Write deploy/grafana/dashboards/pomona.json, the Pomona dashboard, from the panel list below.

The JSON is committed (Grafana provisions it from files); edit this list and rerun
``python deploy/grafana/build_dashboard.py`` rather than editing the JSON by hand. ``--check`` exits 1
when the committed JSON differs from what this script writes (tests/deploy/test_grafana.py runs it).
Metric names: services/runtime/metrics.py. ``$__rate_interval`` is Grafana's rate window (at least four
scrape intervals); the integration test substitutes a fixed window for it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parent / "dashboards" / "pomona.json"
DS = {"type": "prometheus", "uid": "${datasource}"}
RATE = "$__rate_interval"
BUDGET_S = (
    0.32  # services/runtime/metrics.py BUDGET_S; the dashboard also plots pomona_latency_budget_seconds
)


def target(expr: str, legend: str, ref: str) -> dict:
    return {"datasource": DS, "expr": expr, "legendFormat": legend, "refId": ref, "range": True}


def timeseries(title: str, targets: list[dict], unit: str, grid: tuple[int, int, int, int], **extra) -> dict:
    x, y, w, h = grid
    custom = {"lineWidth": 2, "fillOpacity": 10, "showPoints": "never", "spanNulls": True}
    custom.update(extra.pop("custom", {}))
    panel = {
        "type": "timeseries",
        "title": title,
        "datasource": DS,
        "gridPos": {"x": x, "y": y, "w": w, "h": h},
        "targets": targets,
        "fieldConfig": {
            "defaults": {"unit": unit, "custom": custom},
            "overrides": extra.pop("overrides", []),
        },
        "options": {
            "legend": {"displayMode": "table", "placement": "bottom", "calcs": ["lastNotNull", "max"]},
            "tooltip": {"mode": "multi", "sort": "desc"},
        },
    }
    panel.update(extra)
    return panel


def stat(
    title: str, targets: list[dict], unit: str, grid: tuple[int, int, int, int], thresholds: list
) -> dict:
    x, y, w, h = grid
    return {
        "type": "stat",
        "title": title,
        "datasource": DS,
        "gridPos": {"x": x, "y": y, "w": w, "h": h},
        "targets": targets,
        "fieldConfig": {
            "defaults": {"unit": unit, "thresholds": {"mode": "absolute", "steps": thresholds}},
            "overrides": [],
        },
        "options": {
            "reduceOptions": {"calcs": ["lastNotNull"]},
            "colorMode": "background",
            "graphMode": "area",
        },
    }


def e2e_quantile(q: float) -> str:
    return f"histogram_quantile({q}, sum by (le) (rate(pomona_e2e_latency_seconds_bucket[{RATE}])))"


def panels() -> list[dict]:
    budget_line = {
        "matcher": {"id": "byName", "options": "budget"},
        "properties": [
            {"id": "color", "value": {"mode": "fixed", "fixedColor": "red"}},
            {"id": "custom.lineStyle", "value": {"fill": "dash", "dash": [10, 10]}},
            {"id": "custom.fillOpacity", "value": 0},
        ],
    }
    return [
        timeseries(
            "Capture-to-pose latency p50 / p95 / p99 (budget 0.32 s)",
            [
                target(e2e_quantile(0.5), "p50", "A"),
                target(e2e_quantile(0.95), "p95", "B"),
                target(e2e_quantile(0.99), "p99", "C"),
                # The budget as the services export it, so the line follows the code's constant.
                target("max(pomona_latency_budget_seconds)", "budget", "D"),
            ],
            "s",
            (0, 0, 16, 9),
            overrides=[budget_line],
            description="End-to-end latency from capture to grasp pose, measured by the pose consumer "
            "from each frame's timing trail. Red dashed: the paper's 0.32 s per frame.",
        ),
        stat(
            "Frames over budget (5 min)",
            [target("pomona:frames_over_budget:ratio_rate5m", "over budget", "A")],
            "percentunit",
            (16, 0, 4, 9),
            [
                {"color": "green", "value": None},
                {"color": "orange", "value": 0.01},
                {"color": "red", "value": 0.05},
            ],
        ),
        stat(
            "Live instances per stage",
            [target("count by (service) (pomona_service_info)", "{{service}}", "A")],
            "none",
            (20, 0, 4, 9),
            [{"color": "red", "value": None}, {"color": "green", "value": 1}],
        ),
        timeseries(
            "Throughput (frames per second)",
            [
                target(
                    f'sum(rate(pomona_messages_out_total{{service="camera_ingest"}}[{RATE}]))',
                    "camera",
                    "A",
                ),
                target(
                    f'sum(rate(pomona_frames_accounted_total{{outcome="processed"}}[{RATE}]))',
                    "processed end to end",
                    "B",
                ),
                target(
                    f"sum by (service) (rate(pomona_processing_seconds_count[{RATE}]))",
                    "{{service}} processed",
                    "C",
                ),
            ],
            "none",
            (0, 9, 12, 8),
            description="Camera frames published, frames that came out as grasp poses, and messages "
            "processed by each stage (all its workers together).",
        ),
        timeseries(
            "Drops by reason",
            [
                target(
                    f'sum by (outcome, stage, reason) (rate(pomona_frames_accounted_total{{outcome!="processed"}}[{RATE}]))',
                    "{{stage}} {{reason}} ({{outcome}})",
                    "A",
                ),
            ],
            "none",
            (12, 9, 12, 8),
            custom={"drawStyle": "bars", "stacking": {"mode": "normal"}, "fillOpacity": 60},
            description="Frames per second that did not become grasp poses, by the stage and reason "
            "reported (stale: replaced by a newer frame while the stage was busy; lost: no notice at all).",
        ),
        timeseries(
            "Per-stage latency p95 (from the timing trail)",
            [
                target(
                    f"histogram_quantile(0.95, sum by (le, stage) (rate(pomona_stage_latency_seconds_bucket[{RATE}])))",
                    "{{stage}}",
                    "A",
                )
            ],
            "s",
            (0, 17, 12, 8),
            description="Receive-to-publish time of each stage for frames that reached the pose consumer; "
            "'bus' is the time spent between stages.",
        ),
        timeseries(
            "Processing time p95 per instance",
            [
                target(
                    f"histogram_quantile(0.95, sum by (le, service, instance) (rate(pomona_processing_seconds_bucket[{RATE}])))",
                    "{{instance}}",
                    "A",
                )
            ],
            "s",
            (12, 17, 12, 8),
            description="Time each service instance spends on one message (workers of a scaled stage "
            "appear separately).",
        ),
        timeseries(
            "In progress / scrape health",
            [
                target("sum by (service) (pomona_in_progress)", "{{service}} in progress", "A"),
                target('sum by (service) (up{job="pomona"})', "{{service}} targets up", "B"),
            ],
            "none",
            (0, 25, 24, 6),
        ),
        # The harvest: what the robot is for (the closed loop; see pomona eval harvest).
        timeseries(
            "Picks per minute",
            [
                target(
                    f'60 * sum(rate(pomona_arm_picks_total{{result="succeeded"}}[{RATE}]))',
                    "picked",
                    "A",
                ),
                target(f"60 * sum(rate(pomona_arm_picks_total[{RATE}]))", "attempted", "B"),
            ],
            "none",
            (0, 31, 10, 8),
            description="Fruit the arm reported picked, and every pick it finished (picked, failed, "
            "timed out), per minute.",
        ),
        timeseries(
            "Pick results by reason (per minute)",
            [
                target(
                    f"60 * sum by (result) (rate(pomona_arm_picks_total[{RATE}]))",
                    "{{result}}",
                    "A",
                )
            ],
            "none",
            (10, 31, 8, 8),
            custom={"drawStyle": "bars", "stacking": {"mode": "normal"}, "fillOpacity": 60},
            description="succeeded, failed_<reason> (position_off / approach_off: the grasp pose was off "
            "the fruit; detach_failed: the arm; no_fruit: nothing there) and timeout.",
        ),
        stat(
            "Fruits counted (yield estimate)",
            [target("sum(pomona_fruits_counted_total)", "fruits", "A")],
            "none",
            (18, 31, 6, 8),
            [{"color": "blue", "value": None}],
        ),
    ]


def dashboard() -> dict:
    ps = panels()
    for i, p in enumerate(ps, 1):
        p["id"] = i
    return {
        "uid": "pomona-pipeline",
        "title": "Pomona pipeline",
        "description": "Latency against the 0.32 s budget, throughput, drops and live instances of the "
        "Pomona perception stack.",
        "tags": ["pomona"],
        "timezone": "browser",
        "editable": False,
        "graphTooltip": 1,
        "refresh": "5s",
        "time": {"from": "now-30m", "to": "now"},
        "schemaVersion": 39,
        "version": 1,
        "templating": {
            "list": [
                {
                    "name": "datasource",
                    "label": "Prometheus",
                    "type": "datasource",
                    "query": "prometheus",
                    "current": {"text": "Pomona Prometheus", "value": "pomona-prometheus"},
                    "hide": 0,
                }
            ]
        },
        "annotations": {"list": []},
        "panels": ps,
    }


def render() -> str:
    return json.dumps(dashboard(), indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="exit 1 if the committed JSON is not up to date")
    args = p.parse_args(argv)
    text = render()
    if args.check:
        if not OUT.is_file() or OUT.read_text() != text:
            print(f"{OUT} is out of date: run python {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
