"""Dasnet over overlapping tiles of a frame larger than the network's input: where the tiles start
(``tile_origins``) and one NMS over all tiles with boxes cut by an interior tile edge joined
(``merge_tiles``).
"""

from __future__ import annotations

import numpy as np

from services.recognition.postprocess import nms


def tile_origins(length: int, tile: int, overlap: int) -> list[int]:
    """Start offsets of tiles of ``tile`` px covering ``length`` px with at least ``overlap`` px shared by
    neighbours, spread evenly; one tile at 0 when it fits."""
    if length <= tile:
        return [0]
    n = -(-(length - overlap) // (tile - overlap))
    return [round(i * (length - tile) / (n - 1)) for i in range(n)] if n > 1 else [0]


def _ioa(box: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Intersection of ``box`` (4,) with each of ``others`` (N, 4), over the area of ``box``."""
    ix0 = np.maximum(box[0], others[:, 0])
    iy0 = np.maximum(box[1], others[:, 1])
    ix1 = np.minimum(box[2], others[:, 2])
    iy1 = np.minimum(box[3], others[:, 3])
    inter = np.maximum(ix1 - ix0, 0) * np.maximum(iy1 - iy0, 0)
    return inter / max(float((box[2] - box[0]) * (box[3] - box[1])), 1e-9)


def merge_tiles(
    boxes: np.ndarray,
    scores: np.ndarray,
    cut: np.ndarray,
    tile_ids: np.ndarray,
    nms_iou: float,
    cover_ioa: float = 0.5,
    join_ioa: float = 0.3,
) -> list[list[int]]:
    """One NMS over the candidates of all tiles, with boxes cut by an interior tile edge merged.

    boxes (N, 4) xyxy in one frame; scores (N,); cut (N,) bool: the box touches an edge its tile shares with
    a neighbour; tile_ids (N,). Whole boxes go through NMS. A cut box mostly inside (intersection over its
    own area >= cover_ioa) a kept whole box is the same apple seen truncated: dropped. Cut boxes left (an
    apple wider than the overlap, cut in every tile) are joined with cut boxes of other tiles they overlap
    (>= join_ioa of the smaller) into their union. Returns groups of candidate indices, best first; a group
    of several is one detection whose box is their union.
    """
    whole = np.nonzero(~cut)[0]
    keep = whole[nms(boxes[whole], scores[whole], nms_iou)] if len(whole) else np.zeros(0, np.int64)
    groups = [[int(i)] for i in keep]
    kept_boxes = boxes[keep]
    rest = [int(i) for i in np.nonzero(cut)[0][np.argsort(-scores[cut], kind="stable")]]
    rest = [i for i in rest if not (len(kept_boxes) and _ioa(boxes[i], kept_boxes).max() >= cover_ioa)]
    if rest:
        r = np.asarray(rest)
        rest = [int(i) for i in r[nms(boxes[r], scores[r], nms_iou)]]  # same-tile duplicates
    used: set[int] = set()
    for i in rest:
        if i in used:
            continue
        used.add(i)
        group, union = [i], boxes[i].copy()
        for j in rest:
            if j in used or tile_ids[j] == tile_ids[i]:
                continue
            a = max(_ioa(boxes[j], union[None])[0], _ioa(union, boxes[j][None])[0])
            if a >= join_ioa:
                group.append(j)
                used.add(j)
                union = np.concatenate(
                    [np.minimum(union[:2], boxes[j][:2]), np.maximum(union[2:], boxes[j][2:])]
                )
        groups.append(group)
    # best first by the group's best score
    groups.sort(key=lambda g: -float(scores[g].max()))
    return groups
