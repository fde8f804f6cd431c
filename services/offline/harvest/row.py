"""``pomona eval harvest --row K``: one pipeline, the platform driven through K overlapping stations.

The router and services start once: the pose consumer's tracker, occupancy map and yield count carry
across stations. At station k the camera (restarted in turn, its frame ids continuing) stands at
y = k * spacing along the row; each station's tree keeps its own slice of the row and a frame shows the
neighbouring slices too (orchard_sim.row), so fruit near an edge is seen from two stations and must be
counted once. The base frame is the row's (the simulated platform's odometry is exact): the pose
consumer's and the arm's workspace boxes cover the row, and an apple is reachable at station k when its
grasp lies in the box shifted to that station. The arm's base rides on the platform: between stations
the arm controller is restarted with its home shifted along the row (``station_arm_sets``), so a pick
at station k costs what the same pick costs at station 0.

Per station: the figures of ``score_tree`` (``counted``: fruits the tracker added while there;
``countable``: apples countable there that no earlier station could count). Per row: apples counted
once (unions of the stations' truth), the tracker's final count, one tracking score over every frame.
"""

from __future__ import annotations

import time

import numpy as np

from services.offline.harvest.count import count_errors, count_ids_by_apple
from services.offline.harvest.log import Listener, TreeLog
from services.offline.harvest.mot import mot_accumulator, mot_scores
from services.offline.harvest.scoring import score_tree, summarise, truth_sets
from services.offline.harvest.station import drain_frames, station_options, watch_station


def row_sets(args, workspace) -> dict[str, list[str]]:
    """The extra settings of a row run: overlapping slices, the workspace boxes along the row."""
    span = (args.row - 1) * args.row_spacing_m
    hi = list(workspace.max_xyz_m)
    hi[1] += span
    return {
        "camera_ingest": [
            "synthetic.row_slices=true",
            f"synthetic.station_spacing_m={args.row_spacing_m}",
            f"synthetic.n_stations={args.row}",
            "synthetic.station=0",
        ],
        "pose_consumer": [f"workspace.max_xyz_m={hi}"],
        "arm_controller": [f"workspace.max_xyz_m={hi}"],
    }


def station_arm_sets(k: int, args, spec=None) -> list[str]:
    """The arm controller's settings at station ``k``: its base rides on the platform, so its home (where
    each pick starts and ends, ``ArmSpec.home_xyz_m``) moves along the row with the camera; the detach
    draws are station k's, as ``run_tree``'s."""
    from services.runtime.gripper import ArmSpec

    home = list((spec or ArmSpec()).home_xyz_m)
    home[1] += k * args.row_spacing_m
    return [f"spec.home_xyz_m={[round(float(v), 6) for v in home]}", f"sim.seed={args.seed + k}"]


def _move_arm(pipe, obs, log: TreeLog, k: int, args) -> None:
    """The platform moved to station ``k``: restart the arm controller with its home there, once no
    pick is in flight (the pose consumer, its tracker and map, runs through)."""
    from services.offline.harvest.station import wait_arm_idle

    wait_arm_idle(log, timeout_s=60.0)
    arm = next(p for p in pipe.procs if p.service == "arm_controller")
    arm.proc.terminate()
    arm.proc.wait(10)
    deadline = time.monotonic() + 10
    while obs.live.get("arm_controller", 0) > 0 and time.monotonic() < deadline:
        time.sleep(0.1)  # its liveliness token gone: the new life's is the one waited for
    proc = pipe.respawn(arm, station_arm_sets(k, args))
    # Not pipeline.wait_live: the camera is down between stations, and it counts as dead there.
    deadline = time.monotonic() + 60
    while obs.live.get("arm_controller", 0) < 1:
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"the arm controller did not come back at station {k}; see {arm.log_path}")
        time.sleep(0.1)


