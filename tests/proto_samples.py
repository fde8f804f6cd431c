"""Deterministic samples of every v1 message, for round-trip tests and the golden fixtures.

A message's shape after an add-only change gets a sample of its own (``DetectionsWithDepth``), so that
the fixture of the older shape keeps proving old payloads still decode.
"""

from __future__ import annotations

import numpy as np

from proto.v1 import messages as m
from services.runtime.geometry import T_camera_grasp


def header(schema: str, frame_id: int = 42) -> m.Header:
    return m.make_header(
        schema,
        "harvester1",
        "cam0",
        frame_id,
        1_700_000_000_000_000_000,
        [
            m.StageStamp(
                stage="camera_ingest",
                instance="cam-1",
                recv_ns=1_700_000_000_000_000_000,
                pub_ns=1_700_000_000_001_000_000,
            )
        ],
    )


def samples() -> dict[str, object]:
    rng = np.random.default_rng(7)
    intr = m.CameraIntrinsics(fx=615.0, fy=615.0, cx=32.0, cy=24.0, width=64, height=48)
    mask = np.zeros((48, 64), bool)
    mask[10:20, 30:45] = True
    depth = np.random.default_rng(8).integers(0, 2000, (48, 64), dtype=np.uint16)
    mounting = np.array([[0, 0, 1, 0.1], [-1, 0, 0, 0], [0, -1, 0, 1.0], [0, 0, 0, 1]], np.float64)
    grasp = m.Grasp(
        detection_index=0,
        centre_m=np.array([0.01, -0.02, 0.8], np.float32),
        radius_m=0.04,
        position_m=np.array([0.01, -0.02, 0.76], np.float32),
        theta_rad=0.1,
        phi_rad=-0.05,
        T_camera_grasp=T_camera_grasp(np.array([0.01, -0.02, 0.76]), 0.1, -0.05),
        method="pointnet",
        valid=True,
        flags=[],
        score=0.93,
    )
    return {
        "Frame": m.Frame(
            header=header(m.Frame.SCHEMA),
            color=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
            depth=rng.integers(0, 2000, (48, 64), dtype=np.uint16),
            depth_scale_m=0.001,
            intrinsics=intr,
            T_base_camera=np.eye(4),
        ),
        # The add-only shape of issue 34: compressed for a link. The wire contract only carries the bytes
        # (services/runtime/image_transport decodes them), so fixed bytes, not an encoder's output.
        "FrameCompressed": m.Frame(
            header=header(m.Frame.SCHEMA),
            color=np.empty((0, 0, 3), np.uint8),
            depth=np.empty((0, 0), np.uint16),
            intrinsics=intr,
            color_jpeg=np.frombuffer(b"\xff\xd8" + bytes(range(200)) + b"\xff\xd9", np.uint8),
            depth_zstd=np.frombuffer(b"\x28\xb5\x2f\xfd" + bytes(range(100)), np.uint8),
        ),
        "Detections": m.Detections(
            header=header(m.Detections.SCHEMA),
            image_width=64,
            image_height=48,
            model="dasnet-test",
            instances=[
                m.Instance(
                    box_xyxy=np.array([30, 10, 45, 20], np.float32),
                    score=0.9,
                    class_id=0,
                    mask=m.PackedMask.from_full(mask),
                )
            ],
        ),
        "DetectionsWithDepth": m.Detections(
            header=header(m.Detections.SCHEMA),
            image_width=64,
            image_height=48,
            model="dasnet-test",
            instances=[
                m.Instance(
                    box_xyxy=np.array([29.5, 9.5, 45.0, 20.0], np.float32),
                    score=0.9,
                    class_id=0,
                    mask=m.PackedMask.from_full(mask),
                    depth=m.DepthCrop.under_box(depth, np.array([29.5, 9.5, 45.0, 20.0])),
                )
            ],
            depth_scale_m=0.001,
            intrinsics=intr,
            T_base_camera=mounting,
        ),
        "FruitClouds": m.FruitClouds(
            header=header(m.FruitClouds.SCHEMA),
            n_detections=2,
            clouds=[
                m.FruitCloud(
                    detection_index=0,
                    points=rng.normal(0, 0.02, (200, 3)).astype(np.float32),
                    centre_m=np.array([0.0, 0.0, 0.8], np.float32),
                    n_raw=900,
                    n_filtered=880,
                    n_voxel=400,
                    box_xyxy=np.array([30, 10, 45, 20], np.float32),
                    score=0.9,
                )
            ],
            rejected=[m.RejectedFruit(detection_index=1, reason="too_few_points")],
        ),
        "FruitCloudsWithMounting": m.FruitClouds(
            header=header(m.FruitClouds.SCHEMA),
            n_detections=1,
            clouds=[
                m.FruitCloud(
                    detection_index=0,
                    points=np.random.default_rng(9).normal(0, 0.02, (200, 3)).astype(np.float32),
                    centre_m=np.array([0.0, 0.0, 0.8], np.float32),
                    n_raw=900,
                    n_filtered=880,
                    n_voxel=400,
                    box_xyxy=np.array([30, 10, 45, 20], np.float32),
                    score=0.9,
                )
            ],
            T_base_camera=mounting,
        ),
        "GraspPoses": m.GraspPoses(header=header(m.GraspPoses.SCHEMA), grasps=[grasp]),
        "FrameDropped": m.FrameDropped(
            header=header(m.FrameDropped.SCHEMA), stage="recognition", reason="no_fruit", detail=""
        ),
        "ArmCommand": m.ArmCommand(
            header=header(m.ArmCommand.SCHEMA),
            command_id=3,
            target_id=11,
            T_base_grasp=np.eye(4),
            radius_m=0.04,
            approach_speed_m_s=0.1,
        ),
        "ArmStatus": m.ArmStatus(
            header=header(m.ArmStatus.SCHEMA), command_id=3, state="succeeded", reason="", duration_s=2.5
        ),
        "SimTruth": m.SimTruth(
            header=header(m.SimTruth.SCHEMA),
            scene_seed=1000,
            station=0,
            T_base_camera=np.eye(4),
            apples=[
                m.TrueApple(
                    apple_id=4,
                    centre_m=np.array([0.8, 0.1, 1.05]),
                    radius_m=0.04,
                    grasp_position_m=np.array([0.77, 0.1, 1.05]),
                    approach=np.array([1.0, 0.0, 0.0]),
                    visible_fraction=0.7,
                    n_visible_px=2100,
                    angles_clipped=False,
                )
            ],
        ),
        "FruitTracks": m.FruitTracks(
            header=header(m.FruitTracks.SCHEMA),
            fruits=[m.TrackedFruit(detection_index=0, fruit_id=12, position_m=np.array([0.8, 0.1, 1.05]))],
            n_counted=5,
        ),
        "ArmHeartbeat": m.ArmHeartbeat(
            header=header(m.ArmHeartbeat.SCHEMA), sender="pose_consumer-0", seq=41, rearm=False
        ),
        "FramesSkipped": m.FramesSkipped(
            header=header(m.FramesSkipped.SCHEMA, frame_id=1054), first_skipped_id=1043, last_skipped_id=1053
        ),
        "CameraStatus": m.CameraStatus(
            header=header(m.CameraStatus.SCHEMA, frame_id=1054),
            frames_sent=1054,
            first_frame_id=0,
            final=True,
        ),
    }
