"""Dasnet runtime on onnxruntime: load the shipped model and THE pre/post-processing used by the service,
``pomona infer`` and ``pomona eval recognition`` alike (what is evaluated is what is served).

The ONNX graph takes a uint8 RGB image (1, h, w, 3) (fixed S x S, or any size for dynamic-shape exports)
and returns decoded candidates (boxes in network pixels, scores, class ids, SPRNet mask logits). The frame
is resized by the scale the model was trained at (``frame_scale_from_metadata``) and run whole or in
overlapping tiles (``DasnetModel``); ``postprocess`` / ``merge_tiles`` do the rest: score threshold, NMS,
mapping back to the frame and mask pasting at full resolution.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.recognition.config import SCALE_POLICIES, ScalePolicy  # noqa: F401 (re-exported)
from services.runtime.onnx_meta import ModelMetadataError, read_metadata, require
from services.runtime.onnx_session import create_session
from services.runtime.paths import models_dir

LETTERBOX_FILL = 114
FORMAT_VERSION = 1
REQUIRED_FIELDS = ("input_size", "classes", "mask_size", "score_threshold", "nms_iou", "max_detections")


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
    """Greedy NMS; boxes (N, 4) xyxy, scores (N,) -> kept indices (int64) by descending score."""
    order = np.argsort(-scores, kind="stable")
    areas = np.maximum(boxes[:, 2] - boxes[:, 0], 0) * np.maximum(boxes[:, 3] - boxes[:, 1], 0)
    keep = []
    while len(order):
        i = order[0]
        keep.append(i)
        rest = order[1:]
        ix0 = np.maximum(boxes[i, 0], boxes[rest, 0])
        iy0 = np.maximum(boxes[i, 1], boxes[rest, 1])
        ix1 = np.minimum(boxes[i, 2], boxes[rest, 2])
        iy1 = np.minimum(boxes[i, 3], boxes[rest, 3])
        inter = np.maximum(ix1 - ix0, 0) * np.maximum(iy1 - iy0, 0)
        iou = inter / np.maximum(areas[i] + areas[rest] - inter, 1e-9)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, np.int64)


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


@dataclass
class ScaleChoice:
    """What ``choose_scales`` picked: the scales run, why, and the canopy depth it used (None without)."""

    scales: tuple[float, ...]
    reason: str  # "fixed", "depth", "multi", or "multi (no depth: ...)"
    canopy_depth_m: float | None = None
    expected_apple_px: float | None = None  # frame px of the reference apple at that depth


def canopy_depth_m(
    depth: np.ndarray, depth_scale_m: float, min_m: float, max_m: float, min_valid_fraction: float
) -> float | None:
    """Median of the valid depth readings (metres, within [min_m, max_m]); None when fewer than
    ``min_valid_fraction`` of the pixels have one."""
    if depth is None or depth.size == 0:
        return None
    z = depth[::4, ::4].astype(np.float32) * np.float32(depth_scale_m)  # a 1/16 sample is plenty for a median
    valid = z[(z >= min_m) & (z <= max_m)]
    if valid.size < min_valid_fraction * z.size or valid.size == 0:
        return None
    return float(np.median(valid))


def depth_guided_scale(z_m: float, fx_px: float, policy: ScalePolicy) -> tuple[float, float]:
    """(network px per frame px, expected frame px of the reference apple) for a canopy at ``z_m``."""
    apple_px = fx_px * policy.apple_diameter_m / z_m
    return float(np.clip(policy.target_net_px / apple_px, policy.scale_min, policy.scale_max)), apple_px


def choose_scales(
    policy: ScalePolicy,
    frame_scale: float,
    image_hw: tuple[int, int],
    depth: np.ndarray | None,
    depth_scale_m: float,
    fx_px: float | None,
) -> ScaleChoice:
    if policy.policy == "fixed":
        return ScaleChoice((frame_scale,), "fixed")
    multi = tuple(frame_scale * r for r in policy.multi_scales)
    if policy.policy == "multi":
        return ScaleChoice(multi, "multi")
    if depth is None or fx_px is None or fx_px <= 0:
        return ScaleChoice(multi, "multi (no depth or intrinsics)")
    if depth.shape[:2] != tuple(image_hw):
        return ScaleChoice(multi, f"multi (depth {depth.shape[:2]} is not the colour's {tuple(image_hw)})")
    z = canopy_depth_m(
        depth, depth_scale_m, policy.depth_min_m, policy.depth_max_m, policy.min_valid_fraction
    )
    if z is None:
        return ScaleChoice(multi, "multi (too little valid depth)")
    s, apple_px = depth_guided_scale(z, fx_px, policy)
    if not policy.above_trained_scale:
        s = min(s, frame_scale)
    return ScaleChoice((s,), "depth", z, apple_px)


def _drop_parts(top, lower: list, min_score: float, ioa_min: float = 0.7, area_ratio: float = 2.0):
    """Candidates of the largest scale that are a part of a near apple found whole at a lower scale (at
    least ``ioa_min`` of the box inside a box ``area_ratio`` times larger, scored >= ``min_score``): the
    full scale sees a near apple's lit top or one half as an apple of its own."""
    b, sc, c, ml = top
    big = [p[0][p[1] >= min_score] for p in lower]
    big = np.concatenate(big) if big else np.zeros((0, 4), np.float32)
    if len(b) == 0 or len(big) == 0:
        return top
    ix0 = np.maximum(b[:, None, 0], big[None, :, 0])
    iy0 = np.maximum(b[:, None, 1], big[None, :, 1])
    ix1 = np.minimum(b[:, None, 2], big[None, :, 2])
    iy1 = np.minimum(b[:, None, 3], big[None, :, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    area = np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1e-9)
    area_big = (big[:, 2] - big[:, 0]) * (big[:, 3] - big[:, 1])
    part = ((inter / area[:, None] >= ioa_min) & (area_big[None, :] >= area_ratio * area[:, None])).any(1)
    k = ~part
    return b[k], sc[k], c[k], ml[k]


def frame_scale_from_metadata(meta: dict[str, object]) -> float:
    """Network px per camera-frame px the model was trained at: ``image_scale`` in the metadata, or for
    the first (letterbox) models, which were trained on 640-px crops letterboxed to ``input_size``:
    input_size / anchor_ref_px (320 / 640 = 0.5)."""
    if float(meta.get("image_scale", 0) or 0) > 0:
        return float(meta["image_scale"])
    cfg = meta.get("config") or {}
    ref = float(((cfg.get("net") or {}) if isinstance(cfg, dict) else {}).get("anchor_ref_px", 640.0))
    return int(meta["input_size"]) / ref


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


INFERENCE_MODES = ("auto", "native", "tiles")
# The service's default: the int8 file, within 0.01 F1 of fp32 on the validation photos and faster
# (models/dasnet.md). models/dasnet.onnx (fp32) stays beside it.
DEFAULT_MODEL_NAME = "dasnet_int8.onnx"


def default_model_path() -> Path:
    return models_dir() / DEFAULT_MODEL_NAME


class DasnetModel:
    """Dasnet on onnxruntime (CPU). Build with ``DasnetModel.load``; call ``detect`` per colour frame.

    Any frame size: the frame is resized by the scale the model was trained at (``frame_scale``, network px
    per frame px) and then either run whole ("native", models exported with dynamic height/width) or cut
    into overlapping ``input_size`` tiles whose candidates go through one NMS with cut boxes merged
    ("tiles", any model). "auto" picks native when the model allows it. An apple of a given pixel size thus
    looks the same to the network at 640x480, 1280x720 or 1920x1080.
    """

    def __init__(
        self,
        session,
        metadata: dict[str, object],
        path: Path,
        score_threshold: float | None,
        inference: str = "auto",
        tile_overlap_px: int = 96,
    ):
        self.session = session
        self.metadata = metadata
        self.path = path
        self.input_size = int(metadata["input_size"])
        self.score_threshold = float(
            metadata["score_threshold"] if score_threshold is None else score_threshold
        )
        self.nms_iou = float(metadata["nms_iou"])
        self.max_detections = int(metadata["max_detections"])
        self.classes = list(metadata["classes"])
        self.frame_scale = frame_scale_from_metadata(metadata)
        # prototype masks: raw() turns the coefficients of the candidates it keeps into M x M grid logits
        self.proto_stride = (
            int(metadata.get("mask_proto_stride", 0)) if metadata.get("mask_head") == "protos" else 0
        )
        self.mask_size = int(metadata["mask_size"])
        inp = session.get_inputs()[0]
        self._input_name = inp.name
        self.dynamic = not all(isinstance(d, int) for d in inp.shape[1:3])
        if inference not in INFERENCE_MODES:
            raise ValueError(f"inference mode {inference!r}: expected one of {INFERENCE_MODES}")
        if inference == "native" and not self.dynamic:
            raise ModelMetadataError(f"{path}: fixed input {inp.shape}: 'native' needs a dynamic-shape model")
        self.mode = ("native" if self.dynamic else "tiles") if inference == "auto" else inference
        if not 0 <= tile_overlap_px < self.input_size:
            raise ValueError(
                f"tile_overlap_px={tile_overlap_px}: must be in [0, input_size={self.input_size})"
            )
        self.tile_overlap_px = int(tile_overlap_px)

    @classmethod
    def load(
        cls,
        path: Path | None = None,
        intra_op_threads: int = 2,
        score_threshold: float | None = None,
        inference: str = "auto",
        tile_overlap_px: int = 96,
        allow_spinning: bool = False,
    ) -> DasnetModel:
        """Open an exported Dasnet (default ``default_model_path()``: the shipped int8 file).

        Raises ModelMetadataError when the file or its metadata is wrong.
        """
        path = Path(path) if path is not None else default_model_path()
        meta = read_metadata(path)
        require(meta, path, model="dasnet", format_version=FORMAT_VERSION)
        for f in REQUIRED_FIELDS:
            if f not in meta:
                raise ModelMetadataError(f"{path}: metadata field '{f}' is missing")
        sess = create_session(path, intra_op_threads=intra_op_threads, allow_spinning=allow_spinning)
        shape = sess.get_inputs()[0].shape
        S = int(meta["input_size"])
        fixed = [d for d in shape[1:3] if isinstance(d, int)]
        if len(shape) != 4 or shape[3] != 3 or any(d != S for d in fixed):
            raise ModelMetadataError(f"{path}: input shape {shape} does not match metadata input_size {S}")
        return cls(sess, meta, path, score_threshold, inference, tile_overlap_px)

    def plan(self, image_hw: tuple[int, int], scale: float | None = None) -> list[tuple[int, int, int, int]]:
        """Windows the frame is run in, (x0, y0, x1, y1) in network px of the frame resized by ``scale``
        (default: the model's frame scale)."""
        H, W = image_hw
        scale = self.frame_scale if scale is None else scale
        h, w = max(1, round(H * scale)), max(1, round(W * scale))
        if self.mode == "native":
            return [(0, 0, w, h)]
        S, ov = self.input_size, self.tile_overlap_px
        return [(x, y, x + S, y + S) for y in tile_origins(h, S, ov) for x in tile_origins(w, S, ov)]

    def raw(self, color_rgb: np.ndarray, scale: float | None = None) -> tuple[list[np.ndarray], float]:
        """Resize by ``scale`` (default the model's frame scale) + graph (native mode, or one tile):
        ([boxes, scores, class_ids, mask_logits], scale); boxes in network px of the resized frame. A model
        with prototype masks gives only the candidates at or above the score threshold, with their grid
        logits."""
        scale = self.frame_scale if scale is None else scale
        if self.mode == "native":
            img, scale = resize_to_scale(color_rgb, scale)
        else:
            img, scale = resize_to_scale(color_rgb, scale)
            S = self.input_size
            pad = np.full((S, S, 3), LETTERBOX_FILL, np.uint8)
            pad[: min(S, img.shape[0]), : min(S, img.shape[1])] = img[:S, :S]
            img = pad
        outs = self.session.run(None, {self._input_name: img[None]})
        if self.proto_stride:
            boxes, scores, class_ids, coeffs, protos = outs
            keep = np.nonzero(scores >= self.score_threshold)[0]  # postprocess sees no others
            grid = grid_logits_from_protos(
                boxes[keep], coeffs[keep], protos, self.proto_stride, self.mask_size
            )
            outs = [boxes[keep], scores[keep], class_ids[keep], grid]
        return outs, scale

    def detect(
        self, color_rgb: np.ndarray, with_masks: bool = True, scale: float | None = None
    ) -> RecognitionResult:
        """color (H, W, 3) uint8 RGB, any size -> RecognitionResult in that image's pixels. ``scale``:
        network px per frame px to run at (default the model's frame scale; see ``detect_scaled``)."""
        H, W = color_rgb.shape[:2]
        windows = self.plan((H, W), scale)
        if len(windows) == 1:
            outs, scale = self.raw(color_rgb, scale)
            return postprocess(
                *outs,
                scale=scale,
                image_hw=(H, W),
                score_threshold=self.score_threshold,
                nms_iou=self.nms_iou,
                max_detections=self.max_detections,
                with_masks=with_masks,
            )
        return self._detect_tiles(color_rgb, windows, with_masks, scale)

    def detect_scaled(
        self,
        color_rgb: np.ndarray,
        policy: ScalePolicy,
        depth: np.ndarray | None = None,
        depth_scale_m: float = 0.001,
        fx_px: float | None = None,
        with_masks: bool = True,
    ) -> tuple[RecognitionResult, ScaleChoice]:
        """``detect`` at the scale ``policy`` picks (see ``choose_scales``): one scale, or two merged by
        one NMS. Returns the result and what was chosen."""
        choice = choose_scales(policy, self.frame_scale, color_rgb.shape[:2], depth, depth_scale_m, fx_px)
        if len(choice.scales) == 1:
            return self.detect(color_rgb, with_masks, choice.scales[0]), choice
        return self._detect_multi(color_rgb, choice.scales, policy.multi_min_net_px, with_masks), choice

    def _detect_multi(
        self, color_rgb: np.ndarray, scales: tuple[float, ...], min_net_px: float, with_masks: bool
    ) -> RecognitionResult:
        """Several scales, one NMS: every scale's candidates mapped to frame px and pooled. A candidate of
        a lower scale smaller than ``min_net_px`` network px is left to the larger scales (it is too small
        there to be reliable)."""
        H, W = color_rgb.shape[:2]
        top = max(scales)
        if self.mode != "native" or len(self.plan((H, W), top)) != 1:
            # tiles: each scale merged on its own, then one NMS over the pooled detections
            parts = [self.detect(color_rgb, with_masks, s) for s in scales]
            keep_parts = []
            for s, r in zip(scales, parts):
                side = np.sqrt(
                    np.maximum(r.boxes_xyxy[:, 2] - r.boxes_xyxy[:, 0], 0)
                    * np.maximum(r.boxes_xyxy[:, 3] - r.boxes_xyxy[:, 1], 0)
                )
                keep_parts.append(np.nonzero((s >= top) | (side * s >= min_net_px))[0])
            b = np.concatenate([r.boxes_xyxy[k] for r, k in zip(parts, keep_parts)])
            sc = np.concatenate([r.scores[k] for r, k in zip(parts, keep_parts)])
            c = np.concatenate([r.class_ids[k] for r, k in zip(parts, keep_parts)])
            ms = [r.masks[i] for r, k in zip(parts, keep_parts) for i in k] if with_masks else []
            keep = nms(b, sc, self.nms_iou)[: self.max_detections] if len(sc) else np.zeros(0, np.int64)
            return RecognitionResult(b[keep], sc[keep], c[keep], [ms[i] for i in keep] if with_masks else [])
        pool = []
        for s in scales:
            (b, sc, c, ml), s_used = self.raw(color_rgb, s)
            sel = np.nonzero(sc >= self.score_threshold)[0]
            bb = b[sel].astype(np.float32)
            if s < top:
                side = np.sqrt(np.maximum(bb[:, 2] - bb[:, 0], 0) * np.maximum(bb[:, 3] - bb[:, 1], 0))
                sel, bb = sel[side >= min_net_px], bb[side >= min_net_px]
            pool.append((bb / s_used, sc[sel], c[sel], ml[sel]))
        pool[0] = _drop_parts(pool[0], pool[1:], float(self.metadata["score_threshold"]))
        return postprocess(
            np.concatenate([p[0] for p in pool]),
            np.concatenate([p[1] for p in pool]),
            np.concatenate([p[2] for p in pool]),
            np.concatenate([p[3] for p in pool]),
            scale=1.0,
            image_hw=(H, W),
            score_threshold=self.score_threshold,
            nms_iou=self.nms_iou,
            max_detections=self.max_detections,
            with_masks=with_masks,
        )

    def _detect_tiles(
        self, color_rgb, windows, with_masks: bool, scale: float | None = None
    ) -> RecognitionResult:
        H, W = color_rgb.shape[:2]
        img, scale = resize_to_scale(color_rgb, self.frame_scale if scale is None else scale)
        h, w = max(1, round(H * scale)), max(1, round(W * scale))
        S, edge_px = self.input_size, 2.0
        parts = []
        for t, (x0, y0, x1, y1) in enumerate(windows):
            tile = np.full((S, S, 3), LETTERBOX_FILL, np.uint8)
            crop = img[y0 : min(y1, h), x0 : min(x1, w)]
            tile[: crop.shape[0], : crop.shape[1]] = crop
            b, sc, c, ml = self.session.run(None, {self._input_name: tile[None]})
            sel = np.nonzero(sc >= self.score_threshold)[0]
            if len(sel) > 1000:
                sel = sel[np.argsort(-sc[sel])[:1000]]
            bb = b[sel].astype(np.float32) + np.array([x0, y0, x0, y0], np.float32)
            # touches an edge shared with a neighbour tile (not the frame border)
            cut = (
                ((bb[:, 0] <= x0 + edge_px) & (x0 > 0))
                | ((bb[:, 1] <= y0 + edge_px) & (y0 > 0))
                | ((bb[:, 2] >= x1 - edge_px) & (x1 < w))
                | ((bb[:, 3] >= y1 - edge_px) & (y1 < h))
            )
            parts.append((bb, sc[sel].astype(np.float32), c[sel], ml[sel], cut, np.full(len(sel), t)))
        raw_b = np.concatenate([p[0] for p in parts]) / scale
        sc = np.concatenate([p[1] for p in parts])
        cls = np.concatenate([p[2] for p in parts])
        logits = np.concatenate([p[3] for p in parts])
        cut = np.concatenate([p[4] for p in parts])
        tids = np.concatenate([p[5] for p in parts])
        clipped = raw_b.copy()
        clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, W)
        clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(0, H)
        groups = merge_tiles(clipped, sc, cut, tids, self.nms_iou)[: self.max_detections]
        out_b = np.zeros((len(groups), 4), np.float32)
        for k, g in enumerate(groups):
            out_b[k, :2] = clipped[g, :2].min(0)
            out_b[k, 2:] = clipped[g, 2:].max(0)
        best = [g[int(np.argmax(sc[g]))] for g in groups]
        out_s = sc[best] if groups else np.zeros(0, np.float32)
        out_c = cls[best].astype(np.int32) if groups else np.zeros(0, np.int32)
        if with_masks:
            M = round(float(np.sqrt(logits.shape[1]))) if len(logits) else 0
            masks = []
            for k, g in enumerate(groups):
                if len(g) == 1:
                    masks.append(paste_mask(logits[g[0]].reshape(M, M), raw_b[g[0]], H, W))
                    continue
                # a merged detection's mask is the union of its pieces' masks, over the union box (each
                # piece's pixels lie inside it: the union box is the union of the pieces' clipped boxes)
                x0, y0, x1, y1 = mask_region(out_b[k], H, W)
                union = np.zeros((y1 - y0, x1 - x0), bool)
                for i in g:
                    p = paste_mask(logits[i].reshape(M, M), raw_b[i], H, W)
                    if p.mask.size == 0:
                        continue
                    union[p.y0 - y0 : p.y0 - y0 + p.height, p.x0 - x0 : p.x0 - x0 + p.width] |= p.mask
                masks.append(BoxMask(y0, x0, union))
        else:
            masks = []
        return RecognitionResult(out_b, out_s.astype(np.float32), out_c, masks)
