"""Training data for Dasnet: the real AppleBBCH81 crops (boxes only) and cached synthetic frames (true masks),
the paper's augmentations, and the assignment of boxes to the one anchor per FPN level.

Pure numpy + OpenCV (no torch), so it is testable on its own. Images are RGB uint8 (H, W, 3); boxes are
float32 (K, 4) xyxy in pixels of the image they belong to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from exporters.dasnet.config import AugConfig, NetConfig

# re-exported: the readers live with the torch-free offline tools
from services.offline.training_api import (  # noqa: F401
    list_yolo_pairs,
    photo_id,
    read_rgb,
    read_yolo_labels,
    split_by_photo,
)

LETTERBOX_FILL = 114  # grey padding, also what services.recognition.model pads with


@dataclass
class Sample:
    """One training image. ``instance_ids`` (H, W) int32 (0 none, i+1 = box i) only for synthetic frames."""

    image: np.ndarray
    boxes_xyxy: np.ndarray
    instance_ids: np.ndarray | None = None
    name: str = ""
    px_scale: float = 1.0  # camera-frame px per px of ``image`` (> 1 once pre-shrunk for training)


def load_real(pairs: list[tuple[Path, Path]]) -> list[Sample]:
    out = []
    for img_p, lab_p in pairs:
        img = read_rgb(img_p)
        boxes, _ = read_yolo_labels(lab_p, img.shape[1], img.shape[0])
        out.append(Sample(img, boxes, None, img_p.name))
    return out


def load_synth_cache(cache_dir: Path, limit: int) -> list[Sample]:
    """Synthetic frames pre-rendered by ``exporters.dasnet.synth_cache`` (npz: color, instance_ids, boxes)."""
    files = sorted(Path(cache_dir).glob("frame_*.npz"))[:limit]
    out = []
    for f in files:
        z = np.load(f)
        out.append(Sample(z["color"], z["boxes"].astype(np.float32), z["instance_ids"], f.name))
    return out


def ellipse_mask(size: int) -> np.ndarray:
    """(size, size) float32: the ellipse inscribed in the box (the weak mask target of box-only photos)."""
    c = (np.arange(size, dtype=np.float32) + 0.5) / size * 2 - 1
    return ((c[None, :] ** 2 + c[:, None] ** 2) <= 1.0).astype(np.float32)


def augment(
    sample: Sample,
    size: int | tuple[int, int],
    mask_size: int,
    aug: AugConfig | None,
    rng: np.random.Generator,
    base_scale: float | None = None,
    colour: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One random view of ``sample`` as a network image of ``size`` (square side, or (width, height)).

    The paper's augmentations: random crop, scale 0.8-1.2, horizontal flip, rotation +-10 deg, saturation
    and brightness 0.8-1.2 in HSV; plus the optional ones of ``AugConfig`` (log-uniform zoom, red apples
    re-hued to yellow/green, hue jitter, contrast, blur). ``aug=None`` gives the plain letterbox (evaluation
    view). ``base_scale`` (network px per px of ``sample.image``) replaces the letterbox scale
    size / max(H, W): the model's fixed frame scale, so a zoom of 1 keeps apples at the size they have in
    the camera frame times the model's scale.
    Returns image (h, w, 3) uint8, boxes (K, 4) float32 xyxy px, mask targets (K, M, M) float32,
    has_true_mask (K,) bool.
    """
    img = sample.image
    H, W = img.shape[:2]
    Wo, Ho = (size, size) if isinstance(size, int) else size
    base = base_scale if base_scale is not None else min(Wo, Ho) / max(H, W)
    if aug is None:
        s, ang, flip = base, 0.0, False
        tx, ty = 0.0, 0.0
    else:
        if aug.scale_log_uniform:
            s = base * float(np.exp(rng.uniform(np.log(aug.scale_min), np.log(aug.scale_max))))
        else:
            s = base * rng.uniform(aug.scale_min, aug.scale_max)
        ang = rng.uniform(-aug.rotate_deg, aug.rotate_deg)
        flip = rng.random() < aug.hflip_p
        # random crop: place the scaled image anywhere that keeps it overlapping the window well
        span_x, span_y = Wo - W * s, Ho - H * s
        tx = rng.uniform(min(0.0, span_x), max(0.0, span_x))
        ty = rng.uniform(min(0.0, span_y), max(0.0, span_y))
        focus = _size_balanced_focus(sample.boxes_xyxy, aug, rng, base)
        if focus is not None:  # zoom so one apple lands at a drawn size, and put it inside the window
            s, (fx0, fy0), side_n = focus
            # its centre anywhere that keeps at least ~80 % of it in the window (border apples stay common)
            mx, my = min(0.3 * side_n, 0.45 * Wo), min(0.3 * side_n, 0.45 * Ho)
            dx, dy = rng.uniform(mx, Wo - mx), rng.uniform(my, Ho - my)
            tx = ty = None
    # affine: flip (about image centre) -> rotate+scale about image centre -> translate to window
    a = math.radians(ang)
    ca, sa = math.cos(a) * s, math.sin(a) * s
    fx = -1.0 if flip else 1.0
    cx0, cy0 = W / 2, H / 2
    # p' = R*S*(F*(p - c)) + c*s + t
    M = np.array([[ca * fx, -sa, 0.0], [sa * fx, ca, 0.0]], np.float64)
    if aug is not None and tx is None:  # the focused apple's centre goes to (dx, dy)
        M[:, 2] = np.array([dx, dy]) - M[:, :2] @ np.array([fx0, fy0])
    else:
        M[:, 2] = -M[:, :2] @ np.array([cx0, cy0]) + np.array([cx0 * s + tx, cy0 * s + ty])
    out = cv2.warpAffine(
        img,
        M,
        (Wo, Ho),
        flags=cv2.INTER_AREA if s < 0.7 else cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(LETTERBOX_FILL,) * 3,
    )
    if aug is not None and colour:
        out = colour_augment(out, aug, rng)
    min_px = aug.min_box_px if aug else 2.0
    min_vis = aug.min_visible_frac if aug else 0.0
    if sample.instance_ids is not None:
        ids = cv2.warpAffine(
            sample.instance_ids.astype(np.int32).astype(np.float32),
            M,
            (Wo, Ho),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        ).astype(np.int32)
        return _targets_from_instances(
            out, ids, len(sample.boxes_xyxy), sample, M, mask_size, min_px, min_vis
        )
    boxes = sample.boxes_xyxy
    if len(boxes) == 0:
        return (
            out,
            np.zeros((0, 4), np.float32),
            np.zeros((0, mask_size, mask_size), np.float32),
            np.zeros(0, bool),
        )
    # Box of the rotated inscribed ellipse (apples are round): tighter than rotating the box corners.
    c = np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2, np.ones(len(boxes))], 1)
    cn = c @ M.T
    ra, rb = (boxes[:, 2] - boxes[:, 0]) / 2 * s, (boxes[:, 3] - boxes[:, 1]) / 2 * s
    hw = np.sqrt((ra * math.cos(a)) ** 2 + (rb * math.sin(a)) ** 2)
    hh = np.sqrt((ra * math.sin(a)) ** 2 + (rb * math.cos(a)) ** 2)
    full = np.stack([cn[:, 0] - hw, cn[:, 1] - hh, cn[:, 0] + hw, cn[:, 1] + hh], 1)
    clipped = np.stack(
        [full[:, 0].clip(0, Wo), full[:, 1].clip(0, Ho), full[:, 2].clip(0, Wo), full[:, 3].clip(0, Ho)], 1
    )
    area_full = np.maximum((full[:, 2] - full[:, 0]) * (full[:, 3] - full[:, 1]), 1e-6)
    wc, hc = clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]
    keep = (wc >= min_px) & (hc >= min_px) & (wc * hc / area_full >= min_vis)
    k = int(keep.sum())
    masks = np.repeat(ellipse_mask(mask_size)[None], k, 0)
    return out, clipped[keep].astype(np.float32), masks, np.zeros(k, bool)


