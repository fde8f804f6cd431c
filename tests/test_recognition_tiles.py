"""Any-resolution recognition: the frame is resized by the model's frame scale and run whole or in tiles;
boxes cut by a tile seam are merged, not duplicated.

The geometry is tested with a stand-in session (finds pure-red disks, like a perfect detector) so that
the assertions are exact; the shipped model is then run on one synthetic orchard frame at three sizes.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest

from proto.v1.messages import PackedMask
from services.recognition.model import DasnetModel
from services.recognition.postprocess import BoxMask, paste_mask
from services.recognition.scales import frame_scale_from_metadata
from services.recognition.tiles import merge_tiles, tile_origins
from services.runtime.paths import models_dir

META = {
    "model": "dasnet",
    "format_version": 1,
    "input_size": 320,
    "classes": ["apple"],
    "mask_size": 8,
    "score_threshold": 0.5,
    "nms_iou": 0.5,
    "max_detections": 100,
    "config": {"net": {"anchor_ref_px": 640.0}},
}


class _Input:
    def __init__(self, shape):
        self.shape, self.name = shape, "image_u8"


class RedDiskSession:
    """onnxruntime stand-in: every pure-red blob of the input is one candidate (score 0.9, full mask)."""

    def __init__(self, dynamic: bool):
        self.calls: list[tuple[int, int]] = []
        self.dynamic = dynamic

    def get_inputs(self):
        return [_Input([1, "h", "w", 3] if self.dynamic else [1, 320, 320, 3])]

    def run(self, _names, feeds):
        img = feeds["image_u8"][0]
        self.calls.append(img.shape[:2])
        red = ((img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)).astype(np.uint8)
        _n, _, stats, _ = cv2.connectedComponentsWithStats(red, connectivity=8)
        boxes = np.asarray([[x, y, x + w, y + h] for x, y, w, h, _ in stats[1:]], np.float32).reshape(-1, 4)
        k = len(boxes)
        return [boxes, np.full(k, 0.9, np.float32), np.zeros(k, np.int64), np.full((k, 64), 5.0, np.float32)]


def _model(dynamic: bool, mode: str = "auto", overlap: int = 96) -> DasnetModel:
    return DasnetModel(RedDiskSession(dynamic), dict(META), Path("stand-in.onnx"), None, mode, overlap)


def _frame(h: int, w: int, disks: list[tuple[int, int, int]]) -> np.ndarray:
    img = np.full((h, w, 3), (40, 110, 40), np.uint8)
    for cx, cy, r in disks:
        cv2.circle(img, (cx, cy), r, (255, 0, 0), -1)
    return img


def test_frame_scale_follows_the_model():
    assert frame_scale_from_metadata(META) == 0.5  # 640-px crops letterboxed to 320
    assert frame_scale_from_metadata(dict(META, image_scale=0.8)) == 0.8


def test_tile_origins_cover_with_overlap():
    assert tile_origins(240, 320, 96) == [0]
    for length in (321, 540, 960, 1537):
        xs = tile_origins(length, 320, 96)
        assert xs[0] == 0 and xs[-1] + 320 == length
        assert all(b - a <= 320 - 96 for a, b in itertools.pairwise(xs))


@pytest.mark.parametrize("hw", [(480, 640), (720, 1280), (1080, 1920)])
@pytest.mark.parametrize("dynamic", [False, True])
def test_an_apple_is_found_the_same_at_every_frame_size(hw, dynamic):
    h, w = hw
    model = _model(dynamic)
    r = model.detect(_frame(h, w, [(w // 3, h // 2, 24), (w - 60, 40, 14)]))
    assert model.mode == ("native" if dynamic else "tiles")
    assert len(r) == 2
    order = np.argsort(r.boxes_xyxy[:, 0])
    got = r.boxes_xyxy[order]
    want = np.array([[w // 3 - 24, h // 2 - 24, w // 3 + 25, h // 2 + 25], [w - 74, 26, w - 45, 55]])
    assert np.abs(got - want).max() <= 3.0  # resize by 0.5 and back: a pixel or two
    # masks pasted back at the full frame resolution, over each box only
    for bm, box in zip(r.masks, r.boxes_xyxy):
        assert (bm.x0, bm.y0) == (int(np.floor(box[0])), int(np.floor(box[1])))
        assert bm.mask.shape == (int(np.ceil(box[3])) - bm.y0, int(np.ceil(box[2])) - bm.x0)
    # the network sees the apple at frame px * 0.5 at any frame size
    net_h = round(h * 0.5)
    if dynamic:
        assert model.session.calls == [(-(-net_h // 32) * 32, -(-round(w * 0.5) // 32) * 32)]
    else:
        assert all(c == (320, 320) for c in model.session.calls)


def test_a_box_across_a_tile_seam_is_reported_once():
    model = _model(dynamic=False)
    h, w = 1080, 1920
    xs = tile_origins(round(w * 0.5), 320, 96)
    seam_x = int((xs[1] + 320) / 0.5)  # right edge of tile 0, in frame px: inside tile 1's overlap
    r = model.detect(_frame(h, w, [(seam_x, 300, 30)]))
    assert len(r) == 1
    assert np.abs(r.boxes_xyxy[0] - [seam_x - 30, 270, seam_x + 31, 331]).max() <= 3.0
    assert r.masks[0].mask.sum() > 0.9 * np.pi * 30**2


def test_an_apple_wider_than_the_overlap_is_merged_not_duplicated():
    model = _model(dynamic=False, overlap=16)
    xs = tile_origins(round(1920 * 0.5), 320, 16)
    seam_x = int((xs[1] + 8) / 0.5)  # the middle of the overlap; radius 60 frame px = 30 net px > 16
    r = model.detect(_frame(1080, 1920, [(seam_x, 500, 60)]))
    assert len(r) == 1
    assert np.abs(r.boxes_xyxy[0] - [seam_x - 60, 440, seam_x + 61, 561]).max() <= 3.0
    # the merged mask (union of the pieces' masks, over the union box) covers the whole apple
    bm = r.masks[0]
    assert bm.mask.shape == (
        int(np.ceil(r.boxes_xyxy[0, 3])) - bm.y0,
        int(np.ceil(r.boxes_xyxy[0, 2])) - bm.x0,
    )
    assert bm.mask.sum() > 0.9 * np.pi * 60**2


def test_merge_tiles_groups():
    boxes = np.array([[100, 0, 140, 40], [100, 0, 120, 40], [300, 0, 340, 40]], np.float32)
    scores = np.array([0.8, 0.9, 0.7], np.float32)
    cut = np.array([False, True, False])
    groups = merge_tiles(boxes, scores, cut, np.array([1, 0, 1]), 0.5)
    assert groups == [[0], [2]]  # the truncated view inside the whole one is dropped
    both_cut = merge_tiles(boxes[:2], scores[:2], np.array([True, True]), np.array([1, 0]), 0.5)
    assert both_cut == [[1, 0]]  # one apple: the union of its two pieces


def test_native_mode_needs_a_dynamic_model():
    with pytest.raises(ValueError, match="native"):
        _model(dynamic=False, mode="native")


@pytest.mark.skipif(not (models_dir() / "dasnet.onnx").is_file(), reason="models/dasnet.onnx not shipped")
def test_shipped_model_finds_the_same_apples_in_a_larger_frame():
    from services.orchard_sim import SceneConfig, render_frame

    frame = render_frame(SceneConfig(), 100010)
    model = DasnetModel.load(intra_op_threads=1)
    small = model.detect(frame.color, with_masks=False)
    assert len(small) >= 5
    h, w = frame.color.shape[:2]
    for H, W in ((720, 1280), (1080, 1920)):
        big = np.full((H, W, 3), 114, np.uint8)
        oy, ox = (H - h) // 2, (W - w) // 2 + 37  # not on a tile boundary
        big[oy : oy + h, ox : ox + w] = frame.color
        r = model.detect(big, with_masks=False)
        inside = (r.boxes_xyxy[:, 0] >= ox - 2) & (r.boxes_xyxy[:, 2] <= ox + w + 2)
        shifted = r.boxes_xyxy[inside] - [ox, oy, ox, oy]
        matched = 0
        for b in small.boxes_xyxy:
            ix = np.clip(np.minimum(b[2], shifted[:, 2]) - np.maximum(b[0], shifted[:, 0]), 0, None)
            iy = np.clip(np.minimum(b[3], shifted[:, 3]) - np.maximum(b[1], shifted[:, 1]), 0, None)
            inter = ix * iy
            area = (b[2] - b[0]) * (b[3] - b[1]) + (shifted[:, 2] - shifted[:, 0]) * (
                shifted[:, 3] - shifted[:, 1]
            )
            matched += bool(len(shifted) and (inter / (area - inter)).max() >= 0.5)
        assert matched >= 0.8 * len(small), (H, W, matched, len(small))


def _old_paste_full(logits_mm, box_xyxy, height, width):
    """The full-frame paste recognition did before masks became box-local (the reference for BoxMask)."""
    x0, y0 = int(np.floor(max(box_xyxy[0], 0))), int(np.floor(max(box_xyxy[1], 0)))
    x1, y1 = int(np.ceil(min(box_xyxy[2], width))), int(np.ceil(min(box_xyxy[3], height)))
    out = np.zeros((height, width), bool)
    if x1 <= x0 or y1 <= y0:
        return out
    bw, bh = box_xyxy[2] - box_xyxy[0], box_xyxy[3] - box_xyxy[1]
    M = logits_mm.shape[0]
    u = ((np.arange(x0, x1) + 0.5 - box_xyxy[0]) / max(bw, 1e-6)) * M - 0.5
    v = ((np.arange(y0, y1) + 0.5 - box_xyxy[1]) / max(bh, 1e-6)) * M - 0.5
    mx, my = np.meshgrid(u.astype(np.float32), v.astype(np.float32))
    vals = cv2.remap(logits_mm.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out[y0:y1, x0:x1] = vals > 0.0
    return out


def test_box_mask_to_full_reproduces_the_full_frame_paste():
    rng = np.random.default_rng(4)
    H, W = 120, 160
    for _ in range(200):
        x0, y0 = rng.uniform(-40, W + 5), rng.uniform(-40, H + 5)
        box = np.array([x0, y0, x0 + rng.uniform(0.2, 90), y0 + rng.uniform(0.2, 70)], np.float32)
        logits = rng.normal(0, 1, (14, 14)).astype(np.float32)
        bm = paste_mask(logits, box, H, W)
        assert bm.mask.dtype == bool and 0 <= bm.y0 <= H and 0 <= bm.x0 <= W
        assert np.array_equal(bm.to_full(H, W), _old_paste_full(logits, box, H, W))
        # and the wire message is the one the full mask gave
        a, b = PackedMask.from_crop(bm.mask, bm.x0, bm.y0), PackedMask.from_full(bm.to_full(H, W))
        assert (a.x0, a.y0, a.width, a.height) == (b.x0, b.y0, b.width, b.height)
        assert np.array_equal(a.bits, b.bits)
    full = np.zeros((H, W), bool)
    full[30:41, 7:9] = True
    assert np.array_equal(BoxMask.from_full(full).to_full(H, W), full)
    assert BoxMask.from_full(np.zeros((H, W), bool)).to_full(H, W).sum() == 0


@pytest.mark.parametrize("dynamic", [False, True])
def test_masks_at_1080p_are_box_local_not_full_frame(dynamic):
    import tracemalloc

    H, W = 1080, 1920
    disks = [(60 + 150 * i, 70 + 170 * j, 28 + 3 * (i % 4)) for i in range(13) for j in range(6)]
    disks += [(5, 500, 30), (W - 4, 300, 25), (900, H - 3, 30)]  # cut by the frame border
    model = _model(dynamic)
    frame = _frame(H, W, disks)
    model.detect(frame)  # warm up
    tracemalloc.start()
    r = model.detect(frame)
    peak_b = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(r) == len(disks) and len(r.masks) == len(r)
    region_px = 0
    for bm, box in zip(r.masks, r.boxes_xyxy):
        x0, y0 = int(np.floor(box[0])), int(np.floor(box[1]))
        x1, y1 = int(np.ceil(box[2])), int(np.ceil(box[3]))
        assert (bm.x0, bm.y0, bm.mask.shape) == (x0, y0, (y1 - y0, x1 - x0))
        assert bm.mask.mean() > 0.7  # the disk fills its box (the stand-in's mask is the whole box)
        region_px += (y1 - y0) * (x1 - x0)
    total_b = sum(bm.mask.nbytes for bm in r.masks)
    assert total_b == region_px < H * W  # all masks together are smaller than ONE full-frame mask
    # nothing full-frame per detection during detect either: before, 81 masks were 81 x 2 MB
    assert peak_b < 4 * H * W, f"detect peaked at {peak_b / 1e6:.1f} MB"


def _greedy_nms(boxes, scores, iou_threshold):
    """The greedy NMS the recognition stage ran before OpenCV's (the reference)."""
    order = np.argsort(-scores, kind="stable")
    areas = np.maximum(boxes[:, 2] - boxes[:, 0], 0) * np.maximum(boxes[:, 3] - boxes[:, 1], 0)
    keep = []
    while len(order):
        i, rest = order[0], order[1:]
        keep.append(i)
        lo, hi = np.maximum(boxes[i, :2], boxes[rest, :2]), np.minimum(boxes[i, 2:], boxes[rest, 2:])
        inter = np.prod(np.maximum(hi - lo, 0), axis=1)
        order = rest[inter / np.maximum(areas[i] + areas[rest] - inter, 1e-9) <= iou_threshold]
    return keep


def test_opencv_nms_keeps_what_the_greedy_loop_kept():
    from services.recognition.postprocess import nms

    rng = np.random.default_rng(4)
    for trial in range(200):
        n = int(rng.integers(0, 120))
        xy = rng.uniform(0, 600, (n, 2))
        wh = rng.uniform(5, 80, (n, 2))
        boxes = np.concatenate([xy, xy + wh], axis=1).astype(np.float32)
        scores = rng.permutation(n).astype(np.float32) / max(n, 1)  # distinct: the order is defined
        assert nms(boxes, scores, 0.5).tolist() == _greedy_nms(boxes, scores, 0.5), trial
