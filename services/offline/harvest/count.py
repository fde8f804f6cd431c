"""The yield count scored against the truth: over- and under-count, not only the net error (pure).

The pose consumer counts a fruit once a track of it is seen in ``tracking.count_hits`` frames,
confirmed or not, and names it by a count id in every ``TrackedFruit`` after (kept across gaps and
stations; ids two tracks of one fruit merged away are listed in ``FruitTracks.merged_count_ids``).
Each live count id is the apple its positions fell in most often (``MATCH_SURFACE_M`` of the surface,
against the apples in that frame's truth). Then:

- ``under``: countable apples no count id landed on (never detected, or seen too few times);
- ``over_double``: count ids beyond the first on one apple (a track that drifted, a double box, a
  fruit recounted from the next station);
- ``over_no_apple``: count ids on no apple (a fit on a leaf);
- ``over_not_countable``: count ids on an apple the truth does not count (under ``COUNTABLE_FRACTION``
  in view in every frame): counted by the tracker, over the truth.

``counted - countable`` is ``over - under`` when every count id was heard (the net error hides both).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from services.offline.harvest.log import MATCH_SURFACE_M

# Yield count error reported by the field work the issue names, beside ours.
PUBLISHED_YIELD_ERROR = {
    "Stein et al. 2016 (per tree, multi-view)": 0.014,
    "MangoYOLO + Kalman (Koirala et al.)": 0.026,
}


def count_ids_by_apple(log, apples: dict) -> tuple[dict[int, int | None], dict[int, int]]:
    """-> ({live count id: the apple it counts, None: no apple}, {count id: first frame id})."""
    votes: dict[int, Counter] = {}
    first: dict[int, int] = {}
    retired: set[int] = set()
    ids = list(apples)
    centres = np.stack([apples[i][0] for i in ids]) if ids else np.zeros((0, 3))
    radii = np.array([apples[i][1] for i in ids])
    for fid in sorted(log.tracks):
        t = log.tracks[fid]
        retired |= set(t.merged_count_ids)
        truth = log.truths.get(fid)
        present = None if truth is None else np.isin(ids, [a.apple_id for a in truth.apples])
        for f in t.fruits:
            if not f.count_id:
                continue
            first.setdefault(int(f.count_id), fid)
            apple = None
            if ids:
                d = np.linalg.norm(centres - np.asarray(f.position_m, float), axis=1) - radii
                if present is not None:
                    d = np.where(present, d, np.inf)
                j = int(np.argmin(d))
                apple = ids[j] if d[j] <= MATCH_SURFACE_M else None
            votes.setdefault(int(f.count_id), Counter())[apple] += 1
    live = {cid: v.most_common(1)[0][0] for cid, v in votes.items() if cid not in retired}
    return live, first


def count_errors(
    apple_of: dict[int, int | None],
    countable: set[int],
    covered: set[int] | None = None,
    countable_any: set[int] | None = None,
) -> dict[str, int]:
    """Over- and under-count of the count ids ``apple_of`` against the ``countable`` apples. One station
    of a row: ``apple_of`` its new count ids, ``countable`` its new countable apples, ``covered`` the
    apples count ids had landed on by then (one counted from the station before is not under here),
    ``countable_any`` the row's countable apples (one countable before is not over here).
    """
    per_apple = Counter(a for a in apple_of.values() if a is not None)
    covered = set(per_apple) if covered is None else covered
    countable_any = countable if countable_any is None else countable_any
    out = {
        "count_ids": len(apple_of),
        "counted_right": len(set(per_apple) & countable),
        "under": len(countable - covered),
        "over_double": sum(n - 1 for a, n in per_apple.items() if a in countable_any),
        "over_no_apple": sum(1 for a in apple_of.values() if a is None),
        "over_not_countable": sum(n for a, n in per_apple.items() if a not in countable_any),
    }
    out["over"] = out["over_double"] + out["over_no_apple"] + out["over_not_countable"]
    return out
