"""Single-view apple point clouds under the paper's five test conditions, from ray-cast RGB-D.

Every sample is a mini orchard scene around one target apple (sphere), ray cast over the pixel
window of the target through the same depth sensor model as render_frame; the cloud is the
back-projection of the depth pixels under a mask, as a mask over a real depth image gives it:

- "normal":   mask = the target's true visible mask (0-2 leaves may occlude it); sensor-model depth.
- "noise":    normal + isotropic Gaussian on every point (CloudSetConfig.noise_sigma_m).
- "outlier":  normal + 1-5 % extra points: half uniform in the grown cloud box, half flying pixels.
- "clutter":  touching neighbour apples and leaves in front; mask = the target's whole projected disc
              grown by clutter_dilate_px, so points of neighbours and leaves fall inside it.
- "combined": clutter + noise + outliers.
"""

from __future__ import annotations

import numpy as np

from .config import CloudSetConfig, SceneConfig
from .depth_model import apply_depth_model
from .raycast import _window, ray_axes, raycast, sphere_depth
from .render import apple_truth, depth_noise
from .scene import (
    FAR_WALL,
    GROUND,
    SKY,
    Scene,
    _unit,
    make_apples,
    make_branches,
    make_leaves,
    ray_of_pixel,
    sample_background,
    sample_lighting,
)
from .textures import texture_size

CONDITIONS: tuple[str, ...] = ("normal", "noise", "outlier", "clutter", "combined")

# Point labels in the returned "label" array.
TARGET, CLUTTER, OUTLIER = 0, 1, 2


def _sample_scene(cfg: CloudSetConfig, scfg: SceneConfig, clutter: bool, rng: np.random.Generator) -> Scene:
    cam = cfg.camera
    r = rng.uniform(*cfg.radius_m)
    z = rng.uniform(*cfg.distance_m)
    u = rng.uniform(0.12, 0.88) * cam.width
    v = rng.uniform(0.12, 0.88) * cam.height
    c = ray_of_pixel(cam, u, v) * z
    centres, radii = [c], [r]
    if clutter:
        k = int(rng.integers(cfg.clutter_neighbours[0], cfg.clutter_neighbours[1] + 1))
        for _ in range(40 * k):
            if len(centres) > k:
                break
            rn = rng.uniform(*cfg.radius_m)
            # Beside or in front of the target (never hidden behind it), touching it.
            d = _unit(np.array([rng.normal(), rng.normal(), rng.uniform(-0.5, 0.4)]))
            cn = c + d * (r + rn + rng.uniform(0.0, 0.002))
            others = np.asarray(centres)
            if (
                np.all(np.linalg.norm(others - cn, axis=1) >= np.asarray(radii) + rn - 1e-9)
                and cn[2] > rn + 0.2
            ):
                centres.append(cn)
                radii.append(rn)
    varieties = [str(rng.choice(np.asarray(cfg.varieties)))] * len(radii)
    apples = make_apples(np.asarray(centres), np.asarray(radii), varieties, rng)
    lo, hi = cfg.clutter_leaves if clutter else cfg.normal_leaves
    nl = int(rng.integers(lo, hi + 1))
    lc = np.zeros((nl, 3))
    for j in range(nl):
        ahead = r + rng.uniform(0.005, 0.08)
        lat = rng.normal(0.0, 1.0, 2) * r * (1.2 if clutter else 1.4)
        lc[j] = c - _unit(c) * ahead + np.array([lat[0], lat[1], 0.0])
    leaves = make_leaves(lc, rng)
    branches = make_branches(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), rng)
    S = texture_size(cam.width, cam.height)
    bg = sample_background(scfg, float(z), apples, rng, S)
    return Scene(cam, apples, leaves, branches, bg, sample_lighting(rng))


