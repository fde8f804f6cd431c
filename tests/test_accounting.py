"""The frame ledger: every frame ends processed, dropped or lost; duplicates and reordering are handled."""

from proto.v1 import messages as m
from services.runtime.accounting import FrameLedger, trail_latency


def test_every_frame_gets_one_outcome():
    led = FrameLedger(lost_after_s=10.0)
    led.expect_from(0)
    led.resolve(1, "dropped", "recognition", "no_fruit")  # overtakes frame 0, still in flight
    led.resolve(0, "processed")
    assert led.resolve(0, "processed") is None  # duplicate delivery
    led.resolve(3, "processed")  # frame 2 is missing
    assert led.expire(now=0.0) == []  # not yet: it has not waited lost_after_s
    lost = led.expire(final=True)
    assert [o.frame_id for o in lost] == [2]
    assert led.totals() == {"processed": 2, "dropped": 1, "lost": 1}
    assert led.drops_by_reason() == {"recognition:no_fruit": 1}  # lost is not a drop reason


def test_frames_the_camera_sent_expire_as_lost_even_with_no_later_outcome():
    led = FrameLedger(lost_after_s=0.0)
    led.expect_from(0)
    led.resolve(0, "processed")
    assert led.expire() == []  # frames 1, 2 are unknown to the ledger so far
    led.mark_expected(2)  # the camera's own count: 3 frames sent
    assert [o.frame_id for o in led.expire()] == [1, 2]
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
    assert [o.frame_id for o in led.expire()] == [0, 1]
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
