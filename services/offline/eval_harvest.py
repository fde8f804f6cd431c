"""The closed loop on K simulated trees: how many reachable apples the robot picks, how fast, how cleanly.

``pomona eval harvest --trees K --seconds S --out FILE.json [--condition C|all] [--scene orchard|frame]
[--apples LO,HI] [--seed N] [--time-scale X] [--plot FILE.png]``

For each tree k (scene seed ``seed + k``, one platform station) it starts the real pipeline (router and
every service as its own process, the shipped models, the simulated UR5-class arm) with the synthetic
camera in ``tree`` mode: one persistent tree seen from a shaking camera, apples taken off the tree when
the arm reports a pick succeeded, the truth of every frame on ``sim/truth`` (the simulated arm judges
each pick against it). ``--scene orchard`` (the default) is a fruiting-wall tree of ``--apples`` apples
(orchard_sim.orchard_tree: singles and clusters of 2-5 touching apples, a canopy 0.5 m deep, leaves in
front of most); ``--scene frame`` the benchmark frame's 5-7 apples. ``--condition`` renders the paper's
Table 5 conditions (depth noise, outliers, dense clutter, all combined); ``all`` runs each in turn.
It listens on the bus like an operator (sim/truth, fruit/tracks, arm/command, arm/status, and the
frame ledger) and stops a tree after S seconds, or earlier once no reachable, visible apple is left
and the arm is idle, or when no pick was sent for ``--idle-s`` seconds (the robot would move on).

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
  count what it never sees); also reported against every apple on the trees;
- tracking (``motmetrics``, ``mot_accumulator``): per processed frame, the true apples at least
  ``COUNTABLE_FRACTION`` visible against the tracked fruit (id != 0) inside their sphere: ``idf1``,
  ``mota``, ``id_switches`` (overall and per tree), id switches per 100 tracks (distinct fruit ids
  matched to a true apple);
- duplicate-track frames: frames in which one true apple was matched by more than one track.

Writes FILE.json (keys ``apples``, ``reachable``, ``picked``, ``attempts``, ``pick_success_rate``,
``failed_by_reason``, ``double_attempts``, ``picks_per_minute``, ``seconds_per_fruit``, ``share_picked``,
``yield_count_error``, ``idf1``, ``mota``, ``id_switches``, ``id_switches_per_100``, plus ``per_tree``
(each with ``attempt_detail``: every pick against the truth of the frame its pose came from, and
``double_detail``), ``missed_by_stage``, ``frames``, ``goals``, and ``per_condition`` with
``--condition all``) and a per-tree bar chart (FILE.png). Missed reachable apples are charged to a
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
import logging
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

VISIBLE_FRACTION = 0.5  # "visible" for picking: half the apple in view in some frame
COUNTABLE_FRACTION = 0.15  # the yield truth: apples at least this much in view in some frame
MATCH_SURFACE_M = 0.03  # a command / track belongs to the apple whose surface is this near
# The paper's Table 5 (UR5, pick success per attempt) and its conditions as orchard_sim renders them.
CONDITIONS = ("normal", "noise", "outlier", "clutter", "combined")
PAPER_SUCCESS = {"normal": 0.91, "noise": 0.87, "outlier": 0.90, "clutter": 0.84, "combined": 0.837}
# Issue 20's goals (the figures a grower and the field trials judge by).
GOALS = {
    "share_picked": 0.95,  # per station
    "double_attempts": 0,
    "yield_count_error": 0.03,  # per tree
    "id_switches_per_100": 1.0,
    "idf1": 0.95,
    "seconds_per_fruit": 6.0,  # Silwal et al. 2017
}
GOAL_SUCCESS = {"normal": 0.93, "combined": 0.88}  # pick success per attempt (paper: 0.91, 0.837)


@dataclass
class TreeLog:
    """Everything the bus told about one tree's run (decoded messages, in arrival order)."""

    truths: dict[int, object] = field(default_factory=dict)  # frame id -> SimTruth
    truth_t: dict[int, float] = field(default_factory=dict)  # frame id -> monotonic s it arrived
    tracks: dict[int, object] = field(default_factory=dict)  # frame id -> FruitTracks
    commands: list[tuple[float, object]] = field(default_factory=list)  # (monotonic s, ArmCommand)
    statuses: list[tuple[float, object]] = field(default_factory=list)  # (monotonic s, terminal ArmStatus)
    n_counted: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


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