def _size_balanced_focus(
    boxes: np.ndarray, aug: AugConfig, rng: np.random.Generator, base: float
) -> tuple[float, tuple[float, float], float] | None:
    """The size-balanced sampler: with probability ``aug.size_balanced_p``, one apple of the view and the
    total scale (network px per image px) that brings it to a size drawn log-uniformly in
    ``aug.size_target_px``, the zoom clamped to [scale_min, size_zoom_max]. Returns (scale, apple centre in
    image px, its side in network px) or None."""
    if aug.size_balanced_p <= 0 or len(boxes) == 0 or rng.random() >= aug.size_balanced_p:
        return None
    lo, hi = aug.size_target_px
    target = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    sides = np.sqrt(np.maximum(boxes[:, 2] - boxes[:, 0], 1.0) * np.maximum(boxes[:, 3] - boxes[:, 1], 1.0))
    need = target / (sides * base)
    ok = np.nonzero((need >= aug.scale_min) & (need <= aug.size_zoom_max))[0]
    # an apple that can reach the drawn size within the zoom range, else the one that comes closest
    j = int(rng.choice(ok)) if len(ok) else int(np.argmin(np.abs(np.log(need / np.sqrt(aug.size_zoom_max)))))
    zoom = float(np.clip(need[j], aug.scale_min, aug.size_zoom_max))
    b = boxes[j]
    return base * zoom, (float(b[0] + b[2]) / 2, float(b[1] + b[3]) / 2), float(sides[j] * base * zoom)


