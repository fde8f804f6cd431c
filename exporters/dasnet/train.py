"""Train Dasnet on the real AppleBBCH81 photos (split by source photo) plus cached synthetic frames.

``pomona train dasnet --config small --out /tmp/pomona_runs/dasnet_small`` writes ``last.pt`` (model, EMA,
optimiser, epoch: resumable with ``--resume``) and ``log.jsonl`` (one line per epoch). Runs on the CPU.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", default="small", help="variant TOML path or name under exporters/dasnet/configs"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="run folder (default /tmp/pomona_runs/dasnet_<name>)"
    )
    parser.add_argument("--resume", action="store_true", help="continue from <out>/last.pt")
    parser.add_argument(
        "--init",
        type=Path,
        default=None,
        help="start from these weights (a checkpoint, or the fp16 file models/dasnet_weights.fp16.pt)",
    )
    parser.add_argument("--epochs", type=int, default=None, help="override train.epochs")
    parser.add_argument("--max-iters-per-epoch", type=int, default=None, help="override (smoke runs)")
    parser.add_argument("--synth-frames", type=int, default=None, help="override train.synth_frames")
    parser.add_argument(
        "--val-every", type=int, default=2, help="validate the EMA model every N epochs (0 = never)"
    )
    parser.add_argument("--threads", type=int, default=None, help="override train.threads (torch intra-op)")
    parser.add_argument(
        "--data-dir", type=Path, default=None, help="default: services.runtime.paths.data_dir()"
    )
    parser.add_argument(
        "--epoch-max-min",
        type=float,
        default=0.0,
        help="end an epoch (and checkpoint) after this many minutes even if it has batches left (a checkpoint "
        "at least this often on a loaded machine; 0 = no limit)",
    )
    parser.add_argument(
        "--stop-at-utc",
        default=None,
        help="wall-clock deadline, 'HH:MM' (today, UTC) or ISO 'YYYY-MM-DDTHH:MM': the leg stops at the first "
        "batch past it, checkpoints that epoch as done and exits (resume with --resume)",
    )
    parser.add_argument(
        "--time-budget-min",
        type=float,
        default=0.0,
        help="stop after the epoch that would overrun this wall time (0 = no limit)",
    )


def real_sets(cfg) -> list[tuple[str, int, int]]:
    """(folder, val photo count, split seed) of every photo set the config trains on: AppleBBCH81 with
    ``train.val_photos``/``split_seed`` (today's split, unchanged), then ``train.extra_datasets``."""
    tc = cfg.train
    n = len(tc.extra_datasets)
    if len(tc.extra_val_photos) != n or len(tc.extra_split_seeds) != n:
        raise ValueError("train.extra_datasets, extra_val_photos and extra_split_seeds need the same length")
    return [
        ("applebbch81", tc.val_photos, tc.split_seed),
        *zip(tc.extra_datasets, tc.extra_val_photos, tc.extra_split_seeds),
    ]


def split_metadata(splits: dict) -> dict:
    """The split as the checkpoint and the ONNX metadata keep it: AppleBBCH81's at the top level (what
    single-set readers use) and every set under ``sets`` (``services.offline.datasets.photos.split_photos``)."""
    red = splits["applebbch81"]
    out = {"train_photos": red["train_photos"], "val_photos": red["val_photos"], "seed": red["seed"]}
    if len(splits) > 1:
        out["sets"] = {
            k: {"train_photos": v["train_photos"], "val_photos": v["val_photos"], "seed": v["seed"]}
            for k, v in splits.items()
        }
    return out


def parse_deadline(text: str) -> float:
    """'HH:MM' (today, UTC) or an ISO date-time (UTC) -> epoch seconds."""
    import datetime as dt

    utc = dt.UTC
    if "T" in text:
        when = dt.datetime.fromisoformat(text)
        when = when.replace(tzinfo=when.tzinfo or utc)
    else:
        hh, mm = (int(v) for v in text.split(":"))
        when = dt.datetime.now(utc).replace(hour=hh, minute=mm, second=0, microsecond=0)
    return when.timestamp()


def shrink(samples, max_side: int = 0, factor: float = 0.0):
    """Pre-shrink (INTER_AREA, like the runtime letterbox) so the random warp only rescales mildly: to
    ``max_side`` (letterbox models) or by ``factor`` (fixed-frame-scale models)."""
    import cv2
    import numpy as np

    for s in samples:
        H, W = s.image.shape[:2]
        f = factor if factor > 0 else max_side / max(H, W)
        if f >= 1:
            continue
        s.px_scale /= f
        size = (round(W * f), round(H * f))
        s.image = cv2.resize(s.image, size, interpolation=cv2.INTER_AREA)
        s.boxes_xyxy = (s.boxes_xyxy * np.float32(f)).astype(np.float32)
        if s.instance_ids is not None:
            s.instance_ids = cv2.resize(
                s.instance_ids.astype(np.float32), size, interpolation=cv2.INTER_NEAREST
            ).astype(np.int32)
    return samples


def freeze_except(model, prefixes: list[str]) -> list:
    """Train only the parameters whose names start with one of ``prefixes`` (all when empty).

    Returns the batch-norm modules with no trainable parameter: call ``.eval()`` on them after every
    ``model.train()``, so their running statistics stay those of the weights they belong to."""
    from torch import nn

    if not prefixes:
        return []
    names = [n for n, _ in model.named_parameters()]
    for pref in prefixes:
        if not any(n.startswith(pref) for n in names):
            raise ValueError(f"train.trainable: no parameter name starts with {pref!r}")
    for name, p in model.named_parameters():
        p.requires_grad_(any(name.startswith(pref) for pref in prefixes))
    return [
        m
        for m in model.modules()
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and not any(p.requires_grad for p in m.parameters())
    ]


def param_groups(model, backbone_lr_scale: float) -> list[dict]:
    """The trainable parameters as optimiser groups: the backbone's with ``lr_scale`` = backbone_lr_scale."""
    back = [p for n, p in model.named_parameters() if p.requires_grad and n.startswith("backbone.")]
    rest = [p for n, p in model.named_parameters() if p.requires_grad and not n.startswith("backbone.")]
    groups = [{"params": rest, "lr_scale": 1.0}]
    if back:
        groups.append({"params": back, "lr_scale": backbone_lr_scale})
    return groups


def load_init(model, state: dict, trainable: list[str]) -> list[str]:
    """Load ``--init`` weights. Layers that the config adds or reshapes (a new mask head) keep their fresh
    initialisation, but only where they are trained (``train.trainable``); anything else must match.
    Returns the names of the tensors left fresh."""
    own = model.state_dict()
    fits = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    fresh = sorted(set(own) - set(fits))
    if fresh:
        untrained = [k for k in fresh if not (trainable and any(k.startswith(p) for p in trainable))]
        if untrained:
            raise ValueError(
                f"--init weights lack or mis-shape {len(untrained)} tensors that this config does not train, "
                f"e.g. {untrained[:3]}"
            )
    model.load_state_dict(fits, strict=False)
    return fresh


def validate(model_eval, val_samples, cfg, max_images: int = 0):
    """EMA model through the SAME letterbox + postprocess as the runtime; returns best-threshold metrics
    (all validation crops together, and per photo set when there are several)."""
    import torch

    from exporters.dasnet.model import DasnetExport
    from services.offline.training_api import Tally
    from services.recognition.postprocess import letterbox, postprocess, resize_to_scale

    wrap = DasnetExport(model_eval).eval()
    tally = Tally()
    per_set: dict[str, Tally] = {}
    with torch.no_grad():
        for s in val_samples[: max_images or None]:
            if cfg.net.image_scale > 0:  # native shape at the model's frame scale, as the runtime runs it
                img, scale = resize_to_scale(s.image_full, cfg.net.image_scale)
            else:
                img, scale = letterbox(s.image_full, cfg.net.input_size)
            outs = [o.numpy()[0] for o in wrap(torch.from_numpy(img[None]))][:4]  # image 0; no prototypes
            r = postprocess(
                *outs,
                scale=scale,
                image_hw=s.image_full.shape[:2],
                score_threshold=0.05,
                nms_iou=0.5,
                max_detections=300,
                with_masks=False,
            )
            tally.add(r.boxes_xyxy, r.scores, s.boxes_full)
            per_set.setdefault(getattr(s, "set_name", ""), Tally()).add(r.boxes_xyxy, r.scores, s.boxes_full)
    thr, m = tally.best_threshold()
    out = {"val_best_threshold": thr, **{f"val_{k}": v for k, v in m.items()}, "val_at_0.3": tally.at(0.3)}
    if len(per_set) > 1:
        out["val_sets_at_best"] = {k: t.at(thr) for k, t in per_set.items()}
    return out


@dataclass
class Leg:
    """One training leg: its data, the model with its EMA and optimiser, and where it stands."""

    cfg: object
    out: Path
    rng: object  # numpy Generator: the leg's one stream of augmentation draws
    real: list = field(default_factory=list)
    val: list = field(default_factory=list)
    synth: list = field(default_factory=list)
    split_meta: dict = field(default_factory=dict)
    model: object = None
    ema: object = None
    opt: object = None
    params: list = field(default_factory=list)
    frozen_norms: list = field(default_factory=list)
    start_epoch: int = 0
    it_global: int = 0
    elapsed_prev: float = 0.0  # training seconds of the legs before (--resume)
    history: list = field(default_factory=list)

    @property
    def ckpt_path(self) -> Path:
        return self.out / "last.pt"


def configure(args: argparse.Namespace) -> Leg:
    """The config with the command line's overrides, the run folder, threads and seeds."""
    import random

    import cv2
    import torch

    from exporters.dasnet.config import load_config

    cfg = load_config(args.config)
    if args.epochs is not None:
        cfg.train.epochs = args.epochs
    if args.max_iters_per_epoch is not None:
        cfg.train.max_iters_per_epoch = args.max_iters_per_epoch
    if args.synth_frames is not None:
        cfg.train.synth_frames = args.synth_frames
    if args.threads is not None:
        cfg.train.threads = args.threads
    tc = cfg.train
    out = args.out or Path(f"/tmp/pomona_runs/dasnet_{cfg.name}")
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(tc.threads)
    torch.set_flush_denormal(True)  # denormal activations/moments slow CPU kernels many-fold late in training
    cv2.setNumThreads(1)
    torch.manual_seed(tc.seed)
    rng = np.random.default_rng(tc.seed)
    random.seed(tc.seed)
    return Leg(cfg, out, rng)


def load_data(leg: Leg, data_dir_arg: Path | None) -> None:
    """The real train crops and val photos (split by source photo) and the synthetic pool, pre-shrunk."""
    from exporters.dasnet.data import load_real, load_synth_cache
    from services.offline.training_api import committed_test_photos, photo_id, split_sets
    from services.runtime.paths import data_dir

    cfg, tc, nc = leg.cfg, leg.cfg.train, leg.cfg.net
    splits = split_sets(data_dir_arg or data_dir(), real_sets(cfg))
    leg.split_meta = split_metadata(splits)
    t0 = time.time()
    # pre-shrink no further than the largest zoom needs (the size-balanced views zoom in up to size_zoom_max)
    zmax = max(cfg.aug.scale_max, cfg.aug.size_zoom_max if cfg.aug.size_balanced_p > 0 else 0.0)
    max_side = int(np.ceil(nc.input_size * zmax))
    shrink_factor = nc.image_scale * zmax if nc.image_scale > 0 else 0.0
    for set_name, sp in splits.items():
        leg.real += shrink(load_real(sp["train_pairs"]), max_side, shrink_factor)
        # the committed test photos are held out too, but no leg validates (selects) on them
        test = set(committed_test_photos(set_name))
        for s in load_real([p for p in sp["val_pairs"] if photo_id(p[0].name) not in test]):
            s.image_full, s.boxes_full, s.set_name = s.image, s.boxes_xyxy, set_name
            leg.val.append(s)
    train_ph = [f"{k}:{p}" for k, sp in splits.items() for p in sp["train_photos"]]
    val_ph = [  # the photos validated on: held out, less the committed test photos
        f"{k}:{p}" for k, sp in splits.items() for p in sp["val_photos"] if p not in committed_test_photos(k)
    ]
    if tc.synth_frames > 0:
        leg.synth = load_synth_cache(Path(tc.synth_cache), 100000)
        if not leg.synth:
            print(
                f"warning: synth_frames={tc.synth_frames} but no frames in {tc.synth_cache}: real photos only"
            )
        shrink(leg.synth, max_side, shrink_factor)
    print(
        f"data: {len(leg.real)} real train crops ({len(train_ph)} photos), {len(leg.val)} val crops "
        f"({len(val_ph)} photos), {len(leg.synth)} synthetic frames in the pool; loaded in "
        f"{time.time() - t0:.0f} s"
    )


def build_model(leg: Leg, args: argparse.Namespace) -> None:
    """The model, its EMA copy (ImageNet backbone weights on a fresh start), frozen layers, optimiser."""
    import copy

    import torch

    from exporters.dasnet.model import Dasnet

    tc, nc = leg.cfg.train, leg.cfg.net
    leg.model = model = Dasnet(nc).to(memory_format=torch.channels_last)
    leg.ema = copy.deepcopy(model).eval()
    for p in leg.ema.parameters():
        p.requires_grad_(False)
    fresh_start = args.init is None and not (args.resume and leg.ckpt_path.is_file())
    if nc.backbone != "resnet" and fresh_start:
        from exporters.dasnet.efficientnet_lite import load_imagenet

        print(f"backbone: {load_imagenet(model.backbone, nc.backbone)} ImageNet tensors of {nc.backbone}")
        leg.ema.load_state_dict(model.state_dict())
    leg.frozen_norms = freeze_except(model, tc.trainable)
    leg.params = [p for p in model.parameters() if p.requires_grad]
    leg.opt = torch.optim.Adam(
        param_groups(model, tc.backbone_lr_scale), lr=tc.lr, weight_decay=tc.weight_decay
    )


def start_from(leg: Leg, args: argparse.Namespace) -> None:
    """``--init`` weights (a new leg of an earlier run's history), or ``--resume`` from the checkpoint."""
    import torch

    ckpt_path, tc = leg.ckpt_path, leg.cfg.train
    if args.init is not None and not (args.resume and ckpt_path.is_file()):
        ck0 = torch.load(args.init, map_location="cpu", weights_only=False)
        state = ck0.get("weights_fp16") or ck0.get("ema") or ck0["model"]
        state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
        fresh = load_init(leg.model, state, tc.trainable)
        load_init(leg.ema, state, tc.trainable)
        if fresh:
            print(f"--init: {len(fresh)} tensors of the trained layers start fresh (e.g. {fresh[0]})")
        started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        leg.history = [
            *list(ck0.get("history", [])),
            {"from": str(args.init), "config": leg.cfg.name, "leg_started_utc": started},
        ]
        print(f"initialised from {args.init}")
    if args.resume and ckpt_path.is_file():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        leg.model.load_state_dict(ck["model"])
        leg.ema.load_state_dict(ck["ema"])
        leg.opt.load_state_dict(ck["opt"])
        leg.start_epoch, leg.it_global = ck["epoch"] + 1, ck["iters"]
        leg.elapsed_prev = ck.get("train_seconds", 0.0)
        leg.history = ck.get("history", [])
        leg.rng = np.random.default_rng(tc.seed + leg.start_epoch)
        print(f"resumed from {ckpt_path} at epoch {leg.start_epoch}")


def describe_model(leg: Leg) -> str:
    from exporters.dasnet.model import count_parameters, describe_backbone

    tc, nc, model = leg.cfg.train, leg.cfg.net, leg.model
    trained = (
        f"; training only {tc.trainable} ({count_parameters(model, trainable_only=True)} params)"
        if tc.trainable
        else ""
    )
    return (
        f"model: {describe_backbone(nc)}, FPN {nc.fpn_channels}, {count_parameters(model) / 1e6:.2f} M "
        f"params, input {nc.input_size}, anchors {[round(a, 1) for a in nc.scaled_anchors_px()]} px{trained}"
    )


def epoch_plan(leg: Leg) -> tuple[list, np.ndarray, int]:
    """This epoch's samples (a ``real_fraction`` of the real crops, ``synth_frames`` of the pool), their
    order and the number of batches."""
    tc, rng = leg.cfg.train, leg.rng
    if tc.real_fraction < 1.0:
        pick_r = rng.choice(len(leg.real), size=round(len(leg.real) * tc.real_fraction), replace=False)
        items = [("r", int(i)) for i in pick_r]
    else:
        items = [("r", i) for i in range(len(leg.real))]
    if leg.synth and tc.synth_frames:
        pick = rng.choice(len(leg.synth), size=min(tc.synth_frames, len(leg.synth)), replace=False)
        items += [("s", int(i)) for i in pick]
    order = rng.permutation(len(items))
    n_batches = len(items) // tc.batch_size
    if tc.max_iters_per_epoch:
        n_batches = min(n_batches, tc.max_iters_per_epoch)
    return items, order, n_batches


def make_batch(leg: Leg, picked: list[tuple[str, int]]):
    """Augmented views (mosaic, hard negatives) of ``picked`` as the loss takes them: (input tensor,
    anchor assignments, boxes, masks, mask weights)."""
    import torch

    from exporters.dasnet.data import assign, augment, mosaic
    from exporters.dasnet.model import STRIDES, normalise
    from services.offline.training_api import paste_hard_negatives

    cfg, nc, rng, M = leg.cfg, leg.cfg.net, leg.rng, leg.cfg.net.mask_size
    imgs, boxes_l, masks_l, mw_l = [], [], [], []
    for kind, idx in picked:
        sample = leg.real[idx] if kind == "r" else leg.synth[idx]
        base = nc.image_scale * sample.px_scale if nc.image_scale > 0 else None
        if cfg.aug.mosaic_p > 0 and rng.random() < cfg.aug.mosaic_p:
            pool = leg.real if kind == "r" else leg.synth
            others = [pool[int(j)] for j in rng.integers(0, len(pool), 3)]
            quad = [sample, *others]
            # quadrant views share the frame scale of their own sample
            frame_scale = nc.image_scale if nc.image_scale > 0 else None
            im, bx, mk, true_m = mosaic(quad, nc.input_size, M, cfg.aug, rng, frame_scale)
        else:
            im, bx, mk, true_m = augment(sample, nc.input_size, M, cfg.aug, rng, base)
        if cfg.aug.hard_negative_p > 0 and rng.random() < cfg.aug.hard_negative_p:
            n_neg = int(rng.integers(1, cfg.aug.hard_negative_max + 1))
            im, _ = paste_hard_negatives(im, bx, rng, n_neg, side_px=tuple(cfg.aug.size_target_px))
        imgs.append(im)
        boxes_l.append(bx)
        masks_l.append(mk.reshape(len(mk), M * M))
        mw_l.append(np.where(true_m, 1.0, cfg.loss.w_mask_real_ellipse).astype(np.float32))
    x = normalise(torch.from_numpy(np.stack(imgs)), nc)
    assigns = assign(boxes_l, nc, STRIDES, cfg.loss.anchor_ratio_max)
    gt_b = torch.from_numpy(np.concatenate(boxes_l) if boxes_l else np.zeros((0, 4), np.float32))
    gt_m = torch.from_numpy(np.concatenate(masks_l))
    gt_w = torch.from_numpy(np.concatenate(mw_l))
    return x, assigns, gt_b, gt_m, gt_w


def train_step(leg: Leg, batch, lr: float) -> dict[str, float]:
    """One optimiser step on ``batch`` at ``lr`` and the EMA's update; the loss and its parts."""
    import torch

    from exporters.dasnet.loss import dasnet_loss

    cfg, nc, tc = leg.cfg, leg.cfg.net, leg.cfg.train
    x, assigns, gt_b, gt_m, gt_w = batch
    for g in leg.opt.param_groups:
        g["lr"] = lr * g.get("lr_scale", 1.0)
    outs, protos = leg.model(x, with_protos=True)
    loss, parts = dasnet_loss(outs, nc.scaled_anchors_px(), assigns, gt_b, gt_m, gt_w, cfg.loss, protos)
    leg.opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(leg.params, 10.0)
    leg.opt.step()
    leg.it_global += 1
    d = tc.ema_decay * (1 - np.exp(-leg.it_global / 200.0))  # EMA warm-up
    with torch.no_grad():
        for pe, pm in zip(leg.ema.state_dict().values(), leg.model.state_dict().values()):
            if pe.dtype.is_floating_point:
                pe.mul_(d).add_(pm.detach(), alpha=1 - d)
            else:
                pe.copy_(pm)
    parts["loss"] = float(loss.detach())
    return parts


def train_epoch(leg: Leg, epoch: int, deadline: float | None, epoch_max_min: float, stop_at: str | None):
    """The epoch's batches: (mean loss parts and timings, learning rate, stop the leg now)."""
    from tqdm import tqdm

    tc = leg.cfg.train
    leg.model.train()
    for m in leg.frozen_norms:
        m.eval()
    items, order, n_batches = epoch_plan(leg)
    lr_epoch = tc.lr * tc.lr_decay_per_epoch**epoch
    sums: dict[str, float] = {}
    stop = False
    bar = tqdm(range(n_batches), desc=f"epoch {epoch + 1}/{tc.epochs}", unit="batch")
    t_epoch = time.time()
    for bi in bar:
        if epoch_max_min and bi and time.time() - t_epoch > epoch_max_min * 60:
            print(f"epoch {epoch + 1}: {epoch_max_min} min reached after {bi} batches: checkpointing")
            n_batches = bi
            break
        if deadline is not None and time.time() >= deadline:
            print(f"deadline {stop_at} UTC reached in epoch {epoch + 1} after {bi} batches: stopping")
            n_batches, stop = max(bi, 1), True
            break
        t_data = time.time()
        batch = make_batch(leg, [items[k] for k in order[bi * tc.batch_size : (bi + 1) * tc.batch_size]])
        lr = lr_epoch * min(1.0, (leg.it_global + 1) / tc.warmup_iters)
        t_net = time.time()
        for k2, v in train_step(leg, batch, lr).items():
            sums[k2] = sums.get(k2, 0.0) + v
        sums["data_s"] = sums.get("data_s", 0.0) + (t_net - t_data)
        sums["net_s"] = sums.get("net_s", 0.0) + (time.time() - t_net)
        bar.set_postfix(loss=f"{sums['loss'] / (bi + 1):.3f}", lr=f"{lr:.1e}", data_s=f"{t_net - t_data:.2f}")
    rec = {"epoch": epoch + 1, "lr": lr_epoch, **{k2: v / max(n_batches, 1) for k2, v in sums.items()}}
    return rec, stop


def save_checkpoint(leg: Leg, epoch: int, train_seconds: float) -> None:
    """``last.pt`` (model, EMA, optimiser, where the leg stands), replaced whole (never half written)."""
    import torch

    tmp = leg.ckpt_path.with_suffix(".tmp")
    torch.save(
        {
            "model": leg.model.state_dict(),
            "ema": leg.ema.state_dict(),
            "opt": leg.opt.state_dict(),
            "epoch": epoch,
            "iters": leg.it_global,
            "config": leg.cfg.to_dict(),
            "train_seconds": train_seconds,
            "split": leg.split_meta,
            "synth_frames_pool": len(leg.synth),
            "history": leg.history,
        },
        tmp,
    )
    tmp.replace(leg.ckpt_path)


def run(args: argparse.Namespace) -> int:
    leg = configure(args)
    tc = leg.cfg.train
    load_data(leg, args.data_dir)
    build_model(leg, args)
    start_from(leg, args)
    print(describe_model(leg))
    stop_at = getattr(args, "stop_at_utc", None)
    deadline = parse_deadline(stop_at) if stop_at else None
    epoch_max_min = float(getattr(args, "epoch_max_min", 0.0) or 0.0)
    t_start = time.time()
    for epoch in range(leg.start_epoch, tc.epochs):
        rec, stop = train_epoch(leg, epoch, deadline, epoch_max_min, stop_at)
        train_seconds = leg.elapsed_prev + time.time() - t_start
        rec["train_seconds"] = train_seconds
        if args.val_every and ((epoch + 1) % args.val_every == 0 or epoch + 1 == tc.epochs):
            tv = time.time()
            rec.update(validate(leg.ema, leg.val, leg.cfg))
            rec["val_seconds"] = time.time() - tv
        save_checkpoint(leg, epoch, train_seconds)
        with (leg.out / "log.jsonl").open("a") as fh:
            fh.write(json.dumps(rec) + "\n")
        print(json.dumps(rec), flush=True)
        if stop:
            break
        epoch_s = (time.time() - t_start) / (epoch + 1 - leg.start_epoch)
        if args.time_budget_min and train_seconds + epoch_s > args.time_budget_min * 60:
            print(f"time budget {args.time_budget_min} min reached after epoch {epoch + 1}: stopping")
            break
    print(f"done: {leg.ckpt_path}")
    return 0
