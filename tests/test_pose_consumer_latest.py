"""The pose consumer takes the newest poses (issue 40): poses it did not get to before newer ones came are
dropped stale and accounted, never acted on late."""

from __future__ import annotations

from proto import codec
from proto.v1 import keys
from services.pose_consumer.service import PoseConsumer
from services.runtime.bus import FakeBus, FakeHub
from tests.test_services_fakebus import CAMERA, ROBOT, camera_says, grasp_poses, one_view_config, started


def accounted(pc, outcome, stage="", reason=""):
    labels = {"outcome": outcome, "stage": stage, "reason": reason}
    return pc.metrics.registry.get_sample_value("pomona_frames_accounted_total", labels) or 0


def test_poses_waiting_behind_newer_ones_are_dropped_stale():
    hub = FakeHub()
    pc = started(PoseConsumer(one_view_config(), FakeBus(hub)))
    camera_says(hub, 3)
    for k in range(3):  # three frames' poses arrive while the loop is busy
        hub.deliver(keys.GRASPS.key(ROBOT, CAMERA), codec.encode(grasp_poses(k, [[0.0, 0.0, 0.6 + 0.1 * k]])))
    pc.step()
    assert accounted(pc, "processed") == 1  # the newest
    assert accounted(pc, "dropped", "pose_consumer", "stale") == 2
    assert pc.metrics.registry.get_sample_value("pomona_e2e_latency_seconds_count") == 1
    pc.close()
