"""Fruit tracking across frames: persistent fruit ids in the robot base frame (pure numpy).

Each processed frame's fruit positions (sphere centres, base frame, metres) are associated with the
live tracks by 3D distance: nearest pairs first, a pair only within ``gate_m``. A matched track moves
towards the new position (``smoothing``); an unmatched position starts a new track with a new id; a
track unmatched for more than ``max_missed`` frames in a row ends (its fruit was picked, or is hidden
for longer). A track seen in ``confirm_hits`` frames counts as one fruit: the count of distinct
confirmed tracks is the yield estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Track:
    fruit_id: int
    position_m: np.ndarray  # (3,) float64, base frame
    hits: int = 1
    missed: int = 0


@dataclass
class FruitTracker:
    gate_m: float = 0.05
    max_missed: int = 60
    confirm_hits: int = 2
    smoothing: float = 0.5  # weight of the new observation
    tracks: list[Track] = field(default_factory=list)
    n_counted: int = 0
    _next_id: int = 1

    def update(self, positions_m: np.ndarray) -> np.ndarray:
        """Fruit ids (N,) int64 of this frame's positions (N, 3) float64 base frame, in their order."""
        p = np.asarray(positions_m, np.float64).reshape(-1, 3)
        ids = np.zeros(len(p), np.int64)
        matched_tracks: set[int] = set()
        if self.tracks and len(p):
            t = np.stack([tr.position_m for tr in self.tracks])
            d = np.linalg.norm(t[:, None, :] - p[None, :, :], axis=-1)
            for flat in np.argsort(d, axis=None):
                i, j = divmod(int(flat), len(p))
                if d[i, j] > self.gate_m:
                    break
                if i in matched_tracks or ids[j]:
                    continue
                tr = self.tracks[i]
                tr.position_m = (1 - self.smoothing) * tr.position_m + self.smoothing * p[j]
                tr.hits += 1
                tr.missed = 0
                if tr.hits == self.confirm_hits:
                    self.n_counted += 1
                ids[j] = tr.fruit_id
                matched_tracks.add(i)
        for i, tr in enumerate(self.tracks):
            if i not in matched_tracks:
                tr.missed += 1
        self.tracks = [tr for tr in self.tracks if tr.missed <= self.max_missed]
        for j in np.flatnonzero(ids == 0):
            tr = Track(self._next_id, p[j].copy())
            self._next_id += 1
            if self.confirm_hits <= 1:
                self.n_counted += 1
            self.tracks.append(tr)
            ids[j] = tr.fruit_id
        return ids
