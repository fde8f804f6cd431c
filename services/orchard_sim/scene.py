"""Scene sampling: the 3D content of one synthetic orchard frame (pure numpy, camera optical frame).

Every position is metres in the optical frame O (x right, y down, z forward) of the camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import CameraConfig, SceneConfig

# Per variety: (base colour, blush colour, blush coverage range, streakiness), sRGB-ish in [0, 1].
VARIETY_COLOURS: dict[
    str, tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float], float]
] = {
    "fuji": ((0.80, 0.72, 0.38), (0.72, 0.16, 0.17), (0.45, 0.9), 0.8),
    "gala": ((0.92, 0.74, 0.32), (0.82, 0.22, 0.10), (0.6, 0.98), 0.9),
    "pink_lady": ((0.78, 0.80, 0.42), (0.93, 0.36, 0.42), (0.3, 0.75), 0.2),
    "granny_smith": ((0.50, 0.76, 0.30), (0.60, 0.62, 0.25), (0.0, 0.25), 0.1),
    "golden": ((0.86, 0.82, 0.36), (0.86, 0.55, 0.25), (0.0, 0.35), 0.1),
}

# Object codes in the id buffer: background layers first, then apples, leaves, branches.
SKY, FAR_WALL, GROUND, BACKDROP = 0, 1, 2, 3
FIRST_OBJECT = 4


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _random_perp(n: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random unit vector perpendicular to each row of n (k, 3)."""
    r = rng.normal(size=n.shape)
    r -= np.sum(r * n, axis=-1, keepdims=True) * n
    return _unit(r)


@dataclass
class Apples:
    centre: np.ndarray  # (N, 3) float64 metres, O
    radius: np.ndarray  # (N,) float64 metres
    variety: list[str]
    base_rgb: np.ndarray  # (N, 3) float32
    blush_rgb: np.ndarray  # (N, 3) float32
    blush_cover: np.ndarray  # (N,) float32 0..1
    streak: np.ndarray  # (N,) float32 0..1
    up: np.ndarray  # (N, 3) unit, stem direction
    blush_dir: np.ndarray  # (N, 3) unit, the sunny side

    @property
    def n(self) -> int:
        return len(self.radius)


@dataclass
class Leaves:
    centre: np.ndarray  # (L, 3)
    normal: np.ndarray  # (L, 3) unit
    e1: np.ndarray  # (L, 3) unit, along the blade
    e2: np.ndarray  # (L, 3) unit, across
    half_len: np.ndarray  # (L,)
    half_wid: np.ndarray  # (L,)
    rgb: np.ndarray  # (L, 3) float32

    @property
    def n(self) -> int:
        return len(self.half_len)


@dataclass
class Branches:
    p0: np.ndarray  # (B, 3) start point
    axis: np.ndarray  # (B, 3) unit direction
    length: np.ndarray  # (B,)
    radius: np.ndarray  # (B,)
    rgb: np.ndarray  # (B, 3)

    @property
    def n(self) -> int:
        return len(self.length)


@dataclass
class Background:
    enabled: bool = True
    wall_z_m: float = 4.0  # distant foliage (next row)
    wall_amp_m: float = 0.8
    treeline_v_px: float = 60.0  # mean image row of the top of the distant trees
    treeline_amp_px: float = 60.0
    ground_height_m: float = 1.2  # camera height above the ground
    pitch_rad: float = 0.0  # camera pitch (positive looks up)
    backdrop_z_m: float = 1.4  # canopy foliage behind the apples
    backdrop_amp_m: float = 0.15
    backdrop_coverage: float = 0.5
    offsets: np.ndarray = field(default_factory=lambda: np.zeros((10, 2), np.int64))  # texture offsets


@dataclass
class Lighting:
    sun_dir: np.ndarray  # (3,) unit, towards the sun, O
    sun: float  # brightness
    ambient: float
    sky_rgb: np.ndarray  # (3,)
    dapple: float  # 0..1 strength of canopy shadow dapples
    exposure: float = 1.0  # camera gain on all light
    foliage_tint: np.ndarray = field(default_factory=lambda: np.ones(3, np.float32))  # (3,) leaf colour gain


@dataclass
class Scene:
    camera: CameraConfig
    apples: Apples
    leaves: Leaves
    branches: Branches
    background: Background
    light: Lighting

    @property
    def first_leaf(self) -> int:
        return FIRST_OBJECT + self.apples.n

    @property
    def first_branch(self) -> int:
        return FIRST_OBJECT + self.apples.n + self.leaves.n


