"""One station's figures from its log, and the run's from the stations' (pure; no bus)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from services.offline.harvest.count import count_errors, count_ids_by_apple
from services.offline.harvest.log import (
    COUNTABLE_FRACTION,
    GOAL_SUCCESS,
    GOALS,
    MATCH_SURFACE_M,
    VISIBLE_FRACTION,
    TreeLog,
)
from services.offline.harvest.mot import mot_accumulator, mot_scores


def _nearest_apple(
    p: np.ndarray, apples: dict[int, tuple[np.ndarray, float]], max_surface_m: float
) -> tuple[int, float] | None:
    """-> (apple id, distance of ``p`` to its surface in m), or None when no apple is that close."""
    if not apples:
        return None
    ids = list(apples)
    c = np.stack([apples[i][0] for i in ids])
    r = np.array([apples[i][1] for i in ids])
    d = np.linalg.norm(c - p, axis=1) - r
    j = int(np.argmin(d))
    return (ids[j], float(d[j])) if d[j] <= max_surface_m else None


def _attempt_detail(log: TreeLog, status_of: dict) -> list[dict]:
    """Each pick's pose against the truth of the frame its pose came from (the command's capture
    stamp): the apple nearest it, how far off the true grasp position it was, how visible the apple
    was, and what the arm said. Names the stage behind a failure (a pose off a half-visible apple, a
    detection on no apple at all)."""
    by_stamp = sorted((t.header.stamp_ns, fid) for fid, t in log.truths.items())
    stamps = [s for s, _ in by_stamp]
    arrived = sorted((t, fid) for fid, t in log.truth_t.items())
    out = []
    for sent_t, c in log.commands:
        st = status_of.get(c.command_id)
        k = int(np.searchsorted(stamps, c.header.stamp_ns, side="right")) - 1
        row = {
            "command_id": int(c.command_id),
            "state": st.state if st else "unresolved",
            "reason": st.reason if st else "",
        }
        if k >= 0:
            truth = log.truths[by_stamp[k][1]]
            p = np.asarray(c.T_base_grasp, float)[:3, 3]
            if truth.apples:
                cs = np.stack([a.centre_m for a in truth.apples])
                rs = np.array([a.radius_m for a in truth.apples])
                surface = np.linalg.norm(cs - p, axis=1) - rs
                a = truth.apples[int(np.argmin(surface))]
                from services.arm_controller.judge import collision_depth
                from services.runtime.gripper import ArmSpec

                depth, blocker = collision_depth(c.T_base_grasp, a, truth.apples, ArmSpec())
                if blocker is not None:  # the neighbour reaching deepest into the gripper's path
                    b = next(x for x in truth.apples if x.apple_id == blocker)
                    row.update(
                        intrusion_m=round(depth, 4),
                        blocker_visible_fraction=round(float(b.visible_fraction), 3),
                    )
                row.update(
                    apple_id=int(a.apple_id),
                    surface_m=round(float(surface.min()), 4),
                    position_error_m=round(float(np.linalg.norm(p - a.grasp_position_m)), 4),
                    centre_error_m=round(float(np.linalg.norm(p - a.centre_m)) - float(a.radius_m), 4),
                    visible_fraction=round(float(a.visible_fraction), 3),
                    radius_error_m=round(float(c.radius_m) - float(a.radius_m), 4),
                )
        # The tree as the command went out (the latest truth by then): is that apple still on it?
        j = int(np.searchsorted([t for t, _ in arrived], sent_t, side="right")) - 1
        if j >= 0 and "apple_id" in row:
            now_ids = {a.apple_id for a in log.truths[arrived[j][1]].apples}
            row["on_tree_at_send"] = row["apple_id"] in now_ids
            row["pose_age_frames"] = int(arrived[j][1] - by_stamp[k][1])  # capture to send, in frames
        out.append(row)
    return out


VISIBILITY_BANDS = ((0.0, 0.5), (0.5, 0.8), (0.8, 1.01))


def attempts_by_visibility(detail: list[dict]) -> dict[str, dict[str, int]]:
    """{"<lo>-<hi>": {outcome: attempts}} over ``_attempt_detail`` rows; outcome "succeeded" or the
    failure reason; visibility of the apple nearest the pose, in the frame the pose came from."""
    out: dict[str, dict[str, int]] = {}
    for lo, hi in VISIBILITY_BANDS:
        c = Counter(
            r["reason"] or r["state"]
            for r in detail
            if r["state"] in ("succeeded", "failed") and lo <= r.get("visible_fraction", -1.0) < hi
        )
        out[f"{lo:.1f}-{min(hi, 1.0):.1f}"] = dict(sorted(c.items()))
    return out


def truth_sets(log: TreeLog, workspace_min_m, workspace_max_m):
    """-> (apples: id -> (centre, radius), visible, countable, reachable) over every frame's truth."""
    lo, hi = np.asarray(workspace_min_m, float), np.asarray(workspace_max_m, float)
    apples: dict[int, tuple[np.ndarray, float]] = {}  # every apple seen: id -> (centre, radius); static
    visible: set[int] = set()
    countable: set[int] = set()
    reachable: set[int] = set()
    for fid in sorted(log.truths):
        for a in log.truths[fid].apples:
            apples[a.apple_id] = (np.asarray(a.centre_m, float), float(a.radius_m))
            if a.visible_fraction >= COUNTABLE_FRACTION:
                countable.add(a.apple_id)
            if a.visible_fraction >= VISIBLE_FRACTION:
                visible.add(a.apple_id)
                p = np.asarray(a.grasp_position_m, float)
                if not a.angles_clipped and np.all(p >= lo) and np.all(p <= hi):
                    reachable.add(a.apple_id)
    reachable &= visible
    return apples, visible, countable, reachable


