"""``pomona up``'s per-station figures (services/launcher/stations.py): frames, grasps, picks and the time
the arm stood idle while fruit hung in reach."""

from __future__ import annotations

import os

import numpy as np

from proto.v1 import messages as m
from services.launcher.stations import Stations, cpu_share
from services.runtime.geometry import default_T_base_camera
from tests.test_station_reach import station_poses

EPOCH = 5


def truth(frame_id: int, station: int) -> m.SimTruth:
    return m.SimTruth(
        header=m.make_header(m.SimTruth.SCHEMA, "r", "c", frame_id, 1, epoch=EPOCH),
        scene_seed=0,
        station=station,
        T_base_camera=default_T_base_camera(),
        apples=[],
    )


def poses(frame_id: int, station: int) -> m.GraspPoses:
    p = station_poses(frame_id, station, [[0.0, 0.0, 0.7]])
    p.header = m.make_header(m.GraspPoses.SCHEMA, "r", "c", frame_id, 1, epoch=EPOCH)
    return p


def test_idle_time_counts_only_with_fruit_in_reach_and_no_command_in_flight():
    st = Stations()
    for k in range(5):  # station 1: fruit in reach, nothing commanded for 4 x 0.2 s
        st.on_truth(truth(k, 1))
        st.on_poses(poses(k, 1), 0.1, 0.2 * k)
    cmd = m.ArmCommand(
        header=m.make_header(m.ArmCommand.SCHEMA, "r", "c", 1, 1, epoch=9),
        command_id=1,
        target_id=1,
        T_base_grasp=np.eye(4),
        radius_m=0.04,
        approach_speed_m_s=0.1,
        sent_ns=1,
    )
    st.on_command(cmd)
    for k in range(5, 10):  # a pick in flight: not idle
        st.on_truth(truth(k, 1))
        st.on_poses(poses(k, 1), 0.1, 0.2 * k)
    st.on_status(
        m.ArmStatus(
            header=m.make_header(m.ArmStatus.SCHEMA, "r", "c", 1, 1, epoch=9), command_id=1, state="succeeded"
        )
    )
    st.on_truth(truth(10, 2))
    st.on_poses(poses(10, 2), 0.3, 5.0)
    (s1, s2) = st.summary()
    assert s1["station"] == 1 and s1["frames"] == 10 and s1["grasps_per_frame"] == 1.0
    assert abs(s1["idle_in_reach_s"] - 0.8) < 1e-6 and s1["picks_ok"] == 1 and s1["picks_failed"] == 0
    assert s2["station"] == 2 and s2["frames"] == 1 and s2["idle_in_reach_s"] == 0.0
    assert s2["e2e_p99_s"] == 0.3


def test_frames_of_no_known_station_are_not_counted():
    st = Stations()
    st.on_poses(poses(0, 1), 0.1, 0.0)  # no truth: a real camera
    assert st.summary() == []


def test_cpu_share_of_this_process():
    sum(range(2_000_000))
    share = cpu_share(os.getpid())
    assert share is not None and 0 < share <= 2.0
    assert cpu_share(2**22 + 12345) is None
