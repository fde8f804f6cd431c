"""Cached procedural noise textures (float32 in [0, 1]) shared by every frame.

Generated once per size with a fixed seed; frames take random offsets into them, so per-frame
cost is a slice, not a noise synthesis.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

# Feature sizes (pixels) of the three bands: low for terrain/treeline/light, mid for foliage
# cover, high for leaf and bark grain.
_BANDS_PX = {"low": (256, 128, 64, 32), "mid": (48, 24, 12, 6), "high": (8, 4, 2)}


def texture_size(width: int, height: int) -> int:
    return int(2 * max(width, height, 256))


@lru_cache(maxsize=8)
def noise_texture(band: str, size: int) -> np.ndarray:
    """(size, size) float32 fractal value noise in [0, 1], normalised to its 1st-99th percentile."""
    import cv2

    rng = np.random.default_rng({"low": 11, "mid": 12, "high": 13}[band])
    out = np.zeros((size, size), np.float32)
    amp = 1.0
    for feat in _BANDS_PX[band]:
        n = max(2, size // feat)
        grid = rng.random((n, n), dtype=np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        amp *= 0.55
    lo, hi = np.percentile(out, [1, 99])
    out = np.clip((out - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=8)
def texture_quantiles(band: str, size: int) -> np.ndarray:
    """101 quantiles (0, 1, ..., 100 %) of a texture, to turn a coverage share into a threshold."""
    return np.percentile(noise_texture(band, size)[::4, ::4], np.arange(101)).astype(np.float32)


@lru_cache(maxsize=4)
def white_noise(kind: str, size: int) -> np.ndarray:
    """(size, size) float32 per-pixel noise: "normal" (standard Gaussian) or "uniform" ([0, 1)).

    Frames slice it at random offsets: per-pixel noise at the cost of a view, not a draw.
    """
    rng = np.random.default_rng({"normal": 21, "uniform": 22}[kind])
    out = (
        rng.standard_normal((size, size), dtype=np.float32)
        if kind == "normal"
        else rng.random((size, size), dtype=np.float32)
    )
    out.setflags(write=False)
    return out


@lru_cache(maxsize=4)
def background_albedo(size: int) -> dict[str, np.ndarray]:
    """Baked planar (3, size, size) float32 RGB albedo of the background layers, from the noise bands.

    "wall": distant foliage; "ground": grass and soil; "backdrop": canopy foliage (leaf-sized bright
    and dark patches); "cloud": (size, size) cloud cover of the sky in [0, 1].
    """
    low, mid, high = (noise_texture(b, size) for b in ("low", "mid", "high"))
    g = 0.35 + 0.9 * high * mid
    s = np.clip((low - 0.3) * 2.0, 0.0, 1.0)
    leafy = np.clip((high - 0.35) * 3.0, 0.0, 1.0)
    wall, ground, backdrop = [], [], []
    for c in range(3):
        wall.append((0.11, 0.22, 0.09)[c] * (0.45 + 0.9 * g * (0.6 + 0.8 * low)))
        grass, soil = (0.22, 0.32, 0.10)[c], (0.38, 0.30, 0.20)[c]
        ground.append((grass * (1 - s) + soil * s) * (0.7 + 0.6 * high))
        dark, light = (0.08, 0.19, 0.055)[c], (0.26, 0.46, 0.13)[c]
        backdrop.append((dark * (1 - leafy) + light * leafy) * (0.8 + 0.4 * mid))
    out = {
        "wall": np.stack(wall).astype(np.float32),
        "ground": np.stack(ground).astype(np.float32),
        "backdrop": np.stack(backdrop).astype(np.float32),
        "cloud": np.clip((mid - 0.55) * 2.5, 0.0, 1.0).astype(np.float32),
    }
    for v in out.values():
        v.setflags(write=False)
    return out