def _track_matches(log: TreeLog, apples: dict) -> dict:
    """Which fruit id each true apple got, frame by frame; which apples any fit landed in."""
    ids_of: dict[int, list[int]] = {}
    detected: set[int] = set()  # apples with a fit inside them in some frame (any track, or none)
    matched_ids: set[int] = set()
    all_ids: set[int] = set()
    duplicate_frames = 0
    for fid in sorted(log.tracks):
        truth = log.truths.get(fid)
        present = {a.apple_id: apples[a.apple_id] for a in truth.apples} if truth is not None else apples
        in_frame: dict[int, list[tuple[float, int]]] = {}
        for f in log.tracks[fid].fruits:
            if not f.fruit_id:
                # a tentative track's or a double detection: not a fruit (yet); the apple was detected
                hit = _nearest_apple(np.asarray(f.position_m, float), present, 0.0)
                if hit is not None:
                    detected.add(hit[0])
                continue
            all_ids.add(int(f.fruit_id))
            hit = _nearest_apple(np.asarray(f.position_m, float), present, MATCH_SURFACE_M)
            if hit is not None:
                in_frame.setdefault(hit[0], []).append((hit[1], int(f.fruit_id)))
                matched_ids.add(int(f.fruit_id))
                detected.add(hit[0])
        for apple_id, cands in in_frame.items():
            duplicate_frames += len(cands) > 1
            ids_of.setdefault(apple_id, []).append(min(cands)[1])
    return {
        "ids_of": ids_of,
        "detected": detected,
        "matched_ids": matched_ids,
        "all_ids": all_ids,
        "duplicate_frames": duplicate_frames,
    }