def _targets_from_instances(out, ids, n, sample, M, mask_size, min_px, min_vis):
    Ho, Wo = out.shape[:2]
    area_src = np.bincount(sample.instance_ids.ravel(), minlength=n + 1)[1:].astype(np.float64)
    area_src *= abs(np.linalg.det(M[:, :2]))
    boxes, masks = [], []
    for i in range(1, n + 1):
        m = ids == i
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            continue
        x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
        if x1 - x0 < min_px or y1 - y0 < min_px or len(xs) < min_vis * area_src[i - 1]:
            continue
        crop = m[y0:y1, x0:x1].astype(np.float32)
        masks.append(cv2.resize(crop, (mask_size, mask_size), interpolation=cv2.INTER_AREA))
        boxes.append([x0, y0, x1, y1])
    if not boxes:
        return (
            out,
            np.zeros((0, 4), np.float32),
            np.zeros((0, mask_size, mask_size), np.float32),
            np.zeros(0, bool),
        )
    b = np.asarray(boxes, np.float32)
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, Wo)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, Ho)
    return out, b, np.stack(masks).astype(np.float32), np.ones(len(b), bool)


def colour_augment(img: np.ndarray, aug: AugConfig, rng: np.random.Generator) -> np.ndarray:
    """Photometric part of ``augment`` on an RGB uint8 image: red apple pixels re-hued to a yellow/green
    variety (leaves keep their colour), hue jitter, saturation, brightness, contrast, Gaussian blur."""
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).astype(np.float32)
    h = hsv[..., 0]
    if aug.red_to_yellow_green_p > 0 and rng.random() < aug.red_to_yellow_green_p:
        # red = hue near 0/180 with some saturation; keep each pixel's offset (shading, blush streaks)
        rel = (h + 20.0) % 180.0 - 20.0
        red = (rel < 14.0) & (hsv[..., 1] > 60.0)
        target = rng.uniform(*aug.red_target_hue)
        h[red] = (target + 0.6 * rel[red]) % 180.0
        hsv[..., 1][red] *= rng.uniform(0.7, 1.0)
    if aug.hue_jitter > 0:
        hsv[..., 0] = (h + rng.uniform(-aug.hue_jitter, aug.hue_jitter)) % 180.0
    hsv[..., 1] *= rng.uniform(*aug.saturation)
    hsv[..., 2] *= rng.uniform(*aug.brightness)
    out = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
    c = rng.uniform(*aug.contrast)
    if c != 1.0:
        mean = out.reshape(-1, 3).mean(0)
        out = np.clip((out.astype(np.float32) - mean) * c + mean, 0, 255).astype(np.uint8)
    if aug.blur_p > 0 and rng.random() < aug.blur_p:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(*aug.blur_sigma))
    return out


