"""A drop notice never decides a frame ahead of its poses (issue 41): a forged or early FrameDropped
for a frame whose GraspPoses then come is overturned (the poses are used, the frame counted processed,
the early drop counted as bad by the pose consumer), and a drop notice above the camera's own count
does not raise what is known to exist (nothing below it is declared lost because of it)."""

from __future__ import annotations

import time

from services.runtime.accounting import FrameLedger

EPOCH = 1_700_000_000_000_000_000


def confirmed_ledger(last_sent: int = 9) -> FrameLedger:
    led = FrameLedger(confirm_lives=True, lost_after_s=0.5)
    led.mark_expected(last_sent, epoch=EPOCH, first_frame_id=0)  # the camera's own count
    return led


def test_a_drop_notice_that_came_before_the_frames_poses_does_not_decide_it():
    led = confirmed_ledger()
    first = led.resolve(5, "dropped", "recognition", "stale", epoch=EPOCH)  # forged, or early
    assert first is not None and first.outcome == "dropped"
    poses = led.resolve(5, "processed", epoch=EPOCH)
    assert poses is not None and poses.outcome == "processed" and poses.overturned_drop
    assert led.outcomes[("processed", "", "")] == 1
    assert led.outcomes[("dropped", "recognition", "stale")] == 0  # taken back
    assert led.early_drops == 1
    assert led.resolve(5, "processed", epoch=EPOCH) is None  # the poses delivered twice: a duplicate
    assert led.resolve(5, "dropped", "recognition", "stale", epoch=EPOCH) is None  # a late drop: too


def test_a_drop_notice_above_the_cameras_count_does_not_move_it():
    led = confirmed_ledger(last_sent=9)
    for i in range(10):
        led.resolve(i, "processed", epoch=EPOCH)
    led.resolve(9 + 1000, "dropped", "recognition", "stale", epoch=EPOCH)  # the ceiling: camera + 1000
    assert led.highest_known() == 9
    assert led.expire(time.monotonic() + 5.0) == []  # 10..1008 are not declared lost because of it
    led.mark_expected(10, epoch=EPOCH)
    real = led.resolve(10, "processed", epoch=EPOCH)  # the camera's real next frame
    assert real is not None and not real.found_after_lost and led.found_after_lost == 0