def _station_box(workspace, k: int, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    shift = np.array([0.0, k * spacing_m, 0.0])
    return np.asarray(workspace.min_xyz_m) + shift, np.asarray(workspace.max_xyz_m) + shift


def _merge(logs: list[TreeLog]) -> TreeLog:
    out = TreeLog()
    for log in logs:
        out.truths.update(log.truths)
        out.truth_t.update(log.truth_t)
        out.tracks.update(log.tracks)
        out.commands += log.commands
        out.statuses += log.statuses
        out.n_counted = max(out.n_counted, log.n_counted)
    return out


def run_row(args, workspace) -> tuple[list[dict], list[dict], dict]:
    """Every station of the row in one pipeline -> (per-station rows, frames per station, row figures)."""
    from services.launcher.pipeline import pipeline_running

    opts = station_options(0, args)
    for service, sets in row_sets(args, workspace).items():
        opts.sets.setdefault(service, []).extend(sets)
    rows, frames, logs = [], [], []
    removed: set[int] = set()
    counted_before, totals_before, next_id = 0, {}, 0
    with pipeline_running(opts) as (pipe, obs):
        for k in range(args.row):
            log = TreeLog()
            listener = Listener(obs.bus, opts.robot, log)
            if k == 0:
                pipe.start_camera()
            else:
                cam = next(p for p in pipe.procs if p.service == "camera_ingest")
                pipe.respawn(
                    cam,
                    [
                        f"synthetic.station={k}",
                        f"first_frame_id={next_id}",
                        f"synthetic.removed_ids={sorted(removed)}",
                    ],
                )
                obs.first.ledger.expect_from(next_id)
            lo, hi = _station_box(workspace, k, args.row_spacing_m)
            elapsed_s, why = watch_station(pipe, log, args, lo, hi, f"station {k}")
            fr = drain_frames(pipe, obs, log)
            if k + 1 < args.row:
                _move_arm(pipe, obs, log, k + 1, args)
            listener.close()
            next_id = max(next_id, fr["published"])
            seen = {a.apple_id for t in log.truths.values() for a in t.apples}
            last = max(log.truths, default=None)
            if last is not None:
                removed |= seen - {a.apple_id for a in log.truths[last].apples}
            row = score_tree(log, lo, hi, elapsed_s, why)
            row.update(tree=k, seed=args.seed + k, station=k)
            row["counted"], counted_before = log.n_counted - counted_before, log.n_counted
            station_frames = {
                key: v - totals_before.get(key, 0) for key, v in fr.items() if isinstance(v, int)
            }
            totals_before = {key: v for key, v in fr.items() if isinstance(v, int)}
            rows.append(row)
            frames.append(station_frames)
            logs.append((log, lo, hi))
    return rows, frames, _row_figures(rows, logs)


def _row_figures(rows: list[dict], logs: list) -> dict:
    """Fruit seen from two stations counted once: unions of the stations' apples."""
    countable_seen: set[int] = set()
    reach: set[int] = set()
    apples: set[int] = set()
    new_countable: list[set[int]] = []
    every_apple: dict = {}
    for row, (log, lo, hi) in zip(rows, logs):
        a, _, countable, reachable = truth_sets(log, lo, hi)
        every_apple.update(a)
        row["countable_at_station"] = row["countable"]
        new_countable.append(countable - countable_seen)
        row["countable"] = len(new_countable[-1])  # new to the row here
        countable_seen |= countable
        reach |= reachable
        row["seen_from_an_earlier_station"] = len(set(a) & apples)
        apples |= set(a)
    merged = _merge([lg for lg, _, _ in logs])
    # The count against the truth over the whole row (a fruit seen from two stations is one count id),
    # and per station the count ids first heard there against the apples first countable there.
    apple_of, first_frame = count_ids_by_apple(merged, every_apple)
    earlier: set[int] = set()  # apples counted by an earlier station's count ids
    for row, (log, _, _), countable in zip(rows, logs, new_countable):
        frames = set(log.tracks)
        new_ids = {cid: a for cid, a in apple_of.items() if first_frame[cid] in frames}
        # Under here: new countable apples no count id had landed on by the time the station moved on.
        covered = earlier | {a for a in new_ids.values() if a is not None}
        err = count_errors(new_ids, countable, covered, countable_seen)
        again = sum(1 for a in new_ids.values() if a in earlier and a in countable_seen)  # counted twice
        err["over_double"] += again
        err["over"] += again
        row["count_errors"] = err
        earlier |= {a for a in new_ids.values() if a is not None}
    mot = mot_scores({"row": mot_accumulator(merged)})["row"]
    counted = merged.n_counted
    picked = sum(r["picked"] for r in rows)
    return {
        "stations": len(rows),
        "apples": len(apples),
        "countable": len(countable_seen),
        "counted": counted,
        "count_errors": count_errors(apple_of, countable_seen),
        "yield_count_error": abs(counted - len(countable_seen)) / len(countable_seen)
        if countable_seen
        else 0.0,
        "reachable": len(reach),
        "picked": picked,
        "share_picked": picked / len(reach) if reach else 0.0,
        "idf1": mot["idf1"],
        "id_switches": mot["id_switches"],
        "mota": mot["mota"],
    }


def summarise_row(rows: list[dict], frames: list[dict], row_fig: dict, condition: str) -> dict:
    """The run's summary (as ``summarise``'s, over the stations) with the row's own figures."""
    total = summarise(rows, None, condition)
    total["per_row"] = row_fig
    # Counted once per row: these replace the per-station sums.
    for key in (
        "apples",
        "countable",
        "counted",
        "count_errors",
        "yield_count_error",
        "reachable",
        "share_picked",
    ):
        total[key] = row_fig[key]
    total["idf1"], total["id_switches"], total["mota"] = (
        row_fig["idf1"],
        row_fig["id_switches"],
        row_fig["mota"],
    )
    total["goals"]["idf1>=0.95"] = total["idf1"] >= 0.95
    total["goals"]["yield_count_error_per_row<=0.02"] = total["yield_count_error"] <= 0.02
    return total
