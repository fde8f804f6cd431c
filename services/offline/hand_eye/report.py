"""Hand-eye calibration, the report: the result as JSON (``--out``) and as printed lines, the errors
against the truth of a synthetic set, and the camera config that carries ``T_base_camera``."""

from __future__ import annotations

import numpy as np

from services.offline.hand_eye.data import SyntheticSet
from services.offline.hand_eye.solver import HandEyeResult, T_from_ur_pose, reject_summary, transform_error


def camera_pose(res: HandEyeResult, observe_pose: list[float] | None, truth: SyntheticSet | None):
    """``T_base_camera`` for the camera config: the result itself (eye-to-hand), or the camera on the arm
    at its observation pose (eye-in-hand; a synthetic set's first view stands for it); None without one."""
    if res.mode == "eye-to-hand":
        return res.X
    if observe_pose:
        return T_from_ur_pose(observe_pose) @ res.X
    if truth is not None:
        return truth.T_base_gripper[0] @ res.X
    return None


def result_report(res: HandEyeResult, n_images: int, refined: bool, T_base_camera) -> dict:
    """The result and its residuals (the JSON of ``--out``); prints the two summary lines."""
    r = res.residuals
    print(
        f"{res.mode}, {res.method}{' + refinement' if refined else ''}: {len(res.used_views)} of "
        f"{n_images} views (rejected: {reject_summary(res.rejected_views)})"
    )
    print(
        f"residuals: reprojection RMS {r['reprojection_rms_px']:.3f} px (max {r['reprojection_max_px']:.3f}), "
        f"board pose RMS {r['pose_translation_rms_mm']:.3f} mm / {r['pose_rotation_rms_deg']:.4f} deg"
    )
    return {
        "mode": res.mode,
        "method": res.method,
        "refined": refined,
        "views": n_images,
        "used_views": len(res.used_views),
        "rejected_views": {k: len(v) for k, v in res.rejected_views.items()},
        res.x_name: res.X.tolist(),
        res.y_name: res.Y.tolist(),
        "T_base_camera": None if T_base_camera is None else T_base_camera.tolist(),
        "residuals": r,
    }


def truth_report(res: HandEyeResult, truth: SyntheticSet, synthetic: dict) -> dict:
    """A synthetic set's errors against its truth (refined and closed form); prints the line."""
    dt, dr = transform_error(res.X, truth.X_true)
    dt0, dr0 = transform_error(res.X_closed_form, truth.X_true)
    print(
        f"{res.x_name} against the truth: {dt:.3f} mm, {dr:.4f} deg (closed form alone: {dt0:.3f} mm, {dr0:.4f} deg)"
    )
    return {
        "translation_error_mm": dt,
        "rotation_error_deg": dr,
        "closed_form_translation_error_mm": dt0,
        "closed_form_rotation_error_deg": dr0,
        "truth": {res.x_name: truth.X_true.tolist(), res.y_name: truth.Y_true.tolist()},
        "synthetic": synthetic,
    }


def camera_config_snippet(T_base_camera: np.ndarray, comment: str) -> str:
    """A camera_ingest config file (TOML) that sets only ``T_base_camera``; pass it with ``--config``
    or paste the line into /etc/pomona/camera_ingest.toml."""
    rows = ",\n".join("  [" + ", ".join(f"{v:.9f}" for v in r) + "]" for r in T_base_camera)
    lines = "".join(f"# {c}\n" for c in comment.splitlines())
    return f"{lines}T_base_camera = [\n{rows},\n]\n"


def config_comment(res: HandEyeResult) -> str:
    """The config file's comment: how the pose was measured, and how well."""
    r = res.residuals
    return (
        f"pomona calibrate hand-eye --mode {res.mode} --method {res.method}: {len(res.used_views)} views,\n"
        f"reprojection RMS {r['reprojection_rms_px']:.3f} px, board pose RMS {r['pose_translation_rms_mm']:.3f} mm"
    )
