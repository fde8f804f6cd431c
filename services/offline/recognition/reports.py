"""Evaluation reports beyond the headline figures: larger frames, near apples, frames without apples and
pasted look-alikes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.offline.recognition.data import compose_canvases, zoom_frames
from services.offline.recognition.scoring import IOU_MATCH, Tally, box_iou


def _size_recalls(tally: Tally) -> dict[str, dict]:
    return tally.breakdown()["recall_by_size_px"]


def large_frame_report(model, images, sizes, thr: float, base: Tally, detect_fn=None) -> dict[str, object]:
    """Recall by apple size on frames composed of ``images`` vs on the images themselves (``base``)."""
    from tqdm import tqdm

    ref = _size_recalls(base)
    bd = base.breakdown()
    report: dict[str, object] = {
        "reference": {
            "frames": base.images,
            "recall_by_size_px": ref,
            "recall_on_crop_border": bd.get("recall_on_border"),
            "recall_interior": bd.get("recall_interior"),
        }
    }
    # apples on the border of their crop stay flagged inside a composed frame (the crop edge is then
    # inside the frame, next to grey or another crop)
    edge = []
    for img, b in images:
        h, w = img.shape[:2]
        b = np.asarray(b, np.float64).reshape(-1, 4)
        edge.append((b[:, 0] < 2) | (b[:, 1] < 2) | (b[:, 2] > w - 2) | (b[:, 3] > h - 2))
    for W, H in sizes:
        t = Tally()
        frames = compose_canvases(images, W, H)
        per = max(1, W // images[0][0].shape[1]) * max(1, H // images[0][0].shape[0]) if images else 1
        for k_frame, (frame, gt) in enumerate(tqdm(frames, desc=f"canvas {W}x{H}", unit="frame")):
            res = (
                detect_fn(frame, gt, False)
                if detect_fn is not None
                else model.detect(frame, with_masks=False)
            )
            k = res.scores >= thr
            on_edge = np.concatenate(edge[k_frame * per : (k_frame + 1) * per])
            t.add(res.boxes_xyxy[k], res.scores[k], gt, gt_on_edge=on_edge)
        m = t.at(thr)
        got = _size_recalls(t)
        bdt = t.breakdown()
        deltas = {
            k: round(got[k]["recall"] - ref[k]["recall"], 4)
            for k in ref
            if got[k]["recall"] is not None and ref[k]["recall"] is not None
        }
        report[f"{W}x{H}"] = {
            "frames": len(frames),
            "windows_per_frame": len(model.plan((H, W))),
            "mode": model.mode,
            "precision": m["precision"],
            "recall": m["recall"],
            "f1": m["f1"],
            "recall_by_size_px": got,
            "recall_delta_by_size": deltas,
            "recall_on_crop_border": bdt.get("recall_on_border"),
            "recall_interior": bdt.get("recall_interior"),
            "max_abs_delta": max((abs(v) for v in deltas.values()), default=None),
            "within_0.03": all(abs(v) <= 0.03 for v in deltas.values()),
        }
    return report


def near_report(detect_fn, images, zooms, canvases, thr: float, seed: int = 0) -> dict[str, object]:
    """Recall by apple size with the images upscaled (near apples): one frame per image and zoom. A
    detection on an apple left out (less than half of it in the frame) is not counted either way."""
    from tqdm import tqdm

    if len(canvases) < len(zooms):
        raise SystemExit(f"--zoom-canvas: give a frame size for each of the {len(zooms)} zoom factors")
    report: dict[str, object] = {}
    for z, (W, H) in zip(zooms, canvases):
        rng = np.random.default_rng(seed)
        t = Tally()
        for img, b in tqdm(images, desc=f"zoom {z:g}x in {W}x{H}", unit="frame"):
            frame, gt, left_out = zoom_frames(img, b, z, W, H, rng)
            r = detect_fn(frame, gt, False)
            k = r.scores >= thr
            pb, ps = r.boxes_xyxy[k], r.scores[k]
            if len(left_out) and len(pb):
                drop = box_iou(pb, left_out).max(1) >= IOU_MATCH
                pb, ps = pb[~drop], ps[~drop]
            t.add(pb, ps, gt, image_hw=(H, W))
        m = t.at(thr)
        bd = t.breakdown()
        report[f"{z:g}x_{W}x{H}"] = {
            "zoom": z,
            "frame": f"{W}x{H}",
            "frames": t.images,
            "apples": t.n_gt,
            "precision": m["precision"],
            "recall": m["recall"],
            "f1": m["f1"],
            "recall_by_size_px": bd["recall_by_size_px"],
            "recall_on_border": bd.get("recall_on_border"),
            "false_positives": bd["false_positives"],
        }
    return report


def negatives_report(model, folder: Path, thr: float) -> dict[str, object]:
    """Detections at the operating threshold on frames without apples: false positives per frame."""
    from services.offline.datasets.photos import read_rgb

    # an RGB-D folder keeps its depth PNGs beside the colour ones (the Kinect's frameN_depth.png): not frames
    files = sorted(
        p
        for p in Path(folder).iterdir()
        if p.suffix.lower() in (".jpg", ".jpeg", ".png") and "depth" not in p.stem
    )
    if not files:
        raise SystemExit(f"--negatives {folder}: no .jpg/.png frames there")
    counts = []
    for f in files:
        res = model.detect(read_rgb(f), with_masks=False)
        counts.append(int((res.scores >= thr).sum()))
    return {
        "folder": str(folder),
        "frames": len(files),
        "false_positives": int(sum(counts)),
        "false_positives_per_frame": sum(counts) / len(files),
        "per_frame": counts,
        "target_per_frame": 0.1,
    }


LOOKALIKE_HIT_IOU = 0.3  # a detection this close to a pasted look-alike's box counts as firing on it
LOOKALIKE_SEED = 190000  # + image index: the same look-alikes in the same places for every model


@dataclass
class LookalikeTally:
    """Per kind of pasted look-alike: how many were pasted and how many a detection at the threshold fired on."""

    pasted: dict[str, int] = field(default_factory=dict)
    fired: dict[str, int] = field(default_factory=dict)

    def add(self, placed: list[tuple[str, tuple[int, int, int, int]]], det_boxes: np.ndarray) -> None:
        for kind, bx in placed:
            self.pasted[kind] = self.pasted.get(kind, 0) + 1
            if len(det_boxes) and box_iou(np.asarray([bx], np.float32), det_boxes).max() >= LOOKALIKE_HIT_IOU:
                self.fired[kind] = self.fired.get(kind, 0) + 1

    def report(self) -> dict[str, dict[str, float]]:
        out = {}
        for kind in sorted(self.pasted):
            n, f = self.pasted[kind], self.fired.get(kind, 0)
            out[kind] = {"pasted": n, "fired": f, "rate": f / n}
        n, f = sum(self.pasted.values()), sum(self.fired.values())
        out["all"] = {"pasted": n, "fired": f, "rate": f / n if n else 0.0}
        return out
