"""Hand-eye calibration: measure ``T_base_camera`` with a ChArUco board and the arm's poses.

``pomona calibrate hand-eye`` solves one of two set-ups:

- ``eye-to-hand`` (the harvester's usual mounting): the camera is fixed, the board rides on the
  gripper. Unknowns ``T_base_camera`` (what the camera config needs) and ``T_gripper_board``.
  Each view i: ``T_base_camera @ T_camera_board_i = T_base_gripper_i @ T_gripper_board``.
- ``eye-in-hand``: the camera rides on the gripper, the board lies still. Unknowns
  ``T_gripper_camera`` and ``T_base_board``; each view: ``T_base_gripper_i @ T_gripper_camera @
  T_camera_board_i = T_base_board``. The camera config's ``T_base_camera`` is then the camera's pose at
  the arm's observation pose (``--observe-pose``): ``T_base_gripper(observe) @ T_gripper_camera``.

Pipeline: OpenCV's aruco finds the ChArUco corners of each image (``CharucoDetector.detectBoard``,
``CharucoBoard.matchImagePoints``) and ``solvePnP`` gives ``T_camera_board_i``; OpenCV's
``calibrateHandEye`` (Tsai, Park, Horaud, Andreff, Daniilidis) or ``calibrateRobotWorldHandEye``
(Shah, Li) gives both unknowns in closed form; then a least-squares refinement of both over every
corner's reprojection error (the arm's poses taken as exact: a UR arm repeats to 0.03 mm, a board
corner is found to about a tenth of a pixel). Residuals per view: the reprojection RMS through the
chain (px) and the disagreement between the chain's board pose and the view's own PnP pose (mm, deg).

Arm poses come from a file (JSON or CSV, see ``load_samples``) or are read from a UR arm over RTDE
(``--ur-host``, needs the ``ur`` extra) one sample at a time. ``--synthetic`` renders the board from
known arm poses with the orchard camera's intrinsics and colour noise (``services.orchard_sim``) and
compares the result with the truth. torch-free, Zenoh-free.

The pieces: :mod:`.hand_eye_solver` (detection, closed form, refinement, residuals),
:mod:`.hand_eye_data` (intrinsics, samples files, the UR arm, the synthetic set),
:mod:`.hand_eye_report` (the JSON, the printed lines, the camera config); here, the command.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from services.offline.hand_eye.data import (
    append_ur_sample,
    load_samples,
    orchard_intrinsics,
    read_intrinsics,
    read_ur_tcp_pose,
    synthetic_set,
)
from services.offline.hand_eye.report import (
    camera_config_snippet,
    camera_pose,
    config_comment,
    result_report,
    truth_report,
)
from services.offline.hand_eye.solver import METHODS, MODES, BoardSpec, solve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _input_arguments(parser)
    _synthetic_arguments(parser)
    _solver_arguments(parser)
    _output_arguments(parser)


def _input_arguments(parser: argparse.ArgumentParser) -> None:
    """The set-up, and the files of a real session."""
    parser.add_argument(
        "--mode", choices=MODES, default="eye-to-hand", help="camera fixed (default) or on the arm"
    )
    parser.add_argument(
        "--samples", type=Path, help="arm poses and image names (.json or .csv, see docs/calibration.md)"
    )
    parser.add_argument(
        "--intrinsics", type=Path, help="camera intrinsics JSON (fx, fy, cx, cy, width, height[, distortion])"
    )


def _synthetic_arguments(parser: argparse.ArgumentParser) -> None:
    """``--synthetic``: the rendered views and their errors."""
    parser.add_argument(
        "--synthetic",
        action="store_true",
        help="render the board from known arm poses; score against the truth",
    )
    parser.add_argument("--views", type=int, default=20, help="--synthetic: views (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="--synthetic: seed (default 0)")
    parser.add_argument(
        "--noise",
        type=float,
        default=None,
        help="--synthetic: image noise, fraction of full scale (default: the orchard camera's colour_noise)",
    )
    parser.add_argument(
        "--arm-noise-mm",
        type=float,
        default=0.0,
        help="--synthetic: error of the reported arm positions (default 0)",
    )
    parser.add_argument(
        "--arm-noise-deg",
        type=float,
        default=0.0,
        help="--synthetic: error of the reported arm rotations (default 0)",
    )


def _solver_arguments(parser: argparse.ArgumentParser) -> None:
    """The closed form, the refinement and the board."""
    parser.add_argument(
        "--method", choices=METHODS, default="park", help="OpenCV's closed-form solver (default park)"
    )
    parser.add_argument(
        "--no-refine", action="store_true", help="keep OpenCV's closed form (no reprojection refinement)"
    )
    parser.add_argument("--squares", default="9x7", help="ChArUco squares, XxY (default 9x7)")
    parser.add_argument("--square-m", type=float, default=0.04, help="square side, metres (default 0.04)")
    parser.add_argument("--marker-m", type=float, default=0.03, help="marker side, metres (default 0.03)")
    parser.add_argument(
        "--dictionary", default="DICT_5X5_100", help="OpenCV ArUco dictionary (default DICT_5X5_100)"
    )
    parser.add_argument(
        "--min-corners", type=int, default=8, help="a view needs this many board corners (default 8)"
    )


def _output_arguments(parser: argparse.ArgumentParser) -> None:
    """What is written, and one sample read from a UR arm."""
    parser.add_argument(
        "--observe-pose",
        default=None,
        help="eye-in-hand: the UR TCP pose x,y,z,rx,ry,rz the pipeline sees from (for T_base_camera)",
    )
    parser.add_argument(
        "--write-config", type=Path, help="write a camera_ingest config (TOML) with T_base_camera here"
    )
    parser.add_argument(
        "--out", type=Path, help="write the result, the residuals (and the errors with --synthetic) as JSON"
    )
    parser.add_argument(
        "--ur-host", help="read the UR arm's TCP pose over RTDE and append it to --append-sample"
    )
    parser.add_argument(
        "--append-sample", type=Path, help="with --ur-host: the CSV samples file to append to"
    )
    parser.add_argument("--image", help="with --ur-host: the image file name of this view")


def _board_from_args(args) -> BoardSpec:
    try:
        sx, sy = (int(v) for v in args.squares.lower().split("x"))
    except ValueError:
        raise ValueError(f"--squares: expected XxY, e.g. 9x7, got {args.squares!r}") from None
    return BoardSpec(sx, sy, args.square_m, args.marker_m, args.dictionary)


def append_arm_sample(args: argparse.Namespace) -> int:
    """``--ur-host``: one sample, the arm's TCP pose now, appended to the samples CSV."""
    if not args.append_sample or not args.image:
        raise SystemExit("--ur-host needs --append-sample FILE.csv and --image NAME")
    pose = read_ur_tcp_pose(args.ur_host)
    append_ur_sample(args.append_sample, args.image, pose)
    print(f"{args.append_sample}: {args.image} at TCP pose {', '.join(f'{v:.5f}' for v in pose)}")
    return 0


