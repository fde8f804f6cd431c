"""Issue #19 training data: the size-balanced zoom (near apples, up to 4x), synthetic look-alikes, and two
photo sets each split by its own source photos (and found again by ``--split val``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from exporters.dasnet.config import AugConfig, load_config
from exporters.dasnet.data import Sample, augment
from exporters.dasnet.train import parse_deadline, real_sets, split_metadata
from services.offline.datasets.photos import split_photos, split_sets
from services.offline.recognition.lookalikes import KINDS, paste_hard_negatives


def _one_apple(side: int = 60) -> Sample:
    img = np.full((640, 640, 3), 60, np.uint8)
    b = np.array([[300, 300, 300 + side, 300 + side]], np.float32)
    img[300 : 300 + side, 300 : 300 + side] = (200, 30, 30)
    return Sample(img, b)


def test_size_balanced_zoom_spreads_one_apple_over_the_target_range_up_to_4x():
    aug = AugConfig(size_balanced_p=1.0, size_target_px=(16.0, 240.0), size_zoom_max=4.0, rotate_deg=0.0)
    rng = np.random.default_rng(0)
    sides = []
    for _ in range(300):
        im, boxes, _, _ = augment(_one_apple(), 384, 16, aug, rng, base_scale=0.8)
        assert len(boxes) == 1, "the focused apple stays in the window"
        b = boxes[0]
        sides.append(np.sqrt((b[2] - b[0]) * (b[3] - b[1])))
        cx, cy = int((b[0] + b[2]) / 2), int((b[1] + b[3]) / 2)
        assert im[min(cy, 383), min(cx, 383), 0] > 150, "the box is on the apple"
    sides = np.asarray(sides)
    # a 60-px apple at frame scale 0.8 is 48 network px; zoom 0.8..4 takes it to 38..192 (min_visible cuts some)
    assert sides.max() > 0.8 * 60 * 3.5, "zoom-in reaches about 4x"
    assert sides.min() < 0.8 * 60 * 0.9
    # log-uniform targets clamped at 4x: well spread, not piled at the crop's size
    counts = np.histogram(sides, [0, 45, 60, 80, 120, 180, 400])[0]
    assert (counts[1:5] >= 20).all(), counts
    # off by default: today's views never zoom past scale_max
    plain = replace(aug, size_balanced_p=0.0, scale_max=1.25)
    big = [augment(_one_apple(), 384, 16, plain, rng, base_scale=0.8)[1] for _ in range(50)]
    assert (
        max(np.sqrt((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])).max(initial=0) for b in big) <= 0.8 * 60 * 1.3
    )


def test_look_alikes_are_pasted_away_from_the_apples_and_carry_no_box():
    rng = np.random.default_rng(3)
    img = np.full((384, 384, 3), 80, np.uint8)
    boxes = np.array([[50, 50, 150, 150], [250, 200, 330, 280]], np.float32)
    kinds_seen = set()
    for _ in range(20):
        out, placed = paste_hard_negatives(img, boxes, rng, 3, side_px=(16, 120), max_cover=0.15)
        assert out.shape == img.shape and out.dtype == np.uint8
        for kind, (x0, y0, x1, y1) in placed:
            kinds_seen.add(kind)
            assert 0 <= x0 < x1 <= 384 and 0 <= y0 < y1 <= 384
            for b in boxes:
                iw = max(0.0, min(x1, b[2]) - max(x0, b[0]))
                ih = max(0.0, min(y1, b[3]) - max(y0, b[1]))
                assert iw * ih <= 0.15 * (b[2] - b[0]) * (b[3] - b[1]) + 1e-6
        if placed:
            assert (out != img).any()
    assert kinds_seen == set(KINDS)
    np.testing.assert_array_equal(img, 80)  # the input is not changed in place


def _photo_set(root: Path, name: str, photos: list[str]) -> None:
    (root / name / "images").mkdir(parents=True)
    (root / name / "labels").mkdir(parents=True)
    for ph in photos:
        for k in range(2):
            (root / name / "images" / f"{ph}_x_{k}.jpg").write_bytes(b"")
            (root / name / "labels" / f"{ph}_x_{k}.txt").write_text("")


def test_two_photo_sets_are_split_each_by_its_own_photos(tmp_path: Path):
    # photo ids repeat across the sets (as DSC_1081 does in AppleBBCH81 and AppleBBCH76)
    _photo_set(tmp_path, "applebbch81", [f"DSC_{i}" for i in range(10)])
    _photo_set(tmp_path, "applebbch76", [f"DSC_{i}" for i in range(5, 12)])
    cfg = load_config("small_ft_near")
    cfg.train.val_photos, cfg.train.extra_val_photos = 3, [2]
    splits = split_sets(tmp_path, real_sets(cfg))
    assert set(splits) == {"applebbch81", "applebbch76"}
    for sp in splits.values():
        assert not set(sp["train_photos"]) & set(sp["val_photos"])
        names = {p[0].name.rsplit("_", 2)[0] for p in sp["val_pairs"]}
        assert names == set(sp["val_photos"])
    assert len(splits["applebbch81"]["val_photos"]) == 3 and len(splits["applebbch76"]["val_photos"]) == 2
    meta = split_metadata(splits)
    # single-set readers keep working: the top level is AppleBBCH81's split
    assert meta["val_photos"] == splits["applebbch81"]["val_photos"]
    assert (
        split_photos(meta, tmp_path / "applebbch76" / "images", "val") == splits["applebbch76"]["val_photos"]
    )
    assert (
        split_photos(meta, tmp_path / "applebbch81" / "images", "val") == splits["applebbch81"]["val_photos"]
    )
    assert split_photos(meta, tmp_path / "other" / "images", "val") is None
    # a model trained on AppleBBCH81 alone has no split of another set
    legacy = {"train_photos": ["DSC_1"], "val_photos": ["DSC_2"]}
    assert split_photos(legacy, tmp_path / "applebbch81" / "images", "val") == ["DSC_2"]
    assert split_photos(legacy, tmp_path / "applebbch76" / "images", "val") is None


def test_extra_set_lists_must_agree_and_the_deadline_parses():
    cfg = load_config("small_ft_near")
    cfg.train.extra_split_seeds = []
    with pytest.raises(ValueError, match="same length"):
        real_sets(cfg)
    t = parse_deadline("2026-12-17T10:05")
    assert t == pytest.approx(1797501900.0)
    assert parse_deadline("10:05") % 86400 == pytest.approx(10 * 3600 + 5 * 60)
