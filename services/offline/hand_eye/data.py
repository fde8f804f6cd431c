"""Hand-eye calibration, the data: camera intrinsics, the samples file (arm poses and image names), a
UR arm's TCP pose over RTDE, and the synthetic set (the board rendered from known arm poses)."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from proto.v1 import messages as m
from services.offline.hand_eye.solver import (
    MODES,
    BoardSpec,
    T_from_rotvec,
    T_from_ur_pose,
    camera_matrix,
    check_rigid,
    inv_T,
    make_T,
)


def read_intrinsics(path: str | Path) -> m.CameraIntrinsics:
    """The folder source's ``intrinsics.json`` (fx, fy, cx, cy, width, height; optionally ``distortion``,
    OpenCV's k1, k2, p1, p2[, k3...]), read as the camera reads it."""
    from services.camera_ingest.sources import load_intrinsics_json

    return load_intrinsics_json(Path(path))


def orchard_intrinsics() -> m.CameraIntrinsics:
    """The synthetic orchard camera's intrinsics (``orchard_sim.CameraConfig`` defaults, D435-like)."""
    from services.orchard_sim.config import CameraConfig

    c = CameraConfig()
    return m.CameraIntrinsics(fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy, width=c.width, height=c.height)


# ------------------------------------------------------------------------------------------ synthetic


