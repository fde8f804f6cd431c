"""The frame ledger: every frame ends processed, dropped or lost; duplicates and reordering are handled."""

import time

import pytest

from proto.v1 import messages as m
from services.runtime.accounting import FrameLedger, Outcome, trail_latency
from services.runtime.camera_ledgers import CameraLedgers


def ids(outcomes: list[Outcome]) -> list[int]:
    """The frame ids of outcomes, lost ranges spelled out (small test ranges only)."""
    return [k for o in outcomes for k in range(o.frame_id, o.last_frame_id + 1)]


def test_every_frame_gets_one_outcome():
    led = FrameLedger(lost_after_s=10.0)
    led.expect_from(0)
    led.resolve(1, "dropped", "recognition", "no_fruit")  # overtakes frame 0, still in flight
    led.resolve(0, "processed")
    assert led.resolve(0, "processed") is None  # duplicate delivery
    led.resolve(3, "processed")  # frame 2 is missing
    assert led.expire(now=0.0) == []  # not yet: it has not waited lost_after_s
    lost = led.expire(final=True)
    assert ids(lost) == [2]
    assert led.totals() == {"processed": 2, "dropped": 1, "lost": 1}
    assert led.drops_by_reason() == {"recognition:no_fruit": 1}  # lost is not a drop reason


def test_frames_the_camera_sent_expire_as_lost_even_with_no_later_outcome():
    led = FrameLedger(lost_after_s=0.0)
    led.expect_from(0)
    led.resolve(0, "processed")
    assert led.expire() == []  # frames 1, 2 are unknown to the ledger so far
    led.mark_expected(2)  # the camera's own count: 3 frames sent
    assert ids(led.expire()) == [1, 2]
    assert led.totals() == {"processed": 1, "lost": 2} and led.pending() == 0


def test_late_join_counts_reordered_frames_but_never_invents_losses():
    led = FrameLedger(lost_after_s=0.0)
    led.resolve(100, "processed")  # an observer that joined mid-stream
    led.resolve(99, "processed")  # a frame that was overtaken: still counted
    assert led.resolve(40, "processed") is None  # long before we joined: not ours to count
    assert led.expire() == []
    assert led.totals() == {"processed": 2}


def test_lost_after_timeout_and_camera_restart():
    led = FrameLedger(lost_after_s=0.0)
    led.expect_from(0)
    led.resolve(2, "processed")
    assert ids(led.expire()) == [0, 1]
    led.resolve(5000, "processed")
    led.resolve(0, "processed")  # the camera restarted: ids begin again
    assert led.totals()["processed"] == 3


def test_trail_latency_splits_stages_and_transit():
    h = m.make_header(
        "x",
        "r",
        "c",
        1,
        1_000_000_000,
        [
            m.StageStamp(stage="camera_ingest", instance="c", recv_ns=1_000_000_000, pub_ns=1_010_000_000),
            m.StageStamp(stage="recognition", instance="r", recv_ns=1_012_000_000, pub_ns=1_072_000_000),
        ],
    )
    lat = trail_latency(h, now_ns=1_080_000_000)
    assert abs(lat.e2e_s - 0.08) < 1e-9
    assert abs(lat.stages_s["recognition"] - 0.06) < 1e-9 and abs(lat.stages_s["camera_ingest"] - 0.01) < 1e-9
    assert abs(lat.transit_s - 0.010) < 1e-9


def test_lost_frames_come_as_ranges_one_object_per_gap():
    led = FrameLedger(lost_after_s=0.0)
    led.expect_from(0)
    for k in (0, 5, 6, 9):
        led.resolve(k, "processed")
    lost = led.expire()
    assert [(o.frame_id, o.last_frame_id, o.count) for o in lost] == [(1, 4, 4), (7, 8, 2)]
    assert led.totals() == {"processed": 4, "lost": 6}
    assert list(lost[0].last_ids(2)) == [3, 4]


@pytest.mark.parametrize("hostile_id", [2**31, 2**53, 2**63 - 1, 10**12])
def test_a_huge_frame_id_is_refused_in_bounded_time_and_memory(hostile_id):
    """The DoS of issue 23: one FrameDropped with frame_id 10**12 made expire() build one Outcome per id."""
    led = FrameLedger(lost_after_s=0.0)
    led.expect_from(0)
    for k in range(5):
        led.resolve(k, "processed")
    t0 = time.perf_counter()
    assert led.resolve(hostile_id, "dropped", "x", "y") is None
    led.mark_expected(hostile_id)  # the launcher path too
    lost = led.expire(final=True)
    assert time.perf_counter() - t0 < 0.5
    assert lost == [] and led.refused["frame_id_jump"] == 2
    assert led.totals() == {"processed": 5} and led.pending() == 0
    led.resolve(5, "processed")  # the real camera goes on
    assert led.totals() == {"processed": 6}


