"""The arm runs only fresh, unique, authorised, sane commands (issue 29): the pure gate
(services.arm_controller.commands), then through the service on a FakeBus: each refusal answered
``rejected`` with its reason, counted, and nothing picked. The UR adapter refuses, never repairs."""

from __future__ import annotations

import time

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm, URArm
from services.arm_controller.commands import REFUSALS, CommandGate
from services.arm_controller.config import ArmControllerConfig, ArmWorkspace, SimArmConfig, URArmConfig
from services.arm_controller.service import ArmControllerService
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, IdentityConfig
from services.runtime.gripper import ArmSpec, is_rigid_transform
from services.runtime.metrics import BAD_MESSAGES, FRAMES_DROPPED

ROBOT, CAMERA = "harvester1", "cam0"
KEY = keys.ARM_COMMAND.key(ROBOT, CAMERA)
EPOCH = m.new_epoch()


def pose(xyz=(1.0, 0.0, 1.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def cmd(i: int = 1, epoch: int = EPOCH, age_s: float = 0.0, **kw) -> m.ArmCommand:
    now = time.time_ns()
    sent = now - int(age_s * 1e9)
    fields = dict(
        header=m.make_header(
            m.ArmCommand.SCHEMA, kw.pop("robot", ROBOT), kw.pop("camera", CAMERA), i, sent, epoch=epoch
        ),
        command_id=i,
        target_id=i,
        T_base_grasp=pose(),
        radius_m=0.04,
        sent_ns=sent,
    )
    fields.update(kw)
    return m.ArmCommand(**fields)


def gate() -> CommandGate:
    return CommandGate(ROBOT, CAMERA, 0.5, 0.05, ArmWorkspace(), ArmSpec())


def test_a_fresh_sane_command_passes_and_becomes_the_newest():
    g = gate()
    assert g.check(cmd(1), KEY, time.time_ns()) is None
    assert g.newest == (EPOCH, 1)
    assert g.check(cmd(2), KEY, time.time_ns()) is None


HOUR_NS = 3_600_000_000_000


@pytest.mark.parametrize(
    "fields, key, reason",
    [
        (dict(age_s=0.6), KEY, "stale"),  # older than max_command_age_s
        (dict(age_s=3600.0), KEY, "stale"),  # the hour-old command the issue saw executed
        (dict(age_s=-0.2), KEY, "clock_skew"),  # from the future: the pose consumer's guard
        (dict(robot="harvester2"), KEY, "foreign"),
        (dict(camera="cam1"), KEY, "foreign"),
        (dict(), keys.ARM_COMMAND.key(ROBOT, "cam1"), "foreign"),  # the key is another arm's
        (dict(), KEY + "/to/x", "foreign"),
        (dict(epoch=0), KEY, "unknown_commander"),  # no commander life: repeats are not recognisable
        (dict(epoch=EPOCH + HOUR_NS), KEY, "unknown_commander"),  # a life not yet begun
        (dict(T_base_grasp=pose((0.0, 0.0, 0.0))), KEY, "out_of_workspace"),
        (dict(T_base_grasp=pose((1.0, 0.0, 5.0))), KEY, "out_of_workspace"),
        (dict(T_base_grasp=pose() * 1.01), KEY, "bad_rotation"),  # scaled: not orthonormal
        (dict(T_base_grasp=np.diag([1.0, 1.0, -1.0, 1.0]) @ pose()), KEY, "bad_rotation"),  # a reflection
        (dict(radius_m=0.0), KEY, "bad_radius"),
        (dict(radius_m=0.5), KEY, "bad_radius"),
        (dict(approach_speed_m_s=5.0), KEY, "bad_speed"),  # faster than the arm's approach
        (dict(approach_speed_m_s=0.0), KEY, "bad_speed"),
    ],
)
def test_the_gate_refuses_with_a_reason(fields, key, reason):
    assert reason in REFUSALS
    g = gate()
    assert g.check(cmd(**fields), key, time.time_ns()) == reason  # built now: its age is what it says
    assert g.newest == (0, 0)  # a refused command moves nothing


def test_a_repeated_or_older_command_is_a_duplicate():
    g = gate()
    assert g.check(cmd(5), KEY, time.time_ns()) is None
    assert g.check(cmd(5), KEY, time.time_ns()) == "duplicate"  # put twice (the issue: 15 s apart)
    assert g.check(cmd(4), KEY, time.time_ns()) == "duplicate"  # lower than the newest
    assert g.check(cmd(9, epoch=EPOCH - 1), KEY, time.time_ns()) == "duplicate"  # an earlier life's
    assert g.check(cmd(1, epoch=EPOCH + 1), KEY, time.time_ns()) is None  # a later life starts at 1


def test_rigid_transforms_only():
    assert is_rigid_transform(pose())
    R = np.eye(4)
    R[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    assert is_rigid_transform(R)
    bad = pose()
    bad[3] = [0, 0, 0.1, 1]
    assert not is_rigid_transform(bad)
    nan = pose()
    nan[0, 0] = np.nan
    assert not is_rigid_transform(nan)


# -- through the service (FakeBus) ----------------------------------------------------------------


def service(time_scale: float = 0.0) -> tuple[ArmControllerService, FakeHub, list, SimulatedArm]:
    hub = FakeHub()
    statuses: list[m.ArmStatus] = []
    FakeBus(hub).subscribe(
        keys.ARM_STATUS.any_key(ROBOT, "*"), lambda k, p: statuses.append(codec.decode(p, m.ArmStatus))
    )
    cfg = ArmControllerConfig(
        common=CommonConfig(identity=IdentityConfig(robot=ROBOT, camera=CAMERA, instance="arm-t")),
        deadman_s=0.0,
    )
    arm = SimulatedArm(SimArmConfig(time_scale=time_scale, success_rate=1.0))
    svc = ArmControllerService(cfg, FakeBus(hub), arm=arm)
    svc.start()
    return svc, hub, statuses, arm


def dropped(svc, reason: str) -> float:
    v = svc.metrics.registry.get_sample_value(
        FRAMES_DROPPED, {"service": svc.name, "instance": svc.instance, "reason": reason}
    )
    return v or 0.0


def test_the_service_rejects_each_refused_command_counted_and_picks_nothing():
    svc, hub, statuses, arm = service()
    try:
        cases = [
            (cmd(1, age_s=3600.0), KEY, "stale"),
            (cmd(2, epoch=0), KEY, "unknown_commander"),
            (cmd(4, T_base_grasp=pose((3.0, 0.0, 1.0))), KEY, "out_of_workspace"),
            (cmd(5, T_base_grasp=pose() * 2.0), KEY, "bad_rotation"),
        ]
        for c, key, _ in cases:
            hub.deliver(key, codec.encode(c))
            svc.step()
        # Another camera's header on this arm's key never reaches the gate: the subscription refuses a
        # header that is not its key's own (bad_input, issue 30), and nothing is answered on its behalf.
        hub.deliver(KEY, codec.encode(cmd(3, camera="cam1")))
        svc.step()
        got = [(s.command_id, s.state, s.reason) for s in statuses]
        assert got == [(c.command_id, "rejected", why) for c, _, why in cases]
        for _, _, why in cases:
            assert dropped(svc, why) == 1
        bad = svc.metrics.registry.get_sample_value(
            BAD_MESSAGES,
            {"service": svc.name, "instance": svc.instance, "reason": "bad_input"},
        )
        assert bad == 1
        assert arm.picks == []
    finally:
        svc.close()


def test_a_command_put_twice_is_picked_once():
    svc, hub, statuses, arm = service(time_scale=0.001)
    try:
        c = codec.encode(cmd(7))
        hub.deliver(KEY, c)
        svc.step()
        hub.deliver(KEY, c)  # the same bytes again (a replay, a duplicate delivery)
        svc.step()
        assert [(s.state, s.reason) for s in statuses] == [
            ("accepted", ""),
            ("executing", ""),
            ("succeeded", ""),
            ("rejected", "duplicate"),
        ]
        assert len(arm.picks) == 1 and dropped(svc, "duplicate") == 1
        # "accepted" carries the arm's own wall-clock estimate of the pick (the pose consumer's deadline)
        assert statuses[0].duration_s > 0
        assert statuses[0].duration_s == pytest.approx(arm.cycle_s(pose(), 0.04) * 0.001)
    finally:
        svc.close()


class NoRotationFakeRTDE:
    def __init__(self) -> None:
        self.moves = 0

    def setWatchdog(self, min_frequency):
        return True

    def kickWatchdog(self):
        return True

    def moveL(self, *a, **k):
        self.moves += 1
        return True


def test_the_ur_adapter_refuses_a_pose_that_is_not_a_rotation():
    fake = NoRotationFakeRTDE()
    arm = URArm(URArmConfig(), control=fake, receive=fake, io=fake)
    r = arm.pick(pose() * 1.5, 0.04)
    assert (r.success, r.reason) == (False, "bad_rotation") and fake.moves == 0


def test_a_forged_huge_command_id_does_not_lock_out_the_real_commander():
    """Issue 45: one ArmCommand with command_id 2**62 on a plain router made every later real command a
    duplicate until the controller restarted."""
    g = gate()
    assert g.check(cmd(1), KEY, time.time_ns()) is None
    assert g.check(cmd(2**62), KEY, time.time_ns()) == "command_id_jump"  # the commander's own epoch
    forged_epoch = time.time_ns()  # a newer commander life that is not the real commander
    assert g.check(cmd(2**62, epoch=forged_epoch), KEY, time.time_ns()) == "command_id_jump"
    assert g.check(cmd(1, epoch=forged_epoch), KEY, time.time_ns()) is None  # a forged life, id 1
    assert g.check(cmd(2), KEY, time.time_ns()) is None  # the real commander goes on
    assert g.check(cmd(3), KEY, time.time_ns()) is None
    assert g.check(cmd(3), KEY, time.time_ns()) == "duplicate"
    g2 = gate()
    g2.restore((EPOCH, 7))
    assert g2.check(cmd(7), KEY, time.time_ns()) == "duplicate"
    assert g2.check(cmd(3, epoch=EPOCH - 5), KEY, time.time_ns()) == "duplicate"  # an earlier life
    assert g2.check(cmd(8), KEY, time.time_ns()) is None
