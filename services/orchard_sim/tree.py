"""A persistent tree: one sampled scene kept in the robot base frame and rendered from any camera pose.

The scene is drawn once (``make_tree``) in the optical frame of a reference camera pose and stored in
the base frame (x forward, y left, z up); each frame re-expresses it in the current camera's optical
frame (``view``), so the same apples are seen over many frames, under camera jitter or a moving
platform, and a picked apple can be taken off (``remove``). Background layers (ground, far wall,
canopy backdrop) stay attached to the camera: they are far, and only small motions are rendered.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from .config import SceneConfig
from .render import SynthFrame, render_scene
from .scene import Apples, Branches, Leaves, Scene, sample_scene
from .textures import texture_size


def _points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p, np.float64) @ T[:3, :3].T + T[:3, 3]


def _dirs(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    return np.asarray(d, np.float64) @ T[:3, :3].T


def _inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def transform_scene(scene: Scene, T_to_from: np.ndarray) -> Scene:
    """A copy of ``scene`` with every 3D point and direction mapped by the (4, 4) rigid transform."""
    T = np.asarray(T_to_from, np.float64)
    a, lv, b = scene.apples, scene.leaves, scene.branches
    apples = Apples(
        centre=_points(T, a.centre).reshape(-1, 3),
        radius=a.radius.copy(),
        variety=list(a.variety),
        base_rgb=a.base_rgb,
        blush_rgb=a.blush_rgb,
        blush_cover=a.blush_cover,
        streak=a.streak,
        up=_dirs(T, a.up).reshape(-1, 3),
        blush_dir=_dirs(T, a.blush_dir).reshape(-1, 3),
    )
    leaves = Leaves(
        centre=_points(T, lv.centre).reshape(-1, 3),
        normal=_dirs(T, lv.normal).reshape(-1, 3),
        e1=_dirs(T, lv.e1).reshape(-1, 3),
        e2=_dirs(T, lv.e2).reshape(-1, 3),
        half_len=lv.half_len,
        half_wid=lv.half_wid,
        rgb=lv.rgb,
    )
    branches = Branches(
        p0=_points(T, b.p0).reshape(-1, 3),
        axis=_dirs(T, b.axis).reshape(-1, 3),
        length=b.length,
        radius=b.radius,
        rgb=b.rgb,
    )
    light = copy.copy(scene.light)
    light.sun_dir = _dirs(T, scene.light.sun_dir)
    return Scene(scene.camera, apples, leaves, branches, scene.background, light)


def _take(apples: Apples, keep: np.ndarray) -> Apples:
    return Apples(
        centre=apples.centre[keep],
        radius=apples.radius[keep],
        variety=[v for v, k in zip(apples.variety, keep) if k],
        base_rgb=apples.base_rgb[keep],
        blush_rgb=apples.blush_rgb[keep],
        blush_cover=apples.blush_cover[keep],
        streak=apples.streak[keep],
        up=apples.up[keep],
        blush_dir=apples.blush_dir[keep],
    )


@dataclass
class Tree:
    """One tree in the base frame. ``apple_ids[i]`` is the stable id of ``scene_base.apples`` row i."""

    scene_base: Scene  # geometry in the base frame (not renderable as is)
    apple_ids: np.ndarray  # (N,) int64
    seed: int
    T_base_camera0: np.ndarray  # (4, 4) the reference pose the tree was drawn for
    removed: list[int] = field(default_factory=list)

    @property
    def centres_m(self) -> np.ndarray:
        """(N, 3) float64 apple centres in the base frame."""
        return self.scene_base.apples.centre

    def view(self, T_base_camera: np.ndarray) -> Scene:
        """The scene in the optical frame of a camera at ``T_base_camera`` (4, 4)."""
        return transform_scene(self.scene_base, _inverse(np.asarray(T_base_camera, np.float64)))

    def remove(self, apple_id: int) -> bool:
        """Take an apple off the tree (it was picked); False when there is no such apple."""
        keep = self.apple_ids != apple_id
        if keep.all():
            return False
        self.scene_base.apples = _take(self.scene_base.apples, keep)
        self.apple_ids = self.apple_ids[keep]
        self.removed.append(int(apple_id))
        return True

    def nearest(self, p_base_m: np.ndarray, max_surface_m: float) -> int | None:
        """Id of the apple whose surface is nearest the base-frame point, if within ``max_surface_m``."""
        if not len(self.apple_ids):
            return None
        a = self.scene_base.apples
        d = np.linalg.norm(a.centre - np.asarray(p_base_m, np.float64), axis=1) - a.radius
        i = int(np.argmin(d))
        return int(self.apple_ids[i]) if d[i] <= max_surface_m else None


def make_tree(cfg: SceneConfig, seed: int, T_base_camera0: np.ndarray) -> Tree:
    """Draw one scene (as ``render_frame(cfg, seed)`` would) and keep it in the base frame."""
    rng = np.random.default_rng(seed)
    cam = cfg.camera
    scene = sample_scene(cfg, rng, texture_size(cam.width, cam.height))
    T0 = np.asarray(T_base_camera0, np.float64)
    base = transform_scene(scene, T0)
    return Tree(base, np.arange(base.apples.n, dtype=np.int64), seed, T0.copy())


def jitter_pose(
    T_base_camera: np.ndarray, rng: np.random.Generator, rot_rad: float, shift_m: float
) -> np.ndarray:
    """``T_base_camera`` moved by a small random rotation (about ``rot_rad`` per axis) and shift."""
    rvec = rng.normal(0.0, rot_rad, 3)
    theta = float(np.linalg.norm(rvec))
    R = np.eye(3)
    if theta > 0:
        k = rvec / theta
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K
    J = np.eye(4)
    J[:3, :3] = R
    J[:3, 3] = rng.normal(0.0, shift_m, 3)
    return np.asarray(T_base_camera, np.float64) @ J


def render_tree(
    tree: Tree, T_base_camera: np.ndarray, cfg: SceneConfig, rng: np.random.Generator
) -> SynthFrame:
    """Render the tree from ``T_base_camera``; ``SynthFrame.apples[i]`` is ``tree.apple_ids[i]``
    (its positions in the optical frame of this camera pose)."""
    return render_scene(tree.view(T_base_camera), cfg, rng, tree.seed)


@dataclass(frozen=True)
class Platform:
    """A platform driving along the row (base +y) at ``speed_m_s``, stopping ``dwell_s`` at each
    station, ``spacing_m`` apart; station k is at y = k * spacing_m. speed 0: it stays at station 0."""

    speed_m_s: float = 0.0
    spacing_m: float = 2.0
    dwell_s: float = 60.0
    n_stations: int = 1

    def at(self, t_s: float) -> tuple[float, int]:
        """(y offset in metres, station index or -1 while moving) at ``t_s`` seconds since the start."""
        if self.speed_m_s <= 0 or self.n_stations <= 1:
            return 0.0, 0
        transit_s = self.spacing_m / self.speed_m_s
        period = self.dwell_s + transit_s
        k = int(t_s // period)
        if k >= self.n_stations - 1:
            return (self.n_stations - 1) * self.spacing_m, self.n_stations - 1
        into = t_s - k * period
        if into < self.dwell_s:
            return k * self.spacing_m, k
        return k * self.spacing_m + (into - self.dwell_s) * self.speed_m_s, -1
