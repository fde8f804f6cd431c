"""Hand-made point clouds for testing logic (fakes, not the generator's data)."""

from __future__ import annotations

import numpy as np


def sphere_cap(centre, radius, n, rng, noise=0.0):
    """n points on the camera-facing half of a sphere (camera at the origin). (n, 3) float32, metres."""
    centre = np.asarray(centre, np.float64)
    v = rng.normal(size=(4 * n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    p = centre + radius * v
    p = p[np.sum(v * p, axis=1) < 0][:n]
    return (p + rng.normal(scale=noise, size=p.shape)).astype(np.float32)
