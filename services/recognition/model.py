"""Dasnet runtime on onnxruntime: load the shipped model and THE pre/post-processing used by the service,
``pomona infer`` and ``pomona eval recognition`` alike (what is evaluated is what is served).

The ONNX graph takes the letterboxed uint8 RGB image (1, S, S, 3) and returns decoded candidates (boxes in
network pixels, scores, class ids, SPRNet mask logits); ``letterbox`` and ``postprocess`` here do the rest:
resize + pad, score threshold, NMS, mapping back to the input image and mask pasting.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.runtime.onnx_meta import ModelMetadataError, read_metadata, require
from services.runtime.paths import models_dir

LETTERBOX_FILL = 114
FORMAT_VERSION = 1
REQUIRED_FIELDS = ("input_size", "classes", "mask_size", "score_threshold", "nms_iou", "max_detections")


@dataclass
class RecognitionResult:
    """Detections in the pixel frame of the image given to ``detect``.

    boxes_xyxy (K, 4) float32 px (x0, y0, x1, y1); scores (K,) float32 in [0, 1]; class_ids (K,) int32
    (0 = apple); masks (K, H, W) bool full-image instance masks. Sorted by descending score.
    """

    boxes_xyxy: np.ndarray
    scores: np.ndarray
    class_ids: np.ndarray
    masks: np.ndarray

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


def paste_mask(logits_mm: np.ndarray, box_xyxy: np.ndarray, height: int, width: int) -> np.ndarray:
    """M x M mask logits over the box -> (height, width) bool full-image mask (sigmoid > 0.5)."""
    x0, y0 = int(np.floor(max(box_xyxy[0], 0))), int(np.floor(max(box_xyxy[1], 0)))
    x1, y1 = int(np.ceil(min(box_xyxy[2], width))), int(np.ceil(min(box_xyxy[3], height)))
    out = np.zeros((height, width), bool)
    if x1 <= x0 or y1 <= y0:
        return out
    bw, bh = box_xyxy[2] - box_xyxy[0], box_xyxy[3] - box_xyxy[1]
    M = logits_mm.shape[0]
    # sample the grid at the pixel centres of the integer region (the grid spans the float box)
    u = ((np.arange(x0, x1) + 0.5 - box_xyxy[0]) / max(bw, 1e-6)) * M - 0.5
    v = ((np.arange(y0, y1) + 0.5 - box_xyxy[1]) / max(bh, 1e-6)) * M - 0.5
    mx, my = np.meshgrid(u.astype(np.float32), v.astype(np.float32))
    vals = cv2.remap(logits_mm.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out[y0:y1, x0:x1] = vals > 0.0
    return out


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
        masks = np.stack([paste_mask(lg, bx, H, W) for lg, bx in zip(logits, raw)]) if len(keep) else None
        if masks is None:
            masks = np.zeros((0, H, W), bool)
    else:
        masks = np.zeros((len(keep), 0, 0), bool)
    return RecognitionResult(b.reshape(-1, 4), s, c, masks)


class DasnetModel:
    """Dasnet on onnxruntime (CPU). Build with ``DasnetModel.load``; call ``detect`` per colour frame."""

    def __init__(self, session, metadata: dict[str, object], path: Path, score_threshold: float | None):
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
        self._input_name = session.get_inputs()[0].name

    @classmethod
    def load(
        cls,
        path: Path | None = None,
        intra_op_threads: int = 2,
        score_threshold: float | None = None,
    ) -> DasnetModel:
        """Open an exported Dasnet (default ``models_dir() / "dasnet.onnx"``).

        Raises ModelMetadataError when the file or its metadata is wrong.
        """
        import onnxruntime as ort

        path = Path(path) if path is not None else models_dir() / "dasnet.onnx"
        meta = read_metadata(path)
        require(meta, path, model="dasnet", format_version=FORMAT_VERSION)
        for f in REQUIRED_FIELDS:
            if f not in meta:
                raise ModelMetadataError(f"{path}: metadata field '{f}' is missing")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = intra_op_threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        shape = sess.get_inputs()[0].shape
        S = int(meta["input_size"])
        if list(shape) != [1, S, S, 3]:
            raise ModelMetadataError(f"{path}: input shape {shape} does not match metadata input_size {S}")
        return cls(sess, meta, path, score_threshold)

    def raw(self, color_rgb: np.ndarray) -> tuple[list[np.ndarray], float]:
        """Letterbox + graph: ([boxes, scores, class_ids, mask_logits], scale)."""
        img, scale = letterbox(color_rgb, self.input_size)
        outs = self.session.run(None, {self._input_name: img[None]})
        return outs, scale

    def detect(self, color_rgb: np.ndarray, with_masks: bool = True) -> RecognitionResult:
        """color (H, W, 3) uint8 RGB, any size -> RecognitionResult in that image's pixels."""
        outs, scale = self.raw(color_rgb)
        return postprocess(
            *outs,
            scale=scale,
            image_hw=color_rgb.shape[:2],
            score_threshold=self.score_threshold,
            nms_iou=self.nms_iou,
            max_detections=self.max_detections,
            with_masks=with_masks,
        )
