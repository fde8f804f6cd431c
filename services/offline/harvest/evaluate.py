"""The closed loop on K simulated trees: how many reachable apples the robot picks, how fast, how cleanly.

``pomona eval harvest [--trees K | --row K] --out FILE.json [--seconds S] [--condition C|all]
[--scene orchard|frame] [--apples LO,HI] [--seed N] [--time-scale X] [--plot FILE.png]``

``--row K`` drives one pipeline through K overlapping stations of a row (services/offline/harvest/row.py);
without it each tree is its own pipeline run. docs/harvest.md says what the planner checks and why.

For each tree k (scene seed ``seed + k``, one platform station) it starts the real pipeline (router and
every service as its own process, the shipped models, the simulated UR5-class arm) with the synthetic
camera in ``tree`` mode: one persistent tree seen from a shaking camera, apples taken off the tree when
the arm reports a pick succeeded, the truth of every frame on ``sim/truth`` (the simulated arm judges
each pick against it). ``--scene orchard`` (the default) is a fruiting-wall tree of ``--apples`` apples
(orchard_sim.orchard_tree: singles and clusters of 2-5 touching apples, a canopy 0.5 m deep, leaves in
front of most); ``--scene frame`` the benchmark frame's 5-7 apples. ``--condition`` renders the paper's
Table 5 conditions (depth noise, outliers, dense clutter, all combined); ``all`` runs each in turn.
It listens on the bus like an operator (sim/truth, fruit/tracks, arm/command, arm/status, and the
frame ledger) and ends a station once no reachable, visible apple is left and the arm is idle, or when
no pick was sent for ``--idle-s`` seconds (the robot would move on), or for ``--idle-grace-s`` when no
fruit the pose consumer tracks there is left to send (each picked, given up or blocked); S (default 600) is a cap that
should not bind. The simulated arm sleeps ``--time-scale`` (default 0.25) of each pick; the durations
it reports stay the shipped UR timing (services.runtime.gripper.ArmSpec). Each station prints how many
reachable apples it left when it moved on and why (``left_by_reason``: ``time``, ``blocked``,
``not_detected``, ``failed_3x``, ``not_sent``; see ``harvest_scoring.left_by_reason``) and what each
frame cost on the bus after recognition (``bytes_per_message``: detections, clouds, grasps).

Definitions (base frame; see ``score_tree``):
- visible: the apple's visible fraction reached ``VISIBLE_FRACTION`` in some frame at the station;
- reachable: its true grasp position lies in the pose consumer's workspace box and its true grasp
  angles are within the ±45° the method can represent (not clipped);
- picked: an arm pick reported succeeded that the world matched to the apple (it left the tree);
- attempts: picks the arm carried out (succeeded or failed); pick_success_rate = succeeded / attempts
  (the paper's Table 5 figure);
- seconds_per_fruit: the simulated arm's time (ArmStatus.duration_s, whatever --time-scale) per apple
  picked, failed attempts included;
- double attempt: a pick command for an apple with a pick still in flight, or whose pose lies on
  (within ``MATCH_SURFACE_M`` of) an apple already picked and on none still on the tree;
- yield count error: |fruits counted by the tracker - countable apples| / countable apples, all trees,
  where countable = visible fraction reached ``COUNTABLE_FRACTION`` in some frame (a camera cannot
  count what it never sees); also reported against every apple on the trees. The tracker counts a
  fruit from every view, confirmed or not (``pose_consumer.tracking``: seen in ``count_hits`` frames,
  once across gaps, merges and stations); ``count_errors`` splits the error into over-count (a count id
  on an apple already counted, on no apple, or on one never countable) and under-count (countable
  apples no count id landed on), ``harvest_count``;
- wall_by_use (per station): the arm moving, before the first pick, between picks, the idle tail;
- tracking (``motmetrics``, ``mot_accumulator``): per processed frame, the true apples at least
  ``COUNTABLE_FRACTION`` visible against the tracked fruit (id != 0) inside their sphere: ``idf1``,
  ``mota``, ``id_switches`` (overall and per tree), id switches per 100 tracks (distinct fruit ids
  matched to a true apple);
- duplicate-track frames: frames in which one true apple was matched by more than one track.

Writes FILE.json (keys ``apples``, ``reachable``, ``picked``, ``attempts``, ``pick_success_rate``,
``failed_by_reason``, ``double_attempts``, ``picks_per_minute``, ``seconds_per_fruit``, ``share_picked``,
``yield_count_error``, ``count_errors``, ``idf1``, ``mota``, ``id_switches``, ``id_switches_per_100``,
plus ``per_tree`` (each with ``wall_by_use``, ``count_errors``, ``attempt_detail``: every pick against the truth of the frame its pose came from, and
``double_detail``), ``missed_by_stage``, ``frames``, ``goals``, and ``per_condition`` with
``--condition all``) and the picture (FILE.png: each station from the front, every apple by outcome). Missed reachable apples are charged to a
stage: ``not_detected`` (no track ever matched it: recognition or cloud rejection), ``not_commanded``
(tracked, never sent: pose checks or time), ``grasp_error`` (its last pick failed position_off /
approach_off / no_fruit), ``collision`` (the gripper hit a neighbour), ``arm_failure`` (detach_failed),
``timing`` (a pick still in flight at the end). ``attempts_by_visibility``: each attempt's outcome by how
visible its apple was in the frame its pose came from; the per-attempt detail (``attempt_detail``,
``double_detail``) goes to ``LOG_DIR/attempt_detail.json``, not into FILE.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from services.offline.harvest.log import CONDITIONS, COUNTABLE_FRACTION, VISIBLE_FRACTION, TreeLog
from services.offline.harvest.mot import mot_accumulator, mot_scores
from services.offline.harvest.report import station_line, table, table5
from services.offline.harvest.scoring import score_tree, summarise
from services.offline.harvest.station import run_tree

__all__ = [
    "TreeLog",
    "mot_accumulator",
    "mot_scores",
    "run_tree",
    "score_tree",
    "summarise",
    "table",
    "table5",
]


def _int_pair(text: str) -> tuple[int, int]:
    try:
        lo, hi = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not LO,HI (two integers)") from None
    if not 0 <= lo <= hi:
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 <= LO <= HI")
    return lo, hi


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--trees", type=int, default=3, help="trees (stations) to harvest, one pipeline run each (default 3)"
    )
    p.add_argument(
        "--row",
        type=int,
        default=0,
        metavar="K",
        help="one pipeline driven through K overlapping stations of a row (tracker, occupancy map and "
        "yield carried across; per-station and per-row figures); replaces --trees (default 0: --trees)",
    )
    p.add_argument(
        "--row-spacing-m",
        type=float,
        default=0.7,
        help="--row: metres between stations; a station sees about 1 m of the row, so 0.7 shows each "
        "station's neighbours' edges (default 0.7)",
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=600.0,
        help="most seconds per station, a cap that should not bind: a station ends once the arm is done "
        "(no reachable visible apple left, or no pick sent for --idle-s) (default 600)",
    )
    p.add_argument("--out", type=Path, required=True, help="results JSON")
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        help="the picture: each station from the front, every apple by outcome, the summary (default: next to --out, .png)",
    )
    p.add_argument(
        "--seed", type=int, default=100, help="scene seed of tree 0; tree k uses seed + k (default 100)"
    )
    p.add_argument(
        "--scene",
        choices=("orchard", "frame"),
        default="orchard",
        help="orchard: fruiting-wall trees of --apples apples in clusters behind leaves (default); "
        "frame: the benchmark frame's 5-7 apples",
    )
    p.add_argument(
        "--apples",
        type=_int_pair,
        default=(60, 120),
        metavar="LO,HI",
        help="apples drawn per orchard tree (default 60,120)",
    )
    p.add_argument(
        "--condition",
        choices=(*CONDITIONS, "all"),
        default="normal",
        help="the paper's Table 5 condition in the rendered trees (depth noise, outliers, dense clutter, "
        "combined); all: each in turn, per_condition in the JSON (default normal)",
    )
    p.add_argument("--rate-hz", type=float, default=3.0, help="camera frame rate (default 3)")
    p.add_argument(
        "--time-scale",
        type=float,
        default=0.25,
        help="simulated arm speed-up: it sleeps this share of each pick; the durations it reports, and "
        "seconds per fruit, stay the shipped UR timing (default 0.25: a station's picks in a quarter of "
        "the robot's time)",
    )
    p.add_argument(
        "--max-age-s",
        type=float,
        default=3.0,
        help="pose consumer: oldest pose it executes (default 3: a 100-apple frame takes 1-2 s from capture to pose on 2 cores, and the tree does not move in the base frame)",
    )
    p.add_argument(
        "--idle-s",
        type=float,
        default=20.0,
        help="a station also ends when no pick was sent for this long and none is in flight (default 20)",
    )
    p.add_argument(
        "--idle-grace-s",
        type=float,
        default=4.0,
        help="... or for this long when no fruit the pose consumer tracks there is left to send: every one "
        "picked, given up or blocked (default 4)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SERVICE.KEY=VALUE",
        help="passed to that service, e.g. recognition.score_threshold=0.35 (repeatable)",
    )
    p.add_argument(
        "--log-dir",
        type=Path,
        default=Path("runs/eval_harvest"),
        help="service logs (default runs/eval_harvest)",
    )


def _bad_args(args: argparse.Namespace) -> str | None:
    """Why the run cannot start (printed, exit 2), or None."""
    from services.launcher.stages import services
    from services.runtime.paths import models_dir

    if args.trees < 1 or args.seconds <= 0 or args.row < 0 or args.row_spacing_m <= 0:
        return "--trees must be >= 1, --seconds and --row-spacing-m > 0, --row >= 0"
    try:
        import motmetrics  # noqa: F401  (the MOT scores; a dev dependency)
    except ImportError:
        return "needs motmetrics (pip install -e '.[dev]')"
    for item in args.set:
        service, dot, assignment = item.partition(".")
        if service not in services() or not dot or "=" not in assignment:
            return f"--set {item!r} is not SERVICE.KEY=VALUE with SERVICE in {services()}"
    missing = [n for n in ("dasnet.onnx", "pointnet.onnx") if not (models_dir() / n).is_file()]
    if missing:
        return f"the shipped models are not in {models_dir()}: {missing}"
    return None


def run(args: argparse.Namespace) -> int:
    from services.pose_consumer.config import WorkspaceConfig

    why = _bad_args(args)
    if why is not None:
        print(f"eval harvest: {why}", file=sys.stderr)
        return 2
    workspace = WorkspaceConfig()
    t0 = time.monotonic()
    conditions = list(CONDITIONS) if args.condition == "all" else [args.condition]
    results: dict[str, dict] = {}
    for condition in conditions:
        cargs = argparse.Namespace(**{**vars(args), "condition": condition})
        if len(conditions) > 1:
            cargs.log_dir = args.log_dir / condition
            print(f"condition {condition}:")
        total = run_condition(cargs, workspace)
        if total is None:
            return 1
        results[condition] = total
    total = dict(results[conditions[0]])
    if len(conditions) > 1:
        total["per_condition"] = results
    total["wall_s"] = time.monotonic() - t0
    total["config"] = _config(args)
    plot_path = _write(args, total, results)
    for condition in conditions:
        if len(conditions) > 1:
            print(f"\n== condition {condition}")
        print(table(results[condition]["per_tree"], results[condition]))
    if len(conditions) > 1:
        print("\n" + table5(results))
    print(f"wrote {args.out} and {plot_path} ({total['wall_s']:.0f} s)")
    return 0


def _config(args: argparse.Namespace) -> dict:
    return {
        "trees": args.trees,
        "row": args.row,
        "row_spacing_m": args.row_spacing_m,
        "seconds": args.seconds,
        "seed": args.seed,
        "scene": args.scene,
        "apples_per_tree": list(args.apples),
        "condition": args.condition,
        "rate_hz": args.rate_hz,
        "time_scale": args.time_scale,
        "max_age_s": args.max_age_s,
        "idle_s": args.idle_s,
        "idle_grace_s": args.idle_grace_s,
        "sets": args.set,
        "visible_fraction": VISIBLE_FRACTION,
        "countable_fraction": COUNTABLE_FRACTION,
    }


def _write(args: argparse.Namespace, total: dict, results: dict) -> Path:
    """FILE.json, the picture, and the per-attempt detail in the log folder -> the picture's path."""
    from services.offline.harvest.picture import harvest_picture

    plot_path = args.plot or args.out.with_suffix(".png")
    harvest_picture(total["per_tree"], total, plot_path, args.row_spacing_m if args.row else 0.0)
    # The per-attempt detail (hundreds of rows a tree) to the log folder; FILE.json keeps the summaries.
    detail = {
        c: [
            {
                "tree": t["tree"],
                "attempt_detail": t.pop("attempt_detail"),
                "double_detail": t.pop("double_detail"),
                "apple_outcomes": t.pop("apple_outcomes", []),
            }
            for t in r["per_tree"]
        ]
        for c, r in results.items()
    }
    args.log_dir.mkdir(parents=True, exist_ok=True)
    (args.log_dir / "attempt_detail.json").write_text(json.dumps(detail))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(total, indent=2))
    return plot_path


