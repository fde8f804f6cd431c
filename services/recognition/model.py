"""Dasnet runtime on onnxruntime: load the shipped model and THE pre/post-processing used by the service,
``pomona infer`` and ``pomona eval recognition`` alike (what is evaluated is what is served).

The ONNX graph takes uint8 RGB images (batch, h, w, 3) (fixed S x S, or any size for dynamic-shape exports)
and returns decoded candidates per image (boxes in network pixels, scores, class ids, mask logits), the
batch axis first; files exported before the batch axis take (1, h, w, 3) and return one image's
candidates without it (both are read). ``detect_batch`` runs frames of the same network size in one call. The frame
is resized by the scale the model was trained at (``scales.frame_scale_from_metadata``) and run whole or
in overlapping tiles (``DasnetModel``); ``postprocess.postprocess`` / ``tiles.merge_tiles`` do the rest:
score threshold, NMS, mapping back to the frame and mask pasting at full resolution.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.recognition.config import ScalePolicy
from services.recognition.postprocess import (
    LETTERBOX_FILL,
    BoxMask,
    RecognitionResult,
    grid_logits_from_protos,
    mask_region,
    nms,
    paste_mask,
    postprocess,
    resize_to_scale,
)
from services.recognition.scales import ScaleChoice, choose_scales, drop_parts, frame_scale_from_metadata
from services.recognition.tiles import merge_tiles, tile_origins
from services.runtime.onnx_meta import ModelMetadataError, read_metadata, require
from services.runtime.onnx_session import create_session
from services.runtime.paths import models_dir

FORMAT_VERSION = 1
REQUIRED_FIELDS = ("input_size", "classes", "mask_size", "score_threshold", "nms_iou", "max_detections")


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
        # a free batch axis on the input and outputs that keep it (boxes (B, N, 4)); else the older
        # (1, h, w, 3) -> (N, 4) format, one image per call
        self.batched = not isinstance(inp.shape[0], int) and len(session.get_outputs()[0].shape) == 3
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
        return self._candidates(self._run(img[None])[0]), scale

    def _run(self, images: np.ndarray) -> list[list[np.ndarray]]:
        """One session call on (B, h, w, 3) -> per image its outputs (boxes, scores, class_ids, mask
        logits[, protos]) without a batch axis, whichever format the file has."""
        outs = self.session.run(None, {self._input_name: images})
        if not self.batched:
            return [outs]
        return [[o[i] for o in outs] for i in range(images.shape[0])]

    def _candidates(self, outs: list[np.ndarray]) -> list[np.ndarray]:
        """One image's outputs -> [boxes, scores, class_ids, mask_logits]. A model with prototype masks
        gives only the candidates at or above the score threshold, with their grid logits."""
        if not self.proto_stride:
            return outs
        boxes, scores, class_ids, coeffs, protos = outs
        keep = np.nonzero(scores >= self.score_threshold)[0]  # postprocess sees no others
        grid = grid_logits_from_protos(boxes[keep], coeffs[keep], protos, self.proto_stride, self.mask_size)
        return [boxes[keep], scores[keep], class_ids[keep], grid]

    def detect_batch(
        self, frames: list[np.ndarray], with_masks: bool = True, scales: list[float | None] | None = None
    ) -> list[RecognitionResult]:
        """``detect`` on each frame (``scales[i]``: its network px per frame px, default the model's), the
        frames whose network input comes out the same size in one session call (a batched file in native
        mode); the others, and every frame of an unbatched or tiled model, one call each. Results in the
        order of ``frames``, each what ``detect`` gives for it."""
        scales = list(scales) if scales is not None else [None] * len(frames)
        if len(scales) != len(frames):
            raise ValueError(f"detect_batch: {len(frames)} frames but {len(scales)} scales")
        out: list[RecognitionResult | None] = [None] * len(frames)
        groups: dict[tuple[int, ...], list[tuple[int, np.ndarray, float]]] = {}
        for i, (frame, s) in enumerate(zip(frames, scales)):
            if not self.batched or self.mode != "native":
                out[i] = self.detect(frame, with_masks, s)
                continue
            img, used = resize_to_scale(frame, self.frame_scale if s is None else s)
            groups.setdefault(img.shape, []).append((i, img, used))
        for members in groups.values():
            per_image = self._run(np.stack([img for _, img, _ in members]))
            for (i, _, used), outs in zip(members, per_image):
                out[i] = postprocess(
                    *self._candidates(outs),
                    scale=used,
                    image_hw=frames[i].shape[:2],
                    score_threshold=self.score_threshold,
                    nms_iou=self.nms_iou,
                    max_detections=self.max_detections,
                    with_masks=with_masks,
                )
        return out  # type: ignore[return-value]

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

    def detect_scaled_batch(
        self,
        frames: list[tuple[np.ndarray, np.ndarray | None, float, float | None]],
        policy: ScalePolicy,
        with_masks: bool = True,
    ) -> list[tuple[RecognitionResult, ScaleChoice]]:
        """``detect_scaled`` on each (color, depth, depth_scale_m, fx_px): the frames given one scale go
        through ``detect_batch`` together, a frame given two scales on its own."""
        choices = [choose_scales(policy, self.frame_scale, c.shape[:2], d, ds, fx) for c, d, ds, fx in frames]
        single = [i for i, ch in enumerate(choices) if len(ch.scales) == 1]
        results: dict[int, RecognitionResult] = dict(
            zip(
                single,
                self.detect_batch(
                    [frames[i][0] for i in single], with_masks, [choices[i].scales[0] for i in single]
                ),
            )
        )
        for i, ch in enumerate(choices):
            if i not in results:
                results[i] = self._detect_multi(frames[i][0], ch.scales, policy.multi_min_net_px, with_masks)
        return [(results[i], choices[i]) for i in range(len(frames))]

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
        pool[0] = drop_parts(pool[0], pool[1:], float(self.metadata["score_threshold"]))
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
            b, sc, c, ml = self._run(tile[None])[0][:4]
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