def mot_accumulator(log: TreeLog):
    """The tree's tracking as a ``motmetrics`` accumulator, one event list per processed frame.

    Objects: the true apples in the frame's truth at least ``COUNTABLE_FRACTION`` visible.
    Hypotheses: the frame's tracked fruit (id != 0), at the tracker's position. A hypothesis is on an
    object when it lies inside the apple's sphere (distance to the centre <= its radius). One that lies
    inside a less visible apple is left out of the frame (neither a false positive nor a hit: the
    apple is not in the truth set)."""
    import motmetrics as mm

    acc = mm.MOTAccumulator(auto_id=False)
    for fid in sorted(log.tracks):
        truth = log.truths.get(fid)
        if truth is None:
            continue
        gt = [a for a in truth.apples if a.visible_fraction >= COUNTABLE_FRACTION]
        faint = [a for a in truth.apples if 0 < a.visible_fraction < COUNTABLE_FRACTION]
        hyps = []
        for f in log.tracks[fid].fruits:
            if not f.fruit_id:
                continue
            p = np.asarray(f.position_m, float)
            if any(np.linalg.norm(p - a.centre_m) <= a.radius_m for a in faint) and not any(
                np.linalg.norm(p - a.centre_m) <= a.radius_m for a in gt
            ):
                continue
            hyps.append((int(f.fruit_id), p))
        dist = np.full((len(gt), len(hyps)), np.nan)
        for i, a in enumerate(gt):
            for j, (_, p) in enumerate(hyps):
                d = float(np.linalg.norm(p - np.asarray(a.centre_m, float)))
                if d <= a.radius_m:
                    dist[i, j] = d
        acc.update([a.apple_id for a in gt], [h for h, _ in hyps], dist, frameid=int(fid))
    return acc


def mot_scores(accs: dict, overall: bool = False) -> dict:
    """{name: {idf1, mota, id_switches, ...}} from ``motmetrics`` (plus ``OVERALL`` when asked)."""
    import motmetrics as mm

    names = list(accs)
    metrics = [
        "idf1",
        "mota",
        "num_switches",
        "num_false_positives",
        "num_misses",
        "num_objects",
        "num_unique_objects",
        "mostly_tracked",
        "num_fragmentations",
        "precision",
        "recall",
    ]
    mh = mm.metrics.create()
    logging.disable(logging.INFO)  # motmetrics logs its own timings on the root logger
    try:
        df = mh.compute_many([accs[n] for n in names], metrics=metrics, names=names, generate_overall=overall)
    finally:
        logging.disable(logging.NOTSET)
    out = {}
    for name, row in df.iterrows():
        d = {k: float(row[k]) for k in metrics}
        clean = {k: (v if np.isfinite(v) else 0.0) for k, v in d.items()}
        clean["id_switches"] = int(clean.pop("num_switches"))
        out[str(name)] = clean
    return out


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