def inputs(args: argparse.Namespace, spec: BoardSpec):
    """(intrinsics, arm poses, images, synthetic set or None, synthetic image noise or None)."""
    if args.synthetic:
        from services.orchard_sim.config import SceneConfig

        intr = read_intrinsics(args.intrinsics) if args.intrinsics else orchard_intrinsics()
        noise = SceneConfig().colour_noise if args.noise is None else args.noise
        truth = synthetic_set(
            args.mode, args.views, args.seed, spec, intr, noise, args.arm_noise_mm, args.arm_noise_deg
        )
        return intr, truth.T_base_gripper, truth.images, truth, noise
    if not args.samples or not args.intrinsics:
        raise SystemExit("give --samples FILE and --intrinsics FILE (or --synthetic)")
    import cv2

    intr = read_intrinsics(args.intrinsics)
    poses, paths = load_samples(args.samples)
    return intr, poses, [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths], None, None


def run(args: argparse.Namespace) -> int:
    if args.ur_host:
        return append_arm_sample(args)
    spec = _board_from_args(args)
    intr, poses, images, truth, noise = inputs(args, spec)
    res = solve(args.mode, poses, images, spec, intr, args.method, not args.no_refine, args.min_corners)
    observe = [float(v) for v in args.observe_pose.split(",")] if args.observe_pose else None
    T_base_camera = camera_pose(res, observe, truth)
    report = result_report(res, len(images), not args.no_refine, T_base_camera)
    if truth is not None:
        synthetic = {"seed": args.seed, "views": args.views, "noise": noise}
        synthetic |= {"arm_noise_mm": args.arm_noise_mm, "arm_noise_deg": args.arm_noise_deg}
        report.update(truth_report(res, truth, synthetic))
    print(f"{res.x_name} =\n{np.array2string(res.X, precision=6, suppress_small=True)}")
    if args.write_config:
        if T_base_camera is None:
            raise SystemExit(
                "eye-in-hand: --write-config needs --observe-pose (the arm's pose when the pipeline looks)"
            )
        args.write_config.write_text(camera_config_snippet(T_base_camera, config_comment(res)))
        print(f"wrote {args.write_config}")
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0
