"""Every station of ``pomona up``'s row is in the arm's reach (issue 40, item 5).

The synthetic row's camera sends its pose in the row's frame, the platform's travel included (fruit keep
their positions from station to station). On main before this, the pose consumer's and the arm's
workspace boxes stayed at station 0: from the second station every grasp was ``outside_workspace`` and the
arm stood idle with fruit in reach. The row now gives both a reach that rides on the platform.
"""

from __future__ import annotations

import time

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm
from services.arm_controller.commands import CommandGate
from services.arm_controller.config import ArmControllerConfig, SimArmConfig
from services.launcher.up_args import scene_sets
from services.pose_consumer.config import PoseConsumerConfig
from services.pose_consumer.service import PoseConsumer
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import load_config, parse_set_options
from services.runtime.geometry import T_camera_grasp, default_T_base_camera
from tests.test_services_fakebus import CAMERA, ROBOT, camera_says, collect, started

SPACING_M = 2.0  # the row's station spacing (camera_ingest synthetic.station_spacing_m)


def row_config(service: str, cls):
    """The service's config as ``pomona up`` (default scene: the row) starts it."""
    sets = scene_sets("row", None, [])[service]
    cfg = load_config(cls, overrides=parse_set_options(sets))
    cfg.common.identity.robot, cfg.common.identity.camera = ROBOT, CAMERA
    return cfg


def station_poses(frame_id: int, station: int, positions_O) -> m.GraspPoses:
    """Grasps seen by the camera at ``station`` (its pose moved along the row, base +y)."""
    T_bc = default_T_base_camera()
    T_bc[1, 3] += station * SPACING_M
    grasps = []
    for i, p in enumerate(positions_O):
        T = T_camera_grasp(np.asarray(p), 0.0, 0.0)
        grasps.append(
            m.Grasp(
                detection_index=i,
                centre_m=np.asarray(p, np.float32) + np.float32([0, 0, 0.04]),
                radius_m=0.04,
                position_m=np.asarray(p, np.float32),
                theta_rad=0.0,
                phi_rad=0.0,
                T_camera_grasp=T,
                T_base_grasp=T_bc @ T,
            )
        )
    return m.GraspPoses(
        header=m.make_header(m.GraspPoses.SCHEMA, ROBOT, CAMERA, frame_id, time.time_ns()),
        grasps=grasps,
        T_base_camera=T_bc,
    )


def test_the_pose_consumer_commands_fruit_in_reach_at_the_second_station():
    hub = FakeHub()
    commands = collect(hub, keys.ARM_COMMAND.any_key())
    cfg = row_config("pose_consumer", PoseConsumerConfig)
    cfg.lost_after_s = 0.0
    pc = started(PoseConsumer(cfg, FakeBus(hub)))
    camera_says(hub, 12)
    fruit = [[-0.2, 0.0, 0.7], [0.15, -0.1, 0.8]]  # camera frame: in front of the arm at any station
    for k in range(6):  # the default pick rule: confirmed in 2 frames, steady over 3
        hub.deliver(keys.GRASPS.key(ROBOT, CAMERA), codec.encode(station_poses(k, 1, fruit)))
        pc.step()
    rejected = pc.metrics.registry.get_sample_value(
        "pomona_poses_rejected_total", {"reason": "outside_workspace"}
    )
    assert not rejected, f"{rejected} grasps at station 1 refused as outside the workspace"
    assert len(commands) == 1
    cmd = codec.decode(commands[0][1], m.ArmCommand)
    assert cmd.T_base_grasp[1, 3] > 1.5  # a fruit of station 1, along the row
    pc.close()


def test_the_arm_takes_and_times_a_pick_at_the_second_station():
    cfg = row_config("arm_controller", ArmControllerConfig)
    gate = CommandGate(ROBOT, CAMERA, 1.0, 0.05, cfg.workspace, cfg.spec)
    arm = SimulatedArm(SimArmConfig(), cfg.spec)
    T_bc = default_T_base_camera()
    T_bc[1, 3] += SPACING_M
    T = T_bc @ T_camera_grasp(np.array([0.1, 0.0, 0.7]), 0.0, 0.0)
    at_home = arm.cycle_s(default_T_base_camera() @ T_camera_grasp(np.array([0.1, 0.0, 0.7]), 0.0, 0.0), 0.04)
    # What the service does with each SimTruth of the row's camera: the platform's travel.
    from services.runtime.geometry import platform_travel_m

    assert cfg.workspace.follow_platform
    gate.travel_m = arm.travel_m = platform_travel_m(T_bc)
    cmd = m.ArmCommand(
        header=m.make_header(m.ArmCommand.SCHEMA, ROBOT, CAMERA, 1, time.time_ns(), epoch=time.time_ns() - 1),
        command_id=1,
        target_id=1,
        T_base_grasp=T,
        radius_m=0.04,
        approach_speed_m_s=cfg.spec.approach_speed_m_s,
        sent_ns=time.time_ns(),
    )
    assert gate.check_target(cmd) is None
    assert abs(arm.cycle_s(T, 0.04) - at_home) < 1e-6  # the same pick, from the home that moved along


def test_a_ur_never_follows_the_synthetic_platform():
    import pytest

    with pytest.raises(ValueError, match="follow_platform"):
        ArmControllerConfig(arm="ur", workspace=row_config("arm_controller", ArmControllerConfig).workspace)