def score_tree(log: TreeLog, workspace_min_m, workspace_max_m, elapsed_s: float) -> dict:
    """The figures of one tree from its log (pure; unit-tested without the bus)."""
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

    # Tracks: which fruit id each true apple got, frame by frame (the nearest track when several match).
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
    n_tracks = len(matched_ids)
    mot = mot_scores({"tree": mot_accumulator(log)})["tree"]

    # Picks: each command matched to an apple; its terminal status.
    status_of = {s.command_id: s for _, s in log.statuses}
    picked: set[int] = set()
    in_flight: dict[int, int] = {}  # apple id -> command id
    double = 0
    failed: Counter = Counter()
    last_failure: dict[int, str] = {}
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
    n_succeeded = sum(1 for _, s in log.statuses if s.state == "succeeded")
    attempt_detail = _attempt_detail(log, status_of)
    attempts = [s for _, s in log.statuses if s.state in ("succeeded", "failed")]  # rejected: never moved
    arm_s = sum(float(s.duration_s) for s in attempts)
    unresolved = [c.command_id for _, c in log.commands if c.command_id not in status_of]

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
        "tracks": n_tracks,
        "unmatched_tracks": len(all_ids - matched_ids),
        "id_switches": mot["id_switches"],
        "idf1": mot["idf1"],
        "mota": mot["mota"],
        "mot": mot,
        "duplicate_track_frames": duplicate_frames,
        "missed_by_stage": dict(missed),
        # Countable apples by what became of them: why the count misses (recognition or the tracker).
        "countable_by_stage": {
            "counted": len(countable & set(ids_of)),
            "never_detected": len(countable - detected - set(ids_of)),
            "detected_not_confirmed": len((countable & detected) - set(ids_of)),
        },
        "elapsed_s": elapsed_s,
        "attempts_by_visibility": attempts_by_visibility(attempt_detail),
        "attempt_detail": attempt_detail,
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
    for t in per_tree:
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
        "countable_by_stage": dict(countable_stage),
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
    out["goals"] = {
        "share_picked_per_station>=0.95": out["min_share_picked_per_tree"] >= GOALS["share_picked"],
        "double_attempts==0": out["double_attempts"] == 0,
        "yield_count_error_per_tree<=0.03": out["max_yield_count_error_per_tree"]
        <= GOALS["yield_count_error"],
        "id_switches_per_100<=1": out["id_switches_per_100"] <= GOALS["id_switches_per_100"],
        "idf1>=0.95": out["idf1"] >= GOALS["idf1"],
        "seconds_per_fruit<=6": 0 < out["seconds_per_fruit"] <= GOALS["seconds_per_fruit"],
    }
    if condition in GOAL_SUCCESS:
        out["goals"][f"pick_success_rate>={GOAL_SUCCESS[condition]}"] = (
            out["pick_success_rate"] >= GOAL_SUCCESS[condition]
        )
    return out


def _free_metrics_offset() -> int:
    """An offset whose /metrics ports are free and below the kernel's ephemeral range, where a service's
    own Zenoh client socket could take one before its bind."""
    from services.launcher.pipeline import METRICS_PORTS, metrics_port, port_free
    from services.launcher.ports import ephemeral_range

    lo_eph, _ = ephemeral_range()
    for offset in range(23000, 0, -1000):
        ports = [metrics_port(s, 0, offset) for s in METRICS_PORTS]
        if max(ports) < lo_eph and all(port_free(p) for p in ports):
            return offset
    raise RuntimeError(f"no free block of /metrics ports below the ephemeral range ({lo_eph})")


class Listener:
    """Decodes the loop's topics into a TreeLog (bus callbacks)."""

    def __init__(self, bus, robot: str, log: TreeLog) -> None:
        from proto import codec
        from proto.errors import DecodeError
        from proto.v1 import keys
        from proto.v1 import messages as m

        self.log = log
        self.bad = 0

        def on(cls, store):
            def cb(key: str, payload: bytes) -> None:
                try:
                    msg = codec.decode(payload, cls)
                except DecodeError:
                    self.bad += 1
                    return
                with log.lock:
                    store(msg)

            return cb

        def status(s):
            if s.state in ("succeeded", "failed", "rejected"):
                log.statuses.append((time.monotonic(), s))

        def truth(t):
            log.truths[t.header.frame_id] = t
            log.truth_t[t.header.frame_id] = time.monotonic()

        def tracks(t):
            log.tracks[t.header.frame_id] = t
            log.n_counted = max(log.n_counted, t.n_counted)

        self.handles = [
            bus.subscribe(
                keys.SIM_TRUTH.any_key(robot, "*"),
                on(m.SimTruth, truth),
            ),
            bus.subscribe(keys.FRUIT_TRACKS.any_key(robot, "*"), on(m.FruitTracks, tracks)),
            bus.subscribe(
                keys.ARM_COMMAND.any_key(robot, "*"),
                on(m.ArmCommand, lambda c: log.commands.append((time.monotonic(), c))),
            ),
            bus.subscribe(keys.ARM_STATUS.any_key(robot, "*"), on(m.ArmStatus, status)),
        ]

    def close(self) -> None:
        for h in self.handles:
            h.close()


def _done(log: TreeLog, lo, hi, quiet_frames: int = 8) -> bool:
    """No reachable visible apple in the last frames' truth, and no pick in flight."""
    with log.lock:
        ids = sorted(log.truths)[-quiet_frames:]
        if len(ids) < quiet_frames:
            return False
        resolved = {s.command_id for _, s in log.statuses}
        if any(c.command_id not in resolved for _, c in log.commands):
            return False
        for fid in ids:
            for a in log.truths[fid].apples:
                p = np.asarray(a.grasp_position_m)
                if (
                    a.visible_fraction >= VISIBLE_FRACTION
                    and not a.angles_clipped
                    and np.all(p >= lo)
                    and np.all(p <= hi)
                ):
                    return False
    return True


