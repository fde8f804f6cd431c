"""Precision/recall/F1 of Dasnet at box IoU >= 0.5 and mask IoU, beside the paper's Table 3.

``pomona eval recognition --images DIR --labels DIR`` (YOLO labels, e.g. the AppleBBCH81 layout) or
``--synthetic N`` (orchard_sim frames with true masks). Detections come from ``DasnetModel.detect``, the
same call the service makes. ``--split val`` restricts AppleBBCH81 to the source photos held out in training.
"""

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.offline.datasets.photos import SPLITS
from services.offline.recognition.data import iter_synth, iter_yolo, oracle_depth, parse_sizes
from services.offline.recognition.pictures import FalsePositiveGallery, MaskGallery, plot_sweep
from services.offline.recognition.reports import (
    LOOKALIKE_HIT_IOU,
    LOOKALIKE_SEED,
    LookalikeTally,
    large_frame_report,
    near_report,
    negatives_report,
)
from services.offline.recognition.scoring import IOU_MATCH, PAPER_TABLE3, SURFACE_TOL_M, Tally


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model", type=Path, default=None, help="ONNX model (default models/dasnet_int8.onnx, the service's)"
    )
    parser.add_argument("--images", type=Path, help="folder of images (YOLO layout)")
    parser.add_argument("--labels", type=Path, help="folder of YOLO label .txt files, one per image")
    parser.add_argument(
        "--split",
        choices=SPLITS,
        default="all",
        help="keep only the source photos of this split (the model's metadata split; for a model trained on "
        "several sets, the split of the set whose folder holds --images, e.g. applebbch76): val = the model's "
        "held-out photos less the committed test photos (services/offline/datasets/dasnet_test_split.json), test = "
        "those, heldout = both",
    )
    parser.add_argument(
        "--split-from",
        type=Path,
        default=None,
        help="take --split's photos from this ONNX file's metadata instead (e.g. the shipped model on a new "
        "leg's green validation photos)",
    )
    parser.add_argument("--synthetic", type=int, default=0, help="evaluate on N orchard_sim frames instead")
    parser.add_argument(
        "--synthetic-seed", type=int, default=100000, help="first seed of the synthetic frames"
    )
    parser.add_argument(
        "--zoom",
        default="",
        help="near-apple evaluation, e.g. '2,3': every image upscaled by each factor and cut to the frame of "
        "--zoom-canvas at the same position in the list (a seeded window), boxes scaled along",
    )
    parser.add_argument(
        "--zoom-canvas",
        default="1280x720,1920x1080",
        help="frame size for each --zoom factor (default 1280x720 for the first, 1920x1080 for the second)",
    )
    parser.add_argument(
        "--scale",
        choices=("fixed", "depth", "multi"),
        default="fixed",
        help="inference scale (the recognition service's scale.policy). Photos have no depth: 'depth' then "
        "uses a simulated canopy depth, the one at which a 75-mm apple has the median size of the image's "
        "labelled apples (an oracle: real canopies mix apple sizes); synthetic frames use their own depth",
    )
    parser.add_argument("--score-threshold", type=float, default=None, help="override the model's threshold")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--limit", type=int, default=0, help="evaluate at most this many images (0 = all)")
    parser.add_argument(
        "--link-jpeg",
        type=int,
        default=0,
        metavar="QUALITY",
        help="send each image through the link's compression first (camera_ingest.link: JPEG at this "
        "quality, depth zstd), as a frame to a worker on another box gets it (0: raw, default)",
    )
    parser.add_argument(
        "--link-subsampling",
        default="4:4:4",
        choices=("4:2:0", "4:2:2", "4:4:4"),
        help="with --link-jpeg: the JPEG's chroma subsampling (camera_ingest.link.jpeg_subsampling)",
    )
    parser.add_argument("--sweep", action="store_true", help="also print F1 over score thresholds")
    parser.add_argument("--out", type=Path, default=None, help="write the metrics JSON here")
    parser.add_argument(
        "--canvas",
        default="",
        help="also compose the images into larger frames of these sizes (e.g. 1280x720,1920x1080) and "
        "compare recall by apple size with the images as they are",
    )
    parser.add_argument(
        "--negatives",
        type=Path,
        default=None,
        help="folder of frames with no apples (e.g. ../shared/data/rgbd/redwood/color): false positives per frame",
    )
    parser.add_argument(
        "--lookalikes",
        type=int,
        default=0,
        help="also paste up to N synthetic look-alikes (tags, posts, balls, yellow leaves; seeded per image) "
        "onto each image away from its apples, and count per kind how many a detection fires on",
    )
    parser.add_argument("--plot", type=Path, default=None, help="write the F1-vs-threshold curve (PNG) here")
    parser.add_argument(
        "--mask-gallery",
        type=Path,
        default=None,
        help="with --synthetic: write a picture (PNG/JPEG) of true positives: the frame, the true mask (green), "
        "the model's mask (red), the ellipse inscribed in its box (blue)",
    )
    parser.add_argument(
        "--fp-gallery",
        type=Path,
        default=None,
        help="write a picture (PNG, or JPEG by the suffix) of the false positives at the operating threshold, background ones "
        "(IoU < 0.1 with every labelled apple) first, then near misses (IoU 0.3-0.5)",
    )


