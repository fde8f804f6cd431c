"""Export a Dasnet checkpoint to ONNX (pinned opset, uint8 RGB in, decoded candidates out), check parity
with torch on random inputs, pick the score threshold on the validation photos, and write the metadata.

``pomona export dasnet --checkpoint /tmp/pomona_runs/dasnet_small/last.pt --out models/dasnet.onnx``
Optionally ``--int8 models/dasnet_int8.onnx``: static QDQ per-channel quantisation calibrated on real
training photos. A model without a checkpoint (random weights, for timing) is ``--random-config r50_paper``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

CLASSES = ["apple"]
NMS_IOU = 0.5
MAX_DETECTIONS = 100


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, default=None, help="last.pt of a training run")
    parser.add_argument("--random-config", default=None, help="export random weights of this config (timing)")
    parser.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    parser.add_argument("--weights", choices=("ema", "model"), default="ema", help="which weights to export")
    parser.add_argument("--int8", type=Path, default=None, help="also write a static-int8 (QDQ) model here")
    parser.add_argument(
        "--calib-images", type=int, default=64, help="real training photos for int8 calibration"
    )
    parser.add_argument(
        "--score-threshold",
        type=float,
        default=None,
        help="fix the threshold instead of picking the F1-best one on the validation photos",
    )
    parser.add_argument("--no-val", action="store_true", help="skip the validation-split evaluation")
    parser.add_argument(
        "--fp16",
        type=Path,
        default=None,
        help="also write the exported weights as an fp16 state dict (models/dasnet_weights.fp16.pt: "
        "the file a later training leg starts from with train dasnet --init)",
    )
    parser.add_argument(
        "--dynamic",
        action="store_true",
        help="free input height/width (always on for models with net.image_scale > 0)",
    )
    parser.add_argument(
        "--data-dir", type=Path, default=None, help="default: services.runtime.paths.data_dir()"
    )
    parser.add_argument(
        "--keep-metadata",
        type=Path,
        default=None,
        help="folder of the files this export re-makes from the same weights (e.g. models/): each written "
        "file keeps the metadata of the file of its name there (threshold, metrics, split, training data), "
        "with only the input format, the parity and the git revision new; use with --no-val",
    )


def build(
    checkpoint: Path | None, random_config: str | None, weights: str = "ema", input_size: int | None = None
):
    """-> (torch DasnetExport in eval mode, DasnetConfig, checkpoint dict or None)."""
    import torch

    from exporters.dasnet.config import from_dict, load_config
    from exporters.dasnet.model import Dasnet, DasnetExport

    if checkpoint is not None:
        ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
        cfg = from_dict(ck["config"], where=f"{checkpoint}:config")
        net = Dasnet(cfg.net)
        net.load_state_dict(ck[weights])
    elif random_config is not None:
        ck, cfg = None, load_config(random_config)
        if input_size:
            cfg.net.input_size = input_size
            cfg.name = f"{cfg.name}_{input_size}"
        torch.manual_seed(0)
        net = Dasnet(cfg.net)
    else:
        raise SystemExit("give --checkpoint or --random-config")
    return DasnetExport(net.eval()).eval(), cfg, ck


def to_onnx(wrap, input_size: int, path: Path, dynamic: bool = False) -> None:
    """``dynamic``: height and width of ``image_u8`` are free (multiples of 32), so the runtime can run a
    whole frame at the model's frame scale; else the input is fixed (B, S, S, 3). A batched ``wrap`` (the
    default) has a free batch axis on the input and on every output (one session call for the frames of
    several cameras); an unbatched one is the older (1, ...) format."""
    import torch

    from exporters.onnx_common import ONNX_OPSET

    path.parent.mkdir(parents=True, exist_ok=True)
    dummy = torch.zeros(1, input_size, input_size, 3, dtype=torch.uint8)
    names = ["boxes", "scores", "class_ids", "mask_logits"]
    if wrap.net.protos is not None:
        names.append("mask_protos")
    batched = getattr(wrap, "batched", False)
    lead = 1 if batched else 0  # the candidates axis of the per-candidate outputs
    axes: dict = {}
    if batched:
        axes = {k: {0: "batch"} for k in ["image_u8", *names]}
    if dynamic:
        axes.setdefault("image_u8", {}).update({1: "height", 2: "width"})
        for k in ("boxes", "scores", "class_ids", "mask_logits"):
            axes.setdefault(k, {})[lead] = "candidates"
        if wrap.net.protos is not None:
            axes.setdefault("mask_protos", {}).update({lead + 1: "proto_height", lead + 2: "proto_width"})
    with torch.no_grad():
        torch.onnx.export(
            wrap,
            (dummy,),
            str(path),
            opset_version=ONNX_OPSET,
            dynamo=False,
            input_names=["image_u8"],
            output_names=names,
            dynamic_axes=axes or None,
        )


def parity(wrap, onnx_path: Path, input_size: int, n: int = 3, seed: int = 0) -> dict[str, float]:
    """Max abs difference torch vs onnxruntime over ``n`` random uint8 images, per output (dynamic-shape
    models also at a non-square size; a batched model also on the first two images as one batch of 2)."""
    import onnxruntime as ort
    import torch

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    shape = sess.get_inputs()[0].shape
    dynamic = not all(isinstance(d, int) for d in shape[1:3])
    rng = np.random.default_rng(seed)
    worst = {o.name: 0.0 for o in sess.get_outputs()}
    feeds = []
    for i in range(n):
        h, w = (input_size, input_size) if not (dynamic and i % 2) else (input_size - 64, input_size + 96)
        feeds.append(rng.integers(0, 256, (1, h, w, 3), dtype=np.uint8))
    if not isinstance(shape[0], int) and n >= 2:
        same = [x for x in feeds if x.shape == feeds[0].shape][:2]
        if len(same) == 2:
            feeds.append(np.concatenate(same))
    for x in feeds:
        with torch.no_grad():
            ref = [t.numpy() for t in wrap(torch.from_numpy(x))]
        got = sess.run(None, {"image_u8": x})
        for k, a, b in zip(worst, ref, got):
            worst[k] = max(worst[k], float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)))))
    return worst


def metadata(cfg, ck, score_threshold: float, metrics: dict | None, extra: dict | None = None) -> dict:
    from exporters.dasnet.model import STRIDES, describe_backbone, pixel_stats
    from exporters.onnx_common import git_revision
    from services.recognition.model import FORMAT_VERSION

    meta = {
        "model": "dasnet",
        "format_version": FORMAT_VERSION,
        "variant": cfg.name,
        "input_size": cfg.net.input_size,
        "input": "image_u8 (batch, h, w, 3) uint8 RGB: each frame resized by image_scale, padded (fill 114) "
        "to a multiple of 32 px (dynamic models) or cut into S x S tiles; outputs keep the batch axis first",
        "image_scale": round(cfg.net.frame_scale(), 6),
        "image_scale_note": "network px per camera-frame px the model was trained at",
        "classes": CLASSES,
        "strides": list(STRIDES),
        "anchors_px": [round(a, 3) for a in cfg.net.scaled_anchors_px()],
        "anchors_note": f"paper anchors {list(cfg.net.anchors_px)} px at {cfg.net.anchor_ref_px:.0f} px, "
        f"scaled by input_size / {cfg.net.anchor_ref_px:.0f}",
        "normalisation": {
            "mean_rgb": list(pixel_stats(cfg.net)[0]),
            "std_rgb": list(pixel_stats(cfg.net)[1]),
            "in_graph": True,
        },
        "mask_size": cfg.net.mask_size,
        "mask_head": cfg.net.mask_head,
        "score_threshold": score_threshold,
        "nms_iou": NMS_IOU,
        "max_detections": MAX_DETECTIONS,
        "backbone": f"{describe_backbone(cfg.net)}, FPN {cfg.net.fpn_channels}",
        "git_revision": git_revision(),
        "config": cfg.to_dict(),
    }
    if cfg.net.mask_head == "protos":
        from exporters.dasnet.model import PROTO_STRIDE

        meta["mask_proto_stride"] = PROTO_STRIDE
        meta["mask_note"] = (
            "mask_logits are K prototype coefficients per candidate; mask_protos (K, h/stride, w/stride); "
            "a mask's M x M logits are the coefficients' sum of the prototypes sampled bilinearly at the grid "
            "cells' centres over its box (services.recognition.model.grid_logits_from_protos)"
        )
    if ck is not None:
        meta["training_data"] = {
            "real": "AppleBBCH81 dev subset (../shared/data/applebbch81)"
            + "".join(f" + {k}" for k in (ck["split"].get("sets") or {}) if k != "applebbch81")
            + ", boxes only, each set split by its own source photos",
            "synthetic_pool_frames": ck.get("synth_frames_pool", 0),
            "synthetic_per_epoch": cfg.train.synth_frames,
            "epochs": ck["epoch"] + 1,
            "train_seconds": round(float(ck.get("train_seconds", 0.0)), 1),
            "mask_supervision": "true masks on synthetic frames (w=1); inscribed ellipse in the box on real "
            f"photos (w={cfg.loss.w_mask_real_ellipse})",
        }
        meta["split"] = ck["split"]
    else:
        meta["training_data"] = "none: random weights (timing only)"
    if metrics is not None:
        meta["metrics"] = metrics
    if extra:
        meta.update(extra)
    return meta


def _set_photos(split, which: str) -> dict[str, list[str]]:
    """{set folder: photos} of a checkpoint's split (``sets`` for several sets; else AppleBBCH81's lists);
    a bare list is AppleBBCH81's."""
    if isinstance(split, (list, tuple)):
        return {"applebbch81": list(split)}
    sets = split.get("sets")
    if sets:
        return {k: list(v[f"{which}_photos"]) for k, v in sets.items()}
    return {"applebbch81": list(split[f"{which}_photos"])}


