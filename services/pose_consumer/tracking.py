"""Fruit tracking across frames: persistent fruit ids in the robot base frame (pure numpy + scipy).

Each fruit is a track with a Kalman state: its sphere centre in the base frame (metres) and that
estimate's covariance. Fruit do not move in the base frame (the camera's pose rides on every frame),
so the motion model is constant position with a small process noise (odometry drift, a swinging
branch). A measurement is a fitted sphere (centre, radius); its noise grows with how far the fitted
radius is from the fruit's radius so far (a half-visible cap's fit gets the radius wrong and its centre
jumps), so one bad fit moves the state little and cannot drag a gate open.

Per frame:
1. predict (P += Q);
2. one global assignment of measurements to tracks (``scipy.optimize.linear_sum_assignment`` on the
   squared Mahalanobis distance), a pair allowed only inside the chi-square gate and ``gate_m``;
3. update the matched tracks. A measurement inside two tracks' gates and not clearly nearer one
   (``ambiguity_ratio``) is a poor fit between cluster neighbours: it updates neither. An unmatched
   measurement inside a gate, or on a fruit already seen in this frame (closer than
   ``duplicate_fraction`` of the two radii), is a double detection. Those get id 0 and start no
   track; any other unmatched measurement starts a tentative track;
4. merge: two tracks never seen in one frame whose centres are closer than ``merge_fraction`` of
   their radii summed (or inside each other's gate) are one fruit seen through an occlusion or a
   jumping fit, and so are two seen in one frame closer than ``same_fruit_fraction`` (two detections
   of one apple): the younger is folded into the older (information-form fusion of the two states);
5. tracks unseen for ``max_missed`` frames end (picked, or hidden for long); tentative ones after
   ``tentative_max_missed``.

A track is confirmed once seen in ``confirm_hits`` frames: only then does it get its fruit id (ids
are 1, 2, ... in order of confirmation), the id the arm is sent to. A tentative track's detections get
fruit id 0 (not a fruit to pick yet).

The yield count is made from every view, confirmed or not: a track counts once seen in
``count_hits`` frames and gets a count id (``last_count_ids``), whether or not it is ever confirmed
(a fruit seen in a frame or two and lost is a fruit). A fruit counts once:
- two tracks the merge step folds into one keep the survivor's count id; the other's is retired
  (``merged_count_ids``, this frame's) and ``n_counted`` goes down by one;
- a counted track that ends is remembered (``ended``); a track that comes to count near one (the
  merge rule above) is that fruit re-found, after a gap or from the next station: it takes its count
  id and is not counted again.
A double detection (id 0 above) never counts. ``n_counted`` is the count ids given, less the retired.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

# At import (the service's start), not at the first frame: a lazy import there costs ~1 s and ages the
# first poses past the freshness check.
from scipy.optimize import linear_sum_assignment

CHI2_3DOF_99 = 11.345  # squared Mahalanobis gate for a 3D position, 99 %


MAX_ENDED_TRACKS = 2000


@dataclass
class Track:
    key: int  # internal, from creation; fruit_id is given at confirmation
    x: np.ndarray  # (3,) float64 centre, base frame
    P: np.ndarray  # (3, 3) covariance
    radius_m: float
    fruit_id: int = 0  # 0 while tentative
    count_id: int = 0  # the yield count's fruit: 0 until seen in count_hits frames
    hits: int = 1
    missed: int = 0
    frames: set[int] = field(default_factory=set)  # frame indices it was seen in
    radii: deque = field(default_factory=lambda: deque(maxlen=15))

    @property
    def position_m(self) -> np.ndarray:
        return self.x

    @property
    def confirmed(self) -> bool:
        return self.fruit_id != 0


@dataclass
class FruitTracker:
    # Never associate a measurement this far from a track's centre (the Mahalanobis gate decides below
    # it: about 2.5 cm for a good fit, wider for a fit whose radius is off).
    gate_m: float = 0.08
    max_missed: int = 60  # frames a confirmed fruit may go unseen before its track ends
    confirm_hits: int = 2  # frames a fruit must be seen in to get an id (to be picked)
    count_hits: int = 2  # frames a fruit must be seen in to be counted (the yield; a one-off is no fruit)
    gate_chi2: float = CHI2_3DOF_99
    meas_sigma_m: float = 0.006  # a good fit's centre error (per axis)
    radius_error_gain: float = 1.5  # extra centre sigma per metre of fitted-radius error
    prior_radius_m: float = 0.04  # a new track's reference radius (apples 3-5 cm)
    process_sigma_m: float = 0.001  # per frame
    tentative_max_missed: int = 3
    duplicate_fraction: float = 0.5  # of r1 + r2: closer than this to a matched fruit = the same fruit
    merge_fraction: float = 0.5
    # Tracks seen in the same frames are still one fruit when their centres are closer than this share
    # of the radii summed (touching apples' centres are the radii summed apart).
    same_fruit_fraction: float = 0.3
    # A measurement in two gates is ambiguous unless its best squared distance is below this share of
    # the second best.
    ambiguity_ratio: float = 0.25
    tracks: list[Track] = field(default_factory=list)
    n_counted: int = 0
    merged: int = 0  # merges done (diagnostics)
    # Counted tracks that ended: re-found, not recounted. Bounded (the oldest go first): every new count
    # scans them, and a fruit thousands of tracks ago lies far behind the platform.
    ended: deque = field(default_factory=lambda: deque(maxlen=MAX_ENDED_TRACKS))
    merged_count_ids: list[int] = field(default_factory=list)  # retired by this update's merges
    _next_count: int = 1
    frame_index: int = 0
    _next_key: int = 1
    _next_id: int = 1
    last_positions_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    last_count_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    # -- the measurement model -----------------------------------------------------------------------
    def _sigma(self, r_fit: float, r_ref: float) -> float:
        return self.meas_sigma_m + self.radius_error_gain * abs(r_fit - r_ref)

    def _confirm(self, tr: Track) -> None:
        if not tr.confirmed and tr.hits >= self.confirm_hits:
            tr.fruit_id = self._next_id
            self._next_id += 1
        if not tr.count_id and tr.hits >= self.count_hits:
            self._count(tr)

    def _same_fruit(self, a: Track, b: Track) -> bool:
        """The merge rule for two tracks never seen together: centres closer than ``merge_fraction`` of
        the radii summed, or inside each other's gate."""
        diff = a.x - b.x
        if np.linalg.norm(diff) < self.merge_fraction * (a.radius_m + b.radius_m):
            return True
        return (
            np.linalg.norm(diff) <= self.gate_m
            and float(diff @ np.linalg.solve(a.P + b.P, diff)) <= self.gate_chi2
        )

    def _count(self, tr: Track) -> None:
        """``tr`` is seen often enough to count: a fruit counted before and ended (re-found), else new."""
        near = [e for e in self.ended if self._same_fruit(tr, e)]
        if near:
            old = min(near, key=lambda e: float(np.linalg.norm(e.x - tr.x)))
            self.ended.remove(old)
            tr.count_id = old.count_id
            return
        tr.count_id = self._next_count
        self._next_count += 1
        self.n_counted += 1

    def update(self, positions_m: np.ndarray, radii_m: np.ndarray | None = None) -> np.ndarray:
        """Fruit ids (N,) int64 of this frame's sphere centres (N, 3) float64 base frame and radii (N,)
        (None: the prior radius), in their order; 0 for a detection that is not (yet) a confirmed fruit.
        ``last_positions_m`` (N, 3) then holds each detection's fruit estimate (the track's state)."""
        p = np.asarray(positions_m, np.float64).reshape(-1, 3)
        n = len(p)
        r = (
            np.full(n, self.prior_radius_m)
            if radii_m is None
            else np.asarray(radii_m, np.float64).reshape(-1)
        )
        frame = self.frame_index
        self.frame_index += 1
        self.merged_count_ids = []
        Q = self.process_sigma_m**2 * np.eye(3)
        for tr in self.tracks:
            tr.P = tr.P + Q

        track_of = np.full(n, -1)  # measurement -> index into self.tracks
        ambiguous = np.zeros(n, bool)
        gated = np.zeros(n, bool)
        if self.tracks and n:
            X = np.stack([tr.x for tr in self.tracks])
            ref = np.array([np.median(tr.radii) if tr.radii else tr.radius_m for tr in self.tracks])
            sig = self.meas_sigma_m + self.radius_error_gain * np.abs(r[None, :] - ref[:, None])  # (T, N)
            S = np.stack([tr.P for tr in self.tracks])[:, None] + (sig**2)[..., None, None] * np.eye(3)
            y = p[None, :, :] - X[:, None, :]  # (T, N, 3)
            d2 = np.einsum("tni,tni->tn", y, np.linalg.solve(S, y[..., None])[..., 0])
            ok = (d2 <= self.gate_chi2) & (np.linalg.norm(y, axis=-1) <= self.gate_m)
            gated = ok.any(axis=0)  # on a known fruit: never a new track
            # Inside two fruits' gates and not clearly nearer one: a poor fit between neighbours of a
            # cluster. It is neither of them for sure: no update, no new track, id 0.
            if len(self.tracks) > 1:
                two = np.sort(np.where(ok, d2, np.inf), axis=0)[:2]
                ambiguous = np.isfinite(two[1]) & (two[0] > self.ambiguity_ratio * two[1])
                ok[:, ambiguous] = False
            cost = np.where(ok, d2, 1e9)
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols):
                if not ok[i, j]:
                    continue
                track_of[j] = i
                tr = self.tracks[i]
                R = sig[i, j] ** 2 * np.eye(3)
                K = tr.P @ np.linalg.inv(tr.P + R)
                tr.x = tr.x + K @ (p[j] - tr.x)
                tr.P = (np.eye(3) - K) @ tr.P
                tr.hits += 1
                tr.missed = 0
                tr.frames.add(frame)
                tr.radii.append(float(r[j]))
                tr.radius_m = float(np.median(tr.radii))
                self._confirm(tr)

        matched = {int(i) for i in track_of if i >= 0}
        for i, tr in enumerate(self.tracks):
            if i not in matched:
                tr.missed += 1
        duplicate = np.zeros(n, bool)  # not a fruit of its own: id 0
        new_tracks: list[tuple[int, Track]] = []
        duplicate |= (ambiguous | gated) & (track_of < 0)
        for j in np.flatnonzero((track_of < 0) & ~duplicate):
            seen = [self.tracks[i] for i in matched] + [t for _, t in new_tracks]
            if any(np.linalg.norm(t.x - p[j]) < self.duplicate_fraction * (t.radius_m + r[j]) for t in seen):
                duplicate[j] = True
                continue
            s = self._sigma(float(r[j]), self.prior_radius_m)
            tr = Track(self._next_key, p[j].copy(), s**2 * np.eye(3), float(r[j]), frames={frame})
            tr.radii.append(float(r[j]))
            self._next_key += 1
            self._confirm(tr)
            new_tracks.append((j, tr))
        for j, tr in new_tracks:
            self.tracks.append(tr)
            track_of[j] = len(self.tracks) - 1

        survivor = self._merge()
        out_tracks = [survivor.get(id(self.tracks[i]), self.tracks[i]) if i >= 0 else None for i in track_of]
        live = []
        for tr in self.tracks:
            if id(tr) in survivor:
                continue
            if tr.missed <= (self.max_missed if tr.confirmed else self.tentative_max_missed):
                live.append(tr)
            elif tr.count_id:
                self.ended.append(tr)  # counted: a later track here is this fruit again
        self.tracks = live
        ids = np.zeros(n, np.int64)
        count_ids = np.zeros(n, np.int64)
        pos = p.copy()
        for j, tr in enumerate(out_tracks):
            if tr is not None and not duplicate[j]:
                ids[j] = tr.fruit_id
                count_ids[j] = tr.count_id
                if tr.confirmed:
                    pos[j] = tr.x
        self.last_positions_m = pos
        self.last_count_ids = count_ids
        return ids

    def _merge(self) -> dict[int, Track]:
        """Fold tracks that are one fruit; -> {id(folded track): the track it went into}."""
        folded: dict[int, Track] = {}
        kept: set[int] = set()  # a track folded into stays put this frame (no chains)
        if len(self.tracks) < 2:
            return folded
        X = np.stack([tr.x for tr in self.tracks])
        rad = np.array([tr.radius_m for tr in self.tracks])
        d = np.linalg.norm(X[:, None] - X[None], axis=-1)
        near = d < self.merge_fraction * (rad[:, None] + rad[None])
        cand = np.argwhere(np.triu(near, 1) | np.triu(d <= self.gate_m, 1))
        for i, j in sorted(cand.tolist(), key=lambda ij: d[ij[0], ij[1]]):
            a, b = self.tracks[i], self.tracks[j]
            if {id(a), id(b)} & (folded.keys() | kept):
                continue
            # Seen in one frame: two fruits, unless their centres lie deeper inside each other than two
            # solid fruits can (two detections of one apple whose tracks converged).
            if a.frames & b.frames and not d[i, j] < self.same_fruit_fraction * (rad[i] + rad[j]):
                continue
            if not near[i, j]:
                diff = a.x - b.x
                if float(diff @ np.linalg.solve(a.P + b.P, diff)) > self.gate_chi2:
                    continue
            keep, gone = (a, b) if self._older(a, b) else (b, a)
            self._fold(keep, gone)
            folded[id(gone)] = keep
            kept.add(id(keep))
        return folded

    @staticmethod
    def _older(a: Track, b: Track) -> bool:
        """True when ``a`` should survive a merge with ``b``: the confirmed one, else the first made."""
        if a.confirmed != b.confirmed:
            return a.confirmed
        if a.confirmed:
            return a.fruit_id < b.fruit_id
        return a.key < b.key

    def _fold(self, keep: Track, gone: Track) -> None:
        Ia, Ib = np.linalg.inv(keep.P), np.linalg.inv(gone.P)
        P = np.linalg.inv(Ia + Ib)
        keep.x = P @ (Ia @ keep.x + Ib @ gone.x)
        keep.P = P
        keep.hits += gone.hits
        keep.missed = min(keep.missed, gone.missed)
        keep.frames |= gone.frames
        keep.radii.extend(gone.radii)
        keep.radius_m = float(np.median(keep.radii))
        if gone.count_id and keep.count_id:
            self.n_counted -= 1  # the same fruit was counted twice
            self.merged_count_ids.append(gone.count_id)
        elif gone.count_id:
            keep.count_id = gone.count_id
        self.merged += 1
        self._confirm(keep)

    def position(self, fruit_id: int) -> np.ndarray | None:
        """The live confirmed fruit's centre estimate (3,), base frame, or None."""
        for tr in self.tracks:
            if tr.fruit_id == fruit_id:
                return tr.x
        return None