def _idle_s(log: TreeLog, t0: float) -> float:
    """Seconds since the last pick command (or the start), 0 while a pick is in flight."""
    with log.lock:
        resolved = {s.command_id for _, s in log.statuses}
        if any(c.command_id not in resolved for _, c in log.commands):
            return 0.0
        last = max([t0] + [t for t, _ in log.commands] + [t for t, _ in log.statuses])
    return time.monotonic() - last


def run_tree(k: int, args, workspace) -> tuple[dict, dict, TreeLog]:
    from tqdm import tqdm

    from services.launcher.pipeline import PipelineOptions, pipeline_running
    from services.launcher.ports import free_port

    seed = args.seed + k
    opts = PipelineOptions(
        router_port=free_port(),
        metrics_offset=_free_metrics_offset(),
        log_dir=args.log_dir / f"tree{k}",
        sets={
            "camera_ingest": [
                'synthetic.mode="tree"',
                f"synthetic.seed={seed}",
                f"rate_hz={args.rate_hz}",
                # Namespaces without these (the integration test's) get the benchmark frame's small tree.
                f'synthetic.scene="{getattr(args, "scene", "frame")}"',
                f'synthetic.condition="{getattr(args, "condition", "normal")}"',
                *(
                    [f"synthetic.n_apples=[{args.apples[0]}, {args.apples[1]}]"]
                    if getattr(args, "apples", None) and getattr(args, "scene", "frame") == "orchard"
                    else []
                ),
            ],
            "arm_controller": [f"sim.time_scale={args.time_scale}", f"sim.seed={seed}"],
            "pose_consumer": [f"checks.max_age_s={args.max_age_s}"],
        },
    )
    for item in getattr(args, "set", None) or []:
        service, _, assignment = item.partition(".")
        opts.sets.setdefault(service, []).append(assignment)
    lo, hi = np.asarray(workspace.min_xyz_m), np.asarray(workspace.max_xyz_m)
    log = TreeLog()
    with pipeline_running(opts) as (pipe, obs):
        listener = Listener(obs.bus, opts.robot, log)
        t0 = time.monotonic()
        pipe.start_camera()
        bar = tqdm(
            total=int(args.seconds),
            desc=f"tree {k} (seed {seed})",
            unit="s",
            leave=False,
            disable=not sys.stderr.isatty(),
        )
        while time.monotonic() - t0 < args.seconds:
            time.sleep(1.0)
            bar.update(1)
            with log.lock:
                ok = sum(1 for _, s in log.statuses if s.state == "succeeded")
            bar.set_postfix(frames=len(log.truths), picks=ok)
            dead = pipe.dead()
            if dead:
                raise RuntimeError(
                    f"{dead[0].instance} exited with {dead[0].proc.returncode}; see {dead[0].log_path}"
                )
            if time.monotonic() - t0 > 10 and _done(log, lo, hi):
                break
            if _idle_s(log, t0) > args.idle_s:
                break  # nothing sent for a while and nothing in flight: the robot is done with this tree
        bar.close()
        elapsed_s = time.monotonic() - t0
        # Stop the camera, then let the frames in flight resolve: every frame must be accounted for.
        cam = next(p for p in pipe.procs if p.service == "camera_ingest")
        cam.proc.terminate()
        cam.proc.wait(10)
        with log.lock:
            last = max(log.truths, default=-1)
        if last >= 0:
            obs.ledger.mark_expected(last)
        deadline = time.monotonic() + 20
        lost_ids: list[int] = []
        while obs.ledger.pending() and time.monotonic() < deadline:
            lost_ids += [k for o in obs.ledgers.expire() for k in o.last_ids(1000)]
            time.sleep(0.2)
        lost_ids += [k for o in obs.ledgers.expire(final=True) for k in o.last_ids(1000)]
        frames = dict(obs.ledger.totals())
        frames["lost_frame_ids"] = sorted(lost_ids)
        frames["published"] = last + 1
        frames["drops_by_reason"] = obs.ledger.drops_by_reason()
        listener.close()
    row = score_tree(log, lo, hi, elapsed_s)
    row["tree"] = k
    row["seed"] = seed
    return row, frames, log


