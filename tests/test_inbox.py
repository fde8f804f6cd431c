"""One bounded inbox per service (issue 23): Zenoh callbacks only decode, count and enqueue; the service
loop runs the handlers and does the publishing, so a slow handler never blocks the thread that carries
other topics (the arm's status and heartbeats among them)."""

from __future__ import annotations

import threading
import time

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, IdentityConfig, MetricsConfig
from services.runtime.service import Inbox, Incoming, Service

ROBOT, CAMERA = "harvester1", "cam0"


def _dropped(frame_id: int) -> bytes:
    return codec.encode(
        m.FrameDropped(
            header=m.make_header(m.FrameDropped.SCHEMA, ROBOT, CAMERA, frame_id, time.time_ns()),
            stage="x",
            reason="y",
        )
    )


class _Slow(Service):
    name = "slow"

    def __init__(self, hub: FakeHub) -> None:
        common = CommonConfig(identity=IdentityConfig(instance="slow-0"), metrics=MetricsConfig(port=0))
        super().__init__(common, FakeBus(hub))
        self.handled: list[tuple[int, str]] = []

    def setup(self) -> None:
        self.subscribe(keys.DROPPED, keys.DROPPED.any_key(), self._on_drop, capacity=4)

    def _on_drop(self, msg: m.FrameDropped, key: str, recv_ns: int) -> None:
        time.sleep(0.2)  # a slow handler: a model, a disk, a lock
        self.handled.append((msg.header.frame_id, threading.current_thread().name))


def test_a_slow_handler_runs_on_the_loop_never_on_the_delivering_thread():
    hub = FakeHub()
    svc = _Slow(hub)
    svc.start()
    try:
        t0 = time.perf_counter()
        for k in range(3):
            hub.deliver(keys.DROPPED.key(ROBOT, CAMERA), _dropped(k))
        assert time.perf_counter() - t0 < 0.1  # the "Zenoh thread" was not held by the 0.2 s handler
        assert svc.handled == []  # nothing ran there
        loop = threading.Thread(target=lambda: svc.dispatch_inbox(1.0), name="service-loop")
        loop.start()
        loop.join()
        assert svc.handled == [(0, "service-loop"), (1, "service-loop"), (2, "service-loop")]
    finally:
        svc.close()


def test_a_full_fifo_pushes_out_the_oldest_and_counts_it():
    hub = FakeHub()
    svc = _Slow(hub)
    svc.start()
    try:
        for k in range(6):  # capacity 4
            hub.deliver(keys.DROPPED.key(ROBOT, CAMERA), _dropped(k))
        svc.dispatch_inbox(0.0)
        assert [k for k, _ in svc.handled] == [2, 3, 4, 5]
        dropped = svc.metrics.registry.get_sample_value(
            "pomona_frames_dropped_total", {"service": "slow", "instance": "slow-0", "reason": "inbox_full"}
        )
        assert dropped == 2
    finally:
        svc.close()


def test_latest_channel_keeps_the_newest_and_hands_the_replaced_one_to_the_loop():
    inbox = Inbox()
    evicted: list[int] = []
    inbox.channel("frames", latest=True, on_evicted=lambda item: evicted.append(item.message))
    inbox.channel("status", capacity=8)
    for k in range(3):
        inbox.put("frames", Incoming(k, 0, "f"))
    inbox.put("status", Incoming("s", 0, "s"))
    assert evicted == []  # not on the putting thread
    for on_evicted, item in inbox.take_evicted():
        on_evicted(item)
    assert evicted == [0, 1]
    assert [inbox.get(0).message, inbox.get(0).message, inbox.get(0)] == [2, "s", None]  # oldest first


def test_the_evicted_backlog_is_bounded_too():
    inbox = Inbox(max_evicted=10)
    inbox.channel("frames", latest=True)
    for k in range(1000):
        inbox.put("frames", Incoming(k, 0, "f"))
    assert len(inbox.take_evicted()) == 10 and inbox.forgotten == 989


class _Busy(Service):
    """A stage-like service: one latest-value channel; frames keep arriving while it handles one."""

    name = "busy"

    def __init__(self, hub: FakeHub) -> None:
        common = CommonConfig(identity=IdentityConfig(instance="busy-0"), metrics=MetricsConfig(port=0))
        super().__init__(common, FakeBus(hub))
        self.hub = hub
        self.events: list[tuple[str, int]] = []
        self.next_id = 1

    def setup(self) -> None:
        self.subscribe(
            keys.DROPPED, keys.DROPPED.any_key(), self._on_msg, latest=True, on_evicted=self._on_evicted
        )

    def _on_msg(self, msg: m.FrameDropped, key: str, recv_ns: int) -> None:
        self.events.append(("handled", msg.header.frame_id))
        if self.next_id < 20:  # two newer ones come in while it works: the first is replaced
            for _ in range(2):
                self.hub.deliver(keys.DROPPED.key(ROBOT, CAMERA), _dropped(self.next_id))
                self.next_id += 1

    def _on_evicted(self, item: Incoming) -> None:
        self.events.append(("evicted", item.message.header.frame_id))


def test_a_replaced_message_is_handed_on_before_the_next_one_runs():
    """Under a steady stream the loop never runs dry; a replaced frame is still reported at once (a stage
    says `stale` within a frame's time), not after the loop's batch of handlers: else ledgers declare the
    frame lost first."""
    hub = FakeHub()
    svc = _Busy(hub)
    svc.start()
    try:
        hub.deliver(keys.DROPPED.key(ROBOT, CAMERA), _dropped(0))
        svc.dispatch_inbox(0.0)
        handled = [k for what, k in svc.events if what == "handled"]
        assert handled == list(range(0, 21, 2))
        for odd in range(1, 20, 2):  # frame `odd` was replaced by `odd + 1`: said before that one runs
            assert svc.events.index(("evicted", odd)) < svc.events.index(("handled", odd + 1))
    finally:
        svc.close()


def test_take_gives_the_waiting_messages_of_one_input_oldest_first():
    """What recognition batches with the frame it took: the other cameras' slots of the same input, the
    longest-waiting first, at most ``n``; another subscription's channel (or one whose name only starts
    alike) is not touched."""
    inbox = Inbox()
    for name in ("frame k", "frame k cam0", "frame k cam1", "frame k cam2", "frame kx", "grasps g"):
        inbox.channel(name, latest=name.startswith("frame"))
    for seq, name in enumerate(("frame k cam2", "grasps g", "frame k cam0", "frame kx", "frame k cam1")):
        inbox.put(name, Incoming(seq, 0, name))
    got = inbox.take("frame k", 2)
    assert [it.message for it in got] == [0, 2]  # cam2 then cam0: the order they came in
    assert [it.message for it in inbox.take("frame k", 5)] == [4]
    assert inbox.take("frame k", 5) == []
    assert inbox.waiting() == 2  # grasps and "frame kx" untouched
