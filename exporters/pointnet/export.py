"""Export a PointNet checkpoint to ONNX (dynamic batch: all fruits of a frame in one call), with metadata,
a parity check against torch and the size limit.

``pomona export pointnet --checkpoint /tmp/pomona_pointnet_run/best.pt --out models/pointnet.onnx``

Graph: input ``points_centred_m`` (N, 200, 3) float32 (a fruit's points minus their mean, metres, optical
frame) -> output ``unit`` (N, 6) float32 [x_u, y_u, z_u, r_u, θ_u, φ_u] after the paper's activations.
Metadata (services.runtime.onnx_meta): model, scale_m, n_points, angle_limit_rad, input/output names,
model and training configs, validation metrics, git revision.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

MAX_MODEL_BYTES = 5 * 1024 * 1024


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint", type=Path, required=True, help="best.pt written by pomona train pointnet"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="ONNX file (default models_dir()/pointnet.onnx)"
    )
    parser.add_argument("--atol", type=float, default=1e-4, help="parity tolerance, unit-free outputs")


def load_checkpoint(path: Path):
    """-> (eval-mode PointNetGrasp, checkpoint dict)."""
    import torch

    from exporters.pointnet.model import PointNetGrasp, model_config_from_dict

    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=False)
    except (OSError, RuntimeError) as exc:
        raise ValueError(f"{path}: cannot load the checkpoint: {exc}") from exc
    for key in ("state_dict", "model_cfg"):
        if key not in ckpt:
            raise ValueError(f"{path}: checkpoint field '{key}' is missing")
    model = PointNetGrasp(model_config_from_dict(ckpt["model_cfg"]))
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), ckpt


def parity_inputs(n_points: int, seed: int = 0) -> list[np.ndarray]:
    """Centred sphere caps and random blobs, batch sizes 1, 7 and 32. float32 metres."""
    rng = np.random.default_rng(seed)
    out = []
    for n in (1, 7, 32):
        v = rng.normal(size=(n, n_points, 3))
        v /= np.linalg.norm(v, axis=2, keepdims=True)
        v[..., 2] = -np.abs(v[..., 2])  # the camera-facing cap
        pts = v * rng.uniform(0.03, 0.05, (n, 1, 1)) + rng.normal(scale=0.002, size=(n, n_points, 3))
        out.append((pts - pts.mean(axis=1, keepdims=True)).astype(np.float32))
    return out


def export(checkpoint: Path, out: Path, atol: float = 1e-4) -> dict:
    """Write the ONNX file; -> {"max_abs_diff": float, "bytes": int}. Raises ValueError on failed parity/size."""
    import onnxruntime as ort
    import torch

    from exporters.onnx_common import ONNX_OPSET, git_revision, write_metadata
    from services.grasp_estimation.estimators import POINTNET_MODEL_NAME
    from services.runtime import geometry

    model, ckpt = load_checkpoint(checkpoint)
    n_points = int(ckpt.get("n_points", 200))
    out.parent.mkdir(parents=True, exist_ok=True)
    example = torch.from_numpy(parity_inputs(n_points)[1])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notice
        torch.onnx.export(
            model,
            (example,),
            str(out),
            input_names=["points_centred_m"],
            output_names=["unit"],
            dynamic_axes={"points_centred_m": {0: "n_fruits"}, "unit": {0: "n_fruits"}},
            opset_version=ONNX_OPSET,
            dynamo=False,
        )
    val = ckpt.get("val", {})
    write_metadata(
        out,
        {
            "model": POINTNET_MODEL_NAME,
            "scale_m": float(model.cfg.scale_m),
            "n_points": n_points,
            "input_frame": model.cfg.input_frame,
            "angle_limit_rad": float(geometry.ANGLE_LIMIT_RAD),
            "input": "points_centred_m (N, n_points, 3) float32 metres: the cloud minus its mean, in the "
            "optical frame or the ray frame (input_frame; estimators.network_input)",
            "output": "unit (N, 6) float32 [x_u, y_u, z_u, r_u, theta_u, phi_u]; metres = x S, rad = x pi/4",
            "model_cfg": ckpt["model_cfg"],
            "augment_cfg": ckpt.get("augment_cfg"),
            "train_cfg": ckpt.get("train_cfg"),
            "pool_cfg": ckpt.get("pool_cfg"),
            "train_step": ckpt.get("step"),
            "val_metrics": {
                k: {m: float(v[m]) for m in ("iou3d", "orientation_error_deg")} for k, v in val.items()
            },
            "opset": ONNX_OPSET,
            "git_revision": git_revision(),
        },
    )
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    worst = 0.0
    with torch.no_grad():
        for x in parity_inputs(n_points, seed=1):
            ref = model(torch.from_numpy(x)).numpy()
            (got,) = sess.run(None, {"points_centred_m": x})
            worst = max(worst, float(np.abs(ref - got).max()))
    size = out.stat().st_size
    if worst > atol:
        raise ValueError(f"{out}: onnxruntime differs from torch by {worst:.2e} > {atol:.0e}")
    if size > MAX_MODEL_BYTES:
        raise ValueError(f"{out}: {size} bytes exceeds the {MAX_MODEL_BYTES} byte limit")
    return {"max_abs_diff": worst, "bytes": size}


def run(args: argparse.Namespace) -> int:
    from services.runtime.paths import models_dir

    out = args.out or models_dir() / "pointnet.onnx"
    try:
        res = export(args.checkpoint, out, args.atol)
    except ValueError as exc:
        print(f"pomona export pointnet: {exc}", file=sys.stderr)
        return 1
    print(
        f"wrote {out}: {res['bytes'] / 1024:.0f} KiB, parity max |torch - onnxruntime| = {res['max_abs_diff']:.2e}"
    )
    return 0