def run_condition(args: argparse.Namespace, workspace) -> dict | None:
    """Every tree (or the row's stations) under one condition -> its summary (None when a service failed)."""
    if getattr(args, "row", 0):
        return _run_row_condition(args, workspace)
    per_tree, frames, accs = [], [], {}
    for k in range(args.trees):
        try:
            row, fr, log = run_tree(k, args, workspace)
        except RuntimeError as exc:  # a service did not start or died: its log names why
            print(f"eval harvest: tree {k}: {exc}", file=sys.stderr)
            return None
        per_tree.append(row)
        frames.append(fr)
        accs[f"tree{k}"] = mot_accumulator(log)
        print(station_line(row, fr))
    total = summarise(per_tree, mot_scores(accs, overall=True)["OVERALL"], args.condition)
    total["condition"] = args.condition
    total["per_tree"] = per_tree
    total["frames"] = frames
    return total


def _run_row_condition(args: argparse.Namespace, workspace) -> dict | None:
    from services.offline.harvest.row import run_row, summarise_row

    try:
        rows, frames, row_fig = run_row(args, workspace)
    except RuntimeError as exc:
        print(f"eval harvest: row: {exc}", file=sys.stderr)
        return None
    for row, fr in zip(rows, frames):
        print(station_line(row, fr))
    total = summarise_row(rows, frames, row_fig, args.condition)
    total.update(condition=args.condition, per_tree=rows, frames=frames)
    print(
        f"row of {row_fig['stations']} stations: {row_fig['picked']}/{row_fig['reachable']} reachable picked, "
        f"{row_fig['counted']} counted of {row_fig['countable']} countable (each once)"
    )
    return total


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pomona eval harvest", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
