"""Inputs for ``pomona infer`` on a 1920x1080 frame and on a 640-px crop inside it, from real validation
crops: ``python -m services.offline.infer_demo OUT`` writes crop640 and frame1080 (colour PNG, flat 1 m
16-bit depth PNG, intrinsics JSON), the frame composed of three consecutive validation crops as
``pomona eval recognition --canvas`` composes them; ``--compare OUT`` then matches the fruits of the two
``pomona infer --out OUT/<name>.out.json`` results."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SEED = 1


def make(out: Path, first: int) -> int:
    import cv2

    from services.offline.datasets.photos import list_yolo_pairs, photo_id, read_rgb
    from services.offline.recognition.data import compose_canvases
    from services.recognition.model import default_model_path
    from services.runtime.onnx_meta import read_metadata
    from services.runtime.paths import data_dir

    root = data_dir() / "applebbch81"
    if not (root / "images").is_dir():
        print(f"infer_demo: {root / 'images'} not found (set POMONA_DATA_DIR)", file=sys.stderr)
        return 2
    val = set(read_metadata(default_model_path())["split"]["val_photos"])
    pairs = [p for p in list_yolo_pairs(root / "images", root / "labels") if photo_id(p[0].name) in val]
    pairs = pairs[first : first + 3]
    imgs = [(read_rgb(p[0]), np.zeros((0, 4), np.float32)) for p in pairs]
    frame = compose_canvases(imgs, 1920, 1080, seed=SEED)[0][0]
    out.mkdir(parents=True, exist_ok=True)
    for name, img in (("frame1080", frame), ("crop640", imgs[0][0])):
        h, w = img.shape[:2]
        cv2.imwrite(str(out / f"{name}.png"), np.ascontiguousarray(img[..., ::-1]))
        cv2.imwrite(str(out / f"{name}_depth.png"), np.full((h, w), 1000, np.uint16))
        intr = {"fx": 1000.0, "fy": 1000.0, "cx": w / 2, "cy": h / 2, "width": w, "height": h}
        (out / f"{name}_intrinsics.json").write_text(json.dumps(intr))
    print(f"wrote {out}: crop640 = {pairs[0][0].name}, frame1080 = {', '.join(p[0].name for p in pairs)}")
    return 0


def compare(out: Path) -> int:
    rng = np.random.default_rng(SEED)  # the offset compose_canvases drew for the crop block
    ox, oy = int(rng.integers(0, 1920 - 3 * 640 + 1)), int(rng.integers(0, 1080 - 640 + 1))
    crop = [f["box_xyxy"] for f in json.loads((out / "crop640.out.json").read_text())["fruits"]]
    big = [f["box_xyxy"] for f in json.loads((out / "frame1080.out.json").read_text())["fruits"]]
    b = np.asarray(big, np.float64).reshape(-1, 4) - [ox, oy, ox, oy]
    for c in np.asarray(crop, np.float64).reshape(-1, 4):
        ix = np.clip(np.minimum(c[2], b[:, 2]) - np.maximum(c[0], b[:, 0]), 0, None)
        iy = np.clip(np.minimum(c[3], b[:, 3]) - np.maximum(c[1], b[:, 1]), 0, None)
        inter = ix * iy
        iou = inter / ((c[2] - c[0]) * (c[3] - c[1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter)
        k = int(np.argmax(iou)) if len(b) else -1
        best = f"{iou[k]:.2f} with {np.round(b[k]).tolist()}" if k >= 0 else "none"
        print(f"crop fruit {np.round(c).tolist()}: best IoU in the frame {best}")
    n = sum(1 for c in crop if len(b) and _best(np.asarray(c), b) >= 0.5)
    print(
        f"{n} of {len(crop)} crop fruits found in the 1920x1080 frame at IoU >= 0.5; {len(big)} in the frame"
    )
    return 0


def _best(c, b):
    ix = np.clip(np.minimum(c[2], b[:, 2]) - np.maximum(c[0], b[:, 0]), 0, None)
    iy = np.clip(np.minimum(c[3], b[:, 3]) - np.maximum(c[1], b[:, 1]), 0, None)
    inter = ix * iy
    return float(
        (inter / ((c[2] - c[0]) * (c[3] - c[1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter)).max()
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="folder for the files")
    p.add_argument("--first", type=int, default=40, help="index of the first validation crop (default 40)")
    p.add_argument("--compare", action="store_true", help="match the two pomona infer results in OUT")
    args = p.parse_args(argv)
    return compare(args.out) if args.compare else make(args.out, args.first)


if __name__ == "__main__":
    raise SystemExit(main())