def test_even_a_huge_accepted_gap_costs_one_range():
    led = FrameLedger(lost_after_s=0.0, max_jump=2**63)  # as if the jump guard were off
    led.expect_from(0)
    led.resolve(0, "processed")
    led.resolve(10**12, "processed")
    t0 = time.perf_counter()
    lost = led.expire(final=True)
    assert time.perf_counter() - t0 < 0.5
    assert [(o.frame_id, o.last_frame_id) for o in lost] == [(1, 10**12 - 1)]
    assert led.totals()["lost"] == 10**12 - 1


def _header(frame_id: int, epoch: int, camera: str = "cam0") -> m.Header:
    return m.make_header(m.GraspPoses.SCHEMA, "r", camera, frame_id, 0, epoch=epoch)


def _status(epoch: int, next_frame_id: int, first_frame_id: int = 0, camera: str = "cam0") -> m.CameraStatus:
    return m.CameraStatus(
        header=m.make_header(m.CameraStatus.SCHEMA, "r", camera, next_frame_id, 0, epoch=epoch),
        frames_sent=next_frame_id - first_frame_id,
        first_frame_id=first_frame_id,
    )


def test_a_camera_restarted_from_zero_with_a_new_epoch_is_a_new_life():
    """Under systemd a restarted camera starts again at id 0: with its new epoch, its frames are neither
    duplicates of the old life's nor a reason to declare the old life's in-flight frames lost early."""
    ledgers = CameraLedgers(lost_after_s=0.0)
    assert ledgers.camera_status(_status(111, next_frame_id=1))  # each life's camera speaks for it
    for k in range(50):
        assert ledgers.resolve(_header(k, epoch=111), "processed") is not None
    assert ledgers.camera_status(_status(222, next_frame_id=1))
    for k in range(3):  # the new life's ids 0..2: not duplicates
        assert ledgers.resolve(_header(k, epoch=222), "processed") is not None
    assert ledgers.resolve(_header(1, epoch=222), "processed") is None  # a real duplicate still is
    ledgers.resolve(_header(51, epoch=111), "processed")  # a late outcome of the old life: frame 50 lost
    lost = ledgers.expire()
    assert [(o.epoch, o.frame_id, o.count) for o in lost] == [(111, 50, 1)]
    assert ledgers.for_camera("cam0").totals() == {"processed": 54, "lost": 1}


def test_a_status_like_id_reuse_across_epochs_is_counted_once_per_life():
    led = FrameLedger(lost_after_s=0.0)
    assert led.resolve(7, "processed", epoch=1) is not None
    assert led.resolve(7, "processed", epoch=2) is not None
    assert led.resolve(7, "processed", epoch=1) is None
    assert led.totals() == {"processed": 2}


def test_many_epochs_stay_bounded_and_the_oldest_life_is_closed_as_lost_ranges():
    led = FrameLedger(lost_after_s=0.0, max_lives=3)
    led.resolve(0, "processed", epoch=1)
    led.resolve(3, "processed", epoch=1)  # 1, 2 pending
    for e in range(2, 200):  # a hostile stream of fresh epochs
        led.resolve(10**12, "dropped", "x", "y", epoch=e)
    assert led.lives() == 3
    lost = led.expire()
    assert [(o.epoch, o.frame_id, o.count) for o in lost if o.epoch == 1] == [(1, 1, 2)]


def test_a_drop_for_a_frame_never_sent_costs_the_real_frames_nothing():
    """A FrameDropped for an id ahead of the camera makes the ids below it look lost; the real frames'
    outcomes that come later are still theirs (and their poses still used), counted once."""
    led = FrameLedger(lost_after_s=0.0)
    for k in range(3):
        led.resolve(k, "processed")
    led.resolve(100, "dropped", "evil", "never_sent")  # id 100 was never sent
    assert ids(led.expire()) == list(range(3, 100))
    got = led.resolve(3, "processed")  # the camera's real frame 3
    assert got is not None and got.found_after_lost
    assert led.resolve(3, "processed") is None  # and only once
    assert led.totals() == {"processed": 4, "dropped": 1, "lost": 96}
    assert led.found_after_lost == 1


# -- issue 30: a ledger forged messages cannot skew (lives confirmed by their camera) ---------------------


def confirmed_ledger(**kw) -> FrameLedger:
    return FrameLedger(lost_after_s=0.0, confirm_lives=True, **kw)


def test_forged_epochs_never_close_the_real_life_nor_count():
    """Four FrameDropped with new epochs closed the real camera's life (max 4 lives), declared its frames
    in flight lost, and the real frame was then counted again: 11 outcomes for 10 frames."""
    led = confirmed_ledger()
    led.confirm(7, next_frame_id=1, first_frame_id=0)
    for k in range(9):
        led.resolve(k, "processed", epoch=7)
    for e in range(1000, 1100):  # forged lives: many more than max_lives
        led.resolve(9, "dropped", "recognition", "stale", epoch=e)
    led.confirm(7, next_frame_id=10, first_frame_id=0)
    led.resolve(9, "processed", epoch=7)  # the real frame 9, after all that
    led.expire(final=True)
    assert led.totals() == {"processed": 10}
    assert led.refused["unconfirmed_life"] == 100 and led.lives() == 1


