"""Dasnet's pre- and post-processing around the ONNX graph: the frame to network pixels (``letterbox``,
``resize_to_scale``), and the graph's decoded candidates back to the frame (score threshold, ``nms``, mask
pasting at full resolution: ``postprocess``). The service, ``pomona infer``, the evaluation and the
exporters' parity checks all use these, so what is evaluated is what is served.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

LETTERBOX_FILL = 114


@dataclass
class BoxMask:
    """One detection's instance mask over its box: ``mask`` (h, w) bool, ``mask[r, c]`` is frame pixel
    (x0 + c, y0 + r). The box is the detection's box clipped to the frame and rounded outwards to whole
    pixels; no pixel of the mask lies outside it, so nothing full-frame is allocated per detection."""

    y0: int
    x0: int
    mask: np.ndarray

    @property
    def height(self) -> int:
        return int(self.mask.shape[0])

    @property
    def width(self) -> int:
        return int(self.mask.shape[1])

    @classmethod
    def empty(cls) -> BoxMask:
        return cls(0, 0, np.zeros((0, 0), bool))

    @classmethod
    def from_full(cls, mask: np.ndarray) -> BoxMask:
        """(H, W) bool full-image mask -> its crop to the mask's extent (empty mask -> 0x0 at (0, 0))."""
        ys, xs = np.nonzero(mask)
        if ys.size == 0:
            return cls.empty()
        y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
        return cls(y0, x0, np.ascontiguousarray(mask[y0:y1, x0:x1], dtype=bool))

    def to_full(self, height: int, width: int) -> np.ndarray:
        """The (height, width) bool full-image mask; pixels outside the image are cut off."""
        full = np.zeros((height, width), bool)
        y1, x1 = min(self.y0 + self.height, height), min(self.x0 + self.width, width)
        if y1 > self.y0 and x1 > self.x0:
            full[self.y0 : y1, self.x0 : x1] = self.mask[: y1 - self.y0, : x1 - self.x0]
        return full


@dataclass
class RecognitionResult:
    """Detections in the pixel frame of the image given to ``detect``.

    boxes_xyxy (K, 4) float32 px (x0, y0, x1, y1); scores (K,) float32 in [0, 1]; class_ids (K,) int32
    (0 = apple); masks: K ``BoxMask`` (each detection's mask over its box, in the same pixels), or an empty
    list when detected without masks. Sorted by descending score.
    """

    boxes_xyxy: np.ndarray
    scores: np.ndarray
    class_ids: np.ndarray
    masks: list[BoxMask]

    def __len__(self) -> int:
        return len(self.scores)


def letterbox(color_rgb: np.ndarray, size: int) -> tuple[np.ndarray, float]:
    """(H, W, 3) uint8 -> ((size, size, 3) uint8, scale): resized by scale = size / max(H, W), placed at the
    top-left corner, the rest filled with grey 114. Network px = image px * scale."""
    if color_rgb.ndim != 3 or color_rgb.shape[2] != 3 or color_rgb.dtype != np.uint8:
        raise ValueError(f"color image must be (H, W, 3) uint8 RGB, got {color_rgb.shape} {color_rgb.dtype}")
    H, W = color_rgb.shape[:2]
    scale = size / max(H, W)
    w, h = max(1, round(W * scale)), max(1, round(H * scale))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    out = np.full((size, size, 3), LETTERBOX_FILL, np.uint8)
    out[:h, :w] = cv2.resize(color_rgb, (w, h), interpolation=interp) if (w, h) != (W, H) else color_rgb
    return out, scale


