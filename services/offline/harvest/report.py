"""``pomona eval harvest``'s printed tables and picture."""

from __future__ import annotations

from services.offline.harvest.count import PUBLISHED_YIELD_ERROR
from services.offline.harvest.log import PAPER_SUCCESS


def count_line(counted: int, countable: int, err: dict) -> str:
    """The yield count against the truth: the net error, and over- and under-count apart."""
    net = abs(counted - countable) / countable if countable else 0.0
    return (
        f"counted {counted} of {countable} countable (error {net:.1%}; over {err.get('over', 0)}: "
        f"double {err.get('over_double', 0)}, no apple {err.get('over_no_apple', 0)}, not countable "
        f"{err.get('over_not_countable', 0)}; under {err.get('under', 0)})"
    )


def published_yield() -> str:
    return "; ".join(f"{k} {v:.1%}" for k, v in PUBLISHED_YIELD_ERROR.items())


def station_line(row: dict, frames: dict) -> str:
    """One station as it moved on: picked of reachable, how many reachable apples it left and why."""
    left = row.get("left_by_reason", {})
    why = ", ".join(f"{k} {v}" for k, v in left.items())
    return (
        f"tree {row['tree']}: {row['picked']}/{row['reachable']} reachable picked, {row['attempts']} attempts, "
        f"ended by {row.get('ended_by', '?')} after {row['elapsed_s']:.0f} s; left {sum(left.values())} "
        f"reachable ({why}); frames processed {frames.get('processed', 0)}, dropped {frames.get('dropped', 0)}; "
        f"yield {count_line(row['counted'], row['countable'], row.get('count_errors', {}))}; "
        f"wall s by use {row.get('wall_by_use', {})}"
    )


def table(per_tree: list[dict], total: dict) -> str:
    head = f"{'tree':>4} {'seed':>5} {'apples':>6} {'countable':>9} {'visible':>7} {'reach':>5} {'picked':>6} {'failed':>6} {'double':>6} {'counted':>7} {'idsw':>4} {'time s':>6} {'ended':>5} {'left':>4}"
    lines = [head, "-" * len(head)]
    for t in per_tree:
        lines.append(
            f"{t['tree']:>4} {t['seed']:>5} {t['apples']:>6} {t['countable']:>9} {t['visible']:>7} {t['reachable']:>5} {t['picked']:>6} "
            f"{sum(t['failed_by_reason'].values()):>6} {t['double_attempts']:>6} {t['counted']:>7} {t['id_switches']:>4} "
            f"{t['elapsed_s']:>6.0f} {t.get('ended_by', '?'):>5} {sum(t.get('left_by_reason', {}).values()):>4}"
        )
    lines.append("")
    g = total["goals"]

    def ok(key: str) -> str:
        return "ok" if g.get(key) else "MISSED"

    succ = next((k for k in g if k.startswith("pick_success_rate")), None)
    lines += [
        *(
            [
                f"row of {total['per_row']['stations']} overlapping stations, each apple once: "
                f"{total['per_row']['picked']}/{total['reachable']} reachable picked; yield "
                f"{total['counted']} counted of {total['countable']} countable, error "
                f"{total['yield_count_error']:.1%} (goal <= 2 % per row)"
            ]
            if "per_row" in total
            else []
        ),
        f"apples on the trees: {total['apples']}, reachable and visible: {total['reachable']}",
        f"pick attempts: {total['attempts']}, succeeded per attempt {total['pick_success_rate']:.1%}"
        + (f" (goal >= {succ.split('>=')[1]}) {ok(succ)}" if succ else ""),
        f"share of reachable visible apples picked: {total['share_picked']:.1%} (lowest tree {total['min_share_picked_per_tree']:.1%}; goal >= 95 % each) {ok('share_picked_per_station>=0.95')}",
        f"double attempts: {total['double_attempts']} (goal 0) {ok('double_attempts==0')}",
        f"yield count error: {total['yield_count_error']:.1%} ({total['counted']} counted, {total['countable']} countable); "
        f"worst tree {total['max_yield_count_error_per_tree']:.1%} (goal <= 3 %) {ok('yield_count_error_per_tree<=0.03')}; "
        f"against every apple on the trees {total['yield_count_error_all_apples']:.1%}",
        f"yield {count_line(total['counted'], total['countable'], total.get('count_errors', {}))}; "
        f"published: {published_yield()}",
        f"id switches per 100 tracks: {total['id_switches_per_100']:.2f} (goal <= 1) {ok('id_switches_per_100<=1')}",
        f"tracking (motmetrics): IDF1 {total['idf1']:.3f} (goal >= 0.95) {ok('idf1>=0.95')}, MOTA {total['mota']:.3f}, "
        f"id switches {total['id_switches']}",
        f"frames in which one apple had two or more tracks (double detections): {total['duplicate_track_frames']}",
        f"seconds per fruit (simulated arm time per apple picked): {total['seconds_per_fruit']:.1f} s "
        f"({total['arm_seconds_per_attempt']:.1f} s per attempt; goal <= 6 s) {ok('seconds_per_fruit<=6')}",
        f"picks per minute: {total['picks_per_minute']:.2f}",
        f"failed picks by reason: {total['failed_by_reason'] or 'none'}",
        f"missed reachable apples by stage: {total['missed_by_stage'] or 'none'}",
        f"reachable apples left when a station moved on, by why: {total.get('left_by_reason') or 'none'}",
        f"countable apples (yield truth) by stage: {total.get('countable_by_stage', {})}",
        "attempts by the apple's visible fraction: "
        + "; ".join(f"{band}: {c}" for band, c in total.get("attempts_by_visibility", {}).items()),
    ]
    return "\n".join(lines)


def table5(results: dict[str, dict]) -> str:
    """The paper's Table 5 beside the closed loop's pick success per attempt, per condition, each row
    with its failed picks by reason and the reachable apples left blocked."""
    head = (
        f"{'condition':<10} {'paper':>6} {'ours':>6} {'attempts':>8} {'picked':>6} {'reach':>5} "
        f"{'s/fruit':>7} {'blocked':>7}  failed picks by reason"
    )
    lines = ["pick success per attempt (paper: Table 5, UR5)", head, "-" * len(head)]
    for c, t in results.items():
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(t["failed_by_reason"].items())) or "none"
        lines.append(
            f"{c:<10} {PAPER_SUCCESS[c]:>6.3f} {t['pick_success_rate']:>6.3f} {t['attempts']:>8} "
            f"{t['picked']:>6} {t['reachable']:>5} {t['seconds_per_fruit']:>7.1f} "
            f"{t.get('left_by_reason', {}).get('blocked', 0):>7}  {reasons}"
        )
    return "\n".join(lines)
