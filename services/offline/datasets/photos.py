"""Readers for the real photo sets (AppleBBCH81 YOLO labels) and the by-photo split: numpy + OpenCV only.

Used by the evaluation and benchmark commands on the box and by ``exporters.dasnet`` for training; the
import goes one way (``exporters`` may import ``services``, never the reverse).
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
# The test photos: half of each set's held-out photos (seeded, drawn once from the validation photos every
# leg since leg 3 was trained without), committed so that no leg selects on them. ``--split val`` is the
# held-out photos less these; ``--split test`` these; ``--split heldout`` both (the earlier cards' "val").
TEST_SPLIT_FILE = Path(__file__).with_name("dasnet_test_split.json")
SPLITS = ("all", "train", "val", "test", "heldout")


def photo_id(name: str) -> str:
    """Source photo of an AppleBBCH81 crop: the first two '_' parts (``DSC_1042_17kv1r16k_3`` -> ``DSC_1042``)."""
    parts = Path(name).stem.split("_")
    return "_".join(parts[:2])


def list_yolo_pairs(images_dir: Path, labels_dir: Path) -> list[tuple[Path, Path]]:
    """(image, label) pairs; an image without a label file is an error (it would count as 'no apple')."""
    if not images_dir.is_dir():
        raise FileNotFoundError(f"{images_dir}: images folder not found")
    if not labels_dir.is_dir():
        raise FileNotFoundError(f"{labels_dir}: labels folder not found")
    pairs = []
    for img in sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        lab = labels_dir / (img.stem + ".txt")
        if not lab.is_file():
            raise FileNotFoundError(f"{lab}: label file missing for image {img.name}")
        pairs.append((img, lab))
    return pairs


def split_by_photo(names: list[str], val_photos: int, seed: int) -> tuple[list[str], list[str]]:
    """Seeded split of the source photos: returns (train_photos, val_photos), each sorted."""
    photos = sorted({photo_id(n) for n in names})
    if not 0 < val_photos < len(photos):
        raise ValueError(f"val_photos={val_photos}: need 0 < val_photos < {len(photos)} source photos")
    rng = random.Random(seed)
    val = sorted(rng.sample(photos, val_photos))
    train = sorted(set(photos) - set(val))
    return train, val


def read_yolo_labels(path: Path, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """YOLO ``cls cx cy w h`` (normalised) -> (boxes (K, 4) float32 xyxy px, class_ids (K,) int32)."""
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 5:
            raise ValueError(f"{path}:{lineno}: expected 'cls cx cy w h', got {line!r}")
        rows.append([float(v) for v in parts])
    if not rows:
        return np.zeros((0, 4), np.float32), np.zeros((0,), np.int32)
    a = np.asarray(rows, np.float64)
    cx, cy, w, h = a[:, 1] * width, a[:, 2] * height, a[:, 3] * width, a[:, 4] * height
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1).astype(np.float32)
    return boxes, a[:, 0].astype(np.int32)


def read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: not a readable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def split_sets(data_root: Path, sets: list[tuple[str, int, int]]) -> dict[str, dict[str, object]]:
    """Split each photo set (``(folder name, val photo count, seed)``) by its own source photos.

    Returns ``{name: {"train_photos", "val_photos", "seed", "train_pairs", "val_pairs"}}``. Photo ids repeat
    across sets (both camera rolls have a ``DSC_1081``), so a split is only meaningful inside its set."""
    out: dict[str, dict[str, object]] = {}
    for name, n_val, seed in sets:
        root = Path(data_root) / name
        pairs = list_yolo_pairs(root / "images", root / "labels")
        train_ph, val_ph = split_by_photo([p[0].name for p in pairs], n_val, seed)
        tr, va = set(train_ph), set(val_ph)
        out[name] = {
            "train_photos": train_ph,
            "val_photos": val_ph,
            "seed": seed,
            "train_pairs": [p for p in pairs if photo_id(p[0].name) in tr],
            "val_pairs": [p for p in pairs if photo_id(p[0].name) in va],
        }
    return out


def committed_test_photos(set_name: str, path: Path = TEST_SPLIT_FILE) -> list[str]:
    """The committed test photos of one photo set (empty for a set without any)."""
    sets = json.loads(path.read_text())["sets"]
    return list(sets.get(set_name, []))


def draw_test_split(heldout: dict[str, list[str]], seed: int = 2026) -> dict[str, list[str]]:
    """Half of each set's held-out photos (rounded down), seeded: how ``TEST_SPLIT_FILE`` was drawn."""
    rng = random.Random(seed)
    return {k: sorted(rng.sample(sorted(v), len(v) // 2)) for k, v in sorted(heldout.items())}


def set_name_of(images_dir: Path | str) -> str:
    """The photo set an images folder belongs to: the folder above ``images/`` (or the folder itself)."""
    p = Path(images_dir).resolve()
    return p.parent.name if p.name == "images" else p.name


def split_photos(split_meta: dict, images_dir: Path | str, which: str) -> list[str] | None:
    """``which`` of ``SPLITS`` for the set of ``images_dir``: ``train``, ``heldout`` (the model's validation
    photos), ``val`` (held out less the committed test photos: what legs are compared on) or ``test`` (the
    committed test photos; an error if the model trained on one)."""
    if which in ("val", "test"):
        held = split_photos(split_meta, images_dir, "heldout")
        if held is None:
            return None
        test = set(committed_test_photos(set_name_of(images_dir)))
        if which == "val":
            return [p for p in held if p not in test]
        trained = set(split_photos(split_meta, images_dir, "train") or [])
        if test & trained:
            raise ValueError(
                f"{TEST_SPLIT_FILE.name}: the model trained on test photos {sorted(test & trained)[:3]}"
            )
        return [p for p in held if p in test]
    return _model_split(split_meta, images_dir, "val" if which == "heldout" else which)


def _model_split(split_meta: dict, images_dir: Path | str, which: str) -> list[str] | None:
    """The ``which`` (``train``/``val``) photos of the set that ``images_dir`` belongs to, from a model's
    metadata ``split``: ``split["sets"][<set folder>]`` when the model was trained on several sets (the set is
    the folder above ``images/``, e.g. ``applebbch76``), else the top-level list (the AppleBBCH81 split of
    models trained on it alone). None when the metadata has no such list."""
    p = Path(images_dir).resolve()
    sets = split_meta.get("sets") or {}
    if sets:
        for cand in (p.parent.name, p.name):
            if cand in sets:
                return list(sets[cand].get(f"{which}_photos", []))
        return None
    # a single-set model: its split is AppleBBCH81's; any other set was never split (nor trained on)
    if "applebbch81" not in (p.parent.name, p.name):
        return None
    lst = split_meta.get(f"{which}_photos")
    return None if lst is None else list(lst)
