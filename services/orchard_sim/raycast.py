"""Vectorised ray casting of a Scene: per-pixel depth and object id (pure numpy).

Every pixel (u, v) casts the ray d = ((u - cx)/fx, (v - cy)/fy, 1) of the optical frame; because
d_z = 1 the ray parameter t of a hit IS its depth z in metres. Each object is intersected only
inside the pixel window its 3D bounding box projects to, then z-buffered: spheres (apples),
lens-shaped planar quads (leaves), finite cylinders (branches), and background layers (distant
foliage and canopy heightfields, the ground plane, sky at infinity).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .config import CameraConfig
from .scene import BACKDROP, FAR_WALL, GROUND, SKY, Scene
from .textures import leaf_scale, leaf_sheet, leaf_sheet_quantiles, noise_texture, texture_size

Roi = tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive), pixels


@lru_cache(maxsize=16)
def ray_axes(cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """(W,) x and (H,) y components (float32) of the z = 1 rays of the camera's columns and rows."""
    dx = ((np.arange(cam.width, dtype=np.float64) - cam.cx) / cam.fx).astype(np.float32)
    dy = ((np.arange(cam.height, dtype=np.float64) - cam.cy) / cam.fy).astype(np.float32)
    dx.setflags(write=False)
    dy.setflags(write=False)
    return dx, dy


@dataclass
class Geometry:
    """Ray-cast result over a pixel window ``roi`` of the camera image.

    z: (h, w) float32 metres along the optical axis, +inf where nothing is hit (sky).
    obj: (h, w) int32 object code (scene.SKY/FAR_WALL/GROUND/BACKDROP, then FIRST_OBJECT + index).
    low/mid/high: (h, w) float32 texture slices the background used (shading reuses them).
    """

    roi: Roi
    z: np.ndarray
    obj: np.ndarray
    low: np.ndarray
    mid: np.ndarray
    high: np.ndarray


