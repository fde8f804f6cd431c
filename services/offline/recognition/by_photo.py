"""Detection figures by source photo.

The crops of one photo share its light, its tree and its annotator, so they are not independent samples:
a figure's spread is the spread over photos. Each photo's counts at the operating threshold (true
positives, detections, labelled apples) are kept; the report gives the pooled F1, the F1 of each photo and a
bootstrap interval that resamples photos, never crops.
"""

from __future__ import annotations

import numpy as np

BOOTSTRAP_RESAMPLES = 2000
INTERVAL = (5.0, 95.0)  # percentiles: a 90 % interval


def f1_of(tp: np.ndarray, det: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Pooled F1 of count arrays (summed over the last axis)."""
    tp, det, gt = (np.asarray(a, np.float64).sum(-1) for a in (tp, det, gt))
    precision = np.divide(tp, det, out=np.zeros_like(tp), where=det > 0)
    recall = np.divide(tp, gt, out=np.zeros_like(tp), where=gt > 0)
    s = precision + recall
    return np.divide(2 * precision * recall, s, out=np.zeros_like(s), where=s > 0)


def by_photo_report(counts: dict[str, tuple[int, int, int]], seed: int = 0) -> dict[str, object]:
    """``counts``: photo id -> (true positives, detections, labelled apples) at the operating threshold."""
    photos = sorted(counts)
    if not photos:
        return {"photos": 0}
    tp, det, gt = (np.asarray([counts[p][i] for p in photos], np.int64) for i in range(3))
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(photos), size=(BOOTSTRAP_RESAMPLES, len(photos)))
    boot = f1_of(tp[pick], det[pick], gt[pick])
    recall_boot = tp[pick].sum(1) / np.maximum(gt[pick].sum(1), 1)
    per_photo = {p: float(f1_of(tp[i], det[i], gt[i])) for i, p in enumerate(photos)}
    return {
        "photos": len(photos),
        "f1_pooled": float(f1_of(tp, det, gt)),
        "f1_interval_90_by_photo": [float(v) for v in np.percentile(boot, INTERVAL)],
        "recall_interval_90_by_photo": [float(v) for v in np.percentile(recall_boot, INTERVAL)],
        "f1_median_of_photos": float(np.median(list(per_photo.values()))),
        "f1_worst_photo": min(per_photo.items(), key=lambda kv: kv[1]),
        "per_photo": {
            p: {"tp": int(tp[i]), "detections": int(det[i]), "apples": int(gt[i]), "f1": per_photo[p]}
            for i, p in enumerate(photos)
        },
    }
