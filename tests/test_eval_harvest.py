"""pomona eval harvest's scoring on a hand-made log (no bus): definitions of every figure."""

from __future__ import annotations

import numpy as np
import pytest

from proto.v1 import messages as m
from services.offline.harvest.evaluate import TreeLog, score_tree, summarise, table, table5

LO, HI = [0.2, -0.9, 0.1], [1.8, 0.9, 2.0]
CENTRES = {
    1: [1.0, 0.0, 1.0],
    2: [1.0, 0.3, 1.0],
    3: [1.0, -0.3, 1.0],
    4: [3.0, 0.0, 1.0],
    5: [1.0, 0.0, 1.5],
}


def _hdr(schema, fid):
    return m.make_header(schema, "r", "c", fid, 0)


def _truth(fid, ids, vis=0.9):
    apples = [
        m.TrueApple(
            apple_id=i,
            centre_m=np.array(CENTRES[i], float),
            radius_m=0.04,
            grasp_position_m=np.array(CENTRES[i], float) - [0.03, 0, 0],
            approach=np.array([1.0, 0, 0]),
            visible_fraction=0.2 if i == 5 else vis,  # apple 5 is mostly hidden
        )
        for i in ids
    ]
    return m.SimTruth(
        header=_hdr(m.SimTruth.SCHEMA, fid), scene_seed=0, T_base_camera=np.eye(4), apples=apples
    )


def _tracks(fid, pairs, n):
    fruits = [
        m.TrackedFruit(detection_index=k, fruit_id=f, position_m=np.array(CENTRES[a], float))
        for k, (a, f) in enumerate(pairs)
    ]
    return m.FruitTracks(header=_hdr(m.FruitTracks.SCHEMA, fid), fruits=fruits, n_counted=n)


def _cmd(cid, apple):
    T = np.eye(4)
    T[:3, 3] = np.array(CENTRES[apple]) - [0.03, 0, 0]
    return m.ArmCommand(header=_hdr(m.ArmCommand.SCHEMA, cid), command_id=cid, target_id=cid, T_base_grasp=T)


def _status(cid, state, reason=""):
    return m.ArmStatus(header=_hdr(m.ArmStatus.SCHEMA, cid), command_id=cid, state=state, reason=reason)


