"""Recover torch weights from an exported Dasnet ONNX file (the torch checkpoint of a shipped model may be
gone: /tmp is not kept).

The exporter folds every BatchNorm into the convolution before it (conv weight and bias in the file). We
load the folded weights into the same ``Dasnet`` and give each BatchNorm running statistics measured on real
training photos, with gamma/beta chosen so that BN(conv(x)) equals the folded convolution exactly in eval
mode; in train mode (batch statistics close to the measured ones) the net then starts where the shipped
model is, so fine-tuning starts from it.

``python -m exporters.dasnet.recover --onnx models/dasnet.onnx --out /tmp/pomona_runs/recovered.pt``
writes a checkpoint ``pomona train dasnet --init`` reads, and with ``--fp16 models/dasnet_weights.fp16.pt``
the fp16 state dict shipped in the repository (a later leg can always start from it).
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np


def _module_path(node_name: str) -> str:
    """'/net/backbone/stages.0/stages.0.0/body/body.0/body.0.0/Conv' -> 'net.backbone.stages.0.0.body.0.0'."""
    segs = node_name.strip("/").split("/")[:-1]
    out: list[str] = []
    prev = ""
    for seg in segs:
        out.append(seg[len(prev) + 1 :] if prev and seg.startswith(prev + ".") else seg)
        prev = seg
    return ".".join(out)


def load_folded(onnx_path: Path):
    """-> (DasnetConfig, DasnetExport with folded weights; BN layers identity in eval mode, ONNX metadata)."""
    import onnx
    import torch
    from onnx import numpy_helper

    from exporters.dasnet.config import from_dict
    from exporters.dasnet.model import Dasnet, DasnetExport

    m = onnx.load(str(onnx_path))
    meta = {p.key: json.loads(p.value) for p in m.metadata_props}
    cfg = from_dict(meta["config"], where=f"{onnx_path}:config")
    wrap = DasnetExport(Dasnet(cfg.net)).eval()
    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    # the exporter shares identical tensors: the second user reads the first through an Identity node
    for node in m.graph.node:
        if node.op_type == "Identity" and node.input[0] in inits:
            inits[node.output[0]] = inits[node.input[0]]
    modules = dict(wrap.named_modules())
    n_loaded = 0
    for node in m.graph.node:
        if node.op_type != "Conv":
            continue
        path = _module_path(node.name)
        conv = modules.get(path)
        if not isinstance(conv, torch.nn.Conv2d):
            raise ValueError(f"{onnx_path}: Conv node {node.name} maps to no torch Conv2d ({path})")
        w = torch.from_numpy(inits[node.input[1]].copy())
        b = torch.from_numpy(inits[node.input[2]].copy()) if len(node.input) > 2 else None
        if tuple(w.shape) != tuple(conv.weight.shape):
            raise ValueError(f"{path}: weight {tuple(w.shape)} vs net {tuple(conv.weight.shape)}")
        with torch.no_grad():
            conv.weight.copy_(w)
            parent, idx = path.rsplit(".", 1)
            bn = modules.get(f"{parent}.{int(idx) + 1}") if idx.isdigit() else None
            if isinstance(bn, torch.nn.BatchNorm2d):
                # identity BN + the folded bias (refined by calibrate_bn below)
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0)
                bn.weight.fill_(float(np.sqrt(1.0 + bn.eps)))
                bn.bias.copy_(b)
            elif conv.bias is not None and b is not None:
                conv.bias.copy_(b)
            else:
                raise ValueError(f"{path}: folded bias has nowhere to go")
        n_loaded += 1
    n_convs = sum(isinstance(v, torch.nn.Conv2d) for v in modules.values())
    if n_loaded != n_convs:
        raise ValueError(f"{onnx_path}: {n_loaded} Conv nodes for {n_convs} torch convolutions")
    return cfg, wrap, meta


def calibrate_bn(wrap, images_u8: list[np.ndarray]) -> None:
    """Measure each conv's output statistics (eval mode, folded net) and re-express every BN with them,
    keeping the eval-mode function unchanged: BN(x) = (x - mu) / sqrt(var + eps) * g + b with
    g = sqrt(var + eps), b = mu + folded bias."""
    import torch

    from exporters.dasnet.model import normalise

    pairs = []
    for mod in wrap.modules():
        if isinstance(mod, torch.nn.Sequential):
            kids = list(mod)
            for a, b in itertools.pairwise(kids):
                if isinstance(a, torch.nn.Conv2d) and isinstance(b, torch.nn.BatchNorm2d):
                    pairs.append((a, b))
    stats = {id(c): [0.0, 0.0, 0] for c, _ in pairs}

    def hook(conv, _inp, out):
        s = stats[id(conv)]
        x = out.detach().double()
        s[0] = s[0] + x.sum((0, 2, 3))
        s[1] = s[1] + (x * x).sum((0, 2, 3))
        s[2] += x.numel() // x.shape[1]

    hs = [c.register_forward_hook(hook) for c, _ in pairs]
    with torch.no_grad():
        for img in images_u8:
            # with_protos: a prototype-mask net's ProtoNet convolutions need their statistics too
            wrap.net(normalise(torch.from_numpy(img[None]), wrap.net.cfg), with_protos=True)
    for h in hs:
        h.remove()
    with torch.no_grad():
        for conv, bn in pairs:
            s0, s1, n = stats[id(conv)]
            mu = s0 / n
            var = (s1 / n - mu * mu).clamp(min=1e-6)
            folded_bias = bn.bias.clone()
            bn.running_mean.copy_(mu.float())
            bn.running_var.copy_(var.float())
            bn.weight.copy_(torch.sqrt(var + bn.eps).float())
            bn.bias.copy_((mu.double() + folded_bias.double()).float())


def max_abs_diff(wrap, onnx_path: Path, images_u8: list[np.ndarray]) -> dict[str, float]:
    import onnxruntime as ort
    import torch

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    worst = {"boxes": 0.0, "scores": 0.0, "class_ids": 0.0, "mask_logits": 0.0}
    with torch.no_grad():
        for x in images_u8:
            ref = [t.numpy() for t in wrap(torch.from_numpy(x[None]))]
            got = sess.run(None, {sess.get_inputs()[0].name: x[None]})
            for k, a, b in zip(worst, ref, got):
                # a batched wrap against a file of either format: compare one image's values
                diff = a.astype(np.float64).reshape(-1) - b.astype(np.float64).reshape(-1)
                worst[k] = max(worst[k], float(np.max(np.abs(diff))))
    return worst


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--onnx", type=Path, default=Path("models/dasnet.onnx"), help="exported Dasnet (fp32)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (for train --init)")
    p.add_argument("--fp16", type=Path, default=None, help="also write the fp16 state dict here")
    p.add_argument("--calib-images", type=int, default=48, help="real training photos for the BN statistics")
    p.add_argument("--data-dir", type=Path, default=None, help="default: services.runtime.paths.data_dir()")
    args = p.parse_args(argv)

    import torch

    from services.offline.training_api import list_yolo_pairs, photo_id, read_rgb
    from services.recognition.postprocess import letterbox
    from services.runtime.paths import data_dir

    torch.set_num_threads(1)
    cfg, wrap, meta = load_folded(args.onnx)
    S = cfg.net.input_size
    rng = np.random.default_rng(0)
    probe = [rng.integers(0, 256, (S, S, 3), dtype=np.uint8) for _ in range(2)]
    print(f"folded weights loaded; parity vs {args.onnx}: {max_abs_diff(wrap, args.onnx, probe)}")
    root = (args.data_dir or data_dir()) / "applebbch81"
    train_ph = set(meta["split"]["train_photos"])
    pairs = [q for q in list_yolo_pairs(root / "images", root / "labels") if photo_id(q[0].name) in train_ph]
    pick = rng.choice(len(pairs), size=min(args.calib_images, len(pairs)), replace=False)
    imgs = [letterbox(read_rgb(pairs[int(i)][0]), S)[0] for i in pick]
    calibrate_bn(wrap, imgs)
    diff = max_abs_diff(wrap, args.onnx, probe + imgs[:2])
    print(f"BN statistics from {len(imgs)} training photos; parity vs {args.onnx}: {diff}")
    if diff["scores"] > 1e-3 or diff["boxes"] > 0.05:
        raise SystemExit(f"{args.onnx}: recovered weights do not reproduce the model: {diff}")
    state = wrap.net.state_dict()
    tm = meta.get("training_data", {})
    ck = {
        "model": state,
        "ema": state,
        # the recovered model's own schedule, so that a re-export writes true metadata
        "epoch": int(tm.get("epochs", 0)) - 1,
        "iters": 0,
        "config": cfg.to_dict(),
        "split": meta["split"],
        "synth_frames_pool": tm.get("synthetic_pool_frames", 0),
        "train_seconds": float(tm.get("train_seconds", 0.0)),
        "recovered_from": {"onnx": str(args.onnx), "git_revision": meta.get("git_revision"), "parity": diff},
        "history": [
            {"from": "scratch", "epochs": tm.get("epochs"), "train_seconds": tm.get("train_seconds")}
        ],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, args.out)
    print(f"wrote {args.out}")
    if args.fp16:
        half = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
        ck16 = {k: v for k, v in ck.items() if k not in ("model", "ema")}
        ck16["weights_fp16"] = half
        args.fp16.parent.mkdir(parents=True, exist_ok=True)
        torch.save(ck16, args.fp16)
        print(f"wrote {args.fp16} ({args.fp16.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