def _counts(m: dict[str, float], n_gt: int) -> tuple[int, int, int]:
    return int(m["tp"]), int(m["detections"]), int(n_gt)


class Detector:
    """The model at the ``--scale`` policy (photos have no depth: the simulated canopy of ``oracle_depth``),
    logging which scale each image ran at."""

    def __init__(self, model, policy_name: str) -> None:
        from services.recognition.config import ScalePolicy

        self.model = model
        self.policy = ScalePolicy(policy=policy_name or "fixed")
        self.scale_log: dict[str, int] = {}

    def __call__(self, img, gt, with_masks, depth_fx=None):
        if self.policy.policy == "fixed":
            return self.model.detect(img, with_masks=with_masks)
        depth, fx = (
            depth_fx
            if depth_fx is not None
            else oracle_depth(img.shape[:2], gt, self.policy.apple_diameter_m)
        )
        r, choice = self.model.detect_scaled(img, self.policy, depth, 0.001, fx, with_masks)
        key = choice.reason if choice.reason != "depth" else "depth"
        self.scale_log[key] = self.scale_log.get(key, 0) + 1
        self.scale_log["_sum_scale"] = self.scale_log.get("_sum_scale", 0) + choice.scales[0]
        return r

    def scale_report(self) -> dict[str, object]:
        n_runs = sum(v for k, v in self.scale_log.items() if not k.startswith("_"))
        return {
            "scale_choices": {k: v for k, v in self.scale_log.items() if not k.startswith("_")},
            "mean_first_scale": self.scale_log.get("_sum_scale", 0) / max(n_runs, 1),
        }


@dataclass
class Evaluation:
    """What one pass over the images collects."""

    tally: Tally = field(default_factory=Tally)  # every detection (the sweep re-scores them)
    tally_thr: Tally = field(default_factory=Tally)  # at the operating threshold, with masks
    per_photo: dict[str, Tally] = field(default_factory=dict)
    kept_images: list = field(default_factory=list)  # (image, boxes) for --canvas / --zoom
    lookalikes: LookalikeTally = field(default_factory=LookalikeTally)
    gallery: FalsePositiveGallery | None = None
    mask_gallery: MaskGallery | None = None