def test_score_tree():
    log = TreeLog()
    for fid in range(4):
        log.truths[fid] = _truth(fid, [1, 2, 3, 4, 5] if fid < 2 else [2, 3, 4, 5])  # 1 picked after frame 1
    log.tracks[0] = _tracks(0, [(1, 10), (2, 11)], 0)
    log.tracks[1] = _tracks(1, [(1, 10), (2, 11)], 2)
    log.tracks[2] = _tracks(2, [(2, 12)], 3)  # apple 2 changes id: one switch
    log.tracks[3] = _tracks(3, [(2, 12)], 3)
    log.n_counted = 3
    log.commands = [(1.0, _cmd(1, 1)), (3.0, _cmd(2, 2)), (4.0, _cmd(3, 1)), (6.0, _cmd(4, 2))]
    log.statuses = [
        (2.0, _status(1, "succeeded")),
        (4.5, _status(3, "failed", "no_fruit")),  # apple 1 again after its pick: a double attempt
        (5.0, _status(2, "failed", "position_off")),
    ]  # command 4 (apple 2, retry) still in flight
    row = score_tree(log, LO, HI, elapsed_s=60.0)
    assert row["apples"] == 5 and row["visible"] == 4 and row["countable"] == 5  # 5 is mostly hidden
    assert row["reachable"] == 3  # 4 is outside the workspace
    assert row["picked"] == 1 and row["double_attempts"] == 1
    assert row["failed_by_reason"] == {"no_fruit": 1, "position_off": 1}
    assert row["id_switches"] == 1 and row["tracks"] == 3
    assert row["missed_by_stage"] == {"timing": 1, "not_detected": 1}  # 2 in flight, 3 never tracked
    assert row["unresolved_commands"] == 1
    # Left when the station moved on: 2 with its pick in flight (time), 3 never tracked.
    assert row["left_by_reason"] == {
        "time": 1,
        "blocked": 0,
        "not_detected": 1,
        "failed_3x": 0,
        "not_sent": 0,
    }
    # The same station ended idle, apple 2's retry resolved as a third failure, apple 3 tracked and
    # named blocked by the pose consumer: failed_3x and blocked.
    log.statuses.append((7.0, _status(4, "failed", "position_off")))
    log.commands.append((8.0, _cmd(5, 2)))
    log.statuses.append((9.0, _status(5, "failed", "position_off")))
    log.tracks[3] = _tracks(3, [(2, 12), (3, 13)], 4)
    log.tracks[3].blocked_ids = [13]
    again = score_tree(log, LO, HI, elapsed_s=60.0, ended_by="idle")
    assert again["left_by_reason"] == {
        "time": 0,
        "blocked": 1,
        "not_detected": 0,
        "failed_3x": 1,
        "not_sent": 0,
    }
    del log.statuses[-1], log.commands[-1], log.statuses[-1]
    log.tracks[3] = _tracks(3, [(2, 12)], 3)
    assert row["attempts"] == 3 and row["pick_success_rate"] == 1 / 3
    # motmetrics: 18 apple-frames (apple 5 at 0.2 visible is in the truth set), 6 hits, 1 switch.
    assert row["mota"] == pytest.approx(1 - (12 + 0 + 1) / 18)
    assert row["idf1"] == pytest.approx(2 * 4 / (18 + 6))
    total = summarise([row])
    assert total["idf1"] == row["idf1"] and total["id_switches"] == 1 and total["attempts"] == 3
    assert total["share_picked"] == 1 / 3
    assert total["yield_count_error"] == abs(3 - 5) / 5
    assert total["id_switches_per_100"] == 100 / 3
    assert total["picks_per_minute"] == 1.0
    assert total["goals"]["double_attempts==0"] is False
    assert total["goals"]["pick_success_rate>=0.93"] is False
    text = table([{**row, "tree": 0, "seed": 100}], total)
    assert "succeeded per attempt 33.3%" in text and "IDF1" in text
    assert "combined" in table5({"combined": total}) and "0.837" in table5({"combined": total})
    outcomes = {a[0]: a[4] for a in row["apple_outcomes"]}
    assert outcomes == {1: "picked", 2: "time", 3: "not_detected", 4: "unreachable", 5: "not_visible"}


def test_the_picture_draws_every_station_and_the_summary(tmp_path):
    import cv2

    from services.offline.harvest.picture import PANEL_H, PANEL_W, harvest_picture, round_ticks

    # Ticks at round multiples of 0.2 m whatever the station's offset (station 1 of a 0.7 m row).
    assert round_ticks(0.1, 1.3) == [0.2, 0.4, 0.6, 0.8, 1.0, 1.2]
    assert round_ticks(-0.6, 0.6) == [-0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6]
    rows = [
        {
            "tree": k,
            "reachable": 2,
            "picked": 1,
            "ended_by": "idle",
            "apple_outcomes": [
                [1, 0.0 + 0.7 * k, 1.0, 0.04, "picked"],
                [2, 0.1 + 0.7 * k, 1.2, 0.04, "failed_3x:collision"],
            ],
        }
        for k in range(2)
    ]
    total = {
        "picked": 2,
        "reachable": 4,
        "share_picked": 0.5,
        "pick_success_rate": 0.5,
        "attempts": 4,
        "counted": 4,
        "countable": 4,
        "yield_count_error": 0.0,
        "count_errors": {"over": 1, "under": 1},
        "seconds_per_fruit": 12.0,
        # Many reasons: the summary grows the picture, never runs off its bottom.
        "failed_by_reason": {f"reason_{i}": 1 for i in range(12)},
        "left_by_reason": {"not_sent": 2, "blocked": 1},
    }
    path = tmp_path / "h.png"
    harvest_picture(rows, total, path, spacing_m=0.7)
    img = cv2.imread(str(path))
    assert img.shape[1] >= 2 * PANEL_W + 360 and img.shape[0] > PANEL_H
    side = img[:, 2 * PANEL_W :]
    ink_rows = np.flatnonzero((side < 128).all(axis=2).any(axis=1))
    assert ink_rows.max() < img.shape[0] - 5  # the last line is drawn whole
    ink_cols = np.flatnonzero((side < 128).all(axis=2).any(axis=0))
    assert ink_cols.max() < side.shape[1] - 5  # and nothing runs off the right
    # The picked apple of station 1 is drawn green at its place (y = 0.7 is that panel's middle).
    green = np.all(np.abs(img[:, PANEL_W : 2 * PANEL_W].astype(int) - (60, 170, 60)) < 10, axis=2)
    assert green.sum() > 100


