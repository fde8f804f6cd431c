"""Colour of a ray-cast scene: Lambert + ambient + Blinn-Phong highlights, procedural albedo.

Colours are designed and shaded directly in display (sRGB-like) space in [0, 1]; the output is
RGB uint8 (h, w, 3). Normals come from the true geometry of each hit (sphere, blade, cylinder).
"""

from __future__ import annotations

import numpy as np

from .raycast import Geometry, ray_axes
from .scene import BACKDROP, FAR_WALL, FIRST_OBJECT, GROUND, SKY, Scene


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.sqrt(np.sum(v * v, axis=-1, keepdims=True)), 1e-9)


def _pow_sq(x: np.ndarray, squarings: int) -> np.ndarray:
    for _ in range(squarings):
        x = x * x
    return x


def shade(scene: Scene, geo: Geometry, rng: np.random.Generator, colour_noise: float = 0.015) -> np.ndarray:
    cam = scene.camera
    X0, Y0, X1, Y1 = geo.roi
    h, w = geo.z.shape
    dx_all, dy_all = ray_axes(cam)
    obj = geo.obj.ravel()
    z = geo.z.ravel()
    low, mid, high = geo.low.ravel(), geo.mid.ravel(), geo.high.ravel()
    out = np.empty((h * w, 3), np.float32)
    L = scene.light
    Ld = L.sun_dir.astype(np.float32)
    sun_rgb = np.array([1.0, 0.97, 0.9], np.float32) * np.float32(L.sun)
    amb_rgb = (np.float32(L.ambient) * (0.6 + 0.4 * L.sky_rgb / L.sky_rgb.max())).astype(np.float32)
    # Canopy shadow dapples on everything near: low-frequency light modulation.
    dapple = np.float32(1.0) - np.float32(L.dapple) * np.clip((low - 0.45) * 4.0, 0.0, 1.0)

    def px_points(idx: np.ndarray) -> np.ndarray:
        u = idx % w + X0
        v = idx // w + Y0
        zz = z[idx]
        return np.stack([dx_all[u] * zz, dy_all[v] * zz, zz], axis=-1)

    def lit(idx, albedo, n, ks=0.0, shininess_sq=4):
        """albedo (k, 3), n (k, 3) facing the camera; returns colours (k, 3)."""
        lam = np.clip(n @ Ld, 0.0, None)
        d = dapple[idx]
        col = albedo * (amb_rgb + (lam * d)[:, None] * sun_rgb)
        if ks > 0:
            P = px_points(idx)
            H = _unit_rows(Ld - _unit_rows(P))
            spec = _pow_sq(np.clip(np.sum(n * H, axis=-1), 0.0, 1.0), shininess_sq) * d
            col += (np.float32(ks) * spec)[:, None] * sun_rgb
        return col

    # Sky: vertical gradient, clouds from the mid band.
    idx = np.flatnonzero(obj == SKY)
    if idx.size:
        t = np.clip((idx // w + Y0) / cam.height, 0.0, 1.0).astype(np.float32)
        sky = L.sky_rgb[None, :] * (1.0 - 0.35 * t[:, None]) + np.float32(0.35) * t[:, None]
        cloud = np.clip((mid[idx] - 0.55) * 2.5, 0.0, 1.0)[:, None]
        out[idx] = (sky * (1 - cloud) + cloud * np.float32(0.92)) * np.float32(0.6 + 0.4 * min(L.sun, 1.2))

    # Distant foliage: dark green, hazed towards the sky colour.
    idx = np.flatnonzero(obj == FAR_WALL)
    if idx.size:
        g = (0.35 + 0.9 * high[idx] * mid[idx])[:, None]
        base = np.array([0.10, 0.20, 0.07], np.float32) * g
        out[idx] = base * (amb_rgb * 1.6 + 0.5 * sun_rgb) * 0.8 + 0.25 * L.sky_rgb * (0.5 + 0.5 * L.ambient)

    # Ground: grass and soil.
    idx = np.flatnonzero(obj == GROUND)
    if idx.size:
        s = np.clip((low[idx] - 0.3) * 2.0, 0.0, 1.0)[:, None]
        base = (
            np.array([0.22, 0.32, 0.10], np.float32) * (1 - s) + np.array([0.38, 0.30, 0.20], np.float32) * s
        )
        base = base * (0.7 + 0.6 * high[idx])[:, None]
        up_l = max(0.0, -float(Ld[1]))
        out[idx] = base * (amb_rgb + up_l * sun_rgb * dapple[idx][:, None])

    # Canopy foliage behind the apples: leaf-sized bright/dark patches.
    idx = np.flatnonzero(obj == BACKDROP)
    if idx.size:
        hi = high[idx]
        leafy = np.clip((hi - 0.35) * 3.0, 0.0, 1.0)[:, None]
        base = (
            np.array([0.07, 0.16, 0.05], np.float32) * (1 - leafy)
            + np.array([0.16, 0.32, 0.09], np.float32) * leafy
        )
        base = base * (0.8 + 0.4 * mid[idx])[:, None]
        out[idx] = base * (amb_rgb * 1.2 + (0.55 * dapple[idx])[:, None] * sun_rgb)

    ap = scene.apples
    a0 = FIRST_OBJECT
    idx = np.flatnonzero((obj >= a0) & (obj < a0 + ap.n))
    if idx.size:
        k = obj[idx] - a0
        P = px_points(idx)
        n = (P - ap.centre[k].astype(np.float32)) / ap.radius[k].astype(np.float32)[:, None]
        up = ap.up[k].astype(np.float32)
        lat = np.sum(n * up, axis=-1)
        ea = _unit_rows(np.cross(up, np.array([0.0, 0.0, 1.0], np.float32)) + np.float32(1e-4))
        eb = np.cross(up, ea)
        lon = np.arctan2(np.sum(n * eb, axis=-1), np.sum(n * ea, axis=-1))
        streak = 0.5 + 0.25 * np.sin(lon * 23.0 + k) + 0.25 * np.sin(lon * 41.0 + 2.0 * k)
        score = 0.5 + 0.5 * np.sum(n * ap.blush_dir[k].astype(np.float32), axis=-1)
        score = score + ap.streak[k] * 0.35 * (streak - 0.5) * (1.0 - np.abs(lat))
        mix = np.clip((score - (1.0 - ap.blush_cover[k])) / 0.18, 0.0, 1.0)[:, None]
        alb = ap.base_rgb[k] * (1 - mix) + ap.blush_rgb[k] * mix
        # Stem cavity and calyx: darker, brownish near the poles; lenticel speckles.
        pole = np.clip((np.abs(lat) - 0.9) * 10.0, 0.0, 1.0)[:, None]
        alb = alb * (1 - 0.55 * pole) + np.array([0.25, 0.2, 0.08], np.float32) * 0.55 * pole
        alb = alb * (0.94 + 0.12 * high[idx])[:, None]
        out[idx] = lit(idx, alb, n, ks=0.45, shininess_sq=5)

    lv = scene.leaves
    l0 = scene.first_leaf
    idx = np.flatnonzero((obj >= l0) & (obj < l0 + lv.n))
    if idx.size:
        k = obj[idx] - l0
        P = px_points(idx)
        n = lv.normal[k].astype(np.float32)
        facing = np.sum(n * P, axis=-1) > 0  # normal points away from the camera: flip
        n[facing] = -n[facing]
        b = np.sum(
            (P - lv.centre[k].astype(np.float32)) * lv.e2[k].astype(np.float32), axis=-1
        ) / lv.half_wid[k].astype(np.float32)
        rib = np.clip(1.0 - np.abs(b) * 12.0, 0.0, 1.0)[:, None]
        alb = lv.rgb[k] * (0.85 + 0.3 * high[idx])[:, None] * (1 + 0.5 * rib)
        col = lit(idx, alb, n, ks=0.12, shininess_sq=4)
        back = np.clip(-(n @ Ld), 0.0, None) * dapple[idx]  # sun through the blade
        col += (0.3 * back)[:, None] * alb * np.array([1.1, 1.3, 0.6], np.float32) * np.float32(L.sun)
        out[idx] = col

    br = scene.branches
    b0 = scene.first_branch
    idx = np.flatnonzero((obj >= b0) & (obj < b0 + br.n))
    if idx.size:
        k = obj[idx] - b0
        P = px_points(idx)
        wv = P - br.p0[k].astype(np.float32)
        ax = br.axis[k].astype(np.float32)
        n = _unit_rows(wv - np.sum(wv * ax, axis=-1, keepdims=True) * ax)
        alb = br.rgb[k] * (0.7 + 0.5 * high[idx])[:, None]
        out[idx] = lit(idx, alb, n)

    if colour_noise > 0:
        out += rng.standard_normal(h * w, dtype=np.float32)[:, None] * np.float32(colour_noise)
    np.clip(out, 0.0, 1.0, out=out)
    return (out * np.float32(255.0) + np.float32(0.5)).astype(np.uint8).reshape(h, w, 3)