def _pick_events(log: TreeLog, apples: dict) -> dict:
    """Each command matched to an apple, in time order with the terminal statuses."""
    picked: set[int] = set()
    in_flight: dict[int, int] = {}  # apple id -> command id
    double = 0
    failed: Counter = Counter()
    last_failure: dict[int, str] = {}
    failures: Counter = Counter()  # apple id -> failed picks
    commanded: set[int] = set()
    events = sorted(
        [(t, 0, c) for t, c in log.commands] + [(t, 1, s) for t, s in log.statuses],
        key=lambda e: (e[0], e[1]),
    )
    target_of: dict[int, int | None] = {}
    doubles: list[dict] = []
    for _, kind, msg in events:
        if kind == 0:
            # The apple the pick goes for: the nearest still on the tree (as the arm's judge and the
            # camera's removal see it); only a pose on no apple left but on a picked one is a pick of
            # a picked apple (in a touching cluster, a pose for the neighbour may lie nearer the picked
            # apple's old surface).
            p = np.asarray(msg.T_base_grasp, float)[:3, 3]
            hit = _nearest_apple(p, {i: a for i, a in apples.items() if i not in picked}, MATCH_SURFACE_M)
            if hit is None:
                hit = _nearest_apple(p, {i: apples[i] for i in picked}, MATCH_SURFACE_M)
            apple_id = hit[0] if hit is not None else None
            target_of[msg.command_id] = apple_id
            if apple_id is None:
                continue
            commanded.add(apple_id)
            if apple_id in picked or apple_id in in_flight:
                double += 1
                doubles.append(
                    {
                        "command_id": int(msg.command_id),
                        "apple_id": int(apple_id),
                        "was": "picked" if apple_id in picked else "in_flight",
                        "surface_m": round(hit[1], 4),
                    }
                )
            in_flight[apple_id] = msg.command_id
        else:
            apple_id = target_of.get(msg.command_id)
            if apple_id is not None and in_flight.get(apple_id) == msg.command_id:
                del in_flight[apple_id]
            if msg.state == "succeeded":
                if apple_id is not None:
                    picked.add(apple_id)
            else:
                reason = msg.reason or msg.state
                failed[reason] += 1
                if apple_id is not None:
                    last_failure[apple_id] = reason
                    failures[apple_id] += 1
    return {
        "failures": failures,
        "picked": picked,
        "in_flight": in_flight,
        "double": double,
        "doubles": doubles,
        "failed": failed,
        "last_failure": last_failure,
        "commanded": commanded,
    }


def _missed_by_stage(reachable: set, ids_of: dict, ev: dict) -> Counter:
    """Each reachable apple not picked, charged to the stage that lost it."""
    picked, in_flight, commanded, last_failure = (
        ev["picked"],
        ev["in_flight"],
        ev["commanded"],
        ev["last_failure"],
    )
    missed: Counter = Counter()
    for apple_id in reachable - picked:
        if apple_id in in_flight:
            missed["timing"] += 1
        elif apple_id not in ids_of:
            missed["not_detected"] += 1
        elif apple_id not in commanded:
            missed["not_commanded"] += 1
        elif last_failure.get(apple_id) == "detach_failed":
            missed["arm_failure"] += 1
        elif last_failure.get(apple_id) == "collision":
            missed["collision"] += 1
        else:
            missed["grasp_error"] += 1
    return missed


LEFT_REASONS = ("time", "blocked", "not_detected", "failed_3x", "not_sent")
GIVE_UP_REASONS = ("no_fruit",)  # the pose consumer's no_retry_reasons: one such failure and it gives up


def _blocked_ids(log: TreeLog) -> set[int]:
    """Fruit ids the pose consumer's latest tracks name blocked."""
    out: set[int] = set()
    for fid in sorted(log.tracks)[-5:]:
        out.update(getattr(log.tracks[fid], "blocked_ids", []) or [])
    return out


def left_reason(apple_id: int, ids_of: dict, ev: dict, blocked_ids: set[int], ended_by: str) -> str:
    """Why a reachable apple was still on the tree when the station ended (see ``left_by_reason``)."""
    if apple_id in ev["in_flight"]:
        return "time"
    if apple_id not in ids_of:
        return "not_detected"
    if ev["failures"][apple_id] >= 3 or ev["last_failure"].get(apple_id) in GIVE_UP_REASONS:
        return "failed_3x"
    if blocked_ids & set(ids_of[apple_id]):
        return "blocked"
    return "time" if ended_by == "time" else "not_sent"


