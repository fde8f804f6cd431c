"""Judging a simulated pick against the synthetic world's truth (pure numpy, robot base frame)."""

from __future__ import annotations

import math

import numpy as np

from proto.v1 import messages as m


def judge_pick(
    T_base_grasp: np.ndarray,
    apples: list[m.TrueApple],
    max_position_m: float,
    max_approach_rad: float,
    match_m: float,
) -> tuple[str | None, int | None]:
    """(failure reason or None, the apple's id or None) for a pick at ``T_base_grasp`` (4, 4).

    The target is the apple whose surface is nearest the grasp position, within ``match_m``
    (else ``no_fruit``). The pick fails ``position_off`` when the position is more than
    ``max_position_m`` from the true grasp position, ``approach_off`` when the gripper's x axis is more
    than ``max_approach_rad`` from the true approach direction.
    """
    T = np.asarray(T_base_grasp, np.float64)
    p, approach = T[:3, 3], T[:3, 0]
    if not apples:
        return "no_fruit", None
    centres = np.stack([a.centre_m for a in apples])
    radii = np.array([a.radius_m for a in apples])
    surface = np.linalg.norm(centres - p, axis=1) - radii
    i = int(np.argmin(surface))
    a = apples[i]
    if surface[i] > match_m:
        return "no_fruit", None
    if float(np.linalg.norm(p - a.grasp_position_m)) > max_position_m:
        return "position_off", a.apple_id
    cos = float(approach @ a.approach) / max(
        float(np.linalg.norm(approach) * np.linalg.norm(a.approach)), 1e-12
    )
    if math.acos(max(-1.0, min(1.0, cos))) > max_approach_rad:
        return "approach_off", a.apple_id
    return None, a.apple_id