def table(per_tree: list[dict], total: dict) -> str:
    head = f"{'tree':>4} {'seed':>5} {'apples':>6} {'countable':>9} {'visible':>7} {'reach':>5} {'picked':>6} {'failed':>6} {'double':>6} {'counted':>7} {'idsw':>4} {'time s':>6}"
    lines = [head, "-" * len(head)]
    for t in per_tree:
        lines.append(
            f"{t['tree']:>4} {t['seed']:>5} {t['apples']:>6} {t['countable']:>9} {t['visible']:>7} {t['reachable']:>5} {t['picked']:>6} "
            f"{sum(t['failed_by_reason'].values()):>6} {t['double_attempts']:>6} {t['counted']:>7} {t['id_switches']:>4} "
            f"{t['elapsed_s']:>6.0f}"
        )
    lines.append("")
    g = total["goals"]

    def ok(key: str) -> str:
        return "ok" if g.get(key) else "MISSED"

    succ = next((k for k in g if k.startswith("pick_success_rate")), None)
    lines += [
        f"apples on the trees: {total['apples']}, reachable and visible: {total['reachable']}",
        f"pick attempts: {total['attempts']}, succeeded per attempt {total['pick_success_rate']:.1%}"
        + (f" (goal >= {succ.split('>=')[1]}) {ok(succ)}" if succ else ""),
        f"share of reachable visible apples picked: {total['share_picked']:.1%} (lowest tree {total['min_share_picked_per_tree']:.1%}; goal >= 95 % each) {ok('share_picked_per_station>=0.95')}",
        f"double attempts: {total['double_attempts']} (goal 0) {ok('double_attempts==0')}",
        f"yield count error: {total['yield_count_error']:.1%} ({total['counted']} counted, {total['countable']} countable); "
        f"worst tree {total['max_yield_count_error_per_tree']:.1%} (goal <= 3 %) {ok('yield_count_error_per_tree<=0.03')}; "
        f"against every apple on the trees {total['yield_count_error_all_apples']:.1%}",
        f"id switches per 100 tracks: {total['id_switches_per_100']:.2f} (goal <= 1) {ok('id_switches_per_100<=1')}",
        f"tracking (motmetrics): IDF1 {total['idf1']:.3f} (goal >= 0.95) {ok('idf1>=0.95')}, MOTA {total['mota']:.3f}, "
        f"id switches {total['id_switches']}",
        f"frames in which one apple had two or more tracks (double detections): {total['duplicate_track_frames']}",
        f"seconds per fruit (simulated arm time per apple picked): {total['seconds_per_fruit']:.1f} s "
        f"({total['arm_seconds_per_attempt']:.1f} s per attempt; goal <= 6 s) {ok('seconds_per_fruit<=6')}",
        f"picks per minute: {total['picks_per_minute']:.2f}",
        f"failed picks by reason: {total['failed_by_reason'] or 'none'}",
        f"missed reachable apples by stage: {total['missed_by_stage'] or 'none'}",
        f"countable apples (yield truth) by stage: {total.get('countable_by_stage', {})}",
        "attempts by the apple's visible fraction: "
        + "; ".join(f"{band}: {c}" for band, c in total.get("attempts_by_visibility", {}).items()),
    ]
    return "\n".join(lines)