def resize_to_scale(color_rgb: np.ndarray, scale: float, multiple: int = 32) -> tuple[np.ndarray, float]:
    """(H, W, 3) uint8 -> (h', w', 3) uint8 resized by ``scale`` and padded (grey 114, bottom/right) to a
    multiple of ``multiple`` px, and the scale (network px = image px * scale)."""
    if color_rgb.ndim != 3 or color_rgb.shape[2] != 3 or color_rgb.dtype != np.uint8:
        raise ValueError(f"color image must be (H, W, 3) uint8 RGB, got {color_rgb.shape} {color_rgb.dtype}")
    H, W = color_rgb.shape[:2]
    w, h = max(1, round(W * scale)), max(1, round(H * scale))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    hp, wp = -(-h // multiple) * multiple, -(-w // multiple) * multiple
    out = np.full((hp, wp, 3), LETTERBOX_FILL, np.uint8)
    out[:h, :w] = cv2.resize(color_rgb, (w, h), interpolation=interp) if (w, h) != (W, H) else color_rgb
    return out, scale


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS (OpenCV's ``cv2.dnn.NMSBoxes``); boxes (N, 4) xyxy, scores (N,) -> kept indices (int64)
    by descending score. A box goes when its IoU with a kept, higher-scoring box is above the threshold."""
    if len(scores) == 0:
        return np.zeros(0, np.int64)
    b = np.asarray(boxes, np.float64)
    xywh = np.column_stack(
        [b[:, 0], b[:, 1], np.maximum(b[:, 2] - b[:, 0], 0), np.maximum(b[:, 3] - b[:, 1], 0)]
    )
    s = np.asarray(scores, np.float64)
    s = s + max(0.0, 1e-6 - float(s.min()))  # OpenCV keeps scores above a threshold >= 0: all positive
    keep = cv2.dnn.NMSBoxes(xywh.tolist(), s.tolist(), 0.0, float(iou_threshold))
    return np.asarray(keep, np.int64).reshape(-1)


def mask_region(box_xyxy: np.ndarray, height: int, width: int) -> tuple[int, int, int, int]:
    """The whole pixels (x0, y0, x1, y1) a box touches, clipped to the (height, width) image."""
    x0 = min(int(np.floor(max(box_xyxy[0], 0))), width)
    y0 = min(int(np.floor(max(box_xyxy[1], 0))), height)
    x1, y1 = int(np.ceil(min(box_xyxy[2], width))), int(np.ceil(min(box_xyxy[3], height)))
    return x0, y0, max(x1, x0), max(y1, y0)


def paste_mask(logits_mm: np.ndarray, box_xyxy: np.ndarray, height: int, width: int) -> BoxMask:
    """M x M mask logits over the box -> the mask (sigmoid > 0.5) at full resolution over the pixels of the
    box inside the (height, width) image."""
    x0, y0, x1, y1 = mask_region(box_xyxy, height, width)
    if x1 <= x0 or y1 <= y0:
        return BoxMask(y0, x0, np.zeros((y1 - y0, x1 - x0), bool))
    bw, bh = box_xyxy[2] - box_xyxy[0], box_xyxy[3] - box_xyxy[1]
    M = logits_mm.shape[0]
    # sample the grid at the pixel centres of the integer region (the grid spans the float box)
    u = ((np.arange(x0, x1) + 0.5 - box_xyxy[0]) / max(bw, 1e-6)) * M - 0.5
    v = ((np.arange(y0, y1) + 0.5 - box_xyxy[1]) / max(bh, 1e-6)) * M - 0.5
    mx, my = np.meshgrid(u.astype(np.float32), v.astype(np.float32))
    vals = cv2.remap(logits_mm.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return BoxMask(y0, x0, vals > 0.0)


def grid_logits_from_protos(
    boxes_xyxy: np.ndarray, coeffs: np.ndarray, protos: np.ndarray, stride: int, grid: int
) -> np.ndarray:
    """Prototype masks (net.mask_head = "protos") -> the M x M grid logits ``postprocess`` pastes.

    boxes_xyxy (n, 4) float32 network px; coeffs (n, K) float32; protos (K, Hp, Wp) float32, cell j's centre
    at network px (j + 0.5) * stride. Bilinear, clamped at the border, at the centres of an M x M grid over
    each box (what training samples: exporters.dasnet.model.proto_grid_logits). -> (n, M*M) float32."""
    n = len(boxes_xyxy)
    K, Hp, Wp = protos.shape
    if n == 0:
        return np.zeros((0, grid * grid), np.float32)
    t = (np.arange(grid, dtype=np.float32) + 0.5) / grid
    b = boxes_xyxy.astype(np.float32)
    px = (b[:, 0:1] + t[None] * (b[:, 2:3] - b[:, 0:1])) / stride - 0.5  # (n, M) prototype cells
    py = (b[:, 1:2] + t[None] * (b[:, 3:4] - b[:, 1:2])) / stride - 0.5
    px, py = np.clip(px, 0, Wp - 1), np.clip(py, 0, Hp - 1)
    x0, y0 = np.floor(px).astype(np.int64), np.floor(py).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, Wp - 1), np.minimum(y0 + 1, Hp - 1)
    wx, wy = (px - x0)[:, None, :], (py - y0)[:, :, None]  # (n, 1, M), (n, M, 1)
    # per box the K prototypes combined first: (n, Hp*Wp) would be large, so gather the 4 corners instead
    flat = protos.reshape(K, Hp * Wp)

    def corner(yy, xx):  # (n, M, M, K) . coeffs -> (n, M, M)
        idx = yy[:, :, None] * Wp + xx[:, None, :]
        return np.einsum("kn...,nk->n...", flat[:, idx], coeffs.astype(np.float32))

    top = corner(y0, x0) * (1 - wx) + corner(y0, x1) * wx
    bottom = corner(y1, x0) * (1 - wx) + corner(y1, x1) * wx
    return (top * (1 - wy) + bottom * wy).reshape(n, grid * grid).astype(np.float32)


def postprocess(
    boxes: np.ndarray,
    scores: np.ndarray,
    class_ids: np.ndarray,
    mask_logits: np.ndarray,
    scale: float,
    image_hw: tuple[int, int],
    score_threshold: float,
    nms_iou: float,
    max_detections: int,
    with_masks: bool = True,
) -> RecognitionResult:
    """Decoded candidates (network px, N rows) -> detections in the input image.

    boxes (N, 4) float32 network px; scores (N,); class_ids (N,); mask_logits (N, M*M); ``scale`` from
    ``letterbox``; image_hw = (H, W) of the input image.
    """
    H, W = image_hw
    sel = np.nonzero(scores >= score_threshold)[0]
    if len(sel) > 1000:  # bound NMS cost on pathological frames
        sel = sel[np.argsort(-scores[sel])[:1000]]
    b = boxes[sel].astype(np.float32) / scale
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, W)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, H)
    s = scores[sel].astype(np.float32)
    keep = nms(b, s, nms_iou)[:max_detections] if len(sel) else np.zeros(0, np.int64)
    b, s = b[keep], s[keep]
    c = class_ids[sel][keep].astype(np.int32)
    M = round(float(np.sqrt(mask_logits.shape[1]))) if mask_logits.ndim == 2 else 0
    if with_masks:
        # the mask grid spans the unclipped box
        raw = boxes[sel][keep].astype(np.float32) / scale
        logits = mask_logits[sel][keep].reshape(-1, M, M)
        masks = [paste_mask(lg, bx, H, W) for lg, bx in zip(logits, raw)]
    else:
        masks = []
    return RecognitionResult(b.reshape(-1, 4), s, c, masks)
