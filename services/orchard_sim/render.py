"""render_frame: one synthetic RGB-D orchard frame with its ground truth."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.runtime.geometry import approach_angles

from .config import CameraConfig, SceneConfig
from .depth_model import apply_depth_model
from .raycast import Geometry, Roi, _window, ray_axes, raycast
from .scene import FIRST_OBJECT, Scene, sample_scene
from .shading import shade
from .textures import noise_texture, texture_size, white_noise


@dataclass
class AppleTruth:
    """Ground truth of one apple. Positions are metres in the camera optical frame (x right, y down, z fwd).

    centre_m: (3,) float64 sphere centre. radius_m: sphere radius, metres.
    visible_fraction: visible pixels / area (pixels) of the apple's whole projected disc without
      occluders (parts cut off by the image border count as not visible), in [0, 1].
    box_xyxy: (4,) float64 pixel box (x0, y0, x1, y1) of the visible mask, x1/y1 exclusive;
      all zero when n_visible_px == 0.
    visible_centre_m: (3,) mean of the true (noise-free) visible surface points; for a fully hidden
      apple, the sphere point nearest the camera.
    theta_rad, phi_rad: grasp angles per services.runtime.geometry.approach_angles(visible_centre_m,
      centre_m), clipped to ±SceneConfig.max_angle_rad (angles_clipped says it happened).
    variety: "fuji", "gala", "pink_lady", "granny_smith" or "golden". n_visible_px: mask pixel count.
    """

    centre_m: np.ndarray
    radius_m: float
    visible_fraction: float
    box_xyxy: np.ndarray
    visible_centre_m: np.ndarray
    theta_rad: float
    phi_rad: float
    variety: str
    n_visible_px: int
    angles_clipped: bool = False
    disc_area_px: float = 0.0

    def T_camera_grasp(self) -> np.ndarray:
        """(4, 4) grasp pose in the optical frame (services.runtime.geometry.T_camera_grasp)."""
        from services.runtime.geometry import T_camera_grasp

        return T_camera_grasp(self.visible_centre_m, self.theta_rad, self.phi_rad)


@dataclass
class SynthFrame:
    """One registered RGB-D frame and its truth.

    color: (H, W, 3) uint8 RGB. depth_mm: (H, W) uint16 millimetres after the sensor model, 0 = no
    reading. instance_ids: (H, W) int32, 0 = not an apple, i + 1 = apples[i] (its visible pixels).
    depth_true_m: (H, W) float32 exact ray-cast depth in metres, 0 where nothing is hit (sky).
    meta: scene facts (sun direction in the optical frame, brightness, leaf/branch counts).
    """

    color: np.ndarray
    depth_mm: np.ndarray
    instance_ids: np.ndarray
    apples: list[AppleTruth]
    camera: CameraConfig
    depth_true_m: np.ndarray | None = None
    seed: int | None = None
    meta: dict = field(default_factory=dict)

    @property
    def depth_scale_m(self) -> float:
        return 0.001


def disc_area_px(cam: CameraConfig, centre_m: np.ndarray, radius_m: float) -> float:
    """Area in pixels of a sphere's projection (an ellipse) on the image plane, border ignored.

    A ray p = (x, y, 1) hits the sphere iff p^T M p >= 0 with M = c c^T - (|c|^2 - r^2) I; that conic's
    ellipse has area pi det(M) / det(M_2x2)^(3/2) in normalised coordinates; times fx fy in pixels.
    """
    c = np.asarray(centre_m, np.float64)
    k = float(c @ c - radius_m * radius_m)
    if c[2] <= radius_m or k <= 0:
        return float("inf")
    M = np.outer(c, c) - k * np.eye(3)
    det2 = float(np.linalg.det(M[:2, :2]))
    if det2 <= 0:
        return float("inf")
    return float(np.pi * np.linalg.det(M) / det2**1.5 * cam.fx * cam.fy)


def apple_truth(scene: Scene, geo: Geometry, max_angle_rad: float) -> tuple[np.ndarray, list[AppleTruth]]:
    """Instance ids (h, w) int32 over geo.roi and the AppleTruth list of scene.apples."""
    cam = scene.camera
    ap = scene.apples
    X0, Y0, _X1, _Y1 = geo.roi
    _h, w = geo.z.shape
    obj = geo.obj
    is_apple = (obj >= FIRST_OBJECT) & (obj < FIRST_OBJECT + ap.n)
    inst = np.where(is_apple, obj - (FIRST_OBJECT - 1), 0).astype(np.int32)
    if ap.n == 0:
        return inst, []
    flat = inst.ravel()
    idx = np.flatnonzero(flat)
    lab = flat[idx]
    counts = np.bincount(lab, minlength=ap.n + 1)
    dx_all, dy_all = ray_axes(cam)
    zz = geo.z.ravel()[idx].astype(np.float64)
    px = dx_all[idx % w + X0] * zz
    py = dy_all[idx // w + Y0] * zz
    sums = np.stack([np.bincount(lab, weights=q, minlength=ap.n + 1) for q in (px, py, zz)], axis=-1)
    truths = []
    for i in range(ap.n):
        c, r = ap.centre[i], float(ap.radius[i])
        n_px = int(counts[i + 1])
        box = np.zeros(4)
        if n_px:
            v = sums[i + 1] / n_px
            win = _window(c - r, c + r, cam, geo.roi)
            x0, y0, x1, y1 = win
            m = inst[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0] == i + 1
            rows = np.flatnonzero(m.any(axis=1))
            cols = np.flatnonzero(m.any(axis=0))
            box = np.array([x0 + cols[0], y0 + rows[0], x0 + cols[-1] + 1, y0 + rows[-1] + 1], np.float64)
        else:
            v = c - r * c / np.linalg.norm(c)
        theta, phi = (float(a) for a in approach_angles(v, c))
        clipped = abs(theta) > max_angle_rad or abs(phi) > max_angle_rad
        theta = float(np.clip(theta, -max_angle_rad, max_angle_rad))
        phi = float(np.clip(phi, -max_angle_rad, max_angle_rad))
        area = disc_area_px(cam, c, r)
        truths.append(
            AppleTruth(
                centre_m=c.copy(),
                radius_m=r,
                visible_fraction=float(min(1.0, n_px / area)) if np.isfinite(area) else 0.0,
                box_xyxy=box,
                visible_centre_m=np.asarray(v, np.float64),
                theta_rad=theta,
                phi_rad=phi,
                variety=ap.variety[i],
                n_visible_px=n_px,
                angles_clipped=bool(clipped),
                disc_area_px=area,
            )
        )
    return inst, truths


def depth_noise(scene: Scene, roi: Roi) -> dict[str, np.ndarray]:
    """Slices of the cached noise textures the depth model uses for this scene (blob, normal, uniform, smooth)."""
    cam = scene.camera
    S = texture_size(cam.width, cam.height)
    X0, Y0, X1, Y1 = roi
    off = scene.background.offsets
    out = {}
    for key, k, tex in (
        ("blob_noise", 5, noise_texture("mid", S)),
        ("normal", 6, white_noise("normal", S)),
        ("uniform", 7, white_noise("uniform", S)),
        ("smooth", 9, white_noise("smooth", S)),
    ):
        oy, ox = off[k]
        out[key] = tex[oy + Y0 : oy + Y1, ox + X0 : ox + X1]
    return out


def render_scene(
    scene: Scene, cfg: SceneConfig, rng: np.random.Generator, seed: int | None = None
) -> SynthFrame:
    """Ray-cast, shade, apply the depth model and extract the truth of an already sampled scene."""
    geo = raycast(scene)
    color = shade(scene, geo, rng, cfg.colour_noise)
    depth_mm = apply_depth_model(geo.z, cfg.depth, rng, **depth_noise(scene, geo.roi))
    inst, truths = apple_truth(scene, geo, cfg.max_angle_rad)
    depth_true = np.where(np.isfinite(geo.z), geo.z, np.float32(0.0)).astype(np.float32)
    L = scene.light
    meta = {
        "sun_dir_optical": [float(v) for v in L.sun_dir],
        "sun_brightness": float(L.sun),
        "ambient": float(L.ambient),
        "n_leaves": scene.leaves.n,
        "n_branches": scene.branches.n,
        "dense_clutter": bool(cfg.dense_clutter),
    }
    return SynthFrame(color, depth_mm, inst, truths, scene.camera, depth_true, seed, meta)


def warm_up(camera: CameraConfig | None = None) -> None:
    """Bake the cached textures for this camera size now (about a second, once per process), so a
    live camera's first frame is not slow."""
    from .textures import background_albedo, leaf_scale, leaf_sheet, leaf_sheet_quantiles, noise_texture

    cam = camera or CameraConfig()
    S = texture_size(cam.width, cam.height)
    for band in ("low", "mid", "high"):
        noise_texture(band, S)
    white_noise("normal", S)
    white_noise("uniform", S)
    white_noise("smooth", S)
    background_albedo(S)
    leaf_sheet(S, leaf_scale(cam.fx))
    leaf_sheet_quantiles(S, leaf_scale(cam.fx))


def render_frame(cfg: SceneConfig, seed: int) -> SynthFrame:
    """One synthetic orchard frame, fully determined by (cfg, seed)."""
    rng = np.random.default_rng(seed)
    cam = cfg.camera
    scene = sample_scene(cfg, rng, texture_size(cam.width, cam.height))
    return render_scene(scene, cfg, rng, seed)
