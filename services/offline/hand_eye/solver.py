"""Hand-eye calibration, the solver: ChArUco detection, OpenCV's closed forms, the reprojection
refinement and the residuals (see :mod:`services.offline.hand_eye.calibrate` for the set-ups and the command).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from proto.v1 import messages as m

MODES = ("eye-to-hand", "eye-in-hand")
# calibrateHandEye methods, then calibrateRobotWorldHandEye methods (which estimate both unknowns at once).
HAND_EYE_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
ROBOT_WORLD_METHODS = ("shah", "li")
METHODS = HAND_EYE_METHODS + ROBOT_WORLD_METHODS
MIN_VIEWS = 3  # OpenCV's minimum; use 15 or more in practice
# Why a view is not used (counted in the report's rejected_views).
REJECT_REASONS = ("unreadable_image", "no_board", "too_few_corners", "pnp_failed")


# ---------------------------------------------------------------------------------------------- board


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``squares_x`` x ``squares_y`` chessboard squares of ``square_m`` metres, ArUco
    markers of ``marker_m`` in the white squares, from OpenCV's predefined ``dictionary``. The board
    frame: origin at the board's outer corner, x along squares_x, y along squares_y, z into the board."""

    squares_x: int = 9
    squares_y: int = 7
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"board: at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not 0 < self.marker_m < self.square_m:
            raise ValueError(f"board: need 0 < marker_m < square_m, got {self.marker_m}, {self.square_m}")

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    def make(self):
        import cv2

        try:
            dict_id = getattr(cv2.aruco, self.dictionary)
        except AttributeError:
            raise ValueError(f"board: unknown ArUco dictionary {self.dictionary!r}") from None
        dictionary = cv2.aruco.getPredefinedDictionary(dict_id)
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary
        )


def camera_matrix(intr: m.CameraIntrinsics) -> np.ndarray:
    """(3, 3) float64 pinhole matrix K of ``intr`` (pixels)."""
    return np.array([[intr.fx, 0.0, intr.cx], [0.0, intr.fy, intr.cy], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------- transforms


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def T_from_rotvec(rotvec, t) -> np.ndarray:
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(rotvec, float).reshape(3, 1))
    return make_T(R, t)


def rotvec_of(T: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))[0].ravel()


def T_from_ur_pose(pose) -> np.ndarray:
    """A UR TCP pose ``[x, y, z, rx, ry, rz]`` (metres, rotation vector in radians; getActualTCPPose)."""
    p = np.asarray(pose, float).ravel()
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise ValueError(f"a UR pose is 6 finite numbers x, y, z, rx, ry, rz; got {pose!r}")
    return T_from_rotvec(p[3:], p[:3])


def transform_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error in mm, rotation error in degrees) between two poses."""
    dt = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])) * 1000.0
    c = (np.trace(T_est[:3, :3].T @ T_true[:3, :3]) - 1.0) / 2.0
    return dt, math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def check_rigid(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: a 4x4 finite matrix expected, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or abs(np.linalg.det(R) - 1.0) > 1e-4:
        raise ValueError(f"{what}: the rotation part is not a rotation")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{what}: the last row must be 0 0 0 1")
    return T


def _mean_T(Ts: list[np.ndarray]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    R = Rotation.from_matrix(np.stack([T[:3, :3] for T in Ts])).mean().as_matrix()
    return make_T(R, np.mean([T[:3, 3] for T in Ts], axis=0))


# ------------------------------------------------------------------------------------------ detection


@dataclass
class BoardView:
    """One image's board: the matched corners and the board's pose from PnP."""

    object_points: np.ndarray  # (n, 3) metres, board frame
    image_points: np.ndarray  # (n, 2) pixels
    T_camera_board: np.ndarray


def detect_board(
    image: np.ndarray, board, intr: m.CameraIntrinsics, min_corners: int = 8
) -> tuple[BoardView | None, str]:
    """The board's corners and pose in one image (grey or BGR/RGB), or (None, reason)."""
    import cv2

    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    detector = cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = detector.detectBoard(grey)
    if corners is None or ids is None or len(ids) == 0:
        return None, "no_board"
    if len(ids) < min_corners:
        return None, "too_few_corners"
    obj, img = board.matchImagePoints(corners, ids)
    obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
    # IPPE is the planar-target solution (no ambiguity for a board seen this well); LM polishes it.
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera_matrix(intr), intr.distortion, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None, "pnp_failed"
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera_matrix(intr), intr.distortion, rvec, tvec)
    return BoardView(obj, img, T_from_rotvec(rvec, tvec)), ""


