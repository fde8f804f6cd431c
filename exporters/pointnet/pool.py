"""The PointNet training pool: clouds from the ONE synthetic generator, pre-processed as at runtime.

``build_pool`` calls ``services.orchard_sim.make_fruit_clouds`` per condition in seeded chunks, runs
``filter_and_downsample`` of ``services.cloud_processing.preprocess`` on each raw cloud (outlier rejection,
3 mm voxels, the 200-point rejection) and keeps the whole voxel cloud, so training draws fresh 200-point
subsets every epoch exactly as the runtime's random pick does. Cached as one .npz per (split, condition)
under ``pool_dir`` (outside the repository): points (n, max_points, 3) float32 padded by repeating,
counts (n,), centre (n, 3), radius (n,), theta, phi (n,), visible_centre (n, 3).

Seeds: training chunks use ``seed_base + 1000 * condition_index + chunk`` and validation chunks the same
plus 500; ``pomona eval grasp`` uses seeds from 2_000_000 on, so none of its clouds is in the pool.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.cloud_processing.preprocess import PreprocessConfig, filter_and_downsample


@dataclass(frozen=True)
class PoolConfig:
    pool_dir: str = "/tmp/pomona_pointnet_pool"
    conditions: tuple[str, ...] = ("normal", "noise", "outlier", "clutter", "combined")
    n_train_per_condition: int = 6000
    n_val_per_condition: int = 200
    chunk: int = 500
    max_points: int = 800  # voxel clouds above this keep a random subset (memory)
    seed_base: int = 100_000


def preprocess_clouds(
    raw: dict[str, np.ndarray], pre: PreprocessConfig, max_points: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """A make_fruit_clouds batch -> the kept rows' voxel clouds, padded by repeating, plus their truth."""
    pts, counts, keep = [], [], []
    for i in range(len(raw["points"])):
        n = int(raw["counts"][i])
        res = filter_and_downsample(raw["points"][i, :n], pre)
        if res.points is None:
            continue
        vox = res.points
        if len(vox) > max_points:
            vox = vox[rng.choice(len(vox), max_points, replace=False)]
        pad = np.concatenate([vox, vox[np.arange(max_points - len(vox)) % len(vox)]], axis=0)
        pts.append(pad)
        counts.append(len(vox))
        keep.append(i)
    keep_a = np.asarray(keep, dtype=np.int64)
    out = {
        "points": np.stack(pts).astype(np.float32) if pts else np.zeros((0, max_points, 3), np.float32),
        "counts": np.asarray(counts, np.int32),
    }
    for key in ("centre", "radius", "theta", "phi", "visible_centre"):
        out[key] = np.asarray(raw[key])[keep_a]
    return out


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}


def build_pool(cfg: PoolConfig, pre: PreprocessConfig | None = None) -> dict[str, dict[str, np.ndarray]]:
    """-> {"train": batch, "val": {condition: batch}}; builds the missing cache files first (with progress)."""
    from tqdm import tqdm

    from services.orchard_sim import make_fruit_clouds

    pre = pre or PreprocessConfig()
    root = Path(cfg.pool_dir)
    root.mkdir(parents=True, exist_ok=True)
    result: dict[str, dict] = {"train": [], "val": {}}
    for ci, cond in enumerate(cfg.conditions):
        for split, n_total, seed_off in (
            ("train", cfg.n_train_per_condition, 0),
            ("val", cfg.n_val_per_condition, 500),
        ):
            path = root / f"{split}_{cond}_{n_total}.npz"
            if not path.exists():
                parts = []
                rng = np.random.default_rng(cfg.seed_base + ci)
                n_chunks = -(-n_total // cfg.chunk)
                for k in tqdm(range(n_chunks), desc=f"pool {split}/{cond}", unit="chunk"):
                    n = min(cfg.chunk, n_total - k * cfg.chunk)
                    raw = make_fruit_clouds(n, cond, seed=cfg.seed_base + 1000 * ci + seed_off + k)
                    parts.append(preprocess_clouds(raw, pre, cfg.max_points, rng))
                data = _concat(parts)
                tmp = path.with_suffix(".tmp.npz")
                np.savez(tmp, **data)
                tmp.rename(path)
            with np.load(path) as z:
                data = {k: z[k] for k in z.files}
            if split == "train":
                result["train"].append(data)
            else:
                result["val"][cond] = data
    result["train"] = _concat(result["train"])
    return result


def sample_points(
    points: np.ndarray, counts: np.ndarray, n_points: int, rng: np.random.Generator
) -> np.ndarray:
    """(B, Pmax, 3) padded voxel clouds -> (B, n_points, 3): n_points of each row's real points, no repeats."""
    B = len(points)
    # argsort of uniform keys, real points first: a random subset without replacement per row.
    keys = rng.random((B, points.shape[1]))
    keys[np.arange(points.shape[1])[None, :] >= counts[:, None]] = 2.0
    idx = np.argsort(keys, axis=1)[:, :n_points]
    return np.take_along_axis(points, idx[:, :, None], axis=1)