def plot(per_tree: list[dict], path: Path) -> None:
    from services.runtime.plots import bar_chart

    bar_chart(
        path,
        "Closed-loop harvest per tree (apples)",
        [f"tree {t['tree']} (seed {t['seed']})" for t in per_tree],
        {
            "visible": [float(t["visible"]) for t in per_tree],
            "reachable": [float(t["reachable"]) for t in per_tree],
            "picked": [float(t["picked"]) for t in per_tree],
            "failed picks": [float(sum(t["failed_by_reason"].values())) for t in per_tree],
            "countable (yield truth)": [float(t["countable"]) for t in per_tree],
            "counted (yield)": [float(t["counted"]) for t in per_tree],
        },
        "apples",
    )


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
        "--seconds",
        type=float,
        default=150.0,
        help="most seconds per tree; a tree ends earlier when done (default 150)",
    )
    p.add_argument("--out", type=Path, required=True, help="results JSON")
    p.add_argument(
        "--plot", type=Path, default=None, help="per-tree bar chart (default: next to --out, .png)"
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
        default=1.0,
        help="simulated arm speed-up: 0.5 picks twice as fast (default 1: real time)",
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
        default=30.0,
        help="a tree also ends when no pick was sent for this long and none is in flight (default 30)",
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


def run(args: argparse.Namespace) -> int:
    from services.pose_consumer.config import WorkspaceConfig
    from services.runtime.paths import models_dir

    if args.trees < 1 or args.seconds <= 0:
        print("eval harvest: --trees must be >= 1 and --seconds > 0", file=sys.stderr)
        return 2
    try:
        import motmetrics  # noqa: F401  (the MOT scores; a dev dependency)
    except ImportError:
        print("eval harvest: needs motmetrics (pip install -e '.[dev]')", file=sys.stderr)
        return 2
    from services.launcher.pipeline import SERVICES

    for item in args.set:
        service, dot, assignment = item.partition(".")
        if service not in SERVICES or not dot or "=" not in assignment:
            print(
                f"eval harvest: --set {item!r} is not SERVICE.KEY=VALUE with SERVICE in {SERVICES}",
                file=sys.stderr,
            )
            return 2
    missing = [n for n in ("dasnet.onnx", "pointnet.onnx") if not (models_dir() / n).is_file()]
    if missing:
        print(f"eval harvest: the shipped models are not in {models_dir()}: {missing}", file=sys.stderr)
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
    total["config"] = {
        "trees": args.trees,
        "seconds": args.seconds,
        "seed": args.seed,
        "scene": args.scene,
        "apples_per_tree": list(args.apples),
        "condition": args.condition,
        "rate_hz": args.rate_hz,
        "time_scale": args.time_scale,
        "max_age_s": args.max_age_s,
        "idle_s": args.idle_s,
        "sets": args.set,
        "visible_fraction": VISIBLE_FRACTION,
        "countable_fraction": COUNTABLE_FRACTION,
    }
    # The per-attempt detail (hundreds of rows a tree) to the log folder; FILE.json keeps the summaries.
    detail = {
        c: [
            {
                "tree": t["tree"],
                "attempt_detail": t.pop("attempt_detail"),
                "double_detail": t.pop("double_detail"),
            }
            for t in r["per_tree"]
        ]
        for c, r in results.items()
    }
    args.log_dir.mkdir(parents=True, exist_ok=True)
    (args.log_dir / "attempt_detail.json").write_text(json.dumps(detail))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(total, indent=2))
    plot_path = args.plot or args.out.with_suffix(".png")
    plot(total["per_tree"], plot_path)
    for condition in conditions:
        if len(conditions) > 1:
            print(f"\n== condition {condition}")
        print(table(results[condition]["per_tree"], results[condition]))
    if len(conditions) > 1:
        print("\n" + table5(results))
    print(f"wrote {args.out} and {plot_path} ({total['wall_s']:.0f} s)")
    return 0


def run_condition(args: argparse.Namespace, workspace) -> dict | None:
    """Every tree under one condition -> its summary (None when a service failed)."""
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
        print(
            f"tree {k}: {row['picked']}/{row['reachable']} reachable picked in {row['elapsed_s']:.0f} s, "
            f"{row['attempts']} attempts, frames {fr}"
        )
    total = summarise(per_tree, mot_scores(accs, overall=True)["OVERALL"], args.condition)
    total["condition"] = args.condition
    total["per_tree"] = per_tree
    total["frames"] = frames
    return total


def table5(results: dict[str, dict]) -> str:
    """The paper's Table 5 beside the closed loop's pick success per attempt, per condition."""
    head = f"{'condition':<10} {'paper':>6} {'ours':>6} {'attempts':>8} {'picked':>6} {'reach':>5} {'s/fruit':>7}"
    lines = ["pick success per attempt (paper: Table 5, UR5)", head, "-" * len(head)]
    for c, t in results.items():
        lines.append(
            f"{c:<10} {PAPER_SUCCESS[c]:>6.3f} {t['pick_success_rate']:>6.3f} {t['attempts']:>8} "
            f"{t['picked']:>6} {t['reachable']:>5} {t['seconds_per_fruit']:>7.1f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pomona eval harvest", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