def render_board(
    board,
    spec: BoardSpec,
    intr: m.CameraIntrinsics,
    T_camera_board: np.ndarray,
    rng: np.random.Generator,
    noise_sigma: float,
    supersample: int = 4,
    board_px_per_m: float = 5000.0,
    background: int = 110,
) -> np.ndarray:
    """A grey image of the board at ``T_camera_board``: the board texture (OpenCV's generateImage, a
    white margin of one square around it) warped by the plane's homography at ``supersample`` times the
    resolution and area-averaged down (so edges are anti-aliased as a lens and sensor do), then Gaussian
    noise of ``noise_sigma`` (fraction of full scale, the orchard camera's ``colour_noise``)."""
    import cv2

    w_m, h_m = spec.size_m
    margin = round(spec.square_m * board_px_per_m)
    size = (round(w_m * board_px_per_m) + 2 * margin, round(h_m * board_px_per_m) + 2 * margin)
    texture = board.generateImage(size, marginSize=margin, borderBits=1)
    s = board_px_per_m
    # texture pixel (a, b) centre -> board plane (X, Y) metres
    B = np.array([[1 / s, 0, (0.5 - margin) / s], [0, 1 / s, (0.5 - margin) / s], [0, 0, 1]])
    R, t = T_camera_board[:3, :3], T_camera_board[:3, 3]
    P = camera_matrix(intr) @ np.column_stack([R[:, 0], R[:, 1], t])  # board plane -> image pixels
    k = supersample
    S = np.array([[k, 0, (k - 1) / 2], [0, k, (k - 1) / 2], [0, 0, 1]])  # pixel -> supersampled pixel
    H = S @ P @ B
    hi = cv2.warpPerspective(
        texture,
        H,
        (intr.width * k, intr.height * k),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=background,
    )
    img = cv2.resize(hi, (intr.width, intr.height), interpolation=cv2.INTER_AREA).astype(np.float32)
    img += rng.normal(0.0, noise_sigma * 255.0, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _sample_board_in_camera(
    rng: np.random.Generator, spec: BoardSpec, intr: m.CameraIntrinsics
) -> np.ndarray:
    """A T_camera_board with the whole board in view, 0.45-0.75 m away, tilted up to 35 degrees."""
    w_m, h_m = spec.size_m
    centre_B = np.array([w_m / 2, h_m / 2, 0.0])
    for _ in range(1000):
        z = rng.uniform(0.45, 0.75)
        centre_C = np.array([rng.uniform(-0.08, 0.08) * z, rng.uniform(-0.06, 0.06) * z, z])
        # The board faces the camera (its z axis along the optical axis), then tilts and turns in plane.
        R = (
            _rot("z", rng.uniform(-0.6, 0.6))
            @ _rot("x", rng.uniform(-0.6, 0.6))
            @ _rot("y", rng.uniform(-0.6, 0.6))
        )
        T = make_T(R, centre_C - R @ centre_B)
        corners = np.array([[0, 0, 0], [w_m, 0, 0], [0, h_m, 0], [w_m, h_m, 0]]) @ R.T + T[:3, 3]
        u = intr.fx * corners[:, 0] / corners[:, 2] + intr.cx
        v = intr.fy * corners[:, 1] / corners[:, 2] + intr.cy
        if u.min() > 10 and v.min() > 10 and u.max() < intr.width - 10 and v.max() < intr.height - 10:
            return T
    raise RuntimeError("could not place the board in view")  # pragma: no cover - the ranges above fit


@dataclass
class SyntheticSet:
    mode: str
    T_base_gripper: list[np.ndarray]
    images: list[np.ndarray]
    X_true: np.ndarray
    Y_true: np.ndarray


def synthetic_set(
    mode: str,
    n_views: int,
    seed: int,
    spec: BoardSpec,
    intr: m.CameraIntrinsics,
    noise_sigma: float,
    arm_noise_mm: float = 0.0,
    arm_noise_deg: float = 0.0,
) -> SyntheticSet:
    """Known transforms, arm poses that show the camera the board, and the rendered images.

    Eye-to-hand truth: the camera 1 m up looking along base +x (``default_T_base_camera``) moved and
    turned a little; the board 5 cm out from the tool flange. Eye-in-hand: the camera 8 cm off the flange
    looking along the tool axis; the board 0.6 m in front of the base. The arm reports its poses with
    ``arm_noise_mm`` / ``arm_noise_deg`` of Gaussian error (0: exact, as a UR arm nearly is).
    """
    from services.runtime.geometry import default_T_base_camera

    rng = np.random.default_rng(seed)
    board = spec.make()
    w_m, h_m = spec.size_m
    if mode == "eye-to-hand":
        X_true = make_T(_rot("z", 0.05) @ _rot("y", -0.08), [0.03, -0.12, 0.0]) @ default_T_base_camera(0.95)
        Y_true = make_T(_rot("z", 0.1), [-w_m / 2, -h_m / 2, 0.05])  # T_gripper_board
    elif mode == "eye-in-hand":
        X_true = make_T(_rot("z", math.pi / 2) @ _rot("x", 0.04), [0.02, -0.08, 0.04])  # T_gripper_camera
        Y_true = make_T(_rot("y", math.pi / 2) @ _rot("z", math.pi / 2), [0.6, -w_m / 2, 0.3])  # T_base_board
    else:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    poses, images = [], []
    for _ in range(n_views):
        C = _sample_board_in_camera(rng, spec, intr)
        if mode == "eye-to-hand":
            A = X_true @ C @ inv_T(Y_true)
        else:
            A = Y_true @ inv_T(C) @ inv_T(X_true)
        images.append(render_board(board, spec, intr, C, rng, noise_sigma))
        if arm_noise_mm > 0 or arm_noise_deg > 0:
            dR = T_from_rotvec(
                rng.normal(0, math.radians(arm_noise_deg), 3), rng.normal(0, arm_noise_mm / 1e3, 3)
            )
            A = A @ dR
        poses.append(A)
    return SyntheticSet(mode, poses, images, X_true, Y_true)


# ---------------------------------------------------------------------------------------------- files


def load_samples(path: str | Path) -> tuple[list[np.ndarray], list[Path]]:
    """Arm poses and image paths (relative to the file) of a calibration session.

    JSON: ``{"samples": [{"image": "000.png", "T_base_gripper": [[4x4]]}, {"image": "001.png",
    "tcp_pose": [x, y, z, rx, ry, rz]}, ...]}`` (either form per sample). CSV: a header
    ``image,x,y,z,rx,ry,rz`` (a UR TCP pose: metres and a rotation vector in radians), one row a view.
    """
    path = Path(path)
    root = path.parent
    poses, images = [], []
    if path.suffix.lower() == ".json":
        data = json.loads(path.read_text())
        samples = data.get("samples") if isinstance(data, dict) else None
        if not isinstance(samples, list):
            raise ValueError(f"{path}: expected {{'samples': [...]}}")
        for i, s in enumerate(samples):
            if "T_base_gripper" in s:
                poses.append(check_rigid(np.asarray(s["T_base_gripper"], float), f"{path} sample {i}"))
            elif "tcp_pose" in s:
                poses.append(T_from_ur_pose(s["tcp_pose"]))
            else:
                raise ValueError(f"{path} sample {i}: needs T_base_gripper or tcp_pose")
            images.append(root / s["image"])
    elif path.suffix.lower() == ".csv":
        with path.open(newline="") as f:
            for i, row in enumerate(csv.DictReader(f)):
                try:
                    poses.append(T_from_ur_pose([float(row[k]) for k in ("x", "y", "z", "rx", "ry", "rz")]))
                    images.append(root / row["image"])
                except (KeyError, TypeError, ValueError) as exc:
                    raise ValueError(f"{path} row {i + 1}: need image,x,y,z,rx,ry,rz ({exc})") from None
    else:
        raise ValueError(f"{path}: samples must be a .json or .csv file")
    if not poses:
        raise ValueError(f"{path}: no samples")
    return poses, images


def read_ur_tcp_pose(host: str, receive_factory=None) -> list[float]:
    """The UR arm's current TCP pose over RTDE (``ur_rtde``'s RTDEReceiveInterface.getActualTCPPose)."""
    if receive_factory is None:
        try:
            import rtde_receive
        except ImportError:
            raise SystemExit("--ur-host needs ur_rtde: pip install 'pomona[ur]'") from None
        receive_factory = rtde_receive.RTDEReceiveInterface
    rtde = receive_factory(host)
    try:
        pose = [float(x) for x in rtde.getActualTCPPose()]
    finally:
        if hasattr(rtde, "disconnect"):
            rtde.disconnect()
    T_from_ur_pose(pose)  # refuse a malformed answer here, not at calibration time
    return pose


def append_ur_sample(csv_path: str | Path, image: str, pose: list[float]) -> None:
    """Add one view (image name and TCP pose) to a CSV samples file, writing its header first if new."""
    csv_path = Path(csv_path)
    new = not csv_path.exists() or csv_path.stat().st_size == 0
    with csv_path.open("a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(["image", "x", "y", "z", "rx", "ry", "rz"])
        w.writerow([image, *(f"{v:.9g}" for v in pose)])
