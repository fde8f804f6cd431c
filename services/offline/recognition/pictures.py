"""Pictures of an evaluation: the threshold sweep plot, the false-positive and mask galleries."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.offline.recognition.scoring import Tally, box_ellipse, box_iou, match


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
