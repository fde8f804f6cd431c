"""The tracker scored by ``motmetrics``: per processed frame, true apples against tracked fruit."""

from __future__ import annotations

import logging

import numpy as np

from services.offline.harvest.log import COUNTABLE_FRACTION, TreeLog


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