def test_two_tracks_on_one_apple_are_duplicates_not_id_switches():
    log = TreeLog()
    for fid in range(5):
        log.truths[fid] = _truth(fid, [1, 2])
        # apple 1 keeps id 10; a double detection (track 20, 1 cm further out) rides along in frames 1-3
        fruits = [m.TrackedFruit(detection_index=0, fruit_id=10, position_m=np.array(CENTRES[1], float))]
        if 1 <= fid <= 3:
            p = np.array(CENTRES[1], float) + np.array([0.05, 0.0, 0.0])
            fruits.append(m.TrackedFruit(detection_index=1, fruit_id=20, position_m=p))
        log.tracks[fid] = m.FruitTracks(header=_hdr(m.FruitTracks.SCHEMA, fid), fruits=fruits, n_counted=2)
    log.n_counted = 2
    row = score_tree(log, LO, HI, elapsed_s=10.0)
    assert row["id_switches"] == 0  # was 6 when every matching track was appended in turn
    assert row["duplicate_track_frames"] == 3
    assert row["tracks"] == 2 and row["unmatched_tracks"] == 0
    assert summarise([row])["duplicate_track_frames"] == 3


def test_tentative_ids_are_not_tracks_and_arm_time_gives_seconds_per_fruit():
    log = TreeLog()
    for fid in range(3):
        log.truths[fid] = _truth(fid, [1, 2])
        log.tracks[fid] = _tracks(fid, [(1, 0 if fid == 0 else 10), (2, 0)], 1)  # 0: not a fruit yet
    log.commands = [(1.0, _cmd(1, 1)), (9.0, _cmd(2, 2))]
    log.statuses = [
        (
            8.0,
            m.ArmStatus(
                header=_hdr(m.ArmStatus.SCHEMA, 1),
                command_id=1,
                state="failed",
                reason="position_off",
                duration_s=5.0,
            ),
        ),
        (
            15.0,
            m.ArmStatus(header=_hdr(m.ArmStatus.SCHEMA, 2), command_id=2, state="succeeded", duration_s=4.0),
        ),
    ]
    row = score_tree(log, LO, HI, elapsed_s=20.0)
    assert row["tracks"] == 1 and row["unmatched_tracks"] == 0
    assert row["mot"]["num_false_positives"] == 0 and row["mot"]["num_misses"] == 4
    total = summarise([row])
    assert total["seconds_per_fruit"] == 9.0 and total["arm_seconds_per_attempt"] == 4.5
    assert total["pick_success_rate"] == 0.5 and total["apples"] == 2


def test_a_pick_for_the_neighbour_of_a_picked_apple_is_not_a_double_attempt():
    log = TreeLog()
    CENTRES[6] = [1.0, 0.08, 1.0]  # touching apple 1 (radii 4 cm)
    try:
        log.truths[0] = _truth(0, [1, 6])
        log.truths[1] = _truth(1, [6])
        T = np.eye(4)
        T[:3, 3] = [0.97, 0.035, 1.0]  # 14 mm off 6, 6 mm off where picked apple 1 was
        log.commands = [
            (1.0, _cmd(1, 1)),
            (
                3.0,
                m.ArmCommand(header=_hdr(m.ArmCommand.SCHEMA, 2), command_id=2, target_id=2, T_base_grasp=T),
            ),
        ]
        log.statuses = [(2.0, _status(1, "succeeded")), (4.0, _status(2, "succeeded"))]
        row = score_tree(log, LO, HI, elapsed_s=10.0)
        assert row["double_attempts"] == 0 and row["picked_any"] == 2
        log.commands.append((5.0, _cmd(3, 1)))  # straight at apple 1's old place: nothing else near
        log.statuses.append((6.0, _status(3, "failed", "no_fruit")))
        assert score_tree(log, LO, HI, elapsed_s=10.0)["double_attempts"] == 1
    finally:
        del CENTRES[6]