def left_by_reason(reachable: set, ids_of: dict, ev: dict, log: TreeLog, ended_by: str) -> dict[str, int]:
    """Reachable apples still on the tree when the station ended, by why: ``not_detected`` (no fruit id
    ever matched it), ``failed_3x`` (given up after its failed picks: 3, or one the arm found nothing
    at), ``blocked`` (the pose consumer's latest tracks name it blocked: every approach runs into what
    the camera sees), ``time`` (the station's time ran out, or its pick was in flight), ``not_sent``
    (the station ended idle with it tracked but never steady or fresh enough to send)."""
    blocked = _blocked_ids(log)
    out = dict.fromkeys(LEFT_REASONS, 0)
    for apple_id in reachable - ev["picked"]:
        out[left_reason(apple_id, ids_of, ev, blocked, ended_by)] += 1
    return out


def apple_outcomes(
    apples: dict, visible: set, reachable: set, ids_of: dict, ev: dict, log: TreeLog, ended_by: str
) -> list[list]:
    """[apple id, y, z, radius (m, base frame), outcome] of every apple seen at the station; outcome
    ``picked``, a ``left_reason`` (``failed_3x:<last reason>``), ``unreachable`` or ``not_visible``."""
    blocked = _blocked_ids(log)
    out = []
    for apple_id, (c, r) in sorted(apples.items()):
        if apple_id in ev["picked"]:
            o = "picked"
        elif apple_id in reachable:
            o = left_reason(apple_id, ids_of, ev, blocked, ended_by)
            if o == "failed_3x":
                o += ":" + ev["last_failure"].get(apple_id, "")
        else:
            o = "unreachable" if apple_id in visible else "not_visible"
        out.append([int(apple_id), round(float(c[1]), 4), round(float(c[2]), 4), round(r, 4), o])
    return out


def wall_by_use(log: TreeLog) -> dict[str, float]:
    """Where a station's wall time went: the arm moving (a command out to its status), waiting for the
    first pick, waiting between picks (the pose consumer had none ready), and the idle tail after the
    last pick until the station moved on (``--idle-s``); and the longest wait that a pick still ended."""
    if not log.t_end:
        return {}
    with log.lock:
        status_t = {s.command_id: t for t, s in log.statuses}
        spans = sorted((t, status_t.get(c.command_id, log.t_end)) for t, c in log.commands)
    busy = sum(min(b, log.t_end) - a for a, b in spans)
    first = spans[0][0] - log.t_start if spans else log.t_end - log.t_start
    tail = log.t_end - max((b for _, b in spans), default=log.t_start) if spans else 0.0
    gaps = [spans[i + 1][0] - spans[i][1] for i in range(len(spans) - 1)]
    return {
        "wall_s": round(log.t_end - log.t_start, 1),
        "arm_busy_s": round(busy, 1),
        "before_first_pick_s": round(first, 1),
        "between_picks_s": round(sum(g for g in gaps if g > 0), 1),
        "idle_tail_s": round(max(tail, 0.0), 1),
        "longest_wait_before_a_pick_s": round(max(gaps, default=0.0), 1),
    }