def _one_cloud(cfg: CloudSetConfig, scfg: SceneConfig, condition: str, rng: np.random.Generator):
    """One accepted sample or None (re-draw)."""
    cam = cfg.camera
    clutter = condition in ("clutter", "combined")
    scene = _sample_scene(cfg, scfg, clutter, rng)
    c, r = scene.apples.centre[0], float(scene.apples.radius[0])
    pad = cfg.clutter_dilate_px + 2
    win = _window(c - r, c + r, cam, (0, 0, cam.width, cam.height))
    if win is None:
        return None
    roi = (
        max(win[0] - pad, 0),
        max(win[1] - pad, 0),
        min(win[2] + pad, cam.width),
        min(win[3] + pad, cam.height),
    )
    geo = raycast(scene, roi)
    inst, truths = apple_truth(scene, geo, cfg.max_angle_rad)
    t0 = truths[0]
    if t0.angles_clipped or t0.visible_fraction < cfg.min_visible_fraction:
        return None
    depth_mm = apply_depth_model(geo.z, cfg.depth, rng, **depth_noise(scene, roi))
    target = inst == 1
    if clutter:
        import cv2

        dx_all, dy_all = ray_axes(cam)
        X0, Y0, X1, Y1 = roi
        disc = np.isfinite(sphere_depth(dx_all[X0:X1][None, :], dy_all[Y0:Y1][:, None], c, r))
        k = 2 * cfg.clutter_dilate_px + 1
        disc = cv2.dilate(disc.view(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        mask = disc & ~np.isin(geo.obj, (SKY, FAR_WALL, GROUND))
    else:
        mask = target
    mask &= depth_mm > 0
    n_target = int(np.count_nonzero(mask & target))
    if n_target < cfg.min_points:
        return None
    ys, xs = np.nonzero(mask)
    zz = depth_mm[ys, xs].astype(np.float32) * np.float32(0.001)
    dx_all, dy_all = ray_axes(cam)
    u = xs + roi[0]
    v = ys + roi[1]
    pts = np.stack([dx_all[u] * zz, dy_all[v] * zz, zz], axis=-1)
    label = np.where(target[ys, xs], TARGET, CLUTTER).astype(np.int8)
    share = np.count_nonzero(label == CLUTTER) / len(label)
    if clutter and not (cfg.clutter_share[0] <= share <= cfg.clutter_share[1]):
        return None  # a clutter sample must hold clutter, but the target must stay the majority
    if condition in ("noise", "combined") and cfg.noise_sigma_m > 0:
        pts = pts + rng.normal(0.0, cfg.noise_sigma_m, pts.shape).astype(np.float32)
    if condition in ("outlier", "combined"):
        n_out = max(1, round(rng.uniform(*cfg.outlier_fraction) * len(pts)))
        n_box = n_out // 2
        lo = pts.min(axis=0) - cfg.outlier_margin_m
        hi = pts.max(axis=0) + cfg.outlier_margin_m
        box = rng.uniform(lo, hi, (n_box, 3)).astype(np.float32)
        # Flying pixels: a mask ray read at a wrong depth (between near and far of the scene).
        j = rng.integers(0, len(pts), n_out - n_box)
        zf = rng.uniform(0.6, 1.6, n_out - n_box) * zz[j]
        fly = np.stack([dx_all[u[j]] * zf, dy_all[v[j]] * zf, zf], axis=-1).astype(np.float32)
        pts = np.concatenate([pts, box, fly])
        label = np.concatenate([label, np.full(n_out, OUTLIER, np.int8)])
    if cfg.max_points is not None and len(pts) > cfg.max_points:
        keep = rng.choice(len(pts), cfg.max_points, replace=False)
        pts, label = pts[keep], label[keep]
    return pts.astype(np.float32), label, t0


def make_fruit_clouds(
    n: int, condition: str, seed: int, cfg: CloudSetConfig | None = None, progress: bool = False
) -> dict:
    """n single-view apple clouds under ``condition`` (one of CONDITIONS), reproducible from seed.

    Returns a dict of numpy arrays (metres, camera optical frame of each sample's own camera):
      points (n, P, 3) float32 raw clouds (not filtered/voxelised/sampled), P = the largest count
        (or cfg.max_points); rows shorter than P repeat their own points cyclically.
      counts (n,) int32 real points per row. label (n, P) int8: 0 target apple, 1 clutter (other
        apples, leaves), 2 added outlier (padding repeats the labels too).
      centre (n, 3) float32 true sphere centre; radius (n,) float32; theta, phi (n,) float32 radians
        (geometry.approach_angles, within ±cfg.max_angle_rad without clipping: samples beyond are
        re-drawn); visible_centre (n, 3) float32 mean of the true visible points of the target;
        visible_fraction (n,) float32.
    """
    if condition not in CONDITIONS:
        raise ValueError(f"make_fruit_clouds: condition must be one of {CONDITIONS}, got {condition!r}")
    if n < 0:
        raise ValueError(f"make_fruit_clouds: n must be >= 0, got {n}")
    cfg = cfg or CloudSetConfig()
    scfg = SceneConfig(camera=cfg.camera, depth=cfg.depth, radius_m=cfg.radius_m)
    rng = np.random.default_rng([seed, CONDITIONS.index(condition)])
    clouds, labels, truths = [], [], []
    tries = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"clouds {condition}", unit="cloud")
    while len(clouds) < n:
        tries += 1
        if tries > 50 * n + 100:
            raise RuntimeError(
                f"make_fruit_clouds: only {len(clouds)} of {n} samples accepted after {tries} draws; "
                "relax CloudSetConfig.min_points / min_visible_fraction"
            )
        got = _one_cloud(cfg, scfg, condition, rng)
        if got is None:
            continue
        clouds.append(got[0])
        labels.append(got[1])
        truths.append(got[2])
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    counts = np.array([len(p) for p in clouds], np.int32)
    P = int(counts.max()) if n else 0
    points = np.zeros((n, P, 3), np.float32)
    label = np.zeros((n, P), np.int8)
    for i, (p, lab) in enumerate(zip(clouds, labels)):
        rep = np.arange(P) % len(p)
        points[i] = p[rep]
        label[i] = lab[rep]
    return {
        "points": points,
        "counts": counts,
        "label": label,
        "centre": np.array([t.centre_m for t in truths], np.float32).reshape(n, 3),
        "radius": np.array([t.radius_m for t in truths], np.float32),
        "theta": np.array([t.theta_rad for t in truths], np.float32),
        "phi": np.array([t.phi_rad for t in truths], np.float32),
        "visible_centre": np.array([t.visible_centre_m for t in truths], np.float32).reshape(n, 3),
        "visible_fraction": np.array([t.visible_fraction for t in truths], np.float32),
    }
