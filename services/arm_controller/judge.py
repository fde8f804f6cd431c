"""Judging a simulated pick against the synthetic world's truth (pure numpy, robot base frame)."""

from __future__ import annotations

import math

import numpy as np

from proto.v1 import messages as m
from services.runtime.gripper import ArmSpec, gripper_intrusion_m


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


def collision_depth(
    T_base_grasp: np.ndarray,
    target: m.TrueApple,
    apples: list[m.TrueApple],
    spec: ArmSpec,
) -> tuple[float, int | None]:
    """(deepest intrusion in m, that apple's id) of the target's neighbours into the gripper's path.

    The open gripper (``spec``, services.runtime.gripper) is a cylinder of radius target radius +
    ``finger_clearance_m`` about its approach axis (the pose's x axis through the grasp position), swept
    from ``standoff_m`` in front of the fruit's surface
    to the fruit's centre plane (the fingers close around its equator). A neighbour sphere that reaches
    into it is pushed by the fingers; the paper (Kang et al., robotic grasp tests) names that collision
    with fruit side by side, which shifts the target, as the cause of its failed grasps."""
    others = [b for b in apples if b.apple_id != target.apple_id]
    if not others:
        return 0.0, None
    depth = gripper_intrusion_m(
        T_base_grasp,
        np.asarray(target.centre_m, np.float64),
        float(target.radius_m),
        np.stack([np.asarray(b.centre_m, np.float64) for b in others]),
        np.array([float(b.radius_m) for b in others]),
        spec,
    )
    k = int(np.argmax(depth))
    return (float(depth[k]), int(others[k].apple_id)) if depth[k] > 0 else (0.0, None)
