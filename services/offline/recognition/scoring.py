"""Matching detections to labelled apples (box IoU >= 0.5) and the tallies every recognition figure is
counted from: precision / recall / F1, recall by size and border contact, mask IoU against the box's ellipse."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PAPER_TABLE3 = {"f1": 0.873, "recall": 0.868, "accuracy": 0.88, "iou_mask": 0.873}
IOU_MATCH = 0.5
# apple size classes (sqrt of box area, frame px); the near evaluation (--zoom) fills the classes above 80
SIZE_BINS_PX = ((0, 30), (30, 45), (45, 60), (60, 80), (80, 120), (120, 180), (180, 300), (300, 10000))
# D435-like colour focal length (px) per frame width: what the simulated depth of --scale depth assumes


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a (N, 4), b (M, 4) xyxy -> (N, M) IoU."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), np.float64)
    ix0 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy0 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix1 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None] - inter, 1e-9)


def _box_local_iou(mask: np.ndarray, y0: int, x0: int, gt_mask: np.ndarray) -> float:
    """IoU of a box-local (h, w) bool mask placed at (y0, x0) with a full-frame (H, W) bool mask: intersect
    inside the box, count the rest of the true mask apart."""
    h, w = mask.shape
    inter = int(np.logical_and(mask, gt_mask[y0 : y0 + h, x0 : x0 + w]).sum())
    union = int(mask.sum()) + int(np.count_nonzero(gt_mask)) - inter
    return inter / union if union else 0.0


def box_ellipse(box_xyxy: np.ndarray, y0: int, x0: int, height: int, width: int) -> np.ndarray:
    """The ellipse inscribed in a float box, as a (height, width) bool mask over the pixels from (y0, x0)."""
    cx, cy = (box_xyxy[0] + box_xyxy[2]) / 2, (box_xyxy[1] + box_xyxy[3]) / 2
    rx, ry = max((box_xyxy[2] - box_xyxy[0]) / 2, 1e-6), max((box_xyxy[3] - box_xyxy[1]) / 2, 1e-6)
    xs = (np.arange(x0, x0 + width) + 0.5 - cx) / rx
    ys = (np.arange(y0, y0 + height) + 0.5 - cy) / ry
    return xs[None, :] ** 2 + ys[:, None] ** 2 <= 1.0


# a mask pixel is "on the apple" when its 3-D point lies this close to the apple's sphere
SURFACE_TOL_M = 0.005


@dataclass
class Spheres:
    """Synthetic truth for the surface share: ``depth_m`` (H, W) float32 exact depth (0 = no hit), the
    pinhole intrinsics (px) and each GT apple's sphere, ``centres_m`` (K, 3) and ``radii_m`` (K,), camera frame."""

    depth_m: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    centres_m: np.ndarray
    radii_m: np.ndarray


def surface_share(mask: np.ndarray, y0: int, x0: int, spheres: Spheres, k: int) -> float | None:
    """Share of a box-local (h, w) bool mask's depth pixels whose 3-D point lies within SURFACE_TOL_M of GT
    apple ``k``'s sphere: what the cloud stage would keep as the apple, versus leaf, branch and neighbour
    points. None when the mask has no pixel with depth."""
    h, w = mask.shape
    z = spheres.depth_m[y0 : y0 + h, x0 : x0 + w]
    sel = mask[: z.shape[0], : z.shape[1]] & (z > 0)
    if not sel.any():
        return None
    vs, us = np.nonzero(sel)
    zz = z[vs, us].astype(np.float64)
    pts = np.stack(
        [(us + x0 - spheres.cx) * zz / spheres.fx, (vs + y0 - spheres.cy) * zz / spheres.fy, zz], 1
    )
    dist = np.abs(np.linalg.norm(pts - spheres.centres_m[k], axis=1) - spheres.radii_m[k])
    return float(np.mean(dist <= SURFACE_TOL_M))


def match(pred_boxes: np.ndarray, pred_scores: np.ndarray, gt_boxes: np.ndarray, iou_thr: float = IOU_MATCH):
    """Greedy by descending score: each prediction takes the unmatched GT of highest IoU >= iou_thr.

    Returns (is_tp (N,) bool in the order of ``pred_scores`` descending, scores sorted, gt_index (N,) int
    with -1 for false positives).
    """
    order = np.argsort(-pred_scores, kind="stable")
    iou = box_iou(pred_boxes[order], gt_boxes)
    used = np.zeros(len(gt_boxes), bool)
    gt_idx = np.full(len(order), -1, np.int64)
    for k in range(len(order)):
        if iou.shape[1] == 0:
            break
        cand = np.where(used, -1.0, iou[k])
        j = int(np.argmax(cand))
        if cand[j] >= iou_thr:
            used[j] = True
            gt_idx[k] = j
    return gt_idx >= 0, pred_scores[order], gt_idx, order


