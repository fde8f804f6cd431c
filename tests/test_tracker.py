"""The fruit tracker through what an orchard does to it: occlusion while the camera moves, touching
clusters, half-visible fits whose centre jumps, double detections, false positives."""

from __future__ import annotations

import numpy as np

from services.pose_consumer.tracking import FruitTracker, Track


def _fit(centre, radius, rng, cam_y, visible=1.0, jump_m=0.0):
    """One fitted sphere as the pipeline makes it: depth noise along the viewing ray (camera at
    (0, cam_y, 1), looking along +x), and for a half-visible cap a centre pushed off by ``jump_m``
    with the radius wrong by a third of that."""
    c = np.asarray(centre, float)
    ray = c - np.array([0.0, cam_y, 1.0])
    ray /= np.linalg.norm(ray)
    p = c + rng.normal(0, 0.004) * ray + rng.normal(0, 0.002, 3)
    r = radius + rng.normal(0, 0.002)
    if visible < 0.5:
        side = np.cross(ray, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        p = p + jump_m * side
        r = radius - jump_m / 3
    return p, r


def _run(tracker, frames):
    """frames: list of (positions, radii, truth labels) -> {truth label: set of non-zero ids}."""
    ids_of: dict[int, list[int]] = {}
    for pos, rad, labels in frames:
        ids = tracker.update(np.reshape(pos, (-1, 3)), np.asarray(rad))
        for label, fid in zip(labels, ids):
            ids_of.setdefault(label, []).append(int(fid))
    return ids_of


def test_a_fruit_hidden_for_20_frames_while_the_camera_moves_keeps_its_one_id():
    rng = np.random.default_rng(0)
    fruits = np.array([[1.0, 0.0, 1.1], [1.05, 0.15, 0.95], [0.95, -0.18, 1.2]])
    radius = np.array([0.04, 0.035, 0.045])
    frames = []
    for k in range(70):
        cam_y = -0.3 + 0.01 * k  # the platform drives 0.7 m past the tree
        pos, rad, labels = [], [], []
        for i, (c, r) in enumerate(zip(fruits, radius)):
            if i == 0 and 20 <= k < 40:
                continue  # hidden behind a leaf for 20 frames
            # Half-visible for 3 frames either side of the occlusion: the fit's centre jumps 5.5 cm.
            half = i == 0 and (17 <= k < 20 or 40 <= k < 43)
            p, rr = _fit(c, r, rng, cam_y, 0.3 if half else 1.0, 0.055)
            pos.append(p)
            rad.append(rr)
            labels.append(i)
        frames.append((pos, rad, labels))
    tr = FruitTracker()
    ids_of = _run(tr, frames)
    per_fruit = [set(ids_of[i]) - {0} for i in range(3)]
    assert all(len(s) == 1 for s in per_fruit), per_fruit
    assert len(set.union(*per_fruit)) == 3
    assert ids_of[0][-1] == ids_of[0][0] or ids_of[0][0] == 0  # the same id before and after
    assert tr.n_counted == 3


def test_three_touching_apples_keep_three_ids():
    rng = np.random.default_rng(1)
    r = 0.035
    # A cluster: three apples touching (centres 2 r apart), in a triangle.
    base = np.array([1.0, 0.0, 1.0])
    fruits = np.array(
        [base, np.add(base, [0.0, 2 * r, 0.0]), np.add(base, [0.0, r, 2 * r * np.sin(np.pi / 3)])]
    )
    frames = []
    for k in range(60):
        cam_y = -0.2 + 0.008 * k
        pos, rad, labels = [], [], []
        for i in rng.permutation(3):  # detections come in any order
            if rng.random() < 0.15:
                continue  # a missed detection
            # The middle one is often half-hidden by its neighbours: its fit jumps 4 cm.
            half = i == 2 and rng.random() < 0.3
            p, rr = _fit(fruits[i], r, rng, cam_y, 0.3 if half else 1.0, 0.04)
            pos.append(p)
            rad.append(rr)
            labels.append(int(i))
        frames.append((pos, rad, labels))
    tr = FruitTracker()
    ids_of = _run(tr, frames)
    per_fruit = [set(ids_of[i]) - {0} for i in range(3)]
    assert all(len(s) == 1 for s in per_fruit), per_fruit
    assert len(set.union(*per_fruit)) == 3
    assert tr.n_counted == 3


def test_two_tracks_never_seen_together_and_close_are_merged_into_one_fruit():
    tr = FruitTracker(gate_m=0.02)  # a tight gate, so the jumped fits start a second track
    c = np.array([1.0, 0.0, 1.0])
    for _ in range(5):
        first = tr.update(c[None], [0.04])
    assert first[0] != 0
    # The fruit, now seen only through a gap: its fits sit 3 cm off (outside the gate) for 4 frames.
    for _ in range(4):
        tr.update(np.add(c, [0, 0.03, 0])[None], [0.03])
    assert tr.merged >= 1
    assert tr.update(c[None], [0.04])[0] == first[0]
    assert tr.n_counted == 1 and len(tr.tracks) == 1


def test_a_double_detection_is_not_a_second_fruit():
    tr = FruitTracker()
    c = np.array([1.0, 0.0, 1.0])
    for _ in range(6):
        ids = tr.update(np.stack([c, np.add(c, [0.005, 0.008, 0.0])]), [0.04, 0.038])
    assert ids[0] != 0 and ids[1] == 0
    assert tr.n_counted == 1


def test_a_one_off_false_positive_gets_no_id_and_is_not_counted():
    tr = FruitTracker(confirm_hits=3)
    c = np.array([[1.0, 0.0, 1.0]])
    tr.update(c, [0.04])
    out = tr.update(np.vstack([c, [[1.2, 0.4, 0.8]]]), [0.04, 0.03])
    assert list(out) == [0, 0]
    for _ in range(5):
        out = tr.update(c, [0.04])
    assert out[0] != 0 and tr.n_counted == 1
    assert len(tr.tracks) == 1  # the tentative false positive ended


def test_filtered_position_is_closer_to_the_truth_than_the_fits():
    rng = np.random.default_rng(2)
    c = np.array([1.0, 0.1, 1.2])
    tr = FruitTracker()
    fits = []
    for _ in range(30):
        p, r = _fit(c, 0.04, rng, 0.0)
        fits.append(p)
        tr.update(p[None], [r])
    err_fit = np.mean([np.linalg.norm(p - c) for p in fits])
    assert np.linalg.norm(tr.last_positions_m[0] - c) < err_fit / 2


def test_two_tracks_seen_together_inside_one_apple_are_merged_touching_ones_not():
    """Two confirmed tracks seen in the same frames whose centres lie 1 cm apart (two detections of one
    apple whose fits converged) are one fruit; two touching apples' tracks (centres 8 cm apart) stay."""

    for gap_m, want in ((0.01, 1), (0.08, 2)):
        tr = FruitTracker()
        for key, x in ((1, 0.0), (2, gap_m)):
            t = Track(
                key, np.array([x, 0.0, 1.0]), 1e-5 * np.eye(3), 0.04, fruit_id=key, count_id=key, hits=5
            )
            t.frames = {0, 1}
            t.radii.append(0.04)
            tr.tracks.append(t)
        tr.n_counted, tr._next_id, tr._next_key, tr.frame_index, tr._next_count = 2, 3, 3, 2, 3
        ids = tr.update(np.array([[0.0, 0.0, 1.0], [gap_m, 0.0, 1.0]]), np.array([0.04, 0.04]))
        assert len(tr.tracks) == want and tr.n_counted == want
        assert len(set(ids.tolist()) - {0}) == want


# -- the yield count from every view -----------------------------------------------------------------


def test_a_fruit_seen_in_two_frames_and_lost_is_counted_once():
    tr = FruitTracker(confirm_hits=3, count_hits=2)  # never confirmed: still a fruit for the count
    c = np.array([[1.0, 0.0, 1.0]])
    tr.update(c, [0.04])
    tr.update(c + 0.002, [0.04])
    assert tr.last_count_ids[0] != 0 and tr.n_counted == 1
    for _ in range(5):  # lost: the tentative track ends
        tr.update(np.zeros((0, 3)), np.zeros(0))
    assert not tr.tracks and tr.n_counted == 1
    # A one-frame detection elsewhere is no fruit: not counted.
    tr.update(np.array([[1.3, 0.2, 1.0]]), [0.04])
    assert tr.n_counted == 1


def test_two_tracks_of_one_fruit_merged_count_once():
    # Counted from the first view, picked only once confirmed: both tracks count before they merge.
    tr = FruitTracker(confirm_hits=5, count_hits=1)
    a = np.array([[1.0, 0.0, 1.0]])
    tr.update(a, [0.04])
    tr.update(np.zeros((0, 3)), np.zeros(0))
    # Its fit re-found 3 cm off (outside the gate: a new track, counted), folded into the first.
    tr.update(a + np.array([0.0, 0.0, 0.03]), [0.04])
    assert tr.merged_count_ids == [2] and tr.n_counted == 1 and len(tr.tracks) == 1
    assert tr.last_count_ids[0] == 1
    tr.update(a, [0.04])
    assert tr.merged_count_ids == [] and tr.n_counted == 1


def test_a_fruit_seen_from_two_stations_counts_once_its_neighbour_apart():
    tr = FruitTracker(max_missed=5)
    fruit, neighbour = np.array([1.0, 0.35, 1.0]), np.array([1.0, 0.43, 1.0])  # touching apples
    for _ in range(4):  # station 0 sees the fruit at its edge
        tr.update(fruit[None], [0.04])
    for _ in range(8):  # the platform moves on: the track ends
        tr.update(np.zeros((0, 3)), np.zeros(0))
    assert not tr.tracks and tr.n_counted == 1
    # Station 1 sees it again from the other side (its fit 1.5 cm off) and its neighbour for the first time.
    again = fruit + np.array([0.0, 0.015, 0.0])
    for _ in range(3):
        tr.update(np.stack([again, neighbour]), [0.04, 0.04])
    assert tr.n_counted == 2
    assert sorted(tr.last_count_ids.tolist()) == [1, 2]


def test_the_ended_tracks_kept_for_recounting_are_bounded():
    from services.pose_consumer.tracking import MAX_ENDED_TRACKS, FruitTracker

    tr = FruitTracker()
    assert tr.ended.maxlen == MAX_ENDED_TRACKS  # a day's harvest cannot grow the scan every count makes
