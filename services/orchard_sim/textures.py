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


@lru_cache(maxsize=4)
def white_noise(kind: str, size: int) -> np.ndarray:
    """(size, size) float32 per-pixel noise: "normal" (standard Gaussian), "uniform" ([0, 1)) or
    "smooth" (Gaussian correlated over about 1.5 px, rescaled to unit standard deviation).

    Frames slice it at random offsets: per-pixel noise at the cost of a view, not a draw.
    """
    rng = np.random.default_rng({"normal": 21, "uniform": 22, "smooth": 23}[kind])
    if kind == "uniform":
        out = rng.random((size, size), dtype=np.float32)
    else:
        out = rng.standard_normal((size, size), dtype=np.float32)
    if kind == "smooth":
        import cv2

        out = cv2.GaussianBlur(out, (0, 0), 1.5)
        out = (out / out.std()).astype(np.float32)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=4)
def background_albedo(size: int) -> dict[str, np.ndarray]:
    """Baked planar (3, size, size) float32 RGB albedo of the background layers, from the noise bands.

    "wall": distant foliage; "ground": grass and soil; "cloud": (size, size) cloud cover of the sky
    in [0, 1]. (The canopy backdrop is the leaf sheet.)
    """
    low, mid, high = (noise_texture(b, size) for b in ("low", "mid", "high"))
    g = 0.35 + 0.9 * high * mid
    s = np.clip((low - 0.3) * 2.0, 0.0, 1.0)
    wall, ground = [], []
    for c in range(3):
        wall.append((0.11, 0.22, 0.09)[c] * (0.45 + 0.9 * g * (0.6 + 0.8 * low)))
        grass, soil = (0.22, 0.32, 0.10)[c], (0.38, 0.30, 0.20)[c]
        ground.append((grass * (1 - s) + soil * s) * (0.7 + 0.6 * high))
    out = {
        "wall": np.stack(wall).astype(np.float32),
        "ground": np.stack(ground).astype(np.float32),
        "cloud": np.clip((mid - 0.55) * 2.5, 0.0, 1.0).astype(np.float32),
    }
    for v in out.values():
        v.setflags(write=False)
    return out


def leaf_scale(fx: float) -> float:
    """Leaf-sheet blade size factor for a focal length (px): blades are 20-46 px at fx = 615."""
    return float(np.clip(round(fx / 615.0 * 20) / 20, 0.25, 4.0))


@lru_cache(maxsize=4)
def leaf_sheet(size: int, scale: float = 1.0) -> dict[str, np.ndarray]:
    """A baked canopy of overlapping lens-shaped leaves (painter's order), for the foliage backdrop.

    id: (size, size) int32 leaf index per pixel, 0 = gap. value: (n + 1,) float32 per-leaf cover key
    (mid-band noise at the leaf, so leaves thin out in clumps; a frame keeps leaves with value above
    a threshold). normal: (n + 1, 3) float32 unit leaf normals facing the camera (optical frame).
    albedo: (3, size, size) float32 planar RGB with a lighter midrib. depth_off_m: (size, size)
    float32 per-leaf depth offset plus tilt across the blade, metres. pixel_value: (size, size)
    float32 value of the leaf at each pixel (-1 in gaps).
    """
    import cv2

    rng = np.random.default_rng(31)
    mid = noise_texture("mid", size)
    area = size * size
    n = int(2.6 * area / (420.0 * scale * scale))  # mean blade area ~420 px at scale 1: 2.6 layers deep
    ids = np.zeros((size, size), np.int32)
    cx = rng.uniform(-20, size + 20, n)
    cy = rng.uniform(-20, size + 20, n)
    length = rng.uniform(20, 46, n) * scale
    width = length * rng.uniform(0.36, 0.55, n)
    ang = rng.uniform(0, np.pi, n)
    # Lens outlines, all at once: half width (1 - t^2) along the blade.
    t = np.linspace(-1.0, 1.0, 13)
    xs = np.concatenate([t, t[::-1]])[None, :] * (length[:, None] / 2)
    ys = np.concatenate([1 - t * t, -(1 - t[::-1] ** 2)])[None, :] * (width[:, None] / 2)
    ca, sa = np.cos(ang)[:, None], np.sin(ang)[:, None]
    polys = np.round(np.stack([cx[:, None] + ca * xs - sa * ys, cy[:, None] + sa * xs + ca * ys], axis=-1))
    polys = polys.astype(np.int32)
    for i in range(n):
        cv2.fillConvexPoly(ids, polys[i], i + 1)
    ix = np.clip(cx.astype(int), 0, size - 1)
    iy = np.clip(cy.astype(int), 0, size - 1)
    value = np.concatenate([[-1.0], mid[iy, ix] + rng.normal(0, 0.04, n)]).astype(np.float32)
    normal = rng.normal(size=(n + 1, 3)) + np.array([0.0, -0.3, -1.3])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    g = rng.uniform(0.0, 1.0, n + 1)
    base = np.stack([0.11 + 0.16 * g, 0.28 + 0.24 * g, 0.05 + 0.07 * g], axis=1)
    base *= rng.uniform(0.75, 1.15, (n + 1, 1))
    base[0] = (0.03, 0.06, 0.02)  # gaps (never shown: they are not backdrop)
    # Distance from each pixel to its leaf's axis, for the midrib and tilt.
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    ca, sa = np.cos(ang).astype(np.float32), np.sin(ang).astype(np.float32)
    ca, sa = np.concatenate([[1.0], ca]).astype(np.float32), np.concatenate([[0.0], sa]).astype(np.float32)
    cxp = np.concatenate([[0.0], cx]).astype(np.float32)
    cyp = np.concatenate([[0.0], cy]).astype(np.float32)
    wp = np.concatenate([[1.0], width]).astype(np.float32)
    ox, oy = xx - cxp[ids], yy - cyp[ids]
    across = (-sa[ids] * ox + ca[ids] * oy) / (wp[ids] / 2)
    along = ca[ids] * ox + sa[ids] * oy
    rib = 1.0 + 0.35 * np.clip(1.0 - np.abs(across) * 8.0, 0.0, 1.0)
    edge = 0.85 + 0.15 * (1.0 - np.abs(across))
    hi = noise_texture("high", size)
    shade_px = (rib * edge * (0.9 + 0.2 * hi)).astype(np.float32)
    albedo = np.stack([base[ids, c].astype(np.float32) * shade_px for c in range(3)])
    tilt = (rng.uniform(-0.0012, 0.0012, n + 1) / scale).astype(
        np.float32
    )  # metres per pixel along the blade
    offset = rng.uniform(-0.03, 0.03, n + 1).astype(np.float32)
    depth_off = offset[ids] + tilt[ids] * along
    out = {
        "id": ids,
        "value": value,
        "normal": normal.astype(np.float32),
        "albedo": albedo.astype(np.float32),
        "depth_off_m": depth_off.astype(np.float32),
        "pixel_value": value[ids],
    }
    for v in out.values():
        v.setflags(write=False)
    return out


@lru_cache(maxsize=4)
def leaf_sheet_quantiles(size: int, scale: float = 1.0) -> np.ndarray:
    """101 quantiles of leaf_sheet pixel_value: threshold for a wanted backdrop coverage."""
    return np.percentile(leaf_sheet(size, scale)["pixel_value"][::4, ::4], np.arange(101)).astype(np.float32)
