"""The paper's PointNet augmentations, in numpy, on a batch of fruit clouds (no torch here).

A batch is ``points`` (B, P, 3) float32 absolute metres in the optical frame O plus its truth: sphere
``centre`` (B, 3), ``radius`` (B,), approach angles ``theta``, ``phi`` (B,) radians
(services.runtime.geometry).
Each call draws, per sample: a rotation of ±rotate_deg in θ and in φ about the apple centre (the new angles
are kept within ±π/4 by shrinking the draw), a scale in ``scale`` about the apple centre, a translation
within ±translate_m per axis, Gaussian noise (with probability ``noise_prob``, σ uniform in
``noise_sigma_m``) and outliers (with probability ``outlier_prob``, a share in ``outlier_fraction`` of the
points replaced by uniform points in the cloud's box grown by ``outlier_margin_m``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.runtime import geometry


@dataclass(frozen=True)
class AugmentConfig:
    scale: tuple[float, float] = (0.8, 1.2)
    translate_m: float = 0.15
    rotate_deg: float = 10.0
    noise_prob: float = 0.5
    noise_sigma_m: tuple[float, float] = (0.0, 0.005)
    outlier_prob: float = 0.5
    outlier_fraction: tuple[float, float] = (0.01, 0.05)
    outlier_margin_m: float = 0.03


def _R_optical_grasp(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """(B,) angles -> (B, 3, 3) rotations whose first column is the approach direction in O."""
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    z = np.zeros_like(theta)
    R_BG = np.stack(
        [
            np.stack([ct * cp, -st, ct * sp], -1),
            np.stack([st * cp, ct, st * sp], -1),
            np.stack([-sp, z, cp], -1),
        ],
        axis=-2,
    )
    return geometry.R_OPTICAL_BODY[None] @ R_BG


def augment_batch(
    points: np.ndarray,
    centre: np.ndarray,
    radius: np.ndarray,
    theta: np.ndarray,
    phi: np.ndarray,
    cfg: AugmentConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """-> augmented (points (B, P, 3) float32, centre (B, 3), radius (B,), theta, phi (B,)), truth float64."""
    p = np.asarray(points, np.float64)
    c = np.asarray(centre, np.float64)
    r = np.asarray(radius, np.float64)
    th = np.asarray(theta, np.float64)
    ph = np.asarray(phi, np.float64)
    B, P, _ = p.shape
    lim = geometry.ANGLE_LIMIT_RAD
    rot = np.radians(cfg.rotate_deg)
    th2 = np.clip(th + rng.uniform(-rot, rot, B), -lim, lim)
    ph2 = np.clip(ph + rng.uniform(-rot, rot, B), -lim, lim)
    # R maps the old approach frame onto the new one, so R d_old = d_new exactly.
    R = _R_optical_grasp(th2, ph2) @ np.transpose(_R_optical_grasp(th, ph), (0, 2, 1))
    s = rng.uniform(cfg.scale[0], cfg.scale[1], B)
    p = c[:, None, :] + s[:, None, None] * np.einsum("bij,bpj->bpi", R, p - c[:, None, :])
    r = r * s
    t = rng.uniform(-cfg.translate_m, cfg.translate_m, (B, 3))
    p = p + t[:, None, :]
    c = c + t
    noisy = rng.random(B) < cfg.noise_prob
    sigma = np.where(noisy, rng.uniform(cfg.noise_sigma_m[0], cfg.noise_sigma_m[1], B), 0.0)
    p = p + rng.normal(size=p.shape) * sigma[:, None, None]
    with_out = np.nonzero(rng.random(B) < cfg.outlier_prob)[0]
    for b in with_out:
        k = max(1, round(rng.uniform(*cfg.outlier_fraction) * P))
        lo = p[b].min(axis=0) - cfg.outlier_margin_m
        hi = p[b].max(axis=0) + cfg.outlier_margin_m
        idx = rng.choice(P, k, replace=False)
        p[b, idx] = rng.uniform(lo, hi, (k, 3))
    return p.astype(np.float32), c, r, th2, ph2
