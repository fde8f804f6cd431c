"""The committed test photos (no leg selects on them) and figures by source photo."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.offline.datasets.photos import (
    TEST_SPLIT_FILE,
    committed_test_photos,
    draw_test_split,
    split_photos,
)
from services.offline.recognition.by_photo import by_photo_report, f1_of


def _meta(red_val: list[str], red_train: list[str]) -> dict:
    return {
        "train_photos": red_train,
        "val_photos": red_val,
        "sets": {"applebbch81": {"train_photos": red_train, "val_photos": red_val, "seed": 81}},
    }


def test_val_and_test_partition_the_held_out_photos(tmp_path: Path):
    test = committed_test_photos("applebbch81")
    assert len(test) == 10
    held = sorted([*test, "DSC_0001", "DSC_0002"])
    meta = _meta(held, ["DSC_9000"])
    images = tmp_path / "applebbch81" / "images"
    val = split_photos(meta, images, "val")
    tst = split_photos(meta, images, "test")
    assert set(val) == {"DSC_0001", "DSC_0002"}
    assert set(tst) == set(test)
    assert sorted(val + tst) == split_photos(meta, images, "heldout") == held


def test_a_model_trained_on_a_test_photo_cannot_report_test(tmp_path: Path):
    test = committed_test_photos("applebbch81")
    meta = _meta(["DSC_0001"], [test[0]])
    with pytest.raises(ValueError, match=TEST_SPLIT_FILE.name):
        split_photos(meta, tmp_path / "applebbch81" / "images", "test")


def test_the_committed_split_is_the_seeded_draw_from_the_shipped_models_held_out_photos():
    import json

    from services.runtime.onnx_meta import read_metadata
    from services.runtime.paths import REPO_ROOT

    doc = json.loads(TEST_SPLIT_FILE.read_text())
    sets = read_metadata(REPO_ROOT / "models" / "dasnet_int8.onnx")["split"]["sets"]
    held = {k: v["val_photos"] for k, v in sets.items()}
    assert draw_test_split(held, seed=doc["seed"]) == doc["sets"]


def test_by_photo_interval_resamples_photos_not_crops():
    # two photos: one perfect, one where nothing is found. Pooled F1 is in between; the interval spans
    # both extremes because a resample can draw the same photo twice.
    rep = by_photo_report({"A": (10, 10, 10), "B": (0, 5, 10)})
    assert rep["photos"] == 2
    assert rep["per_photo"]["A"]["f1"] == pytest.approx(1.0)
    assert rep["per_photo"]["B"]["f1"] == 0.0
    lo, hi = rep["f1_interval_90_by_photo"]
    assert lo == 0.0 and hi == pytest.approx(1.0)
    assert rep["f1_worst_photo"][0] == "B"
    pooled = f1_of(np.array([10, 0]), np.array([10, 5]), np.array([10, 10]))
    assert rep["f1_pooled"] == pytest.approx(float(pooled))


def test_identical_photos_give_a_point_interval():
    rep = by_photo_report({f"P{i}": (8, 10, 10) for i in range(6)})
    lo, hi = rep["f1_interval_90_by_photo"]
    assert lo == pytest.approx(hi) == pytest.approx(0.8)
