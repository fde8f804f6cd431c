"""Mine a model's false positives on the training photos: what would a hard-negative set of them hold?

``python -m exporters.dasnet.mine_negatives --config small_ft_mix --out /tmp/pomona_mined_fp`` runs the
model (default: the shipped int8 file, fixed frame scale, its own threshold) over the *training* crops of
every photo set the config trains on (never the validation photos) and keeps each detection whose box
overlaps no labelled apple (box IoU < ``--max-iou``). It writes ``fp_NNNNN.png`` (the RGB patch under the
box), ``index.json`` (source crop, box, score, best IoU) and ``sheet.jpg`` (the most confident patches
first, to look at before any of them is trained on as background).

On the shipped model most confident ones are apples the labels leave out (blurred apples behind the row,
rotten ones, clusters), so training does not paste them back (models/dasnet.md, "Mined false positives").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="small_ft_mix", help="variant whose photo sets and splits are mined")
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: the shipped int8 file)")
    p.add_argument("--out", type=Path, default=Path("/tmp/pomona_mined_fp"), help="folder to write")
    p.add_argument("--data-dir", type=Path, default=None, help="default: services.runtime.paths.data_dir()")
    p.add_argument("--max-iou", type=float, default=0.1, help="a detection below this IoU with every label")
    p.add_argument("--min-side-px", type=float, default=10.0, help="smaller boxes are not kept")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    args = p.parse_args(argv)

    import cv2
    import numpy as np
    from tqdm import tqdm

    from exporters.dasnet.config import load_config
    from exporters.dasnet.train import real_sets
    from services.offline.training_api import box_iou, read_yolo_labels, split_sets
    from services.recognition.model import DasnetModel, default_model_path
    from services.runtime.paths import data_dir

    cfg = load_config(args.config)
    model = DasnetModel.load(args.model or default_model_path(), intra_op_threads=args.threads)
    splits = split_sets(args.data_dir or data_dir(), real_sets(cfg))
    pairs = [(name, img, lab) for name, sp in splits.items() for img, lab in sp["train_pairs"]]
    args.out.mkdir(parents=True, exist_ok=True)
    for old in args.out.glob("fp_*.png"):
        old.unlink()
    index, patches = [], []
    for set_name, img_path, lab_path in tqdm(pairs, desc="mine false positives", unit="crop"):
        bgr = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SystemExit(f"{img_path}: not an image")
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        gt, _ = read_yolo_labels(lab_path, rgb.shape[1], rgb.shape[0])
        res = model.detect(rgb, with_masks=False)
        if not len(res.boxes_xyxy):
            continue
        best = box_iou(res.boxes_xyxy, gt).max(1) if len(gt) else np.zeros(len(res.boxes_xyxy))
        for box, score, iou in zip(res.boxes_xyxy, res.scores, best):
            x0, y0, x1, y1 = (round(float(v)) for v in box)
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, rgb.shape[1]), min(y1, rgb.shape[0])
            if iou >= args.max_iou or min(x1 - x0, y1 - y0) < args.min_side_px:
                continue
            name = f"fp_{len(index):05d}.png"
            patch = rgb[y0:y1, x0:x1]
            cv2.imwrite(str(args.out / name), patch[..., ::-1])
            patches.append(patch)
            index.append(
                {
                    "file": name,
                    "set": set_name,
                    "crop": img_path.name,
                    "box_xyxy": [x0, y0, x1, y1],
                    "score": round(float(score), 3),
                    "best_iou": round(float(iou), 3),
                }
            )
    (args.out / "index.json").write_text(json.dumps({"model": str(model.path), "patches": index}, indent=1))
    tile, cols = 64, 16
    by_score = sorted(range(len(index)), key=lambda k: -index[k]["score"])
    shown = [patches[k] for k in by_score[: cols * 8]]
    if shown:
        rows = -(-len(shown) // cols)
        sheet = np.full((rows * tile, cols * tile, 3), 255, np.uint8)
        for k, patch in enumerate(shown):
            f = tile / max(patch.shape[:2])
            small = cv2.resize(patch, (max(round(patch.shape[1] * f), 1), max(round(patch.shape[0] * f), 1)))
            r, c = divmod(k, cols)
            sheet[r * tile : r * tile + small.shape[0], c * tile : c * tile + small.shape[1]] = small
        cv2.imwrite(str(args.out / "sheet.jpg"), sheet[..., ::-1])
    print(f"{len(index)} false positives from {len(pairs)} training crops -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
