"""Synthetic look-alikes pasted onto views as background (issue #19): white plant tags, posts, yellow-green
balls (a tennis ball in the tree) and yellow leaves, the things the shipped model takes for apples. They carry
no box: in training (exporters.dasnet.train) every detection on them is a false positive the loss punishes;
``eval recognition --lookalikes N`` counts how often a model fires on them, by kind.

Pure numpy + OpenCV. A look-alike is placed where it covers at most ``max_cover`` of any labelled apple's
box, so the labels stay true.
"""

from __future__ import annotations

import cv2
import numpy as np

KINDS = ("tag", "post", "ball", "leaf")


def _shade(h: int, w: int, rng: np.random.Generator, strength: float) -> np.ndarray:
    """(h, w) float32 lighting ramp around 1 (light from a random side)."""
    ang = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u = ((xx - w / 2) * np.cos(ang) + (yy - h / 2) * np.sin(ang)) / max(h, w, 1)
    return 1.0 + strength * u * 2


def _draw(kind: str, side: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One look-alike as (rgb (h, w, 3) float32 0..255, alpha (h, w) float32 0..1); ``side`` in px."""
    s = max(round(side), 6)
    if kind == "ball":
        d = s
        rgb = np.zeros((d, d, 3), np.float32)
        alpha = np.zeros((d, d), np.float32)
        cv2.circle(alpha, (d // 2, d // 2), d // 2 - 1, 1.0, -1, cv2.LINE_AA)
        hsv = np.array([[[rng.uniform(28, 40), rng.uniform(120, 220), rng.uniform(170, 250)]]], np.uint8)
        base = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)
        yy, xx = np.mgrid[0:d, 0:d].astype(np.float32)
        hx, hy = rng.uniform(0.25, 0.45) * d, rng.uniform(0.25, 0.45) * d  # highlight
        r = np.sqrt((xx - hx) ** 2 + (yy - hy) ** 2) / d
        light = np.clip(1.25 - 1.1 * r, 0.35, 1.25)[..., None]
        rgb[:] = base * light + rng.normal(0, 8, (d, d, 1)).astype(np.float32)  # felt
        # the seam of a tennis ball
        if rng.random() < 0.7:
            seam = np.zeros((d, d), np.float32)
            cv2.ellipse(seam, (d // 2, int(d * 0.1)), (d // 2, d // 3), 0, 0, 180, 1.0, max(1, d // 18))
            rgb = rgb * (1 - 0.6 * seam[..., None]) + 235 * 0.6 * seam[..., None]
        return rgb, alpha
    if kind == "tag":
        w, h = s, max(int(s * rng.uniform(0.35, 0.8)), 4)
        rgb = np.full((h, w, 3), rng.uniform(200, 250), np.float32)
        rgb *= np.array([1.0, rng.uniform(0.97, 1.0), rng.uniform(0.9, 1.0)], np.float32)
        for _ in range(int(rng.integers(0, 3))):  # writing
            y = int(rng.uniform(0.25, 0.75) * h)
            cv2.line(
                rgb, (int(0.15 * w), y), (int(rng.uniform(0.4, 0.85) * w), y), (40, 40, 40), max(1, h // 10)
            )
        rgb *= _shade(h, w, rng, 0.15)[..., None]
        alpha = np.ones((h, w), np.float32)
        return rgb, alpha
    if kind == "post":
        w = max(int(s * rng.uniform(0.15, 0.4)), 3)
        h = int(s * rng.uniform(2.0, 5.0))
        grey = rng.uniform(90, 200)
        tint = np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.75, 1.0)], np.float32)  # concrete / wood
        rgb = np.full((h, w, 3), grey, np.float32) * tint
        xx = np.linspace(-1, 1, w, dtype=np.float32)[None, :, None]
        rgb *= 1.15 - 0.35 * xx**2  # a round post: lit in the middle
        rgb += rng.normal(0, 6, (h, w, 1)).astype(np.float32)
        return rgb, np.ones((h, w), np.float32)
    # leaf: a yellow, pointed ellipse with a midrib
    w, h = s, max(int(s * rng.uniform(0.35, 0.55)), 4)
    alpha = np.zeros((h, w), np.float32)
    pts = np.array(
        [
            [0, h // 2],
            [w // 3, 0],
            [2 * w // 3, h // 6],
            [w - 1, h // 2],
            [2 * w // 3, 5 * h // 6],
            [w // 3, h - 1],
        ],
        np.int32,
    )
    cv2.fillPoly(alpha, [pts], 1.0, cv2.LINE_AA)
    hsv = np.array([[[rng.uniform(20, 32), rng.uniform(120, 230), rng.uniform(150, 240)]]], np.uint8)
    base = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)
    rgb = np.empty((h, w, 3), np.float32)
    rgb[:] = base
    rgb *= _shade(h, w, rng, 0.2)[..., None]
    cv2.line(rgb, (0, h // 2), (w - 1, h // 2), tuple(float(v) for v in base * 0.75), max(1, h // 12))
    ang = rng.uniform(0, 180)
    M = cv2.getRotationMatrix2D((w / 2, h / 2), ang, 1.0)
    n = int(np.ceil(np.hypot(w, h)))
    M[:, 2] += (n - w) / 2, (n - h) / 2
    rgb = cv2.warpAffine(rgb, M, (n, n), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpAffine(alpha, M, (n, n), flags=cv2.INTER_LINEAR)
    return rgb, alpha


def paste_hard_negatives(
    img: np.ndarray,
    boxes_xyxy: np.ndarray,
    rng: np.random.Generator,
    count: int,
    side_px: tuple[float, float] = (12.0, 120.0),
    max_cover: float = 0.15,
    kinds: tuple[str, ...] = KINDS,
    tries: int = 10,
) -> tuple[np.ndarray, list[tuple[str, tuple[int, int, int, int]]]]:
    """Paste up to ``count`` look-alikes onto a copy of ``img`` (RGB uint8) away from ``boxes_xyxy``.

    Sizes are log-uniform in ``side_px`` (network px: the same range as the apples). Returns the image and
    the (kind, (x0, y0, x1, y1)) of what was pasted (clipped to the image)."""
    out = img.astype(np.float32)
    H, W = img.shape[:2]
    placed: list[tuple[str, tuple[int, int, int, int]]] = []
    areas = np.maximum((boxes_xyxy[:, 2] - boxes_xyxy[:, 0]) * (boxes_xyxy[:, 3] - boxes_xyxy[:, 1]), 1e-6)
    for _ in range(count):
        kind = kinds[int(rng.integers(len(kinds)))]
        side = float(np.exp(rng.uniform(np.log(side_px[0]), np.log(side_px[1]))))
        rgb, alpha = _draw(kind, side, rng)
        h, w = alpha.shape
        for _t in range(tries):
            x0 = int(rng.integers(-w // 3, max(W - 2 * w // 3, 1)))
            y0 = int(rng.integers(-h // 3, max(H - 2 * h // 3, 1)))
            bx = (max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H))
            if bx[2] - bx[0] < 3 or bx[3] - bx[1] < 3:
                continue
            if len(boxes_xyxy):
                iw = np.clip(
                    np.minimum(bx[2], boxes_xyxy[:, 2]) - np.maximum(bx[0], boxes_xyxy[:, 0]), 0, None
                )
                ih = np.clip(
                    np.minimum(bx[3], boxes_xyxy[:, 3]) - np.maximum(bx[1], boxes_xyxy[:, 1]), 0, None
                )
                if np.any(iw * ih / areas > max_cover):
                    continue
            sx0, sy0 = bx[0] - x0, bx[1] - y0
            sub_a = alpha[sy0 : sy0 + bx[3] - bx[1], sx0 : sx0 + bx[2] - bx[0], None]
            sub_c = rgb[sy0 : sy0 + bx[3] - bx[1], sx0 : sx0 + bx[2] - bx[0]]
            region = out[bx[1] : bx[3], bx[0] : bx[2]]
            region[:] = region * (1 - sub_a) + sub_c * sub_a
            placed.append((kind, bx))
            break
    return np.clip(out, 0, 255).astype(np.uint8), placed
