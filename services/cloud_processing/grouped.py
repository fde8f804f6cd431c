"""The pre-processing of every fruit of a frame at once: one pass over all their points (numpy, no loop
over fruit), the same steps and the same results as one fruit at a time (``preprocess.py``).

The points of all fruit are concatenated in fruit order, ``labels`` (M,) saying whose each is. Per-fruit
sums and counts are ``np.bincount`` over the labels; the voxel grid is open3d's (``voxel_down_sample``:
each fruit's own min bound less half a voxel, the mean of the points in each voxel), with the voxels of
all fruit found by one ``np.unique`` of packed (fruit, i, j, k) keys. ``tests/test_preprocess.py`` holds
the voxel means equal to open3d's, fruit by fruit. A frame of 50 apples costs one pass instead of 50
open3d calls and 150 outlier passes in Python (docs/results.md, ``pomona bench density``).
"""

from __future__ import annotations

import numpy as np


def group_means(
    points: np.ndarray, labels: np.ndarray, n_groups: int, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-group mean (n_groups, 3) float64 and count (n_groups,) of points (M, 3), counting only the
    points whose ``weights`` (M,) is 1 when given; NaN for an empty group."""
    count = np.bincount(labels, weights=weights, minlength=n_groups).astype(np.float64)
    w = (lambda col: col) if weights is None else (lambda col: col * weights)
    sums = np.stack(
        [np.bincount(labels, weights=w(points[:, d]), minlength=n_groups) for d in range(3)], axis=1
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / count[:, None], count


def reject_outliers_grouped(
    points: np.ndarray, labels: np.ndarray, n_groups: int, factor: float, passes: int
) -> np.ndarray:
    """Keep-mask (M,) of points within ``factor`` x their group's mean distance to its centroid, applied
    ``passes`` times (``preprocess.reject_outliers`` for every group at once). A pass that keeps all of a
    group's points changes nothing in the next, so no group needs to stop early."""
    keep = np.ones(len(points), bool)
    cols = np.ascontiguousarray(np.asarray(points, np.float64).T)  # (3, M): each axis one contiguous row
    for _ in range(passes):
        w = keep.astype(np.float64)
        count = np.bincount(labels, weights=w, minlength=n_groups)
        safe = np.maximum(count, 1)
        d2 = np.zeros(len(keep))
        for axis in cols:
            centre = np.bincount(labels, weights=axis * w, minlength=n_groups) / safe
            diff = axis - centre[labels]
            d2 += diff * diff
        dist = np.sqrt(d2)
        mean_dist = np.bincount(labels, weights=dist * w, minlength=n_groups) / safe
        drop = keep & (dist > factor * mean_dist[labels]) & (count[labels] >= 2)
        if not drop.any():
            break
        keep &= ~drop
    return keep


def _voxel_keys(index: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """One int64 key per point from (label, i, j, k), all >= 0: packed when the ranges fit in 62 bits,
    else the rows' order in a lexicographic sort (the same grouping, slower)."""
    span = index.max(axis=0) + 1
    n_labels = int(labels.max()) + 1
    if np.log2(float(n_labels)) + np.log2(span.astype(np.float64)).sum() < 62:
        key = labels.astype(np.int64)
        for d in range(3):
            key = key * int(span[d]) + index[:, d]
        return key
    _, inverse = np.unique(np.column_stack([labels, index]), axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64)


def voxel_downsample_grouped(
    points: np.ndarray, labels: np.ndarray, n_groups: int, voxel_size_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """The mean of the points in each voxel of each group, on each group's own grid (open3d's: its min
    bound less half a voxel) -> (voxels (K, 3) float32, their labels (K,)), sorted by label."""
    if len(points) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    p = np.asarray(points, np.float64)
    if voxel_size_m <= 0:
        return p.astype(np.float32), labels
    order = np.argsort(labels, kind="stable")
    p, lab = p[order], labels[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    mins = np.full((n_groups, 3), np.nan)
    mins[lab[starts]] = np.minimum.reduceat(p, starts, axis=0)
    index = np.floor((p - (mins[lab] - 0.5 * voxel_size_m)) / voxel_size_m).astype(np.int64)
    keys, inverse = np.unique(_voxel_keys(index, lab), return_inverse=True)
    count = np.bincount(inverse, minlength=len(keys)).astype(np.float64)
    vox = np.stack([np.bincount(inverse, weights=p[:, d], minlength=len(keys)) for d in range(3)], axis=1)
    vox_labels = np.zeros(len(keys), np.int64)
    vox_labels[inverse] = lab
    return (vox / count[:, None]).astype(np.float32), vox_labels


def pick_grouped(
    vox_labels: np.ndarray, n_groups: int, n_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n_points`` voxels of each group at random without replacement (groups with fewer get none) ->
    (indices into the voxels (G * n_points,), the groups served (G,)), grouped by label in label order."""
    count = np.bincount(vox_labels, minlength=n_groups)
    served = np.flatnonzero(count >= n_points)
    # A random key in [label, label + 1) per voxel, sorted: within each group a uniform random order, so
    # the first n_points of a group are a draw without replacement.
    order = np.argsort(vox_labels + rng.random(len(vox_labels)))
    first = np.r_[0, np.cumsum(count)[:-1]]  # where each group starts in ``order``
    take = (first[served][:, None] + np.arange(n_points)[None, :]).reshape(-1)
    return order[take], served
