"""Which scales Dasnet runs a frame at: the scale the model was trained at (``frame_scale_from_metadata``),
one scale from the canopy's depth (``choose_scales`` with the depth policy), or several; and, when several
ran, dropping the parts of a near apple the largest scale saw as apples of their own (``drop_parts``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.recognition.config import ScalePolicy


@dataclass
class ScaleChoice:
    """What ``choose_scales`` picked: the scales run, why, and the canopy depth it used (None without)."""

    scales: tuple[float, ...]
    reason: str  # "fixed", "depth", "multi", or "multi (no depth: ...)"
    canopy_depth_m: float | None = None
    expected_apple_px: float | None = None  # frame px of the reference apple at that depth


def canopy_depth_m(
    depth: np.ndarray, depth_scale_m: float, min_m: float, max_m: float, min_valid_fraction: float
) -> float | None:
    """Median of the valid depth readings (metres, within [min_m, max_m]); None when fewer than
    ``min_valid_fraction`` of the pixels have one."""
    if depth is None or depth.size == 0:
        return None
    z = depth[::4, ::4].astype(np.float32) * np.float32(depth_scale_m)  # a 1/16 sample is plenty for a median
    valid = z[(z >= min_m) & (z <= max_m)]
    if valid.size < min_valid_fraction * z.size or valid.size == 0:
        return None
    return float(np.median(valid))


def depth_guided_scale(z_m: float, fx_px: float, policy: ScalePolicy) -> tuple[float, float]:
    """(network px per frame px, expected frame px of the reference apple) for a canopy at ``z_m``."""
    apple_px = fx_px * policy.apple_diameter_m / z_m
    return float(np.clip(policy.target_net_px / apple_px, policy.scale_min, policy.scale_max)), apple_px


def choose_scales(
    policy: ScalePolicy,
    frame_scale: float,
    image_hw: tuple[int, int],
    depth: np.ndarray | None,
    depth_scale_m: float,
    fx_px: float | None,
) -> ScaleChoice:
    if policy.policy == "fixed":
        return ScaleChoice((frame_scale,), "fixed")
    multi = tuple(frame_scale * r for r in policy.multi_scales)
    if policy.policy == "multi":
        return ScaleChoice(multi, "multi")
    if depth is None or fx_px is None or fx_px <= 0:
        return ScaleChoice(multi, "multi (no depth or intrinsics)")
    if depth.shape[:2] != tuple(image_hw):
        return ScaleChoice(multi, f"multi (depth {depth.shape[:2]} is not the colour's {tuple(image_hw)})")
    z = canopy_depth_m(
        depth, depth_scale_m, policy.depth_min_m, policy.depth_max_m, policy.min_valid_fraction
    )
    if z is None:
        return ScaleChoice(multi, "multi (too little valid depth)")
    s, apple_px = depth_guided_scale(z, fx_px, policy)
    if not policy.above_trained_scale:
        s = min(s, frame_scale)
    return ScaleChoice((s,), "depth", z, apple_px)


def drop_parts(top, lower: list, min_score: float, ioa_min: float = 0.7, area_ratio: float = 2.0):
    """Candidates of the largest scale that are a part of a near apple found whole at a lower scale (at
    least ``ioa_min`` of the box inside a box ``area_ratio`` times larger, scored >= ``min_score``): the
    full scale sees a near apple's lit top or one half as an apple of its own."""
    b, sc, c, ml = top
    big = [p[0][p[1] >= min_score] for p in lower]
    big = np.concatenate(big) if big else np.zeros((0, 4), np.float32)
    if len(b) == 0 or len(big) == 0:
        return top
    ix0 = np.maximum(b[:, None, 0], big[None, :, 0])
    iy0 = np.maximum(b[:, None, 1], big[None, :, 1])
    ix1 = np.minimum(b[:, None, 2], big[None, :, 2])
    iy1 = np.minimum(b[:, None, 3], big[None, :, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    area = np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1e-9)
    area_big = (big[:, 2] - big[:, 0]) * (big[:, 3] - big[:, 1])
    part = ((inter / area[:, None] >= ioa_min) & (area_big[None, :] >= area_ratio * area[:, None])).any(1)
    k = ~part
    return b[k], sc[k], c[k], ml[k]


def frame_scale_from_metadata(meta: dict[str, object]) -> float:
    """Network px per camera-frame px the model was trained at: ``image_scale`` in the metadata, or for
    the first (letterbox) models, which were trained on 640-px crops letterboxed to ``input_size``:
    input_size / anchor_ref_px (320 / 640 = 0.5)."""
    if float(meta.get("image_scale", 0) or 0) > 0:
        return float(meta["image_scale"])
    cfg = meta.get("config") or {}
    ref = float(((cfg.get("net") or {}) if isinstance(cfg, dict) else {}).get("anchor_ref_px", 640.0))
    return int(meta["input_size"]) / ref