def evaluate_images(args, detect: Detector, images, total, thr: float) -> Evaluation:
    from tqdm import tqdm

    ev = Evaluation(
        gallery=FalsePositiveGallery() if args.fp_gallery else None,
        mask_gallery=MaskGallery() if getattr(args, "mask_gallery", None) else None,
    )
    for n, (img, gt, gt_masks, depth_fx, spheres, photo) in enumerate(
        tqdm(images, total=total, desc="eval recognition", unit="img")
    ):
        if args.canvas or args.zoom:
            ev.kept_images.append((img, gt))
        res = detect(img, gt, gt_masks is not None, depth_fx)
        ev.tally.add(res.boxes_xyxy, res.scores, gt)
        k = res.scores >= thr
        kept_masks = [res.masks[i] for i in np.nonzero(k)[0]] if gt_masks is not None else None
        ev.tally_thr.add(
            res.boxes_xyxy[k],
            res.scores[k],
            gt,
            kept_masks,
            gt_masks,
            image_hw=img.shape[:2],
            spheres=spheres,
        )
        if photo is not None:
            ev.per_photo.setdefault(photo, Tally()).add(res.boxes_xyxy[k], res.scores[k], gt)
        if ev.gallery is not None:
            ev.gallery.add(img, res.boxes_xyxy[k], res.scores[k], gt)
        if ev.mask_gallery is not None and gt_masks is not None:
            ev.mask_gallery.add(img, res.boxes_xyxy[k], res.scores[k], kept_masks, gt, gt_masks)
        if args.lookalikes:
            from services.offline.recognition.lookalikes import paste_hard_negatives

            rng = np.random.default_rng(LOOKALIKE_SEED + n)
            fs = detect.model.frame_scale
            side = (12.0 / fs, 120.0 / fs)  # frame px of the training's range
            pasted, placed = paste_hard_negatives(img, gt, rng, args.lookalikes, side_px=side)
            r2 = detect(pasted, gt, False, depth_fx)
            ev.lookalikes.add(placed, r2.boxes_xyxy[r2.scores >= thr])
    return ev


def headline(ev: Evaluation, thr: float) -> dict[str, object]:
    """The figures at the operating threshold (beside the paper's Table 3)."""
    t = ev.tally_thr
    m = t.at(thr)

    def mean(v):
        return float(np.mean(v)) if v else None

    out = {
        "score_threshold": thr,
        "iou_match": IOU_MATCH,
        "precision": m["precision"],
        "recall": m["recall"],
        "f1": m["f1"],
        "iou_mask": mean(t.mask_ious),
        "iou_mask_box_ellipse_baseline": mean(t.ellipse_ious),
        "mask_points_on_apple": mean(t.mask_on_apple),
        "mask_points_on_apple_box_ellipse_baseline": mean(t.ellipse_on_apple),
        "mask_points_on_apple_tol_m": SURFACE_TOL_M,
        "images": ev.tally.images,
        "instances": ev.tally.n_gt,
        "detections": m["detections"],
        "true_positives": m["tp"],
        "paper_table3": PAPER_TABLE3,
        "breakdown_at_threshold": t.breakdown(),
    }
    if ev.per_photo:
        from services.offline.recognition.by_photo import by_photo_report

        out["by_photo"] = by_photo_report({p: _counts(x.at(thr), x.n_gt) for p, x in ev.per_photo.items()})
    return out


def extra_reports(args, detect: Detector, ev: Evaluation, thr: float) -> dict[str, object]:
    """--sweep, --canvas, --zoom, --lookalikes and --negatives (the model now at the operating threshold)."""
    out: dict[str, object] = {}
    model = detect.model
    model.score_threshold = thr
    if args.sweep:
        out["sweep"] = {f"{t:.3f}": ev.tally.at(float(t)) for t in np.round(np.arange(0.1, 0.91, 0.05), 2)}
    if args.canvas:
        sizes = parse_sizes(args.canvas)
        out["large_frames"] = large_frame_report(model, ev.kept_images, sizes, thr, ev.tally_thr, detect)
    if args.zoom:
        zooms = [float(v) for v in str(args.zoom).split(",") if v.strip()]
        canvases = parse_sizes(args.zoom_canvas, "--zoom-canvas")
        out["near"] = near_report(detect, ev.kept_images, zooms, canvases, thr)
    if args.lookalikes:
        out["lookalikes"] = {
            "per_image": args.lookalikes,
            "hit_iou": LOOKALIKE_HIT_IOU,
            **ev.lookalikes.report(),
        }
    if args.negatives:
        out["no_apples"] = negatives_report(model, args.negatives, thr)
    return out


