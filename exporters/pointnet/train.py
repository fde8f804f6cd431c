"""Train PointNet grasp estimation on the synthetic pool with the paper's augmentations.

``pomona train pointnet --config exporters/pointnet/configs/default.toml`` builds (or reuses) the pre-processed
pool of generator clouds (exporters/pointnet/pool.py), trains with squared error on the six unit-free
outputs, evaluates IoU_3D / orientation error on the validation pool every ``eval_every`` steps and keeps
``best.pt`` (lowest score = mean over conditions of (1 - IoU)/0.05 + error/3°) and ``last.pt`` in ``out_dir``,
with ``log.jsonl``. Stops at ``max_steps`` or ``max_minutes`` of wall time, whichever first.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from dataclasses import asdict
from pathlib import Path

import numpy as np

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "default.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="training config (.toml)")
    parser.add_argument("--out-dir", type=Path, default=None, help="override [train].out_dir")
    parser.add_argument("--max-minutes", type=float, default=None, help="override [train].max_minutes")
    parser.add_argument("--max-steps", type=int, default=None, help="override [train].max_steps")
    parser.add_argument("--pool-only", action="store_true", help="build the cached pool and exit")


def _dataclass_from(cls, section: dict, name: str):
    from services.runtime.config import from_dict

    return from_dict(cls, section, f"[{name}]")


def load_config(path: Path) -> dict:
    """The .toml -> {"model": PointNetModelConfig, "pool": PoolConfig, "augment": AugmentConfig, "train": dict}."""
    from exporters.pointnet.augment import AugmentConfig
    from exporters.pointnet.model import model_config_from_dict
    from exporters.pointnet.pool import PoolConfig

    try:
        raw = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the training config: {exc}") from exc
    for section in ("model", "pool", "augment", "train"):
        if section not in raw:
            raise ValueError(f"{path}: section [{section}] is missing")
    train = {
        "out_dir": "/tmp/pomona_pointnet_run",
        "batch_size": 128,
        "lr": 1e-3,
        "lr_final": 3e-5,
        "max_steps": 6000,
        "max_minutes": 18.0,
        "weight_decay": 0.0,
        "eval_every": 250,
        "threads": 1,
        "seed": 0,
    }
    unknown = sorted(set(raw["train"]) - set(train))
    if unknown:
        raise ValueError(f"{path}: [train] unknown key(s) {unknown}; known: {sorted(train)}")
    train.update(raw["train"])
    return {
        "model": model_config_from_dict(raw["model"]),
        "pool": _dataclass_from(PoolConfig, raw["pool"], "pool"),
        "augment": _dataclass_from(AugmentConfig, raw["augment"], "augment"),
        "train": train,
        "raw": raw,
    }


def predict_unit(model, centred: np.ndarray, batch: int = 512) -> np.ndarray:
    """Eval-mode forward pass in chunks. centred (N, P, 3) float32 -> (N, 6) float32."""
    import torch

    model.eval()
    outs = []
    with torch.no_grad():
        for i in range(0, len(centred), batch):
            outs.append(model(torch.from_numpy(centred[i : i + batch])).numpy())
    return np.concatenate(outs) if outs else np.zeros((0, 6), np.float32)


def evaluate_val(
    model, val: dict[str, dict], n_points: int, scale_m: float, input_frame: str = "camera", seed: int = 0
) -> dict:
    """Per validation condition: mean IoU_3D and orientation error of the decoded network outputs."""
    from exporters.pointnet.pool import sample_points
    from services.grasp_estimation.estimators import decode_pointnet, network_input
    from services.offline.training_api import score_estimate

    out = {}
    for cond, d in val.items():
        rng = np.random.default_rng(seed)
        pts = sample_points(d["points"], d["counts"], n_points, rng)
        centred, mean = network_input(pts, input_frame)
        g = decode_pointnet(predict_unit(model, centred), mean, scale_m, input_frame=input_frame)
        out[cond] = score_estimate(g, d["centre"], d["radius"], d["theta"], d["phi"])
    return out


def selection_score(val_metrics: dict) -> float:
    """Lower is better: distance to the targets (IoU 0.95, 3°), averaged over conditions."""
    return float(
        np.mean([(1.0 - m["iou3d"]) / 0.05 + m["orientation_error_deg"] / 3.0 for m in val_metrics.values()])
    )


def train(cfg: dict) -> Path:
    import torch

    from exporters.pointnet.augment import augment_batch
    from exporters.pointnet.model import PointNetGrasp
    from exporters.pointnet.pool import build_pool, sample_points
    from services.cloud_processing.preprocess import PreprocessConfig
    from services.grasp_estimation.estimators import network_input, unit_targets

    tc = cfg["train"]
    torch.set_num_threads(int(tc["threads"]))
    torch.manual_seed(int(tc["seed"]))
    rng = np.random.default_rng(int(tc["seed"]))
    out_dir = Path(tc["out_dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    n_points = PreprocessConfig().n_points
    pool = build_pool(cfg["pool"])
    train_d = pool["train"]
    n_train = len(train_d["counts"])
    if n_train == 0:
        raise ValueError(f"{cfg['pool'].pool_dir}: the training pool is empty")
    print(f"train pool: {n_train} clouds; val: { {k: len(v['counts']) for k, v in pool['val'].items()} }")

    model_cfg = cfg["model"]
    model = PointNetGrasp(model_cfg)
    opt = torch.optim.Adam(model.parameters(), lr=float(tc["lr"]), weight_decay=float(tc["weight_decay"]))
    max_steps, lr0, lr1 = int(tc["max_steps"]), float(tc["lr"]), float(tc["lr_final"])
    deadline = time.monotonic() + 60.0 * float(tc["max_minutes"])
    best = math.inf
    log = (out_dir / "log.jsonl").open("a")
    meta = {
        "model_cfg": asdict(model_cfg),
        "augment_cfg": asdict(cfg["augment"]),
        "pool_cfg": asdict(cfg["pool"]),
        "train_cfg": tc,
        "n_points": n_points,
        "n_train": n_train,
    }
    from tqdm import tqdm

    bar = tqdm(
        total=max_steps, desc="train pointnet", unit="step", mininterval=2.0 if sys.stderr.isatty() else 30.0
    )
    t0 = time.monotonic()
    step = 0
    running = None
    while step < max_steps and time.monotonic() < deadline:
        model.train()
        # Progress is steps or wall time, whichever is further along, so a run cut by max_minutes still
        # ends its cosine decay at lr_final.
        progress = min(1.0, max(step / max_steps, (time.monotonic() - t0) / (deadline - t0)))
        lr = lr1 + 0.5 * (lr0 - lr1) * (1.0 + math.cos(math.pi * progress))
        for group in opt.param_groups:
            group["lr"] = lr
        idx = rng.integers(0, n_train, int(tc["batch_size"]))
        pts = sample_points(train_d["points"][idx], train_d["counts"][idx], n_points, rng)
        pts, c, r, th, ph = augment_batch(
            pts,
            train_d["centre"][idx],
            train_d["radius"][idx],
            train_d["theta"][idx],
            train_d["phi"][idx],
            cfg["augment"],
            rng,
        )
        centred, cloud_centre = network_input(pts, model_cfg.input_frame)
        target = unit_targets(cloud_centre, c, r, th, ph, model_cfg.scale_m, model_cfg.input_frame)
        pred = model(torch.from_numpy(centred))
        loss = ((pred - torch.from_numpy(target)) ** 2).sum(dim=1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        bar.update(1)
        bar.set_postfix(loss=f"{running:.4f}", lr=f"{lr:.1e}", refresh=False)
        last = step >= max_steps or time.monotonic() >= deadline
        if step % int(tc["eval_every"]) == 0 or last:
            val = evaluate_val(model, pool["val"], n_points, model_cfg.scale_m, model_cfg.input_frame)
            score = selection_score(val)
            rec = {"step": step, "wall_s": round(time.monotonic() - t0, 1), "loss": running, "lr": lr}
            rec["score"] = score
            rec["val"] = {
                k: {m: round(v[m], 4) for m in ("iou3d", "orientation_error_deg")} for k, v in val.items()
            }
            log.write(json.dumps(rec) + "\n")
            log.flush()
            ckpt = {"state_dict": model.state_dict(), "step": step, "val": val, "score": score, **meta}
            torch.save(ckpt, out_dir / "last.pt")
            if score < best:
                best = score
                torch.save(ckpt, out_dir / "best.pt")
            summary = " ".join(
                f"{k}:{v['iou3d']:.3f}/{v['orientation_error_deg']:.2f}°" for k, v in val.items()
            )
            tqdm.write(f"step {step} loss {running:.4f} score {score:.3f} (best {best:.3f}) {summary}")
    bar.close()
    log.close()
    print(f"done: {step} steps in {time.monotonic() - t0:.0f} s; best checkpoint {out_dir / 'best.pt'}")
    return out_dir / "best.pt"


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.out_dir is not None:
        cfg["train"]["out_dir"] = str(args.out_dir)
    if args.max_minutes is not None:
        cfg["train"]["max_minutes"] = args.max_minutes
    if args.max_steps is not None:
        cfg["train"]["max_steps"] = args.max_steps
    if args.pool_only:
        from exporters.pointnet.pool import build_pool

        pool = build_pool(cfg["pool"])
        print(f"pool ready: {len(pool['train']['counts'])} training clouds in {cfg['pool'].pool_dir}")
        return 0
    train(cfg)
    return 0