def test_stepping_ids_cannot_walk_the_count_past_the_camera_s_own():
    """Ten drops of +9,999 each stepped past max_jump (99,980 lost): ids are bounded by what the camera
    itself counted (plus max_ahead)."""
    led = confirmed_ledger()
    led.confirm(7, next_frame_id=10, first_frame_id=0)
    for k in range(10):
        led.resolve(k, "processed", epoch=7)
    for step in range(1, 11):
        assert led.resolve(9 + step * 9_999, "dropped", "recognition", "stale", epoch=7) is None
    led.expire(final=True)
    assert led.totals() == {"processed": 10} and led.refused["frame_id_jump"] == 10
    # and a count itself cannot jump either
    assert not led.confirm(7, next_frame_id=10**12)


def test_outcomes_before_the_camera_speaks_are_held_then_counted():
    led = confirmed_ledger()
    for k in (1, 0, 2):  # outcomes come before the camera's first count (a fake bus's order)
        assert led.resolve(k, "processed", epoch=7) is not None
    assert led.totals() == {}  # held
    led.confirm(7, next_frame_id=5, first_frame_id=0)
    assert led.totals() == {"processed": 3}
    lost = led.expire()
    assert [(o.frame_id, o.count) for o in lost] == [(3, 2)]  # the camera sent 3 and 4: lost now
    assert led.totals() == {"processed": 3, "lost": 2}


def test_a_life_its_camera_never_confirms_is_forgotten_uncounted():
    led = confirmed_ledger(unconfirmed_s=5.0)
    for k in range(10):
        led.resolve(k, "dropped", "recognition", "stale", epoch=99)
    led.expire(now=time.monotonic() + 10.0)
    assert led.totals() == {} and led.lives() == 0 and led.refused["unconfirmed_life"] == 10
    held = confirmed_ledger(max_held=4)
    for k in range(10):
        held.resolve(k, "processed", epoch=5)
    assert held.refused["unconfirmed_life"] == 6  # held outcomes are bounded too


def test_the_camera_s_count_makes_its_frames_lost_with_nothing_behind_them():
    """A dead stage with no later frame's outcome: only the camera's own count says those frames exist
    (what made PomonaFramesLost silent without the launcher)."""
    led = confirmed_ledger()
    led.confirm(7, next_frame_id=1, first_frame_id=0)
    led.resolve(0, "processed", epoch=7)
    led.confirm(7, next_frame_id=6, first_frame_id=0)  # frames 1..5 sent, no outcome ever comes
    assert [(o.frame_id, o.count) for o in led.expire()] == [(1, 5)]


def test_a_late_joiner_does_not_count_the_frames_before_it_lost():
    led = confirmed_ledger()
    led.confirm(7, next_frame_id=100_000, first_frame_id=0)  # a pose consumer restarted mid-life
    led.resolve(99_998, "processed", epoch=7)  # in flight when it joined: counted, never lost
    led.resolve(100_000, "processed", epoch=7)
    led.confirm(7, next_frame_id=100_001, first_frame_id=0)
    assert led.expire(final=True) == []
    assert led.totals() == {"processed": 2}


def test_skipped_gaps_are_bounded_per_life():
    led = confirmed_ledger(max_skipped=16)
    led.confirm(7, next_frame_id=1000, first_frame_id=1000)
    for k in range(10_000):
        led.skip(k, k, epoch=7)
    assert len(led._lives[7].skipped) == 16 and led.refused["too_many_gaps"] == 10_000 - 16


def test_a_count_that_does_not_add_up_is_refused():
    ledgers = CameraLedgers()
    bad = _status(7, next_frame_id=10)
    bad.frames_sent = 3
    assert not ledgers.camera_status(bad) and ledgers.refused == {"bad_input": 1}


def test_counted_outcomes_reach_the_sink_once():
    counted = []
    ledgers = CameraLedgers(lost_after_s=0.0, on_count=lambda *a: counted.append(a))
    ledgers.resolve(_header(0, epoch=7), "dropped", "recognition", "stale")  # held: not yet
    assert counted == []
    ledgers.camera_status(_status(7, next_frame_id=3))
    ledgers.expire()
    assert counted == [("cam0", "dropped", "recognition", "stale", 1), ("cam0", "lost", "", "timeout", 2)]


def test_an_outcome_above_the_camera_s_final_count_is_taken_back():
    """A FrameDropped just ahead of the camera (within max_ahead) is counted while the camera may still
    send that id; its final count says it never did: taken back, so the totals are what it sent."""
    led = confirmed_ledger()
    led.confirm(7, next_frame_id=1, first_frame_id=0)
    for k in range(5):
        led.resolve(k, "processed", epoch=7)
    led.resolve(40, "dropped", "recognition", "stale", epoch=7)  # never sent: the camera stops at 9
    led.confirm(7, next_frame_id=10, first_frame_id=0, final=True)
    for k in range(5, 10):
        led.resolve(k, "processed", epoch=7)
    assert led.resolve(41, "dropped", "recognition", "stale", epoch=7) is None  # past the final count
    led.expire(final=True)
    assert led.totals() == {"processed": 10} and led.refused["frame_id_jump"] == 2