def write_pictures(args, ev: Evaluation, out: dict, name: str, source: str, thr: float) -> None:
    if args.plot:
        title = f"{name} on {source}: {ev.tally.images} images, {ev.tally.n_gt} apples"
        plot_sweep(ev.tally, thr, args.plot, title)
    if ev.mask_gallery is not None:
        ev.mask_gallery.write(
            args.mask_gallery,
            f"{name} on {source}: frame | true mask | model mask (IoU {out['iou_mask']:.3f}) | "
            f"box ellipse ({out['iou_mask_box_ellipse_baseline']:.3f})",
        )
        out["mask_gallery"] = str(args.mask_gallery)
    if ev.gallery is not None:
        ev.gallery.write(args.fp_gallery, f"false positives of {name} at threshold {thr:.3f} on {source}")
        out["fp_gallery"] = str(args.fp_gallery)


def over_the_link(images, jpeg_quality: int, subsampling: str = "4:4:4"):
    """Each image (and depth, where it has one) as recognition gets it from a camera on another box:
    through image_transport's compress and decompress, the wire's own path."""
    from proto.v1 import messages as m
    from services.runtime.image_transport import FrameCodec, LinkCompression, decompress

    codec = FrameCodec(LinkCompression("always", jpeg_quality, subsampling))
    for img, gt, gt_masks, depth_fx, spheres, photo in images:
        h, w = img.shape[:2]
        depth = depth_fx[0] if depth_fx is not None else np.zeros((h, w), np.uint16)
        frame = m.Frame(
            header=m.make_header(m.Frame.SCHEMA, "eval", "cam0", 0, 0),
            color=np.ascontiguousarray(img),
            depth=np.asarray(depth, np.uint16),
            intrinsics=m.CameraIntrinsics(fx=1.0, fy=1.0, cx=w / 2, cy=h / 2, width=w, height=h),
        )
        back = decompress(codec.compress(frame))
        depth_fx = (back.depth, depth_fx[1]) if depth_fx is not None else None
        yield back.color, gt, gt_masks, depth_fx, spheres, photo


def run(args: argparse.Namespace) -> int:
    from services.offline.recognition.console import print_report
    from services.recognition.model import DasnetModel, default_model_path

    path = args.model or default_model_path()
    model = DasnetModel.load(path, intra_op_threads=args.threads, score_threshold=args.score_threshold)
    if args.synthetic:
        source, images, total = "synthetic (services.orchard_sim)", iter_synth(args), args.synthetic
    else:
        if not (args.images and args.labels):
            raise SystemExit("give --images DIR --labels DIR, or --synthetic N")
        source, images, total = f"{args.images} ({args.split})", iter_yolo(args, model.metadata), None
    if getattr(args, "link_jpeg", 0):
        sub = getattr(args, "link_subsampling", "4:4:4")
        images = over_the_link(images, args.link_jpeg, sub)
        source += f", through the link's compression (JPEG quality {args.link_jpeg} {sub}, depth zstd)"
    if getattr(args, "mask_gallery", None) and not args.synthetic:
        raise SystemExit("--mask-gallery needs --synthetic (only synthetic frames have true masks)")
    # Detect once at a low threshold: the sweep re-scores these; the reported figures (and the masks) use
    # only the detections at the operating threshold.
    thr = float(
        args.score_threshold if args.score_threshold is not None else model.metadata["score_threshold"]
    )
    model.score_threshold = min(0.05, thr)
    detect = Detector(model, getattr(args, "scale", "fixed"))
    ev = evaluate_images(args, detect, images, total, thr)
    out = {"model": str(path), "source": source, **headline(ev, thr)}
    out["inference"] = {
        "mode": model.mode,
        "scale_policy": detect.policy.policy,
        "frame_scale": model.frame_scale,
        "tile_px": model.input_size,
        "tile_overlap_px": model.tile_overlap_px,
    }
    out.update(extra_reports(args, detect, ev, thr))
    if detect.policy.policy != "fixed" and detect.scale_log:  # every image run, the reports' included
        out["inference"].update(detect.scale_report())
    write_pictures(args, ev, out, path.name, source, thr)
    print_report(out, source)
    if args.plot:
        print(f"wrote {args.plot}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2))
        print(f"wrote {args.out}")
    return 0
