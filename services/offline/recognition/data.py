"""The images an evaluation runs on: labelled photos (by split), synthetic orchard frames with true masks, and
the frames composed from them (larger canvases, near-apple zooms, a simulated canopy depth)."""

from __future__ import annotations

import numpy as np

from services.offline.recognition.scoring import Spheres

FX_BY_WIDTH_PX = {640: 615.0, 1280: 920.0, 1920: 1380.0}


def iter_yolo(args, meta):
    # exporters.dasnet.data is numpy + OpenCV only (no torch): safe on the harvester box
    from services.offline.datasets.photos import (
        list_yolo_pairs,
        photo_id,
        read_rgb,
        read_yolo_labels,
        split_photos,
    )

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


def iter_synth(args):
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
