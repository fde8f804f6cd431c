"""Dasnet: config, data/augmentation, assignment, post-processing, metrics (no torch needed here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from exporters.dasnet.config import CONFIG_DIR, NetConfig, from_dict, load_config
from exporters.dasnet.data import (
    Sample,
    assign,
    augment,
    ellipse_mask,
    photo_id,
    read_yolo_labels,
    split_by_photo,
)
from services.offline.recognition.scoring import Tally, box_iou, match
from services.recognition.postprocess import letterbox, nms, paste_mask, postprocess
from services.runtime.paths import data_dir

STRIDES = (8, 16, 32)


def test_every_variant_config_loads():
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))
    assert {"small", "r50_paper"} <= set(names)
    for n in names:
        cfg = load_config(n)
        assert cfg.net.input_size % 32 == 0, n
    assert load_config("r50_paper").net.depth == 50


def test_config_rejects_unknown_field():
    with pytest.raises(ValueError, match=r"config.net: unknown field .dpeth."):
        from_dict({"net": {"dpeth": 18}})


def test_anchors_scale_with_input():
    assert NetConfig(input_size=320).scaled_anchors_px() == [16.0, 40.0, 80.0]
    assert NetConfig(input_size=640).scaled_anchors_px() == [32.0, 80.0, 160.0]


def test_photo_split_is_by_photo_and_reproducible():
    names = [f"DSC_{p:04d}_abc_{k}.jpg" for p in range(30) for k in range(5)]
    assert photo_id(names[7]) == "DSC_0001"
    tr, va = split_by_photo(names, 6, seed=3)
    assert len(va) == 6 and len(tr) == 24 and not set(tr) & set(va)
    assert split_by_photo(names, 6, seed=3) == (tr, va)
    assert split_by_photo(names, 6, seed=4) != (tr, va)


def test_yolo_labels(tmp_path: Path):
    p = tmp_path / "a.txt"
    p.write_text("0 0.5 0.25 0.2 0.1\n\n")
    boxes, cls = read_yolo_labels(p, 640, 480)
    np.testing.assert_allclose(boxes, [[256, 96, 384, 144]], atol=1e-4)
    assert cls.tolist() == [0]
    p.write_text("0 0.5 0.5\n")
    with pytest.raises(ValueError, match=r"a\.txt:1"):
        read_yolo_labels(p, 640, 480)


def _sample() -> Sample:
    img = np.full((640, 640, 3), 60, np.uint8)
    boxes = np.array([[100, 100, 160, 170], [400, 300, 480, 380]], np.float32)
    for b in boxes:
        img[int(b[1]) : int(b[3]), int(b[0]) : int(b[2])] = (200, 30, 30)
    return Sample(img, boxes)


def test_plain_view_is_the_letterbox_geometry():
    s = _sample()
    im, boxes, masks, true_m = augment(s, 320, 16, None, np.random.default_rng(0))
    assert im.shape == (320, 320, 3) and im.dtype == np.uint8
    np.testing.assert_allclose(boxes, s.boxes_xyxy * 0.5, atol=1e-3)
    assert masks.shape == (2, 16, 16) and not true_m.any()
    lb, scale = letterbox(s.image, 320)
    assert scale == 0.5
    assert np.abs(lb.astype(int) - im.astype(int)).mean() < 3.0


def test_augmented_boxes_stay_on_the_red_squares():
    s = _sample()
    rng = np.random.default_rng(1)
    aug = load_config("small").aug
    for _ in range(10):
        im, boxes, _, _ = augment(s, 320, 16, aug, rng)
        assert (boxes >= 0).all() and (boxes <= 320).all()
        for b in boxes:
            cx, cy = int((b[0] + b[2]) / 2), int((b[1] + b[3]) / 2)
            r, g, _b = im[min(cy, 319), min(cx, 319)].astype(int)
            assert r > g + 50, "box centre must land on the (red) object after the warp"


def test_synthetic_targets_come_from_instance_masks():
    ids = np.zeros((480, 640), np.int32)
    yy, xx = np.mgrid[:480, :640]
    ids[(xx - 200) ** 2 + (yy - 200) ** 2 < 40**2] = 1
    img = np.zeros((480, 640, 3), np.uint8)
    s = Sample(img, np.array([[160, 160, 240, 240]], np.float32), ids)
    _, boxes, masks, true_m = augment(s, 320, 16, None, np.random.default_rng(0))
    assert true_m.all()
    np.testing.assert_allclose(boxes[0], [80.5, 80.5, 120, 120], atol=1.0)
    iou = (np.minimum(masks[0], ellipse_mask(16)).sum()) / np.maximum(masks[0], ellipse_mask(16)).sum()
    assert iou > 0.8


def test_assignment_uses_the_best_level_and_the_centre_cell():
    net = NetConfig(input_size=320)
    box = np.array([[100, 100, 140, 140]], np.float32)  # 40 px: the C4 anchor (40 px at 320)
    a = assign([np.zeros((0, 4), np.float32), box], net, STRIDES, ratio_max=1.5)
    assert [len(x.b) for x in a] == [0, 3, 0]
    assert (a[1].b == 1).all() and (a[1].gt == 0).all()
    assert (7, 7) in set(zip(a[1].gy.tolist(), a[1].gx.tolist()))


def test_nms_and_postprocess_map_back_to_the_image():
    boxes = np.array([[10, 10, 50, 50], [12, 12, 52, 52], [100, 100, 140, 150]], np.float32)
    scores = np.array([0.9, 0.8, 0.7], np.float32)
    assert nms(boxes, scores, 0.5).tolist() == [0, 2]
    logits = np.full((3, 16 * 16), 5.0, np.float32)
    r = postprocess(
        boxes,
        scores,
        np.zeros(3, np.int64),
        logits,
        scale=0.5,
        image_hw=(480, 640),
        score_threshold=0.6,
        nms_iou=0.5,
        max_detections=10,
    )
    assert len(r) == 2 and r.boxes_xyxy.dtype == np.float32 and r.class_ids.dtype == np.int32
    np.testing.assert_allclose(r.boxes_xyxy[0], [20, 20, 100, 100])
    assert len(r.masks) == 2 and all(bm.mask.dtype == bool for bm in r.masks)
    # box-local: the mask covers the box's pixels only, at full resolution
    assert (r.masks[0].y0, r.masks[0].x0, r.masks[0].mask.shape) == (20, 20, (80, 80))
    full = r.masks[0].to_full(480, 640)
    assert full[20:100, 20:100].all() and full.sum() == 80 * 80


def test_paste_mask_follows_the_grid():
    logits = -np.ones((16, 16), np.float32)
    logits[:, :8] = 1.0  # left half on
    m = paste_mask(logits, np.array([0, 0, 32, 32], np.float32), 40, 40).to_full(40, 40)
    assert m[:, :15].sum() == 32 * 15 and not m[:, 17:].any() and not m[32:].any()


def test_match_and_tally_count_tp_fp_fn():
    gt = np.array([[0, 0, 10, 10], [20, 20, 30, 30], [50, 50, 60, 60]], np.float32)
    pred = np.array([[0, 0, 10, 11], [0, 0, 10, 10], [21, 21, 31, 31], [80, 80, 90, 90]], np.float32)
    scores = np.array([0.9, 0.8, 0.7, 0.6], np.float32)
    tp, _, gi, _ = match(pred, scores, gt)
    assert tp.tolist() == [True, False, True, False] and gi.tolist()[:3] == [0, -1, 1]
    t = Tally()
    t.add(pred, scores, gt)
    m = t.at(0.5)
    assert m["tp"] == 2 and m["detections"] == 4
    assert m["precision"] == pytest.approx(0.5) and m["recall"] == pytest.approx(2 / 3)
    assert t.at(0.75)["precision"] == pytest.approx(0.5)
    assert box_iou(gt, gt).diagonal().tolist() == [1.0, 1.0, 1.0]


def test_mask_iou_and_its_box_ellipse_baseline():
    from services.offline.recognition.scoring import box_ellipse
    from services.recognition.postprocess import BoxMask

    H = W = 100
    yy, xx = np.mgrid[:H, :W]
    disc = (xx + 0.5 - 50) ** 2 + (yy + 0.5 - 50) ** 2 <= 20**2  # the true apple: a disc of radius 20
    box = np.array([30, 30, 70, 70], np.float32)
    assert (box_ellipse(box, 30, 30, 40, 40) == disc[30:70, 30:70]).all()
    t = Tally()
    full_box = BoxMask(30, 30, np.ones((40, 40), bool))  # a mask branch that only fills its box
    t.add(box[None], np.array([0.9], np.float32), box[None], [full_box], disc[None])
    assert t.mask_ious[0] == pytest.approx(disc.sum() / 1600)  # pi/4
    assert t.ellipse_ious[0] == pytest.approx(1.0)


def test_surface_share_counts_the_mask_pixels_on_the_apple_sphere():
    from services.offline.recognition.scoring import Spheres, surface_share

    H = W = 64
    f, c = 100.0, 31.5
    yy, xx = np.mgrid[:H, :W]
    centre, radius = np.array([0.0, 0.0, 1.0]), 0.1
    # depth of the sphere's front surface where the ray hits it, else a wall at 1.5 m (a leaf behind it)
    dx, dy = (xx - c) / f, (yy - c) / f
    a = dx**2 + dy**2 + 1
    # ray t * (dx, dy, 1) meets the sphere where a t^2 - 2 t + (1 - r^2) = 0 (its centre is on the axis at 1 m)
    under = 1 - a * (1 - radius**2)
    disc = under >= 0
    t = np.where(disc, (1 - np.sqrt(np.clip(under, 0, None))) / a, 1.5)
    depth = t.astype(np.float32)
    spheres = Spheres(depth, f, f, c, c, centre[None], np.array([radius]))
    assert surface_share(disc, 0, 0, spheres, 0) == pytest.approx(1.0)
    whole = np.ones((H, W), bool)  # the apple and the wall around it
    assert surface_share(whole, 0, 0, spheres, 0) == pytest.approx(disc.mean(), abs=1e-6)
    assert surface_share(~disc, 0, 0, spheres, 0) == pytest.approx(0.0)
    assert surface_share(np.zeros((4, 4), bool), 0, 0, spheres, 0) is None


def test_real_data_split_has_no_photo_in_both():
    root = data_dir() / "applebbch81"
    if not (root / "images").is_dir():
        pytest.skip(f"real data not found at {root} (set POMONA_DATA_DIR)")
    names = [p.name for p in (root / "images").glob("*.jpg")]
    cfg = load_config("small")
    tr, va = split_by_photo(names, cfg.train.val_photos, cfg.train.split_seed)
    assert len(tr) + len(va) == len({photo_id(n) for n in names}) and not set(tr) & set(va)


def test_lookalike_tally_counts_what_a_detection_fires_on():
    from services.offline.recognition.reports import LookalikeTally

    t = LookalikeTally()
    dets = np.array([[10, 10, 30, 30], [100, 100, 110, 110]], np.float32)
    t.add([("ball", (11, 11, 31, 31)), ("tag", (200, 200, 240, 220)), ("ball", (100, 100, 140, 140))], dets)
    t.add([("tag", (0, 0, 20, 10))], np.zeros((0, 4), np.float32))
    r = t.report()
    assert r["ball"] == {"pasted": 2, "fired": 1, "rate": 0.5}  # the second ball's IoU is 100/1600
    assert r["tag"]["fired"] == 0 and r["tag"]["pasted"] == 2
    assert r["all"]["pasted"] == 4 and r["all"]["fired"] == 1


def test_mask_gallery_draws_one_row_per_kept_true_positive(tmp_path):
    import cv2

    from services.offline.recognition.pictures import GALLERY_TILE_PX, MaskGallery
    from services.recognition.postprocess import BoxMask

    H = W = 100
    yy, xx = np.mgrid[:H, :W]
    disc = (xx + 0.5 - 50) ** 2 + (yy + 0.5 - 50) ** 2 <= 20**2
    box = np.array([[30, 30, 70, 70]], np.float32)
    g = MaskGallery(every=1, limit=3)
    for _ in range(4):
        g.add(
            np.zeros((H, W, 3), np.uint8),
            box,
            np.array([0.9]),
            [BoxMask(30, 30, disc[30:70, 30:70])],
            box,
            disc[None],
        )
    assert len(g.rows) == 3 and g.rows[0].shape == (GALLERY_TILE_PX, 4 * GALLERY_TILE_PX, 3)
    g.write(tmp_path / "m.png", "title")
    assert cv2.imread(str(tmp_path / "m.png")).shape[0] == 30 + 2 * GALLERY_TILE_PX
    with pytest.raises(SystemExit, match="no true positive"):
        MaskGallery().write(tmp_path / "e.png", "t")