# ---------------------------------------------------------------------------------------------- solve


def _closed_form(mode: str, A: list[np.ndarray], C: list[np.ndarray], method: str):
    """OpenCV's closed form: (X, Y), see ``solve``."""
    import cv2

    if method in HAND_EYE_METHODS:
        flag = getattr(cv2, f"CALIB_HAND_EYE_{method.upper()}")
        # Eye-in-hand: gripper->base poses, the output is cam->gripper. Eye-to-hand: OpenCV's documented
        # trick, base->gripper poses in, and the output is cam->base.
        G = A if mode == "eye-in-hand" else [inv_T(a) for a in A]
        R, t = cv2.calibrateHandEye(
            [g[:3, :3] for g in G],
            [g[:3, 3:] for g in G],
            [c[:3, :3] for c in C],
            [c[:3, 3:] for c in C],
            method=flag,
        )
        X = make_T(R, t)
        if mode == "eye-in-hand":
            Y = _mean_T([a @ X @ c for a, c in zip(A, C)])  # T_base_board
        else:
            Y = _mean_T([inv_T(a) @ X @ c for a, c in zip(A, C)])  # T_gripper_board
        return X, Y
    flag = getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{method.upper()}")
    if mode == "eye-in-hand":
        # cTw . wTb = cTg . gTb with world = board: world2cam = T_camera_board, base2gripper = inv(A).
        W, B = C, [inv_T(a) for a in A]
    else:
        # The fixed camera plays the world and the board the camera: T_board_camera . T_camera_base =
        # T_board_gripper . T_gripper_base.
        W, B = [inv_T(c) for c in C], [inv_T(a) for a in A]
    Rbw, tbw, Rgc, tgc = cv2.calibrateRobotWorldHandEye(
        [w[:3, :3] for w in W],
        [w[:3, 3:] for w in W],
        [b[:3, :3] for b in B],
        [b[:3, 3:] for b in B],
        method=flag,
    )
    T_base2world, T_gripper2cam = make_T(Rbw, tbw), make_T(Rgc, tgc)
    if mode == "eye-in-hand":
        return inv_T(T_gripper2cam), inv_T(T_base2world)  # T_gripper_camera, T_base_board
    return inv_T(T_base2world), inv_T(T_gripper2cam)  # T_base_camera, T_gripper_board


def predicted_T_camera_board(mode: str, X: np.ndarray, Y: np.ndarray, A_i: np.ndarray) -> np.ndarray:
    """The board's pose in the camera that the chain (X, Y, arm pose A_i) predicts."""
    if mode == "eye-to-hand":
        return inv_T(X) @ A_i @ Y
    return inv_T(X) @ inv_T(A_i) @ Y


def _refine(mode, X, Y, A, views: list[BoardView], intr: m.CameraIntrinsics):
    """Both unknowns by least squares over every corner's reprojection error (pixels)."""
    import cv2
    from scipy.optimize import least_squares

    K, dist = camera_matrix(intr), intr.distortion

    def unpack(p):
        return T_from_rotvec(p[0:3], p[3:6]), T_from_rotvec(p[6:9], p[9:12])

    def residual(p):
        Xp, Yp = unpack(p)
        out = []
        for a, v in zip(A, views):
            T = predicted_T_camera_board(mode, Xp, Yp, a)
            proj, _ = cv2.projectPoints(v.object_points, rotvec_of(T), T[:3, 3], K, dist)
            out.append((proj.reshape(-1, 2) - v.image_points).ravel())
        return np.concatenate(out)

    p0 = np.concatenate([rotvec_of(X), X[:3, 3], rotvec_of(Y), Y[:3, 3]])
    sol = least_squares(residual, p0, x_scale="jac", method="lm")
    return unpack(sol.x)