def mosaic(
    samples: list[Sample],
    size: int,
    mask_size: int,
    aug: AugConfig,
    rng: np.random.Generator,
    frame_scale: float | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """2x2 mosaic of four random views (one per sample) around a random centre; every view is an
    ``augment`` of its own quadrant, so boxes and masks are exact (an apple cut by a quadrant edge is cut as
    by a frame border). ``frame_scale``: network px per camera-frame px (None: letterbox each view).
    Same returns as ``augment`` for a (size, size) image."""
    cx = int(rng.uniform(0.3, 0.7) * size)
    cy = int(rng.uniform(0.3, 0.7) * size)
    canvas = np.full((size, size, 3), LETTERBOX_FILL, np.uint8)
    boxes, masks, true_m = [], [], []
    regions = [(0, 0, cx, cy), (cx, 0, size, cy), (0, cy, cx, size), (cx, cy, size, size)]
    for smp, (x0, y0, x1, y1) in zip(samples, regions):
        base = None if frame_scale is None else frame_scale * smp.px_scale
        im, bx, mk, tm = augment(smp, (x1 - x0, y1 - y0), mask_size, aug, rng, base, colour=False)
        canvas[y0:y1, x0:x1] = im
        boxes.append(bx + np.array([x0, y0, x0, y0], np.float32))
        masks.append(mk)
        true_m.append(tm)
    canvas = colour_augment(canvas, aug, rng)
    return canvas, np.concatenate(boxes), np.concatenate(masks), np.concatenate(true_m)


@dataclass
class Assignment:
    """Positives of one batch at one level: batch index, cell (gy, gx), and index into the batch's GT list."""

    b: np.ndarray
    gy: np.ndarray
    gx: np.ndarray
    gt: np.ndarray


def assign(
    boxes_per_image: list[np.ndarray], net: NetConfig, strides: tuple[int, ...], ratio_max: float
) -> list[Assignment]:
    """One anchor per level: a box goes to every level whose anchor is within ``ratio_max`` of its size
    (the best level always), at the cell of its centre plus the two nearest neighbour cells.

    GT indices count over the concatenation of ``boxes_per_image``.
    """
    S = net.input_size
    anchors = net.scaled_anchors_px()
    result = []
    offsets = np.concatenate([np.cumsum([0] + [len(b) for b in boxes_per_image])])
    for lvl, (stride, anchor) in enumerate(zip(strides, anchors)):
        G = S // stride
        bs, gys, gxs, gts = [], [], [], []
        for bi, boxes in enumerate(boxes_per_image):
            if len(boxes) == 0:
                continue
            w = np.maximum(boxes[:, 2] - boxes[:, 0], 1e-3)
            h = np.maximum(boxes[:, 3] - boxes[:, 1], 1e-3)
            side = np.sqrt(w * h)
            r = np.maximum(np.maximum(w / anchor, anchor / w), np.maximum(h / anchor, anchor / h))
            best = np.argmin(np.abs(np.log(side[:, None] / np.asarray(anchors)[None])), 1)
            ok = (r < ratio_max) | (best == lvl)
            cx = (boxes[:, 0] + boxes[:, 2]) / 2 / stride
            cy = (boxes[:, 1] + boxes[:, 3]) / 2 / stride
            for j in np.nonzero(ok)[0]:
                gx, gy = int(min(cx[j], G - 1e-3)), int(min(cy[j], G - 1e-3))
                fx, fy = cx[j] - gx, cy[j] - gy
                cells = [(gy, gx), (gy, gx - 1 if fx < 0.5 else gx + 1), (gy - 1 if fy < 0.5 else gy + 1, gx)]
                for yy, xx in cells:
                    if 0 <= yy < G and 0 <= xx < G:
                        bs.append(bi)
                        gys.append(yy)
                        gxs.append(xx)
                        gts.append(offsets[bi] + j)
        result.append(
            Assignment(
                np.asarray(bs, np.int64),
                np.asarray(gys, np.int64),
                np.asarray(gxs, np.int64),
                np.asarray(gts, np.int64),
            )
        )
    return result