def ray_of_pixel(cam: CameraConfig, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3) un-normalised ray (z = 1) through pixel (u, v)."""
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    return np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)


def make_apples(
    centres: np.ndarray, radii: np.ndarray, varieties: list[str], rng: np.random.Generator
) -> Apples:
    n = len(radii)
    base = np.zeros((n, 3), np.float32)
    blush = np.zeros((n, 3), np.float32)
    cover = np.zeros(n, np.float32)
    streak = np.zeros(n, np.float32)
    for i, var in enumerate(varieties):
        b, bl, cov, st = VARIETY_COLOURS[var]
        jitter = rng.normal(0.0, 0.035, 3)
        base[i] = np.clip(np.asarray(b) + jitter, 0, 1)
        blush[i] = np.clip(np.asarray(bl) + rng.normal(0.0, 0.03, 3), 0, 1)
        cover[i] = rng.uniform(*cov)
        streak[i] = st
    # Stems point roughly up (-y in O), tilted.
    up = _unit(np.array([0.0, -1.0, 0.0]) + rng.normal(0.0, 0.35, (n, 3)))
    blush_dir = _unit(rng.normal(0.0, 1.0, (n, 3)) + np.array([0.0, -0.5, -0.8]))
    return Apples(
        centre=np.asarray(centres, np.float64).reshape(n, 3),
        radius=np.asarray(radii, np.float64).reshape(n),
        variety=list(varieties),
        base_rgb=base,
        blush_rgb=blush,
        blush_cover=cover,
        streak=streak,
        up=up,
        blush_dir=blush_dir,
    )


def _free(c: np.ndarray, r: float, centres: list[np.ndarray], radii: list[float], gap: float) -> bool:
    if not centres:
        return True
    d = np.linalg.norm(np.asarray(centres) - c, axis=1)
    return bool(np.all(d >= np.asarray(radii) + r + gap))


def _sample_apple_positions(cfg: SceneConfig, n: int, canopy_z: float, rng: np.random.Generator):
    """Apple centres (n', 3) and radii (n',), n' <= n (a crowded draw may place fewer).

    Normal scenes: apples spread over the view, at least 4 mm apart. Dense clutter: clusters of
    ``cluster_size`` apples, each new one touching (gap 0-cluster_gap_m) a member of its cluster.
    """
    cam = cfg.camera
    zlo, zhi = cfg.canopy_distance_m
    centres: list[np.ndarray] = []
    radii: list[float] = []
    cluster: list[int] = []  # indices of the current cluster's apples
    target = 0
    tries = 0
    while len(centres) < n and tries < 60 * max(n, 1):
        tries += 1
        r = rng.uniform(*cfg.radius_m)
        grow = cfg.dense_clutter and cluster and len(cluster) < target
        if grow:
            j = cluster[int(rng.integers(len(cluster)))]
            d = _unit(rng.normal(size=3) * np.array([1.0, 1.0, 0.6]))
            c = centres[j] + d * (radii[j] + r + rng.uniform(0.0, cfg.cluster_gap_m))
        else:
            # Cluster seeds stay well inside the image, so clusters are seen whole.
            m = 0.12 if cfg.dense_clutter else -0.05
            u = rng.uniform(m * cam.width, (1 - m) * cam.width)
            v = rng.uniform(m * cam.height, (1 - m) * cam.height)
            z = np.clip(canopy_z + rng.uniform(-cfg.canopy_spread_m, cfg.canopy_spread_m), zlo, zhi)
            c = ray_of_pixel(cam, u, v) * z
        if not (zlo <= c[2] <= zhi):
            continue
        gap = 0.0 if cfg.dense_clutter else 0.004
        if _free(c, r, centres, radii, gap):
            centres.append(c)
            radii.append(r)
            if grow:
                cluster.append(len(centres) - 1)
            else:
                cluster = [len(centres) - 1]
                target = int(rng.integers(cfg.cluster_size[0], cfg.cluster_size[1] + 1))
    return np.asarray(centres, np.float64).reshape(-1, 3), np.asarray(radii, np.float64)


def make_leaves(centre: np.ndarray, rng: np.random.Generator, length_m=(0.06, 0.11)) -> Leaves:
    """Leaves at the given centres (L, 3), random orientation biased to face the camera."""
    n = len(centre)
    normal = _unit(rng.normal(size=(n, 3)) + np.array([0.0, 0.0, -1.2]))
    e1 = _random_perp(normal, rng)
    e2 = np.cross(normal, e1)
    length = rng.uniform(*length_m, n)
    width = length * rng.uniform(0.38, 0.55, n)
    g = rng.uniform(0.0, 1.0, n)
    rgb = np.stack(
        [0.15 + 0.18 * g + rng.normal(0, 0.02, n), 0.36 + 0.26 * g + rng.normal(0, 0.03, n), 0.07 + 0.08 * g],
        axis=-1,
    )
    return Leaves(
        centre=np.asarray(centre, np.float64).reshape(n, 3),
        normal=normal,
        e1=e1,
        e2=e2,
        half_len=length / 2,
        half_wid=width / 2,
        rgb=np.clip(rgb, 0, 1).astype(np.float32),
    )


def _sample_leaves(cfg: SceneConfig, apples: Apples, canopy_z: float, rng: np.random.Generator) -> Leaves:
    cam = cfg.camera
    n = int(rng.integers(cfg.n_leaves[0], cfg.n_leaves[1] + 1))
    centres = np.zeros((n, 3))
    for k in range(n):
        if apples.n and rng.random() < cfg.leaf_in_front_share:
            # In front of an apple, offset sideways: partial (sometimes full) occlusion.
            i = int(rng.integers(apples.n))
            c, r = apples.centre[i], apples.radius[i]
            ahead = rng.uniform(0.005, 0.12) + r
            lateral = rng.normal(0.0, 1.0, 2) * (r * 1.1)
            p = c - _unit(c) * ahead
            p = p + np.array([lateral[0], lateral[1], 0.0])
        else:
            u = rng.uniform(-0.1, 1.1) * cam.width
            v = rng.uniform(-0.1, 1.1) * cam.height
            z = max(0.3, canopy_z + rng.uniform(-0.35, 0.3))
            p = ray_of_pixel(cam, u, v) * z
        centres[k] = p
    return make_leaves(centres, rng, cfg.leaf_length_m)


def make_branches(p0, p1, radius, rng: np.random.Generator) -> Branches:
    p0 = np.asarray(p0, np.float64).reshape(-1, 3)
    p1 = np.asarray(p1, np.float64).reshape(-1, 3)
    d = p1 - p0
    length = np.linalg.norm(d, axis=1)
    n = len(length)
    tone = rng.uniform(0.0, 1.0, n)
    rgb = np.stack([0.30 + 0.1 * tone, 0.24 + 0.08 * tone, 0.18 + 0.06 * tone], axis=-1)
    return Branches(
        p0=p0,
        axis=_unit(d),
        length=length,
        radius=np.asarray(radius, np.float64).reshape(n),
        rgb=rgb.astype(np.float32),
    )


def _sample_branches(cfg: SceneConfig, canopy_z: float, apples: Apples, rng: np.random.Generator) -> Branches:
    """Branches (thick, across the view) then twigs (thin, from apples' stems or anywhere)."""
    cam = cfg.camera
    n = int(rng.integers(cfg.n_branches[0], cfg.n_branches[1] + 1))
    p0, p1, rad = [], [], []
    for _ in range(int(rng.integers(cfg.n_twigs[0], cfg.n_twigs[1] + 1))):
        if apples.n and rng.random() < 0.7:
            i = int(rng.integers(apples.n))
            a = apples.centre[i] + apples.up[i] * (apples.radius[i] - 0.004)  # from inside the stem cavity
        else:
            a = ray_of_pixel(cam, rng.uniform(0, 1) * cam.width, rng.uniform(0, 1) * cam.height) * canopy_z
        d = _unit(rng.normal(size=3) * np.array([1.0, 0.6, 0.5]) + np.array([0.0, -0.6, 0.0]))
        b = a + d * rng.uniform(0.12, 0.4)
        if b[2] < 0.3:
            continue
        p0.append(a)
        p1.append(b)
        rad.append(rng.uniform(*cfg.twig_radius_m))
    for _ in range(n):
        z0 = canopy_z + rng.uniform(-0.1, 0.35)
        z1 = z0 + rng.uniform(-0.25, 0.25)
        a = ray_of_pixel(cam, rng.uniform(-0.2, 1.2) * cam.width, rng.uniform(0, 1) * cam.height) * z0
        b = ray_of_pixel(cam, rng.uniform(-0.2, 1.2) * cam.width, rng.uniform(0, 1) * cam.height) * max(
            z1, 0.35
        )
        p0.append(a)
        p1.append(b)
        rad.append(rng.uniform(*cfg.branch_radius_m))
    return make_branches(np.reshape(p0, (-1, 3)), np.reshape(p1, (-1, 3)), np.asarray(rad), rng)


def _twig_leaves(cfg: SceneConfig, leaves: Leaves, branches: Branches, rng: np.random.Generator) -> Leaves:
    """Move a share of the leaves onto the twigs (thin branches): leaves grow along them."""
    twigs = np.flatnonzero(branches.radius <= cfg.twig_radius_m[1])
    if not len(twigs) or not leaves.n:
        return leaves
    k = round(cfg.twig_leaf_share * leaves.n)
    for j in rng.choice(leaves.n, size=min(k, leaves.n), replace=False):
        t = int(rng.choice(twigs))
        s = rng.uniform(0.1, 1.0) * branches.length[t]
        p = branches.p0[t] + branches.axis[t] * s
        # The blade's base sits on the twig: its centre half a blade away, along the blade axis.
        e1 = leaves.e1[j]
        if e1 @ branches.axis[t] < 0:
            e1 = -e1
        leaves.centre[j] = p + e1 * leaves.half_len[j] * 1.05
    return leaves


def sample_lighting(rng: np.random.Generator, brightness=(0.55, 1.35), exposure=(1.0, 1.0)) -> Lighting:
    # Sun somewhere in the upper hemisphere (-y is up in O), from in front or behind the camera.
    el = rng.uniform(0.15, 1.3)
    az = rng.uniform(-np.pi, np.pi)
    sun_dir = _unit(np.array([np.cos(el) * np.sin(az), -np.sin(el), -np.cos(el) * np.cos(az)]))
    sun = rng.uniform(*brightness)
    overcast = rng.random()
    sky = np.array([0.45, 0.62, 0.90]) * (1 - overcast) + np.array([0.78, 0.80, 0.83]) * overcast
    return Lighting(
        sun_dir=sun_dir,
        sun=float(sun * (1.0 - 0.5 * overcast)),
        ambient=float(rng.uniform(0.3, 0.48) * (0.8 + 0.6 * overcast)),
        sky_rgb=sky.astype(np.float32),
        dapple=float(rng.uniform(0.0, 0.6) * (1 - overcast)),
        exposure=float(rng.uniform(*exposure)),
        # From deep green to the yellow-green of sunlit orchard leaves.
        foliage_tint=np.array([1.0, 1.0, 1.0]) + rng.uniform(0.0, 1.0) * np.array([0.45, 0.12, -0.05]),
    )


def sample_background(
    cfg: SceneConfig, canopy_z: float, apples: Apples, rng: np.random.Generator, tex_size: int
) -> Background:
    cam = cfg.camera
    far_apple = float(np.max(apples.centre[:, 2] + apples.radius)) if apples.n else canopy_z
    max_off = tex_size - max(cam.width, cam.height) - 1
    return Background(
        enabled=cfg.background,
        wall_z_m=float(rng.uniform(3.0, 6.0)),
        wall_amp_m=float(rng.uniform(0.3, 1.2)),
        treeline_v_px=float(rng.uniform(-0.15, 0.6) * cam.height),
        treeline_amp_px=float(rng.uniform(0.05, 0.2) * cam.height),
        ground_height_m=float(rng.uniform(1.0, 2.0)),
        pitch_rad=float(rng.uniform(-0.08, 0.2)),
        backdrop_z_m=float(max(canopy_z + rng.uniform(0.15, 0.5), far_apple + 0.06)),
        backdrop_amp_m=float(rng.uniform(0.03, 0.12)),
        backdrop_coverage=float(rng.uniform(*cfg.backdrop_coverage)),
        offsets=rng.integers(0, max(max_off, 1), (10, 2)),
    )


def sample_scene(cfg: SceneConfig, rng: np.random.Generator, tex_size: int) -> Scene:
    """Draw a whole scene: apples (spheres), leaves (lens-shaped quads), branches, background, light."""
    n = int(rng.integers(cfg.n_apples[0], cfg.n_apples[1] + 1))
    lo, hi = cfg.canopy_distance_m
    canopy_z = rng.uniform(lo + cfg.canopy_spread_m * 0.5, hi - cfg.canopy_spread_m * 0.5)
    centres, radii = _sample_apple_positions(cfg, n, canopy_z, rng)
    varieties = [str(v) for v in rng.choice(np.asarray(cfg.varieties), len(radii))] if len(radii) else []
    # One orchard block mostly grows one variety: usually all apples share the first draw.
    if varieties and rng.random() < 0.7:
        varieties = [varieties[0]] * len(varieties)
    apples = make_apples(centres, radii, varieties, rng)
    leaves = _sample_leaves(cfg, apples, canopy_z, rng)
    branches = _sample_branches(cfg, canopy_z, apples, rng)
    leaves = _twig_leaves(cfg, leaves, branches, rng)
    light = sample_lighting(rng, cfg.sun_brightness, cfg.exposure)
    leaves.rgb = np.clip(leaves.rgb * light.foliage_tint.astype(np.float32), 0.0, 1.0).astype(np.float32)
    bg = sample_background(cfg, canopy_z, apples, rng, tex_size)
    return Scene(cfg.camera, apples, leaves, branches, bg, light)
