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
    out = np.clip((out - lo) / (hi - lo), 0.0, 1.0)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=8)
def texture_quantiles(band: str, size: int) -> np.ndarray:
    """101 quantiles (0, 1, ..., 100 %) of a texture, to turn a coverage share into a threshold."""
    return np.percentile(noise_texture(band, size)[::4, ::4], np.arange(101)).astype(np.float32)