def val_tally(onnx_path: Path, split, data_root: Path, threads: int = 2, per_set: dict | None = None):
    """Evaluate an ONNX file on the validation photos (held out, less the committed test photos) of every set
    of ``split`` (a checkpoint's split dict, or a list of AppleBBCH81 photos) through DasnetModel.detect (low threshold): one Tally over all of them;
    ``per_set`` (a dict) receives one Tally per set."""
    from tqdm import tqdm

    from services.offline.training_api import (
        Tally,
        committed_test_photos,
        list_yolo_pairs,
        photo_id,
        read_rgb,
        read_yolo_labels,
    )
    from services.recognition.model import DasnetModel

    model = DasnetModel.load(onnx_path, intra_op_threads=threads, score_threshold=0.05)
    tally = Tally()
    for set_name, held_out in _set_photos(split, "val").items():
        # the operating threshold is chosen on the validation photos, never on the committed test photos
        photos = [p for p in held_out if p not in committed_test_photos(set_name)]
        root = data_root / set_name
        pairs = [
            p for p in list_yolo_pairs(root / "images", root / "labels") if photo_id(p[0].name) in set(photos)
        ]
        t_set = Tally()
        for img_p, lab_p in tqdm(pairs, desc=f"val {set_name} {onnx_path.name}", unit="img"):
            img = read_rgb(img_p)
            gt, _ = read_yolo_labels(lab_p, img.shape[1], img.shape[0])
            r = model.detect(img, with_masks=False)
            tally.add(r.boxes_xyxy, r.scores, gt)
            t_set.add(r.boxes_xyxy, r.scores, gt)
        if per_set is not None:
            per_set[set_name] = t_set
    return tally