def _window(lo: np.ndarray, hi: np.ndarray, cam: CameraConfig, roi: Roi) -> Roi | None:
    """Pixel window (clipped to roi) covering the projection of the 3D box [lo, hi]; None if outside."""
    if hi[2] <= 0.05:
        return None
    zs = np.array([max(lo[2], 0.05), hi[2]])
    xs = np.array([lo[0], hi[0]])
    ys = np.array([lo[1], hi[1]])
    u = cam.cx + cam.fx * (xs[:, None] / zs[None, :])
    v = cam.cy + cam.fy * (ys[:, None] / zs[None, :])
    x0 = max(int(np.floor(u.min())), roi[0])
    x1 = min(int(np.ceil(u.max())) + 1, roi[2])
    y0 = max(int(np.floor(v.min())), roi[1])
    y1 = min(int(np.ceil(v.max())) + 1, roi[3])
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def sphere_depth(dxw: np.ndarray, dyw: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Depth (h, w) of the near hit of rays (dxw (1, w), dyw (h, 1)) with a sphere; +inf on a miss."""
    b = dxw * np.float32(c[0]) + dyw * np.float32(c[1]) + np.float32(c[2])
    a = dxw * dxw + dyw * dyw + np.float32(1.0)
    disc = b * b - a * np.float32(c @ c - r * r)
    t = (b - np.sqrt(np.maximum(disc, 0))) / a
    t[disc < 0] = np.inf
    return t


def _paint(zwin: np.ndarray, owin: np.ndarray, t: np.ndarray, code: int) -> None:
    hit = (t > 0) & (t < zwin)
    zwin[hit] = t[hit]
    owin[hit] = code


def raycast(scene: Scene, roi: Roi | None = None) -> Geometry:
    """Ray-cast ``scene`` over ``roi`` (default: the whole image)."""
    cam = scene.camera
    if roi is None:
        roi = (0, 0, cam.width, cam.height)
    X0, Y0, X1, Y1 = roi
    h, w = Y1 - Y0, X1 - X0
    dx_all, dy_all = ray_axes(cam)
    dx = dx_all[X0:X1][None, :]
    dy = dy_all[Y0:Y1][:, None]
    bg = scene.background
    S = texture_size(cam.width, cam.height)

    def tex(band: str, k: int) -> np.ndarray:
        oy, ox = bg.offsets[k]
        return noise_texture(band, S)[oy + Y0 : oy + Y1, ox + X0 : ox + X1]

    low, mid, high = tex("low", 0), tex("mid", 1), tex("high", 2)
    # numpy's masked writes (np.where, copyto(where=)) are slow on full frames: background layers
    # are combined with np.minimum and cv2.copyTo instead.
    if bg.enabled:
        import cv2

        # Distant foliage (the next row): a heightfield below a wavy treeline; sky above it.
        oy, ox = bg.offsets[4]
        line = (
            noise_texture("low", S)[oy, ox + X0 : ox + X1]
            + 0.5 * noise_texture("mid", S)[oy, ox + X0 : ox + X1]
        )
        treeline = bg.treeline_v_px + bg.treeline_amp_px * 2.0 * (line - 0.75)  # crowns: broad and bumpy
        rows = np.arange(Y0, Y1, dtype=np.float32)[:, None]
        sky = (rows < treeline[None, :]).view(np.uint8)
        z = np.float32(bg.wall_z_m - 0.5 * bg.wall_amp_m) + np.float32(bg.wall_amp_m) * tex("low", 3)
        obj = np.full((h, w), FAR_WALL, np.int32)
        cv2.copyTo(np.full((h, w), np.inf, np.float32), sky, z)
        cv2.copyTo(np.zeros((h, w), np.int32), sky, obj)
        # Ground plane, camera ground_height_m above it, pitched by pitch_rad (positive = looking up).
        cp, sp = np.float32(np.cos(bg.pitch_rad)), np.float32(np.sin(bg.pitch_rad))
        up_dot_d = (-cp * dy + sp).ravel()  # (h,): world up . ray
        tg = np.full(h, np.inf, np.float32)
        down = up_dot_d < -1e-4
        tg[down] = np.float32(-bg.ground_height_m) / up_dot_d[down]
        tg2 = np.repeat(tg[:, None], w, axis=1)
        # The next row's trees stand on the ground: no ground beyond them (no horizon under the sky).
        g = ((tg2 < z) & (tg2 < np.float32(bg.wall_z_m + 0.5 * bg.wall_amp_m))).view(np.uint8)
        cv2.copyTo(tg2, g, z)
        cv2.copyTo(np.full((h, w), GROUND, np.int32), g, obj)
        # Canopy foliage behind the apples: a baked sheet of overlapping leaves on a heightfield; whole
        # leaves drop out in clumps (their cover key below a threshold), leaving gaps to the far layers.
        sheet = leaf_sheet(S, leaf_scale(cam.fx))
        oy, ox = bg.offsets[8]
        sl = (slice(oy + Y0, oy + Y1), slice(ox + X0, ox + X1))
        thr = leaf_sheet_quantiles(S, leaf_scale(cam.fx))[round(100 * (1.0 - bg.backdrop_coverage))]
        z_b = np.float32(bg.backdrop_z_m - 0.5 * bg.backdrop_amp_m) + np.float32(bg.backdrop_amp_m) * low
        z_b += sheet["depth_off_m"][sl]
        m = ((sheet["pixel_value"][sl] > thr) & (z_b < z)).view(np.uint8)
        cv2.copyTo(z_b, m, z)
        cv2.copyTo(np.full((h, w), BACKDROP, np.int32), m, obj)
    else:
        z = np.full((h, w), np.inf, np.float32)
        obj = np.full((h, w), SKY, np.int32)

    ap = scene.apples
    base = scene.first_leaf - ap.n
    for i in range(ap.n):
        c, r = ap.centre[i], float(ap.radius[i])
        win = _window(c - r, c + r, cam, roi)
        if win is None:
            continue
        x0, y0, x1, y1 = win
        t = sphere_depth(dx[:, x0 - X0 : x1 - X0], dy[y0 - Y0 : y1 - Y0], c, r)
        _paint(
            z[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0], obj[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0], t, base + i
        )

    lv = scene.leaves
    for j in range(lv.n):
        c, n, e1, e2 = lv.centre[j], lv.normal[j], lv.e1[j], lv.e2[j]
        hl, hw = float(lv.half_len[j]), float(lv.half_wid[j])
        ext = np.abs(e1) * hl + np.abs(e2) * hw
        win = _window(c - ext, c + ext, cam, roi)
        if win is None:
            continue
        x0, y0, x1, y1 = win
        dxw, dyw = dx[:, x0 - X0 : x1 - X0], dy[y0 - Y0 : y1 - Y0]
        nd = dxw * np.float32(n[0]) + dyw * np.float32(n[1]) + np.float32(n[2])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(n @ c) / nd
            a = (
                t * (dxw * np.float32(e1[0]) + dyw * np.float32(e1[1]) + np.float32(e1[2]))
                - np.float32(e1 @ c)
            ) / hl
            b = (
                t * (dxw * np.float32(e2[0]) + dyw * np.float32(e2[1]) + np.float32(e2[2]))
                - np.float32(e2 @ c)
            ) / hw
            inside = np.abs(b) <= 1.0 - a * a  # lens-shaped blade, pointed at both ends
        t = np.where(inside, t, np.inf)
        _paint(
            z[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0],
            obj[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0],
            t,
            scene.first_leaf + j,
        )

    br = scene.branches
    for k in range(br.n):
        p0, u_ax, L, R = br.p0[k], br.axis[k], float(br.length[k]), float(br.radius[k])
        p1 = p0 + u_ax * L
        win = _window(np.minimum(p0, p1) - R, np.maximum(p0, p1) + R, cam, roi)
        if win is None:
            continue
        x0, y0, x1, y1 = win
        dxw, dyw = dx[:, x0 - X0 : x1 - X0], dy[y0 - Y0 : y1 - Y0]
        du = dxw * np.float32(u_ax[0]) + dyw * np.float32(u_ax[1]) + np.float32(u_ax[2])
        p0u = float(p0 @ u_ax)
        pp = p0 - p0u * u_ax  # p0 without its axial part
        A = dxw * dxw + dyw * dyw + np.float32(1.0) - du * du
        B = dxw * np.float32(pp[0]) + dyw * np.float32(pp[1]) + np.float32(pp[2])
        disc = B * B - A * np.float32(pp @ pp - R * R)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (B - np.sqrt(np.maximum(disc, 0))) / A
            s = t * du - np.float32(p0u)
        t = np.where((disc >= 0) & (s >= 0) & (s <= L), t, np.inf)
        _paint(
            z[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0],
            obj[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0],
            t,
            scene.first_branch + k,
        )

    return Geometry(roi=roi, z=z, obj=obj, low=low, mid=mid, high=high)