@dataclass
class Tally:
    """Accumulates matches over images; can re-score at any threshold above the one detections were made at."""

    scores: list[np.ndarray] = field(default_factory=list)
    tps: list[np.ndarray] = field(default_factory=list)
    n_gt: int = 0
    images: int = 0
    mask_ious: list[float] = field(default_factory=list)
    # baseline: the ellipse inscribed in the same predicted box, scored the same way. A mask branch that
    # is no better than this has learned the box, not the apple's visible shape.
    ellipse_ious: list[float] = field(default_factory=list)
    # per true positive with synthetic truth: share of the mask's (and the ellipse's) depth pixels on the
    # apple's sphere (surface_share)
    mask_on_apple: list[float] = field(default_factory=list)
    ellipse_on_apple: list[float] = field(default_factory=list)
    gt_side_px: list[np.ndarray] = field(default_factory=list)  # sqrt(box area) of each GT
    gt_on_edge: list[np.ndarray] = field(default_factory=list)  # GT box touches the image border
    gt_found: list[np.ndarray] = field(default_factory=list)
    fp_best_iou: list[np.ndarray] = field(default_factory=list)  # best IoU of each false positive with any GT

    def add(
        self,
        pred_boxes,
        pred_scores,
        gt_boxes,
        pred_masks=None,
        gt_masks=None,
        image_hw=None,
        gt_on_edge=None,
        spheres: Spheres | None = None,
    ) -> None:
        """``pred_masks``: one ``BoxMask`` per prediction (model.RecognitionResult.masks); ``gt_masks``
        (K, H, W) bool, one per GT box. ``gt_on_edge`` (K,) bool overrides the border flags ``image_hw``
        would give (e.g. the border of the crop an apple came from, inside a composed frame). ``spheres``:
        synthetic truth for the share of mask pixels on the apple (with masks only)."""
        tp, s, gi, order = match(pred_boxes, pred_scores, gt_boxes)
        found = np.zeros(len(gt_boxes), bool)
        found[gi[gi >= 0]] = True
        self.gt_found.append(found)
        g = np.asarray(gt_boxes, np.float64).reshape(-1, 4)
        self.gt_side_px.append(
            np.sqrt(np.clip(g[:, 2] - g[:, 0], 0, None) * np.clip(g[:, 3] - g[:, 1], 0, None))
        )
        if gt_on_edge is not None:
            self.gt_on_edge.append(np.asarray(gt_on_edge, bool))
        elif image_hw is not None:
            H, W = image_hw
            self.gt_on_edge.append((g[:, 0] < 2) | (g[:, 1] < 2) | (g[:, 2] > W - 2) | (g[:, 3] > H - 2))
        best = (
            box_iou(pred_boxes[order][~tp], gt_boxes).max(1) if len(gt_boxes) else np.zeros(int((~tp).sum()))
        )
        self.fp_best_iou.append(best)
        self.scores.append(s)
        self.tps.append(tp)
        self.n_gt += len(gt_boxes)
        self.images += 1
        if pred_masks is not None and gt_masks is not None:
            for k in np.nonzero(tp)[0]:
                pm, gm = pred_masks[order[k]], gt_masks[gi[k]]
                ell = box_ellipse(pred_boxes[order[k]], pm.y0, pm.x0, pm.height, pm.width)
                self.mask_ious.append(_box_local_iou(pm.mask, pm.y0, pm.x0, gm))
                self.ellipse_ious.append(_box_local_iou(ell, pm.y0, pm.x0, gm))
                if spheres is not None:
                    on_mask = surface_share(pm.mask, pm.y0, pm.x0, spheres, int(gi[k]))
                    on_ell = surface_share(ell, pm.y0, pm.x0, spheres, int(gi[k]))
                    if on_mask is not None and on_ell is not None:
                        self.mask_on_apple.append(on_mask)
                        self.ellipse_on_apple.append(on_ell)

    def at(self, threshold: float) -> dict[str, float]:
        s = np.concatenate(self.scores) if self.scores else np.zeros(0)
        tp = np.concatenate(self.tps) if self.tps else np.zeros(0, bool)
        keep = s >= threshold
        n_tp, n_det = int(tp[keep].sum()), int(keep.sum())
        precision = n_tp / n_det if n_det else 0.0
        recall = n_tp / self.n_gt if self.n_gt else 0.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        return {"precision": precision, "recall": recall, "f1": f1, "tp": n_tp, "detections": n_det}

    def breakdown(self) -> dict[str, object]:
        """Recall by GT size (px) and by border contact; false positives by their best IoU with a GT."""
        side = np.concatenate(self.gt_side_px) if self.gt_side_px else np.zeros(0)
        found = np.concatenate(self.gt_found) if self.gt_found else np.zeros(0, bool)
        out: dict[str, object] = {"recall_by_size_px": {}}
        for lo, hi in SIZE_BINS_PX:
            m = (side >= lo) & (side < hi)
            out["recall_by_size_px"][f"{lo}-{hi}"] = {
                "n": int(m.sum()),
                "recall": float(found[m].mean()) if m.any() else None,
            }
        if self.gt_on_edge:
            edge = np.concatenate(self.gt_on_edge)
            out["recall_on_border"] = {
                "n": int(edge.sum()),
                "recall": float(found[edge].mean()) if edge.any() else None,
            }
            out["recall_interior"] = {
                "n": int((~edge).sum()),
                "recall": float(found[~edge].mean()) if (~edge).any() else None,
            }
        fp = np.concatenate(self.fp_best_iou) if self.fp_best_iou else np.zeros(0)
        out["false_positives"] = {
            "n": len(fp),
            "iou_0.3_0.5_near_miss": int(((fp >= 0.3) & (fp < 0.5)).sum()),
            "iou_0.1_0.3": int(((fp >= 0.1) & (fp < 0.3)).sum()),
            "iou_below_0.1_background": int((fp < 0.1).sum()),
        }
        return out

    def best_threshold(self, grid=None) -> tuple[float, dict[str, float]]:
        grid = np.round(np.arange(0.05, 0.95, 0.025), 3) if grid is None else grid
        best = max(((float(t), self.at(float(t))) for t in grid), key=lambda kv: kv[1]["f1"])
        return best