def quantize_int8(
    fp32_path: Path,
    int8_path: Path,
    input_size: int,
    train_photos,
    data_root: Path,
    n_images: int,
    image_scale: float = 0.0,
) -> None:
    """Static int8; calibration images are real training photos (of every set of a checkpoint's split dict,
    or a list of AppleBBCH81 photos) prepared as the runtime prepares a frame (resized by ``image_scale``
    for dynamic models, else letterboxed to ``input_size``)."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from services.offline.training_api import list_yolo_pairs, photo_id, read_rgb
    from services.recognition.postprocess import letterbox, resize_to_scale

    pairs = []
    for set_name, photos in _set_photos(train_photos, "train").items():
        root = data_root / set_name
        pairs += [
            p for p in list_yolo_pairs(root / "images", root / "labels") if photo_id(p[0].name) in set(photos)
        ]
    rng = np.random.default_rng(0)
    pick = rng.choice(len(pairs), size=min(n_images, len(pairs)), replace=False)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(int(i) for i in pick)

        def get_next(self):
            i = next(self.it, None)
            if i is None:
                return None
            img = read_rgb(pairs[i][0])
            if image_scale > 0:
                return {"image_u8": resize_to_scale(img, image_scale)[0][None]}
            return {"image_u8": letterbox(img, input_size)[0][None]}

    pre = int8_path.with_suffix(".pre.onnx")
    quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
    # The decode tail (sigmoid, grid offsets, box arithmetic) stays fp32: only convolutions are quantised.
    quantize_static(
        str(pre),
        str(int8_path),
        Reader(),
        quant_format=QuantFormat.QDQ,
        per_channel=True,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        op_types_to_quantize=["Conv"],
        # 7-bit weights: onnxruntime's u8 x s8 kernels on CPUs without VNNI (AVX2 only, the harvester box)
        # sum pairs of products in 16 bits and saturate. With full-range weights the shipped model's int8
        # F1 fell 0.861 -> 0.847 there (precision 0.905 -> 0.872); with reduce_range it is 0.860.
        reduce_range=True,
    )
    pre.unlink(missing_ok=True)


def run(args: argparse.Namespace) -> int:
    from exporters.onnx_common import write_metadata
    from services.offline.training_api import PAPER_TABLE3
    from services.runtime.paths import data_dir

    t0 = time.time()
    wrap, cfg, ck = build(
        args.checkpoint, args.random_config, args.weights, getattr(args, "input_size", None)
    )
    S = cfg.net.input_size
    dynamic = cfg.net.image_scale > 0 or args.dynamic
    if args.dynamic and cfg.net.image_scale <= 0:
        cfg.net.image_scale = cfg.net.frame_scale()  # a letterbox model run at its training scale
    to_onnx(wrap, S, args.out, dynamic=dynamic)
    diff = parity(wrap, args.out, S)
    print(f"parity torch vs onnxruntime (max abs diff): {diff}")
    if diff["scores"] > 1e-3 or diff["boxes"] > 0.05:
        raise SystemExit(f"{args.out}: parity check failed: {diff}")
    data_root = args.data_dir or data_dir()
    thr = 0.5 if args.score_threshold is None else args.score_threshold
    metrics = None
    if ck is not None and not args.no_val:
        write_metadata(args.out, metadata(cfg, ck, thr, None))
        sets: dict = {}
        tally = val_tally(args.out, ck["split"], data_root, per_set=sets)
        if args.score_threshold is None:
            thr, _ = tally.best_threshold()
        m = tally.at(thr)
        metrics = {
            "split": "validation photos (metadata split.val_photos, and split.sets.<set>.val_photos)",
            "iou_match": 0.5,
            "score_threshold_picked_on": "validation F1" if args.score_threshold is None else "fixed",
            "precision": round(m["precision"], 4),
            "recall": round(m["recall"], 4),
            "f1": round(m["f1"], 4),
            "images": tally.images,
            "instances": tally.n_gt,
            "paper_table3": PAPER_TABLE3,
        }
        if len(sets) > 1:
            metrics["per_set"] = {
                k: {q: round(v, 4) for q, v in t.at(thr).items() if q in ("precision", "recall", "f1")}
                for k, t in sets.items()
            }
        print(f"validation at threshold {thr:.3f}: {metrics}")
    extra = {"parity_max_abs_diff": diff}
    write_metadata(args.out, metadata(cfg, ck, thr, metrics, extra))
    size_mb = args.out.stat().st_size / 1e6
    print(f"wrote {args.out} ({size_mb:.1f} MB) in {time.time() - t0:.0f} s")
    if args.int8:
        if ck is None:
            # random weights: calibrate on real photos anyway (no split), so timing sees a real int8 graph
            from services.offline.training_api import list_yolo_pairs, photo_id

            root = data_root / "applebbch81"
            photos = sorted({photo_id(p[0].name) for p in list_yolo_pairs(root / "images", root / "labels")})
        else:
            photos = ck["split"]
        quantize_int8(
            args.out,
            args.int8,
            S,
            photos,
            data_root,
            args.calib_images,
            cfg.net.image_scale if dynamic else 0.0,
        )
        extra8 = dict(
            extra,
            quantisation="static QDQ, per-channel int8 weights, uint8 activations, Conv only, "
            f"calibrated on {args.calib_images} real training photos",
        )
        m8 = None
        if ck is not None and not args.no_val:
            write_metadata(args.int8, metadata(cfg, ck, thr, None, extra8))
            sets8: dict = {}
            t8 = val_tally(args.int8, ck["split"], data_root, per_set=sets8).at(thr)
            m8 = dict(
                metrics,
                precision=round(t8["precision"], 4),
                recall=round(t8["recall"], 4),
                f1=round(t8["f1"], 4),
                score_threshold_picked_on="same threshold as the fp32 model",
            )
            if len(sets8) > 1:  # the int8 file's own per-set figures, not the fp32 ones
                m8["per_set"] = {
                    k: {q: round(v, 4) for q, v in t.at(thr).items() if q in ("precision", "recall", "f1")}
                    for k, t in sets8.items()
                }
            print(f"int8 validation at threshold {thr:.3f}: {m8}  (fp32 F1 {metrics['f1']})")
        write_metadata(args.int8, metadata(cfg, ck, thr, m8, extra8))
        print(f"wrote {args.int8} ({args.int8.stat().st_size / 1e6:.1f} MB)")
    if args.keep_metadata is not None:
        for path in (args.out, args.int8):
            if path is not None:
                keep_metadata(path, args.keep_metadata / path.name)
    if args.fp16:
        if ck is None:
            raise SystemExit("--fp16 needs --checkpoint (random weights are not worth keeping)")
        write_fp16_weights(wrap.net, ck, cfg, args.fp16, {"onnx": str(args.out), "metrics": metrics})
    return 0


# What a re-export of the same weights writes anew; every other field is the earlier file's.
REEXPORT_FIELDS = ("input", "parity_max_abs_diff", "git_revision", "format_version")


def keep_metadata(path: Path, earlier: Path) -> None:
    """``path``'s metadata := ``earlier``'s (the same weights exported before), but ``REEXPORT_FIELDS``."""
    from exporters.onnx_common import write_metadata
    from services.runtime.onnx_meta import read_metadata

    new, old = read_metadata(path), read_metadata(earlier)
    meta = dict(old, **{k: new[k] for k in REEXPORT_FIELDS if k in new})
    meta["reexported_from"] = {"file": str(earlier), "git_revision": old.get("git_revision")}
    write_metadata(path, meta)
    print(f"{path}: metadata of {earlier} kept (new: {', '.join(REEXPORT_FIELDS)})")


def write_fp16_weights(net, ck: dict, cfg, path: Path, exported: dict) -> None:
    """The exported weights in fp16 with the run's config, split and leg history (what ``train dasnet
    --init`` reads): small enough to keep in the repository, so a leg can start on a machine that has
    lost the checkpoint folder."""
    import torch

    half = {k: (v.half() if v.is_floating_point() else v) for k, v in net.state_dict().items()}
    legs = [
        *list(ck.get("history", [])),
        {"epochs": ck["epoch"] + 1, "train_seconds": ck.get("train_seconds")},
    ]
    out = {
        "weights_fp16": half,
        "epoch": ck["epoch"],
        "iters": ck.get("iters", 0),
        "config": cfg.to_dict(),
        "split": ck["split"],
        "synth_frames_pool": ck.get("synth_frames_pool", 0),
        "train_seconds": ck.get("train_seconds", 0.0),
        "history": legs,
        "exported": exported,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, path)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")


def compare_files(new: Path, old: Path, frames: list[np.ndarray]) -> dict[str, float]:
    """Max abs difference per output of two Dasnet files on the same uint8 images (h, w, 3), one image
    per call (a batched file against one without the batch axis: the batch axis dropped)."""
    import onnxruntime as ort

    sa = ort.InferenceSession(str(new), providers=["CPUExecutionProvider"])
    sb = ort.InferenceSession(str(old), providers=["CPUExecutionProvider"])
    worst = {o.name: 0.0 for o in sa.get_outputs()}
    for x in frames:
        got_a = sa.run(None, {"image_u8": x[None]})
        got_b = sb.run(None, {"image_u8": x[None]})
        for k, a, b in zip(worst, got_a, got_b):
            d = a.astype(np.float64).reshape(-1) - b.astype(np.float64).reshape(-1)
            worst[k] = max(worst[k], float(np.max(np.abs(d))))
    return worst


def compare_main(argv: list[str] | None = None) -> int:
    """``python -m exporters.dasnet.export NEW.onnx OLD.onnx``: max abs difference per output at batch 1
    on real training photos resized as the runtime resizes them (and one random image)."""
    p = argparse.ArgumentParser(description=compare_main.__doc__)
    p.add_argument("new", type=Path)
    p.add_argument("old", type=Path)
    p.add_argument("--images", type=int, default=4, help="real photos (applebbch81, sorted, evenly spaced)")
    args = p.parse_args(argv)
    from services.offline.training_api import read_rgb
    from services.recognition.model import DasnetModel
    from services.recognition.postprocess import resize_to_scale
    from services.runtime.paths import data_dir

    scale = DasnetModel.load(args.old, intra_op_threads=1).frame_scale
    photos = sorted((data_dir() / "applebbch81" / "images").glob("*.jpg"))
    step = max(1, len(photos) // max(args.images, 1))
    frames = [resize_to_scale(read_rgb(q), scale)[0] for q in photos[::step][: args.images]]
    frames.append(np.random.default_rng(0).integers(0, 256, (384, 512, 3), dtype=np.uint8))
    print(json.dumps({"new": str(args.new), "old": str(args.old), "images": len(frames),
                      "max_abs_diff": compare_files(args.new, args.old, frames)}))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(compare_main())