def score_tree(
    log: TreeLog, workspace_min_m, workspace_max_m, elapsed_s: float, ended_by: str = "time"
) -> dict:
    """The figures of one tree from its log (pure; unit-tested without the bus)."""
    apples, visible, countable, reachable = truth_sets(log, workspace_min_m, workspace_max_m)
    tm = _track_matches(log, apples)
    ids_of, detected, matched_ids, all_ids = tm["ids_of"], tm["detected"], tm["matched_ids"], tm["all_ids"]
    duplicate_frames, n_tracks = tm["duplicate_frames"], len(matched_ids)
    mot = mot_scores({"tree": mot_accumulator(log)})["tree"]
    status_of = {s.command_id: s for _, s in log.statuses}
    ev = _pick_events(log, apples)
    picked, double, doubles, failed = ev["picked"], ev["double"], ev["doubles"], ev["failed"]
    n_succeeded = sum(1 for _, s in log.statuses if s.state == "succeeded")
    attempt_detail = _attempt_detail(log, status_of)
    attempts = [s for _, s in log.statuses if s.state in ("succeeded", "failed")]  # rejected: never moved
    arm_s = sum(float(s.duration_s) for s in attempts)
    unresolved = [c.command_id for _, c in log.commands if c.command_id not in status_of]
    missed = _missed_by_stage(reachable, ids_of, ev)
    return {
        "apples": len(apples),
        "visible": len(visible),
        "countable": len(countable),
        "reachable": len(reachable),
        "picked": len(picked & reachable),
        "picked_any": len(picked),
        "succeeded_reports": n_succeeded,
        "attempts": len(attempts),
        "pick_success_rate": n_succeeded / len(attempts) if attempts else 0.0,
        "arm_s": arm_s,
        "commands": len(log.commands),
        "unresolved_commands": len(unresolved),
        "failed_by_reason": dict(failed),
        "double_attempts": double,
        "double_detail": doubles,
        "counted": int(log.n_counted),
        # The count against the truth: over- and under-count apart (harvest_count).
        "count_errors": count_errors(count_ids_by_apple(log, apples)[0], countable),
        "tracks": n_tracks,
        "unmatched_tracks": len(all_ids - matched_ids),
        "id_switches": mot["id_switches"],
        "idf1": mot["idf1"],
        "mota": mot["mota"],
        "mot": mot,
        "duplicate_track_frames": duplicate_frames,
        "missed_by_stage": dict(missed),
        "ended_by": ended_by,
        "left_by_reason": left_by_reason(reachable, ids_of, ev, log, ended_by),
        "apple_outcomes": apple_outcomes(apples, visible, reachable, ids_of, ev, log, ended_by),
        # Countable apples by what became of them: why the count misses (recognition or the tracker).
        "countable_by_stage": {
            "counted": len(countable & set(ids_of)),
            "never_detected": len(countable - detected - set(ids_of)),
            "detected_not_confirmed": len((countable & detected) - set(ids_of)),
        },
        "elapsed_s": elapsed_s,
        "wall_by_use": wall_by_use(log),
        "attempts_by_visibility": attempts_by_visibility(attempt_detail),
        "attempt_detail": attempt_detail,
        # Mean and largest message per frame on each topic after recognition (bytes on the bus).
        "bytes_per_message": {k: float(np.mean(v)) for k, v in log.payload_bytes.items() if v},
        "bytes_per_message_max": {k: int(max(v)) for k, v in log.payload_bytes.items() if v},
    }