@dataclass
class HandEyeResult:
    mode: str
    method: str
    X: np.ndarray  # eye-to-hand: T_base_camera; eye-in-hand: T_gripper_camera
    Y: np.ndarray  # eye-to-hand: T_gripper_board; eye-in-hand: T_base_board
    X_closed_form: np.ndarray
    residuals: dict
    used_views: list[int]
    rejected_views: dict[str, list[int]] = field(default_factory=dict)

    @property
    def x_name(self) -> str:
        return "T_base_camera" if self.mode == "eye-to-hand" else "T_gripper_camera"

    @property
    def y_name(self) -> str:
        return "T_gripper_board" if self.mode == "eye-to-hand" else "T_base_board"


def view_residuals(mode, X, Y, A, views: list[BoardView], intr: m.CameraIntrinsics) -> dict:
    """Per view: reprojection RMS through the chain (px) and the chain's board pose against PnP's."""
    import cv2

    per_view = []
    sq = []
    for a, v in zip(A, views):
        T = predicted_T_camera_board(mode, X, Y, a)
        proj, _ = cv2.projectPoints(
            v.object_points, rotvec_of(T), T[:3, 3], camera_matrix(intr), intr.distortion
        )
        d2 = np.sum((proj.reshape(-1, 2) - v.image_points) ** 2, axis=1)
        sq.append(d2)
        dt, dr = transform_error(T, v.T_camera_board)
        per_view.append(
            {
                "reprojection_rms_px": float(np.sqrt(d2.mean())),
                "corners": len(d2),
                "pose_translation_mm": dt,
                "pose_rotation_deg": dr,
            }
        )
    all_sq = np.concatenate(sq)
    return {
        "reprojection_rms_px": float(np.sqrt(all_sq.mean())),
        "reprojection_max_px": float(np.sqrt(all_sq.max())),
        "pose_translation_rms_mm": float(np.sqrt(np.mean([p["pose_translation_mm"] ** 2 for p in per_view]))),
        "pose_rotation_rms_deg": float(np.sqrt(np.mean([p["pose_rotation_deg"] ** 2 for p in per_view]))),
        "per_view": per_view,
    }


def solve(
    mode: str,
    T_base_gripper: list[np.ndarray],
    images: list[np.ndarray | None],
    board_spec: BoardSpec,
    intr: m.CameraIntrinsics,
    method: str = "park",
    refine: bool = True,
    min_corners: int = 8,
) -> HandEyeResult:
    """Calibrate from arm poses and the images taken at them (None: an image that could not be read)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if len(T_base_gripper) != len(images):
        raise ValueError(f"{len(T_base_gripper)} arm poses but {len(images)} images")
    board = board_spec.make()
    A, views, used = [], [], []
    rejected: dict[str, list[int]] = {}
    for i, (a, img) in enumerate(zip(T_base_gripper, images)):
        if img is None:
            rejected.setdefault("unreadable_image", []).append(i)
            continue
        v, reason = detect_board(img, board, intr, min_corners)
        if v is None:
            rejected.setdefault(reason, []).append(i)
            continue
        A.append(check_rigid(a, f"arm pose {i}"))
        views.append(v)
        used.append(i)
    if len(views) < MIN_VIEWS:
        raise ValueError(
            f"the board was found in {len(views)} of {len(images)} views, {MIN_VIEWS} at least are needed "
            f"(rejected: {reject_summary(rejected)})"
        )
    C = [v.T_camera_board for v in views]
    X0, Y0 = _closed_form(mode, A, C, method)
    X, Y = _refine(mode, X0, Y0, A, views, intr) if refine else (X0, Y0)
    res = view_residuals(mode, X, Y, A, views, intr)
    return HandEyeResult(mode, method, X, Y, X0, res, used, rejected)


def reject_summary(rejected: dict[str, list[int]]) -> str:
    return ", ".join(f"{k} {len(v)}" for k, v in rejected.items()) or "none"
