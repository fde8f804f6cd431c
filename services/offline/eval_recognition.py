"""Precision/recall/F1 of Dasnet at box IoU >= 0.5 and mask IoU, beside the paper's Table 3.

``pomona eval recognition --images DIR --labels DIR`` (YOLO labels, e.g. the AppleBBCH81 layout) or
``--synthetic N`` (orchard_sim frames with true masks). Detections come from ``DasnetModel.detect``, the
same call the service makes. ``--split val`` restricts AppleBBCH81 to the source photos held out in training.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.offline.datasets import SPLITS

PAPER_TABLE3 = {"f1": 0.873, "recall": 0.868, "accuracy": 0.88, "iou_mask": 0.873}
IOU_MATCH = 0.5
# apple size classes (sqrt of box area, frame px); the near evaluation (--zoom) fills the classes above 80
SIZE_BINS_PX = ((0, 30), (30, 45), (45, 60), (60, 80), (80, 120), (120, 180), (180, 300), (300, 10000))
# D435-like colour focal length (px) per frame width: what the simulated depth of --scale depth assumes
FX_BY_WIDTH_PX = {640: 615.0, 1280: 920.0, 1920: 1380.0}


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model", type=Path, default=None, help="ONNX model (default models/dasnet_int8.onnx, the service's)"
    )
    parser.add_argument("--images", type=Path, help="folder of images (YOLO layout)")
    parser.add_argument("--labels", type=Path, help="folder of YOLO label .txt files, one per image")
    parser.add_argument(
        "--split",
        choices=SPLITS,
        default="all",
        help="keep only the source photos of this split (the model's metadata split; for a model trained on "
        "several sets, the split of the set whose folder holds --images, e.g. applebbch76): val = the model's "
        "held-out photos less the committed test photos (services/offline/dasnet_test_split.json), test = "
        "those, heldout = both",
    )
    parser.add_argument(
        "--split-from",
        type=Path,
        default=None,
        help="take --split's photos from this ONNX file's metadata instead (e.g. the shipped model on a new "
        "leg's green validation photos)",
    )
    parser.add_argument("--synthetic", type=int, default=0, help="evaluate on N orchard_sim frames instead")
    parser.add_argument(
        "--synthetic-seed", type=int, default=100000, help="first seed of the synthetic frames"
    )
    parser.add_argument(
        "--zoom",
        default="",
        help="near-apple evaluation, e.g. '2,3': every image upscaled by each factor and cut to the frame of "
        "--zoom-canvas at the same position in the list (a seeded window), boxes scaled along",
    )
    parser.add_argument(
        "--zoom-canvas",
        default="1280x720,1920x1080",
        help="frame size for each --zoom factor (default 1280x720 for the first, 1920x1080 for the second)",
    )
    parser.add_argument(
        "--scale",
        choices=("fixed", "depth", "multi"),
        default="fixed",
        help="inference scale (the recognition service's scale.policy). Photos have no depth: 'depth' then "
        "uses a simulated canopy depth, the one at which a 75-mm apple has the median size of the image's "
        "labelled apples (an oracle: real canopies mix apple sizes); synthetic frames use their own depth",
    )
    parser.add_argument("--score-threshold", type=float, default=None, help="override the model's threshold")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--limit", type=int, default=0, help="evaluate at most this many images (0 = all)")
    parser.add_argument("--sweep", action="store_true", help="also print F1 over score thresholds")
    parser.add_argument("--out", type=Path, default=None, help="write the metrics JSON here")
    parser.add_argument(
        "--canvas",
        default="",
        help="also compose the images into larger frames of these sizes (e.g. 1280x720,1920x1080) and "
        "compare recall by apple size with the images as they are",
    )
    parser.add_argument(
        "--negatives",
        type=Path,
        default=None,
        help="folder of frames with no apples (e.g. ../shared/data/rgbd/redwood/color): false positives per frame",
    )
    parser.add_argument(
        "--lookalikes",
        type=int,
        default=0,
        help="also paste up to N synthetic look-alikes (tags, posts, balls, yellow leaves; seeded per image) "
        "onto each image away from its apples, and count per kind how many a detection fires on",
    )
    parser.add_argument("--plot", type=Path, default=None, help="write the F1-vs-threshold curve (PNG) here")
    parser.add_argument(
        "--mask-gallery",
        type=Path,
        default=None,
        help="with --synthetic: write a picture (PNG/JPEG) of true positives: the frame, the true mask (green), "
        "the model's mask (red), the ellipse inscribed in its box (blue)",
    )
    parser.add_argument(
        "--fp-gallery",
        type=Path,
        default=None,
        help="write a picture (PNG, or JPEG by the suffix) of the false positives at the operating threshold, background ones "
        "(IoU < 0.1 with every labelled apple) first, then near misses (IoU 0.3-0.5)",
    )


def _iter_yolo(args, meta):
    # exporters.dasnet.data is numpy + OpenCV only (no torch): safe on the harvester box
    from services.offline.datasets import list_yolo_pairs, photo_id, read_rgb, read_yolo_labels, split_photos

    pairs = list_yolo_pairs(args.images, args.labels)
    if args.split != "all":
        src = meta
        if getattr(
            args, "split_from", None
        ):  # another model's split (a baseline on the new model's val photos)
            from services.runtime.onnx_meta import read_metadata

            src = read_metadata(args.split_from)
        photos = set(split_photos(src.get("split") or {}, args.images, args.split) or [])
        if not photos:
            raise SystemExit(
                f"--split {args.split}: the model metadata has no '{args.split}_photos' list for {args.images}"
            )
        pairs = [p for p in pairs if photo_id(p[0].name) in photos]
    if args.limit:
        pairs = pairs[: args.limit]
    for img_p, lab_p in pairs:
        img = read_rgb(img_p)
        boxes, _ = read_yolo_labels(lab_p, img.shape[1], img.shape[0])
        yield img, boxes, None, None, None, photo_id(img_p.name)


def parse_sizes(text: str, option: str = "--canvas") -> list[tuple[int, int]]:
    """'1280x720,1920x1080' -> [(1280, 720), (1920, 1080)] (width, height)."""
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        try:
            w, h = (int(v) for v in part.lower().split("x"))
        except ValueError:
            raise SystemExit(f"{option}: '{part}' is not WIDTHxHEIGHT") from None
        out.append((w, h))
    return out


def compose_canvases(
    images: list[tuple[np.ndarray, np.ndarray]], width: int, height: int, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pack the images (all the same size) side by side into frames of width x height: as many whole images
    as fit per frame, the block placed at a seeded random offset, grey (114) elsewhere. Boxes are shifted
    with their image. -> [(frame (height, width, 3) uint8, boxes (K, 4) float32)]; every image is used once
    (the last frame may hold fewer)."""
    if not images:
        return []
    h, w = images[0][0].shape[:2]
    cols, rows = max(1, width // w), max(1, height // h)
    if w > width or h > height:
        raise SystemExit(f"--canvas {width}x{height}: smaller than the {w}x{h} images")
    rng = np.random.default_rng(seed)
    out = []
    per = cols * rows
    for start in range(0, len(images), per):
        group = images[start : start + per]
        frame = np.full((height, width, 3), 114, np.uint8)
        ox = int(rng.integers(0, width - cols * w + 1))
        oy = int(rng.integers(0, height - rows * h + 1))
        boxes = []
        for k, (img, b) in enumerate(group):
            x0, y0 = ox + (k % cols) * w, oy + (k // cols) * h
            frame[y0 : y0 + h, x0 : x0 + w] = img
            boxes.append(np.asarray(b, np.float32).reshape(-1, 4) + np.array([x0, y0, x0, y0], np.float32))
        out.append((frame, np.concatenate(boxes)))
    return out


def _size_recalls(tally: Tally) -> dict[str, dict]:
    return tally.breakdown()["recall_by_size_px"]


def large_frame_report(model, images, sizes, thr: float, base: Tally, detect_fn=None) -> dict[str, object]:
    """Recall by apple size on frames composed of ``images`` vs on the images themselves (``base``)."""
    from tqdm import tqdm

    ref = _size_recalls(base)
    bd = base.breakdown()
    report: dict[str, object] = {
        "reference": {
            "frames": base.images,
            "recall_by_size_px": ref,
            "recall_on_crop_border": bd.get("recall_on_border"),
            "recall_interior": bd.get("recall_interior"),
        }
    }
    # apples on the border of their crop stay flagged inside a composed frame (the crop edge is then
    # inside the frame, next to grey or another crop)
    edge = []
    for img, b in images:
        h, w = img.shape[:2]
        b = np.asarray(b, np.float64).reshape(-1, 4)
        edge.append((b[:, 0] < 2) | (b[:, 1] < 2) | (b[:, 2] > w - 2) | (b[:, 3] > h - 2))
    for W, H in sizes:
        t = Tally()
        frames = compose_canvases(images, W, H)
        per = max(1, W // images[0][0].shape[1]) * max(1, H // images[0][0].shape[0]) if images else 1
        for k_frame, (frame, gt) in enumerate(tqdm(frames, desc=f"canvas {W}x{H}", unit="frame")):
            res = (
                detect_fn(frame, gt, False)
                if detect_fn is not None
                else model.detect(frame, with_masks=False)
            )
            k = res.scores >= thr
            on_edge = np.concatenate(edge[k_frame * per : (k_frame + 1) * per])
            t.add(res.boxes_xyxy[k], res.scores[k], gt, gt_on_edge=on_edge)
        m = t.at(thr)
        got = _size_recalls(t)
        bdt = t.breakdown()
        deltas = {
            k: round(got[k]["recall"] - ref[k]["recall"], 4)
            for k in ref
            if got[k]["recall"] is not None and ref[k]["recall"] is not None
        }
        report[f"{W}x{H}"] = {
            "frames": len(frames),
            "windows_per_frame": len(model.plan((H, W))),
            "mode": model.mode,
            "precision": m["precision"],
            "recall": m["recall"],
            "f1": m["f1"],
            "recall_by_size_px": got,
            "recall_delta_by_size": deltas,
            "recall_on_crop_border": bdt.get("recall_on_border"),
            "recall_interior": bdt.get("recall_interior"),
            "max_abs_delta": max((abs(v) for v in deltas.values()), default=None),
            "within_0.03": all(abs(v) <= 0.03 for v in deltas.values()),
        }
    return report


def zoom_frames(
    img: np.ndarray, boxes: np.ndarray, zoom: float, width: int, height: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``img`` upscaled by ``zoom`` and cut to a width x height frame at a random window (grey 114 where
    the upscaled image is smaller). -> (frame, boxes kept, boxes left out): a box is kept (clipped to the
    frame) when at least half of it is inside, and left out (clipped) when less is."""
    import cv2

    up = cv2.resize(img, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_LINEAR)
    uh, uw = up.shape[:2]
    ox = int(rng.integers(0, max(uw - width, 0) + 1))
    oy = int(rng.integers(0, max(uh - height, 0) + 1))
    crop = up[oy : oy + height, ox : ox + width]
    frame = np.full((height, width, 3), 114, np.uint8)
    frame[: crop.shape[0], : crop.shape[1]] = crop
    b = np.asarray(boxes, np.float64).reshape(-1, 4) * zoom - [ox, oy, ox, oy]
    c = b.copy()
    c[:, [0, 2]] = c[:, [0, 2]].clip(0, crop.shape[1])
    c[:, [1, 3]] = c[:, [1, 3]].clip(0, crop.shape[0])
    area = np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1e-9)
    vis = np.clip(c[:, 2] - c[:, 0], 0, None) * np.clip(c[:, 3] - c[:, 1], 0, None) / area
    keep = vis >= 0.5
    return frame, c[keep].astype(np.float32), c[(vis > 0) & ~keep].astype(np.float32)


def near_report(detect_fn, images, zooms, canvases, thr: float, seed: int = 0) -> dict[str, object]:
    """Recall by apple size with the images upscaled (near apples): one frame per image and zoom. A
    detection on an apple left out (less than half of it in the frame) is not counted either way."""
    from tqdm import tqdm

    if len(canvases) < len(zooms):
        raise SystemExit(f"--zoom-canvas: give a frame size for each of the {len(zooms)} zoom factors")
    report: dict[str, object] = {}
    for z, (W, H) in zip(zooms, canvases):
        rng = np.random.default_rng(seed)
        t = Tally()
        for img, b in tqdm(images, desc=f"zoom {z:g}x in {W}x{H}", unit="frame"):
            frame, gt, left_out = zoom_frames(img, b, z, W, H, rng)
            r = detect_fn(frame, gt, False)
            k = r.scores >= thr
            pb, ps = r.boxes_xyxy[k], r.scores[k]
            if len(left_out) and len(pb):
                drop = box_iou(pb, left_out).max(1) >= IOU_MATCH
                pb, ps = pb[~drop], ps[~drop]
            t.add(pb, ps, gt, image_hw=(H, W))
        m = t.at(thr)
        bd = t.breakdown()
        report[f"{z:g}x_{W}x{H}"] = {
            "zoom": z,
            "frame": f"{W}x{H}",
            "frames": t.images,
            "apples": t.n_gt,
            "precision": m["precision"],
            "recall": m["recall"],
            "f1": m["f1"],
            "recall_by_size_px": bd["recall_by_size_px"],
            "recall_on_border": bd.get("recall_on_border"),
            "false_positives": bd["false_positives"],
        }
    return report


def oracle_depth(image_hw: tuple[int, int], gt: np.ndarray, diameter_m: float = 0.075):
    """(depth (H, W) uint16 mm, fx px) of a flat canopy at the depth where a ``diameter_m`` apple has the
    median size of the labelled apples ``gt``; (None, None) without labels."""
    if len(gt) == 0:
        return None, None
    H, W = image_hw
    fx = FX_BY_WIDTH_PX.get(W, 615.0 * W / 640)
    side = float(np.median(np.sqrt((gt[:, 2] - gt[:, 0]) * (gt[:, 3] - gt[:, 1]))))
    z_mm = min(fx * diameter_m / max(side, 1.0) * 1000.0, 65535.0)
    return np.full((H, W), round(z_mm), np.uint16), fx


def negatives_report(model, folder: Path, thr: float) -> dict[str, object]:
    """Detections at the operating threshold on frames without apples: false positives per frame."""
    from services.offline.datasets import read_rgb

    # an RGB-D folder keeps its depth PNGs beside the colour ones (the Kinect's frameN_depth.png): not frames
    files = sorted(
        p
        for p in Path(folder).iterdir()
        if p.suffix.lower() in (".jpg", ".jpeg", ".png") and "depth" not in p.stem
    )
    if not files:
        raise SystemExit(f"--negatives {folder}: no .jpg/.png frames there")
    counts = []
    for f in files:
        res = model.detect(read_rgb(f), with_masks=False)
        counts.append(int((res.scores >= thr).sum()))
    return {
        "folder": str(folder),
        "frames": len(files),
        "false_positives": int(sum(counts)),
        "false_positives_per_frame": sum(counts) / len(files),
        "per_frame": counts,
        "target_per_frame": 0.1,
    }


LOOKALIKE_HIT_IOU = 0.3  # a detection this close to a pasted look-alike's box counts as firing on it
LOOKALIKE_SEED = 190000  # + image index: the same look-alikes in the same places for every model


@dataclass
class LookalikeTally:
    """Per kind of pasted look-alike: how many were pasted and how many a detection at the threshold fired on."""

    pasted: dict[str, int] = field(default_factory=dict)
    fired: dict[str, int] = field(default_factory=dict)

    def add(self, placed: list[tuple[str, tuple[int, int, int, int]]], det_boxes: np.ndarray) -> None:
        for kind, bx in placed:
            self.pasted[kind] = self.pasted.get(kind, 0) + 1
            if len(det_boxes) and box_iou(np.asarray([bx], np.float32), det_boxes).max() >= LOOKALIKE_HIT_IOU:
                self.fired[kind] = self.fired.get(kind, 0) + 1

    def report(self) -> dict[str, dict[str, float]]:
        out = {}
        for kind in sorted(self.pasted):
            n, f = self.pasted[kind], self.fired.get(kind, 0)
            out[kind] = {"pasted": n, "fired": f, "rate": f / n}
        n, f = sum(self.pasted.values()), sum(self.fired.values())
        out["all"] = {"pasted": n, "fired": f, "rate": f / n if n else 0.0}
        return out


def plot_sweep(tally: Tally, thr: float, path: Path, title: str) -> None:
    """F1, precision and recall over the score threshold as a PNG (drawn with OpenCV: no plotting stack on
    the box)."""
    import cv2

    ts = np.round(np.arange(0.05, 0.951, 0.025), 3)
    vals = [tally.at(float(t)) for t in ts]
    W, H, L, R, T, B = 720, 420, 60, 20, 40, 50
    img = np.full((H, W, 3), 255, np.uint8)

    def xy(t, v):
        return int(L + (t - 0.05) / 0.9 * (W - L - R)), int(H - B - v * (H - T - B))

    for g in np.arange(0, 1.01, 0.1):
        cv2.line(img, xy(0.05, g), xy(0.95, g), (225, 225, 225), 1)
        cv2.putText(img, f"{g:.1f}", (8, xy(0.05, g)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1)
    for t in np.arange(0.1, 0.951, 0.1):
        cv2.line(img, xy(t, 0), xy(t, 1), (235, 235, 235), 1)
        cv2.putText(
            img, f"{t:.1f}", (xy(t, 0)[0] - 10, H - B + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1
        )
    cv2.rectangle(img, xy(0.05, 1), xy(0.95, 0), (0, 0, 0), 1)
    cv2.line(img, xy(thr, 0), xy(thr, 1), (150, 150, 150), 1)
    best = tally.at(thr)
    curves = (("f1", (200, 60, 20)), ("precision", (30, 140, 30)), ("recall", (20, 20, 200)))
    for k, (key, colour) in enumerate(curves):
        # no detections above a threshold: precision is undefined there, not 0
        pts = np.array([xy(t, v[key]) for t, v in zip(ts, vals) if v["detections"] or key != "precision"])
        pts = pts.astype(np.int32)
        cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        cv2.putText(
            img, key, (L + 12, T + 18 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA
        )
    cv2.putText(
        img,
        f"threshold {thr:.3f}: F1 {best['f1']:.3f} P {best['precision']:.3f} R {best['recall']:.3f}",
        (xy(thr, 0)[0] + 6, H - B - 10),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.4,
        (90, 90, 90),
        1,
        cv2.LINE_AA,
    )
    cv2.putText(img, "score threshold", (W // 2 - 50, H - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, title[:95], (L, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img[..., ::-1]):
        raise SystemExit(f"--plot {path}: could not write the PNG")


GALLERY_TILE_PX = 96
GALLERY_COLUMNS = 16
GALLERY_ROWS_PER_KIND = 6


@dataclass
class MaskGallery:
    """Synthetic true positives side by side: the frame around the box, the true visible mask (green), the
    model's mask (red) and the ellipse inscribed in its box (blue), one row of four tiles per apple. Every
    ``every``-th true positive is kept, up to ``limit``, so the rows span the evaluation."""

    every: int = 7
    limit: int = 12
    rows: list[np.ndarray] = field(default_factory=list)
    seen: int = 0

    def add(self, image_rgb, pred_boxes, pred_scores, pred_masks, gt_boxes, gt_masks) -> None:
        import cv2

        tp, _, gi, order = match(pred_boxes, pred_scores, gt_boxes)
        H, W = image_rgb.shape[:2]
        T = GALLERY_TILE_PX
        for k in np.nonzero(tp)[0]:
            self.seen += 1
            if len(self.rows) >= self.limit or (self.seen - 1) % self.every:
                continue
            box, pm, gm = pred_boxes[order[k]], pred_masks[order[k]], gt_masks[gi[k]]
            x0, y0, x1, y1 = box
            side = max(x1 - x0, y1 - y0) * 1.3 + 4
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            cx0, cy0 = int(max(0, cx - side / 2)), int(max(0, cy - side / 2))
            cx1, cy1 = int(min(W, cx + side / 2)), int(min(H, cy + side / 2))
            full_pred = np.zeros((H, W), bool)
            full_pred[pm.y0 : pm.y0 + pm.height, pm.x0 : pm.x0 + pm.width] = pm.mask
            full_ell = np.zeros((H, W), bool)
            full_ell[pm.y0 : pm.y0 + pm.height, pm.x0 : pm.x0 + pm.width] = box_ellipse(
                box, pm.y0, pm.x0, pm.height, pm.width
            )
            tiles = []
            for mask, colour in (
                (None, None),
                (gm, (0, 200, 0)),
                (full_pred, (220, 0, 0)),
                (full_ell, (0, 80, 255)),
            ):
                view = image_rgb[cy0:cy1, cx0:cx1].astype(np.float32)
                if mask is not None:
                    m = mask[cy0:cy1, cx0:cx1, None]
                    view = np.where(m, 0.45 * view + 0.55 * np.asarray(colour, np.float32), 0.6 * view)
                f = T / max(cx1 - cx0, cy1 - cy0)
                view = cv2.resize(view.astype(np.uint8), None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST)
                tile = np.full((T, T, 3), 255, np.uint8)
                tile[: view.shape[0], : view.shape[1]] = view[:T, :T]
                tiles.append(tile)
            self.rows.append(np.hstack(tiles))

    def write(self, path: Path, title: str) -> None:
        import cv2

        if not self.rows:
            raise SystemExit(f"--mask-gallery {path}: no true positive with a true mask to draw")
        n = len(self.rows)
        half = (n + 1) // 2  # two columns of rows
        left, right = self.rows[:half], self.rows[half:]
        right += [np.full_like(self.rows[0], 255)] * (half - len(right))
        body = np.hstack(
            [np.vstack(left), np.full((half * GALLERY_TILE_PX, 12, 3), 255, np.uint8), np.vstack(right)]
        )
        top = np.full((30, body.shape[1], 3), 255, np.uint8)
        cv2.putText(top, title[:170], (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), np.vstack([top, body])[..., ::-1]):
            raise SystemExit(f"--mask-gallery {path}: could not write the picture (suffix .png or .jpg)")


@dataclass
class FalsePositiveGallery:
    """Crops of false positives (frame RGB around each box, the box drawn), kept by kind.

    ``add`` takes one image's detections at the operating threshold; ``write`` samples evenly over all
    images, so the picture is not just the first photos of the split."""

    background: list[tuple[np.ndarray, float]] = field(default_factory=list)
    near_miss: list[tuple[np.ndarray, float]] = field(default_factory=list)

    def add(self, image_rgb: np.ndarray, pred_boxes: np.ndarray, pred_scores: np.ndarray, gt_boxes) -> None:
        import cv2

        tp, _, _, order = match(pred_boxes, pred_scores, gt_boxes)
        fp_boxes = pred_boxes[order][~tp]
        best = box_iou(fp_boxes, gt_boxes).max(1) if len(gt_boxes) else np.zeros(len(fp_boxes))
        H, W = image_rgb.shape[:2]
        for box, iou in zip(fp_boxes, best):
            kind = self.background if iou < 0.1 else self.near_miss if 0.3 <= iou < 0.5 else None
            if kind is None:
                continue
            x0, y0, x1, y1 = box
            side = max(x1 - x0, y1 - y0) * 1.6 + 8  # some context around the box
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            cx0, cy0 = int(max(0, cx - side / 2)), int(max(0, cy - side / 2))
            cx1, cy1 = int(min(W, cx + side / 2)), int(min(H, cy + side / 2))
            if cx1 - cx0 < 2 or cy1 - cy0 < 2:
                continue
            f = GALLERY_TILE_PX / max(cx1 - cx0, cy1 - cy0)
            crop = cv2.resize(image_rgb[cy0:cy1, cx0:cx1], None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
            tile = np.full((GALLERY_TILE_PX, GALLERY_TILE_PX, 3), 114, np.uint8)
            tile[: crop.shape[0], : crop.shape[1]] = crop[:GALLERY_TILE_PX, :GALLERY_TILE_PX]
            p0 = (int((x0 - cx0) * f), int((y0 - cy0) * f))
            p1 = (int((x1 - cx0) * f), int((y1 - cy0) * f))
            cv2.rectangle(tile, p0, p1, (255, 255, 0), 1)
            kind.append((tile, float(np.sqrt(max(x1 - x0, 0) * max(y1 - y0, 0)))))

    def write(self, path: Path, title: str) -> None:
        import cv2

        T, C = GALLERY_TILE_PX, GALLERY_COLUMNS
        blocks = []
        for name, items in (
            ("background, IoU < 0.1", self.background),
            ("near misses, IoU 0.3-0.5", self.near_miss),
        ):
            n_show = min(len(items), C * GALLERY_ROWS_PER_KIND)
            pick = np.linspace(0, len(items) - 1, n_show).round().astype(int) if n_show else []
            head = np.full((28, C * T, 3), 255, np.uint8)
            text = f"{name}: {len(items)} false positives, {n_show} shown (evenly sampled); box side px below"
            cv2.putText(head, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
            rows = [head]
            for r0 in range(0, n_show, C):
                row = np.full((T + 14, C * T, 3), 255, np.uint8)
                for c, k in enumerate(pick[r0 : r0 + C]):
                    tile, side_px = items[k]
                    row[:T, c * T : (c + 1) * T] = tile
                    cv2.putText(
                        row,
                        f"{side_px:.0f}",
                        (c * T + 3, T + 11),
                        cv2.FONT_HERSHEY_SIMPLEX,
                        0.35,
                        (60, 60, 60),
                        1,
                    )
                rows.append(row)
            blocks.append(np.vstack(rows))
        top = np.full((30, C * T, 3), 255, np.uint8)
        cv2.putText(top, title[:150], (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), np.vstack([top, *blocks])[..., ::-1]):
            raise SystemExit(f"--fp-gallery {path}: could not write the picture (suffix .png or .jpg)")


def _iter_synth(args):
    from services.orchard_sim import CameraConfig, SceneConfig, render_frame

    n = args.synthetic if not args.limit else min(args.synthetic, args.limit)
    cam = CameraConfig(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5)
    for k in range(n):
        f = render_frame(SceneConfig(camera=cam), args.synthetic_seed + k)
        boxes = np.asarray([a.box_xyxy for a in f.apples], np.float32).reshape(-1, 4)
        masks = np.stack([f.instance_ids == i + 1 for i in range(len(f.apples))]) if len(f.apples) else None
        spheres = None
        if f.depth_true_m is not None:
            spheres = Spheres(
                f.depth_true_m,
                cam.fx,
                cam.fy,
                cam.cx,
                cam.cy,
                np.asarray([a.centre_m for a in f.apples], np.float64).reshape(-1, 3),
                np.asarray([a.radius_m for a in f.apples], np.float64),
            )
        yield f.color, boxes, masks, (f.depth_mm, cam.fx), spheres, None


def _counts(m: dict[str, float], n_gt: int) -> tuple[int, int, int]:
    return int(m["tp"]), int(m["detections"]), int(n_gt)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.offline.by_photo import by_photo_report
    from services.recognition.model import DasnetModel, default_model_path

    path = args.model or default_model_path()
    model = DasnetModel.load(path, intra_op_threads=args.threads, score_threshold=args.score_threshold)
    if args.synthetic:
        source, it, total = "synthetic (services.orchard_sim)", _iter_synth(args), args.synthetic
    else:
        if not (args.images and args.labels):
            raise SystemExit("give --images DIR --labels DIR, or --synthetic N")
        source, it, total = f"{args.images} ({args.split})", _iter_yolo(args, model.metadata), None
    # Detect once at a low threshold: the sweep re-scores these; the reported figures (and the masks) use
    # only the detections at the operating threshold.
    thr = float(
        args.score_threshold if args.score_threshold is not None else model.metadata["score_threshold"]
    )
    model.score_threshold = min(0.05, thr)
    sizes = parse_sizes(args.canvas) if args.canvas else []
    zooms = [float(v) for v in str(args.zoom).split(",") if v.strip()] if args.zoom else []
    from services.recognition.config import ScalePolicy

    policy = ScalePolicy(policy=getattr(args, "scale", "fixed") or "fixed")
    scale_log: dict[str, int] = {}

    def detect_fn(img, gt, with_masks, depth_fx=None):
        """The detection of an image at the --scale policy (photos: the simulated depth of ``gt``)."""
        if policy.policy == "fixed":
            return model.detect(img, with_masks=with_masks)
        depth, fx = (
            depth_fx if depth_fx is not None else oracle_depth(img.shape[:2], gt, policy.apple_diameter_m)
        )
        r, choice = model.detect_scaled(img, policy, depth, 0.001, fx, with_masks)
        key = choice.reason if choice.reason != "depth" else f"depth, scale {choice.scales[0]:.2f}"
        scale_log[key.split(",")[0]] = scale_log.get(key.split(",")[0], 0) + 1
        scale_log["_sum_scale"] = scale_log.get("_sum_scale", 0) + choice.scales[0]
        return r

    kept_images: list[tuple[np.ndarray, np.ndarray]] = []
    lookalikes, lookalikes_images = LookalikeTally(), 0
    tally, tally_thr = Tally(), Tally()
    gallery = FalsePositiveGallery() if args.fp_gallery else None
    mask_gallery = MaskGallery() if getattr(args, "mask_gallery", None) else None
    if mask_gallery is not None and not args.synthetic:
        raise SystemExit("--mask-gallery needs --synthetic (only synthetic frames have true masks)")
    per_photo: dict[str, Tally] = {}
    for img, gt, gt_masks, depth_fx, spheres, photo in tqdm(
        it, total=total, desc="eval recognition", unit="img"
    ):
        if sizes or zooms:
            kept_images.append((img, gt))
        res = detect_fn(img, gt, gt_masks is not None, depth_fx)
        tally.add(res.boxes_xyxy, res.scores, gt)
        k = res.scores >= thr
        tally_thr.add(
            res.boxes_xyxy[k],
            res.scores[k],
            gt,
            [res.masks[i] for i in np.nonzero(k)[0]] if gt_masks is not None else None,
            gt_masks,
            image_hw=img.shape[:2],
            spheres=spheres,
        )
        if photo is not None:
            per_photo.setdefault(photo, Tally()).add(res.boxes_xyxy[k], res.scores[k], gt)
        if gallery is not None:
            gallery.add(img, res.boxes_xyxy[k], res.scores[k], gt)
        if mask_gallery is not None and gt_masks is not None:
            kept = np.nonzero(k)[0]
            mask_gallery.add(
                img, res.boxes_xyxy[k], res.scores[k], [res.masks[i] for i in kept], gt, gt_masks
            )
        if args.lookalikes:
            from services.offline.lookalikes import paste_hard_negatives

            rng = np.random.default_rng(LOOKALIKE_SEED + lookalikes_images)
            lookalikes_images += 1
            side = (12.0 / model.frame_scale, 120.0 / model.frame_scale)  # frame px of the training's range
            pasted, placed = paste_hard_negatives(img, gt, rng, args.lookalikes, side_px=side)
            r2 = detect_fn(pasted, gt, False, depth_fx)
            lookalikes.add(placed, r2.boxes_xyxy[r2.scores >= thr])
    m = tally_thr.at(thr)
    out = {
        "model": str(path),
        "source": source,
        "score_threshold": thr,
        "iou_match": IOU_MATCH,
        "precision": m["precision"],
        "recall": m["recall"],
        "f1": m["f1"],
        "iou_mask": float(np.mean(tally_thr.mask_ious)) if tally_thr.mask_ious else None,
        "iou_mask_box_ellipse_baseline": float(np.mean(tally_thr.ellipse_ious))
        if tally_thr.ellipse_ious
        else None,
        "mask_points_on_apple": float(np.mean(tally_thr.mask_on_apple)) if tally_thr.mask_on_apple else None,
        "mask_points_on_apple_box_ellipse_baseline": float(np.mean(tally_thr.ellipse_on_apple))
        if tally_thr.ellipse_on_apple
        else None,
        "mask_points_on_apple_tol_m": SURFACE_TOL_M,
        "images": tally.images,
        "instances": tally.n_gt,
        "detections": m["detections"],
        "true_positives": m["tp"],
        "paper_table3": PAPER_TABLE3,
        "breakdown_at_threshold": tally_thr.breakdown(),
    }
    if per_photo:
        out["by_photo"] = by_photo_report({p: _counts(t.at(thr), t.n_gt) for p, t in per_photo.items()})
    out["inference"] = {
        "mode": model.mode,
        "scale_policy": policy.policy,
        "frame_scale": model.frame_scale,
        "tile_px": model.input_size,
        "tile_overlap_px": model.tile_overlap_px,
    }
    if args.sweep:
        out["sweep"] = {f"{t:.3f}": tally.at(float(t)) for t in np.round(np.arange(0.1, 0.91, 0.05), 2)}
    if sizes:
        model.score_threshold = thr
        out["large_frames"] = large_frame_report(model, kept_images, sizes, thr, tally_thr, detect_fn)
    if zooms:
        model.score_threshold = thr
        out["near"] = near_report(
            detect_fn, kept_images, zooms, parse_sizes(args.zoom_canvas, "--zoom-canvas"), thr
        )
    if args.lookalikes:
        out["lookalikes"] = {
            "per_image": args.lookalikes,
            "hit_iou": LOOKALIKE_HIT_IOU,
            **lookalikes.report(),
        }
    if args.negatives:
        model.score_threshold = thr
        out["no_apples"] = negatives_report(model, args.negatives, thr)
    if args.plot:
        plot_sweep(
            tally, thr, args.plot, f"{path.name} on {source}: {tally.images} images, {tally.n_gt} apples"
        )
    if mask_gallery is not None:
        mask_gallery.write(
            args.mask_gallery,
            f"{path.name} on {source}: frame | true mask | model mask (IoU {out['iou_mask']:.3f}) | "
            f"box ellipse ({out['iou_mask_box_ellipse_baseline']:.3f})",
        )
        out["mask_gallery"] = str(args.mask_gallery)
    if gallery is not None:
        gallery.write(args.fp_gallery, f"false positives of {path.name} at threshold {thr:.3f} on {source}")
        out["fp_gallery"] = str(args.fp_gallery)
    print(f"\nDasnet recognition on {source}: {tally.images} images, {tally.n_gt} apples, IoU >= {IOU_MATCH}")
    print(f"{'metric':<22}{'ours':>8}{'paper T3':>10}")
    rows = [
        ("F1", out["f1"], PAPER_TABLE3["f1"]),
        ("recall", out["recall"], PAPER_TABLE3["recall"]),
        ("precision (accuracy)", out["precision"], PAPER_TABLE3["accuracy"]),
        ("IoU_mask", out["iou_mask"], PAPER_TABLE3["iou_mask"]),
    ]
    for name, ours, paper in rows:
        print(f"{name:<22}{'n/a' if ours is None else f'{ours:.3f}':>8}{paper:>10.3f}")
    if out["iou_mask_box_ellipse_baseline"] is not None:
        print(
            f"IoU_mask of the ellipse inscribed in each predicted box (baseline): "
            f"{out['iou_mask_box_ellipse_baseline']:.3f}"
        )
    if "lookalikes" in out:
        la = out["lookalikes"]
        print(
            "look-alikes fired on (pasted, a detection at IoU >= 0.3): "
            + ", ".join(
                f"{k} {v['fired']}/{v['pasted']} ({v['rate']:.3f})"
                for k, v in la.items()
                if isinstance(v, dict)
            )
        )
    if out["mask_points_on_apple"] is not None:
        print(
            f"mask depth pixels within {SURFACE_TOL_M * 1000:.0f} mm of the apple's true sphere: "
            f"{out['mask_points_on_apple']:.3f} (the ellipse in the same box: "
            f"{out['mask_points_on_apple_box_ellipse_baseline']:.3f})"
        )
    if "by_photo" in out and out["by_photo"]["photos"]:
        bp = out["by_photo"]
        lo, hi = bp["f1_interval_90_by_photo"]
        print(
            f"by source photo ({bp['photos']} photos): F1 90 % interval {lo:.3f}-{hi:.3f} (resampling photos), "
            f"median photo {bp['f1_median_of_photos']:.3f}, worst {bp['f1_worst_photo'][0]} "
            f"{bp['f1_worst_photo'][1]:.3f}"
        )
    if args.sweep:
        for t, v in out["sweep"].items():
            print(f"  threshold {t}: P {v['precision']:.3f} R {v['recall']:.3f} F1 {v['f1']:.3f}")
    bd = out["breakdown_at_threshold"]
    print(
        "recall by apple size (sqrt box area, px): "
        + ", ".join(
            f"{k}: {v['recall']:.3f} (n={v['n']})"
            for k, v in bd["recall_by_size_px"].items()
            if v["recall"] is not None
        )
    )
    if "recall_on_border" in bd and bd["recall_on_border"]["recall"] is not None:
        print(
            f"recall on the image border {bd['recall_on_border']['recall']:.3f} (n={bd['recall_on_border']['n']}), "
            f"interior {bd['recall_interior']['recall']:.3f} (n={bd['recall_interior']['n']})"
        )
    fpb = bd["false_positives"]
    print(
        f"false positives {fpb['n']}: near misses IoU 0.3-0.5 {fpb['iou_0.3_0.5_near_miss']}, "
        f"IoU 0.1-0.3 {fpb['iou_0.1_0.3']}, background (IoU < 0.1) {fpb['iou_below_0.1_background']}"
    )
    if "large_frames" in out:
        lf = out["large_frames"]
        bins = list(lf["reference"]["recall_by_size_px"])
        print("recall by apple size, images as they are vs composed into larger frames:")
        print(f"{'frame':<12}" + "".join(f"{b:>11}" for b in bins) + f"{'max |d|':>9}")

        def fmt(v):
            return f"{v['recall']:.3f}" if v["recall"] is not None else "-"

        print(f"{'as is':<12}" + "".join(f"{fmt(lf['reference']['recall_by_size_px'][b]):>11}" for b in bins))
        for key, r in lf.items():
            if key == "reference":
                continue
            print(
                f"{key:<12}"
                + "".join(f"{fmt(r['recall_by_size_px'][b]):>11}" for b in bins)
                + f"{r['max_abs_delta']:>9.3f}"
                + ("  (within 0.03)" if r["within_0.03"] else "  (NOT within 0.03)")
            )
        for key, r in lf.items():
            cb, ci = r.get("recall_on_crop_border"), r.get("recall_interior")
            if cb and ci and cb["recall"] is not None and ci["recall"] is not None:
                print(
                    f"  {key}: apples on their crop's border {cb['recall']:.3f} (n={cb['n']}), "
                    f"interior {ci['recall']:.3f} (n={ci['n']})"
                )
    if "no_apples" in out:
        na = out["no_apples"]
        print(
            f"no-apple frames ({na['folder']}): {na['false_positives']} false positives in {na['frames']} "
            f"frames = {na['false_positives_per_frame']:.2f} per frame (target <= 0.1)"
        )
    if "near" in out:
        print("near apples (images upscaled into larger frames): recall by apple size")
        bins = [f"{lo}-{hi}" for lo, hi in SIZE_BINS_PX]
        print(f"{'zoom':<18}{'P':>7}{'R':>7}{'F1':>7}" + "".join(f"{b:>10}" for b in bins))
        for key, r in out["near"].items():
            cells = "".join(
                f"{r['recall_by_size_px'][b]['recall']:>10.3f}"
                if r["recall_by_size_px"][b]["recall"] is not None
                else f"{'-':>10}"
                for b in bins
            )
            print(f"{key:<18}{r['precision']:>7.3f}{r['recall']:>7.3f}{r['f1']:>7.3f}" + cells)
            print(f"{'  n':<39}" + "".join(f"{r['recall_by_size_px'][b]['n']:>10}" for b in bins))
    if policy.policy != "fixed" and scale_log:
        n_runs = sum(v for k, v in scale_log.items() if not k.startswith("_"))
        out["inference"]["scale_choices"] = {k: v for k, v in scale_log.items() if not k.startswith("_")}
        out["inference"]["mean_first_scale"] = scale_log["_sum_scale"] / max(n_runs, 1)
        print(
            f"scale policy {policy.policy}: {out['inference']['scale_choices']}, mean scale "
            f"{out['inference']['mean_first_scale']:.3f}"
        )
    if args.plot:
        print(f"wrote {args.plot}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2))
        print(f"wrote {args.out}")
    return 0