def summarise(per_tree: list[dict], mot_overall: dict | None = None, condition: str = "normal") -> dict:
    """The run's figures from the trees'; ``mot_overall``: motmetrics' OVERALL row over every tree's
    frames (``mot_scores(..., overall=True)``), else the one tree's."""
    reach = sum(t["reachable"] for t in per_tree)
    picked = sum(t["picked"] for t in per_tree)
    countable = sum(t["countable"] for t in per_tree)
    n_apples = sum(t["apples"] for t in per_tree)
    counted = sum(t["counted"] for t in per_tree)
    tracks = sum(t["tracks"] for t in per_tree)
    minutes = sum(t["elapsed_s"] for t in per_tree) / 60.0
    failed: Counter = Counter()
    missed: Counter = Counter()
    countable_stage: Counter = Counter()
    left: Counter = Counter()
    count_err: Counter = Counter()
    for t in per_tree:
        count_err.update(t.get("count_errors", {}))
        left.update(t.get("left_by_reason", {}))
        failed.update(t["failed_by_reason"])
        missed.update(t["missed_by_stage"])
        countable_stage.update(t.get("countable_by_stage", {}))
    attempts = sum(t["attempts"] for t in per_tree)
    succeeded = sum(t["succeeded_reports"] for t in per_tree)
    arm_s = sum(t["arm_s"] for t in per_tree)
    if mot_overall is None:
        mot_overall = per_tree[0]["mot"] if len(per_tree) == 1 else {}
    out = {
        "apples": n_apples,
        "reachable": reach,
        "picked": picked,
        "failed_by_reason": dict(failed),
        "double_attempts": sum(t["double_attempts"] for t in per_tree),
        "picks_per_minute": sum(t["picked_any"] for t in per_tree) / minutes if minutes > 0 else 0.0,
        "share_picked": picked / reach if reach else 0.0,
        "yield_count_error": abs(counted - countable) / countable if countable else 0.0,
        "yield_count_error_all_apples": abs(counted - n_apples) / n_apples if n_apples else 0.0,
        "counted": counted,
        "countable": countable,
        "attempts": attempts,
        "pick_success_rate": succeeded / attempts if attempts else 0.0,
        # The simulated arm's time (ArmStatus.duration_s, UR5-class timing, whatever --time-scale) per
        # apple picked, failed attempts included: Silwal et al.'s "seconds per fruit".
        "seconds_per_fruit": arm_s / succeeded if succeeded else 0.0,
        "arm_seconds_per_attempt": arm_s / attempts if attempts else 0.0,
        "idf1": mot_overall.get("idf1", 0.0),
        "mota": mot_overall.get("mota", 0.0),
        "id_switches": int(mot_overall.get("id_switches", sum(t["id_switches"] for t in per_tree))),
        "mot": mot_overall,
        "id_switches_per_100": 100.0 * sum(t["id_switches"] for t in per_tree) / tracks if tracks else 0.0,
        "duplicate_track_frames": sum(t.get("duplicate_track_frames", 0) for t in per_tree),
        "missed_by_stage": dict(missed),
        "left_by_reason": dict(left),
        "countable_by_stage": dict(countable_stage),
        "count_errors": dict(count_err),
        "min_share_picked_per_tree": min(
            (t["picked"] / t["reachable"] for t in per_tree if t["reachable"]), default=0.0
        ),
    }
    by_vis: dict[str, Counter] = {}
    for t in per_tree:
        for band, c in t.get("attempts_by_visibility", {}).items():
            by_vis.setdefault(band, Counter()).update(c)
    out["attempts_by_visibility"] = {band: dict(sorted(c.items())) for band, c in by_vis.items()}
    out["max_yield_count_error_per_tree"] = max(
        (abs(t["counted"] - t["countable"]) / t["countable"] for t in per_tree if t["countable"]), default=0.0
    )
    out["goals"] = goals(out, condition)
    return out


def goals(out: dict, condition: str) -> dict[str, bool]:
    """Each goal of the issue met or not by the run's figures ``out``."""
    g = {
        "share_picked_per_station>=0.95": out["min_share_picked_per_tree"] >= GOALS["share_picked"],
        "double_attempts==0": out["double_attempts"] == 0,
        "yield_count_error_per_tree<=0.03": out["max_yield_count_error_per_tree"]
        <= GOALS["yield_count_error"],
        "id_switches_per_100<=1": out["id_switches_per_100"] <= GOALS["id_switches_per_100"],
        "idf1>=0.95": out["idf1"] >= GOALS["idf1"],
        "seconds_per_fruit<=6": 0 < out["seconds_per_fruit"] <= GOALS["seconds_per_fruit"],
    }
    if condition in GOAL_SUCCESS:
        g[f"pick_success_rate>={GOAL_SUCCESS[condition]}"] = (
            out["pick_success_rate"] >= GOAL_SUCCESS[condition]
        )
    return g
