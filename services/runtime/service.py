"""The run loop every Pomona service shares.

A stage service subclasses :class:`Stage` and implements ``process(message, recv_ns)``. The runtime:

- opens the bus, announces the instance with a liveliness token, serves ``/metrics``;
- subscribes to the stage's input topic at ``<topic>/v1/to/<instance>`` (upstream dispatches each frame to
  exactly one live worker, see :class:`Dispatcher`), decodes strictly (bad input is counted by reason and
  skipped), and keeps only the newest message (latest-value: a message replaced before it was processed is
  reported dropped as ``stale``);
- hands every subscription's messages from Zenoh's threads to the service loop through one bounded
  :class:`Inbox`: callbacks only decode, count and enqueue, the loop does the work and the publishing;
- stamps the timing trail, publishes outputs, reports every dropped frame on the ``dropped`` topic so the
  end of the line can account for each frame;
- stops cleanly within 2 s on SIGTERM/SIGINT, and feeds the systemd watchdog when run under systemd.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import socket
import threading
import time
import zlib
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime import metrics as mn
from services.runtime.bounds import BoundedNames, header_fault, valid_name
from services.runtime.bus import Bus, Closeable, open_bus
from services.runtime.config import CommonConfig, ConfigError
from services.runtime.graph import load_pipeline
from services.runtime.metrics import ServiceMetrics, service_metrics

log = logging.getLogger(__name__)


def default_instance(service: str) -> str:
    return f"{service}-{socket.gethostname().split('.')[0]}-{os.getpid()}"


@dataclass
class Incoming:
    """A decoded message waiting in the inbox, with the handler the loop will run it through."""

    message: object
    recv_ns: int
    key: str
    handler: Callable[[object, str, int], None] | None = None


class Evicted:
    """What the inbox keeps of a message it pushed out, to report it: the header and the scalar fields
    (a command's id), never arrays, payloads or nested messages (a frame's 1.5 MB stays unreferenced)."""

    def __init__(self, message: object) -> None:
        self.type = type(message)
        for f in dataclasses.fields(message):
            value = getattr(message, f.name)
            if f.name == "header" or isinstance(value, int | float | str | bool):
                setattr(self, f.name, value)


@dataclass
class _Channel:
    capacity: int
    latest: bool
    on_evicted: Callable[[Incoming], None] | None
    items: deque = field(default_factory=deque)  # (arrival seq, Incoming)


class Inbox:
    """The one bounded hand-over from Zenoh's callback threads to the service loop.

    Zenoh callbacks only :meth:`put` (never block, never publish); the loop takes them, oldest first
    across channels, and runs the handler on its own thread. Each subscription is a channel:

    - ``latest`` (a stage's frame input): holds one message; a newer one replaces it;
    - ``fifo`` (arm traffic, drop notices, grasps): holds up to ``capacity``; beyond that the oldest goes.

    A replaced or pushed-out message is kept (at most ``max_evicted``, as an :class:`Evicted`: its header
    and scalars, not its payload) for the loop to hand to the channel's ``on_evicted`` (a stage reports
    the frame dropped as ``stale``), so even an overflow is accounted on the loop's thread. Past ``max_evicted`` the oldest evicted one is forgotten and
    counted in ``forgotten`` (the frame then ends as lost in the ledgers, never silently).
    """

    def __init__(self, max_evicted: int = 1024) -> None:
        self._cond = threading.Condition()
        self._channels: dict[str, _Channel] = {}
        self._seq = 0
        self._evicted: deque = deque()  # (channel name, Incoming)
        self.max_evicted = max_evicted
        self.evicted_total: Counter = Counter()  # channel name -> messages replaced or pushed out
        self.forgotten = 0

    def channel(
        self,
        name: str,
        capacity: int = 64,
        latest: bool = False,
        on_evicted: Callable[[Incoming], None] | None = None,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"inbox channel {name!r}: capacity must be >= 1")
        with self._cond:
            self._channels[name] = _Channel(1 if latest else capacity, latest, on_evicted)

    def has(self, name: str) -> bool:
        with self._cond:
            return name in self._channels

    def count(self) -> int:
        with self._cond:
            return len(self._channels)

    def put(self, name: str, item: Incoming) -> None:
        with self._cond:
            ch = self._channels[name]
            self._seq += 1
            seq = self._seq
            while len(ch.items) >= ch.capacity:
                old_seq, old = ch.items.popleft()
                if ch.latest:
                    # The newer message takes the replaced one's place in line: a latest slot waits since
                    # it was first filled, so several slots (one per camera) are served in turn, never
                    # the one whose messages happen to arrive first in each period over and over.
                    seq = old_seq
                self.evicted_total[name] += 1
                shed = Evicted(old.message) if dataclasses.is_dataclass(old.message) else old.message
                self._evicted.append((name, Incoming(shed, old.recv_ns, old.key)))
                if len(self._evicted) > self.max_evicted:
                    self._evicted.popleft()
                    self.forgotten += 1
            ch.items.append((seq, item))
            self._cond.notify()

    def _oldest(self) -> _Channel | None:
        best = None
        for ch in self._channels.values():
            if ch.items and (best is None or ch.items[0][0] < best.items[0][0]):
                best = ch
        return best

    def get(self, timeout_s: float) -> Incoming | None:
        """The oldest waiting message (waiting up to ``timeout_s`` for one), or None."""
        with self._cond:
            ch = self._oldest()
            if ch is None and timeout_s > 0:
                self._cond.wait(timeout_s)
                ch = self._oldest()
            return None if ch is None else ch.items.popleft()[1]

    def take_evicted(self) -> list[tuple[Callable[[Incoming], None] | None, Incoming]]:
        with self._cond:
            out = [(self._channels[name].on_evicted, item) for name, item in self._evicted]
            self._evicted.clear()
            return out

    def take(self, prefix: str, n: int) -> list[Incoming]:
        """Up to ``n`` waiting messages of the channels whose name starts with ``prefix`` (a stage's input:
        one latest slot per camera), oldest first, without waiting: what a stage batches with the one it
        took (recognition runs them in one model call)."""
        out: list[Incoming] = []
        with self._cond:
            mine = [c for k, c in self._channels.items() if k == prefix or k.startswith(prefix + " ")]
            while len(out) < n and any(c.items for c in mine):
                out.append(min((c for c in mine if c.items), key=lambda c: c.items[0][0]).items.popleft()[1])
        return out

    def waiting(self) -> int:
        with self._cond:
            return sum(len(ch.items) for ch in self._channels.values())

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()


def camera_offset(camera: str) -> int:
    """Where a camera starts in the round robin over the live workers (issue 34): every camera starts at
    frame 0 at the same rate, so with one start for all, frame k of every camera would go to the same
    worker at the same moment while the others idle. A name ending in an index (``cam0``, ``cam1``, as
    ``pomona up --cameras N`` names them) starts at that index, so N such cameras over N workers never
    meet; any other name at a stable hash of it (crc32: the same in every process, unlike ``hash``)."""
    digits = camera[len(camera.rstrip("0123456789")) :]
    return int(digits[-6:]) if digits else zlib.crc32(camera.encode())


class Dispatcher:
    """Chooses which live worker of a downstream stage gets a frame:
    ``sorted(live)[(frame_id + camera_offset(camera)) % n]``.

    Workers are known from their liveliness tokens, so a dead worker drops out after the session lease
    (``bus.lease_ms``, 1 s by default) and its share moves to the others. Each camera's frames go round
    the live workers from its own :func:`camera_offset`, so N cameras at one rate keep N workers busy.
    """

    def __init__(self, bus: Bus, robot: str, service: str) -> None:
        self.service = service
        self._live: set[str] = set()
        self._lock = threading.Lock()
        self._sorted: list[str] = []
        self._handle = bus.watch_liveliness(keys.liveliness_pattern(robot, service), self._on_change)

    def _on_change(self, key: str, alive: bool) -> None:
        instance = key.rsplit("/", 1)[-1]
        with self._lock:
            (self._live.add if alive else self._live.discard)(instance)
            self._sorted = sorted(self._live)

    def live(self) -> list[str]:
        with self._lock:
            return list(self._sorted)

    def choose(self, frame_id: int, camera: str = "") -> str | None:
        live = self.live()
        return live[(frame_id + camera_offset(camera)) % len(live)] if live else None

    def close(self) -> None:
        self._handle.close()


class _Watchdog:
    """sd_notify without libsystemd: READY, WATCHDOG keep-alives (rate-limited), STOPPING."""

    def __init__(self) -> None:
        addr = os.environ.get("NOTIFY_SOCKET", "")
        self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
        usec = int(os.environ.get("WATCHDOG_USEC", "0") or 0)
        self._period_s = usec / 2e6 if usec else 0.0
        self._last = 0.0

    def notify(self, state: str) -> None:
        if not self._addr:
            return
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
                s.sendto(state.encode(), self._addr)
        except OSError:
            pass

    def kick(self) -> None:
        now = time.monotonic()
        if self._period_s and now - self._last >= self._period_s:
            self._last = now
            self.notify("WATCHDOG=1")


DRAIN_MAX_ITEMS = 10_000  # a guard against a sender faster than the handlers, far above any capacity
# A shared worker keeps one latest-value slot per camera it serves (issue 21: a camera's frame never
# replaces another camera's). Past this many cameras the rest share one slot, so a publisher inventing
# camera names cannot grow the inbox.
MAX_CAMERA_SLOTS = 32


def camera_of_key(key: str) -> str:
    """The ``<camera>`` of a ``pomona/<robot>/<camera>/...`` key ("" when the key is not one)."""
    parts = key.split("/")
    return parts[2] if len(parts) > 3 and parts[0] == keys.PREFIX else ""


class Service:
    """Lifecycle shared by all services: bus, token, metrics endpoint, signals, loop."""

    name = "service"

    def __init__(self, common: CommonConfig, bus: Bus | None = None) -> None:
        self.common = common
        self.robot = common.identity.robot
        self.camera = common.identity.camera
        self.instance = common.identity.instance or default_instance(self.name)
        self.metrics: ServiceMetrics = service_metrics(self.name, self.instance)
        self.stop_event = threading.Event()
        self._bus = bus
        self._owns_bus = bus is None
        self._handles: list[Closeable] = []
        self._http = None
        self._watchdog = _Watchdog()
        self.inbox = Inbox()
        # The cameras whose messages this process takes (a shared worker: every camera of the robot that
        # speaks; a camera's own services: their one camera), bounded against invented names.
        self.cameras = BoundedNames()
        self._last_bad_log: dict[str, float] = {}
        self.ready = False  # set once started (token announced): later failures are runtime errors

    @property
    def bus(self) -> Bus:
        assert self._bus is not None, "start() first"
        return self._bus

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        for what, name in (("robot", self.robot), ("camera", self.camera)):
            if not valid_name(name):  # a key chunk, and what every header this service sends will say
                raise ConfigError(f"common.identity.{what} {name!r}: expected [A-Za-z0-9_-]{{1,64}}")
        if self._bus is None:
            self._bus = open_bus(self.common.bus)
        if self.common.metrics.port:
            from prometheus_client import start_http_server

            self._http, _ = start_http_server(
                self.common.metrics.port, addr=self.common.metrics.host, registry=self.metrics.registry
            )
        self.setup()
        self._handles.append(
            self.bus.declare_token(keys.liveliness_key(self.robot, self.name, self.instance))
        )
        self.ready = True
        self._watchdog.notify("READY=1")
        log.info("%s up as %s (robot %s, camera %s)", self.name, self.instance, self.robot, self.camera)

    def setup(self) -> None:
        """Declare subscriptions and load models. Runs before the liveliness token is announced."""

    def step(self) -> None:
        """One iteration of the loop; must return within ~0.2 s when idle. A subclass that overrides it
        calls :meth:`dispatch_inbox` (its subscriptions' handlers run only there)."""
        self.dispatch_inbox(0.1)

    def teardown(self) -> None:
        pass

    def stop(self) -> None:
        self.stop_event.set()
        self.inbox.wake()

    def close(self) -> None:
        self._watchdog.notify("STOPPING=1")
        for h in reversed(self._handles):
            try:
                h.close()
            except Exception:  # closing is best-effort at shutdown
                log.debug("close failed", exc_info=True)
        self._handles.clear()
        self.teardown()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        if self._owns_bus and self._bus is not None:
            self._bus.close()
            self._bus = None

    def run(self) -> int:
        """Start, loop until SIGTERM/SIGINT (or ``stop()``), close. Returns the process exit code."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda *_: self.stop())
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        try:
            while not self.stop_event.is_set():
                self.step()
                self._watchdog.kick()
        finally:
            log.info("%s %s stopping", self.name, self.instance)
            self.close()
        return 0

    # -- helpers for subclasses ------------------------------------------------------------------
    def subscribe(
        self,
        topic: keys.Topic,
        key_expr: str,
        on_message: Callable[[object, str, int], None],
        on_bad: Callable[[DecodeError], None] | None = None,
        count_in: bool = True,
        latest: bool = False,
        capacity: int = 64,
        on_evicted: Callable[[Incoming], None] | None = None,
        per_camera: bool = False,
        on_receipt: Callable[[object, str, int], bool] | None = None,
    ) -> str:
        """The one decode -> count -> enqueue path of every subscription.

        On Zenoh's thread: each payload's bytes are counted (``pomona_bus_received_bytes_total{topic}``)
        and the message counted in (unless ``count_in`` is False: side inputs), then decoded strictly as
        ``topic.message``: a bad one is counted by reason, logged and skipped (``on_bad`` sees the error;
        it must only count); a good one goes into this service's :class:`Inbox`. Nothing else happens
        there, so a slow handler never pushes back into the thread that carries other topics.
        ``on_message(message, key, recv_ns)`` runs later on the service loop (:meth:`dispatch_inbox`).
        ``latest``: keep only the newest message (a frame input); else FIFO of ``capacity``. A message
        replaced or pushed out goes to ``on_evicted`` on the loop (default: counted as dropped
        ``inbox_full``). ``per_camera``: one such channel per camera named in the key (a worker shared by
        several cameras: one camera's frames never replace another's), at most :data:`MAX_CAMERA_SLOTS`.
        ``on_receipt(message, key, recv_ns)``: runs on Zenoh's thread first; True means it took the
        message (not enqueued). Only for what must be timed at receipt and never wait behind the loop
        (the arm's deadman heartbeats); it must be short, lock-cheap and never publish.
        Returns the inbox channel's name (with ``per_camera``, the prefix of every camera's channel).
        """
        received = self.metrics.bus_received.labels(self.name, self.instance, topic.name)
        channel = f"{topic.name} {key_expr}"
        evicted = on_evicted or self._count_evicted
        self.inbox.channel(channel, capacity, latest, evicted)
        slots_lock = threading.Lock()

        def channel_for(key: str) -> str:
            if not per_camera:
                return channel
            name = f"{channel} {camera_of_key(key)}"
            with slots_lock:
                if not self.inbox.has(name):
                    if self.inbox.count() >= MAX_CAMERA_SLOTS:
                        return channel  # the shared slot
                    self.inbox.channel(name, capacity, latest, evicted)
            return name

        def on_payload(key: str, payload: bytes) -> None:
            recv_ns = time.time_ns()
            received.inc(len(payload))
            if count_in:
                self.metrics.count_in()
            try:
                message = codec.decode(payload, topic.message)
                self._admit(getattr(message, "header", None), key)
            except DecodeError as exc:
                self.metrics.bad(exc.reason)
                self._log_bad(exc.reason, "%s: bad %s on %s: %s", self.name, topic.name, key, exc)
                if on_bad is not None:
                    on_bad(exc)
                return
            if on_receipt is not None and on_receipt(message, key, recv_ns):
                return
            self.inbox.put(channel_for(key), Incoming(message, recv_ns, key, on_message))

        self._handles.append(self.bus.subscribe(key_expr, on_payload))
        return channel

    def _admit(self, header, key: str) -> None:
        """Refuse (as a DecodeError: counted by reason, like any bad message) a header whose names are
        not valid or not the key's, or a camera past :data:`bounds.MAX_CAMERAS` in use at once."""
        if not isinstance(header, m.Header):
            return
        fault = header_fault(header, key)
        if fault is not None:
            raise DecodeError(mn.BAD_INPUT, fault)
        if not self.cameras.admit(header.camera):
            raise DecodeError(
                mn.TOO_MANY_CAMERAS, f"camera {header.camera!r}: {self.cameras.max_names} in use"
            )

    def _log_bad(self, reason: str, fmt: str, *args) -> None:
        """A warning per reason at most once a second: a flood of bad messages is counted, not logged."""
        now = time.monotonic()
        if now - self._last_bad_log.get(reason, -1e9) >= 1.0:
            self._last_bad_log[reason] = now
            log.warning(fmt, *args)

    def _count_evicted(self, item: Incoming) -> None:
        self.metrics.drop("inbox_full")
        log.warning("%s: inbox full, a message on %s was pushed out unhandled", self.name, item.key)

    def dispatch_inbox(self, timeout_s: float, max_items: int = 64) -> int:
        """Run waiting messages through their handlers on this (the loop's) thread: wait up to
        ``timeout_s`` for the first, then take what is already there (``max_items`` at most). Evicted
        messages go to their channel's ``on_evicted`` first, and again before each handler: a stage busy
        with a steady stream reports what was replaced at once, not after its ``max_items``. Returns how
        many handlers ran."""
        n = 0
        while n < max_items and not self.stop_event.is_set():
            self._hand_evicted()
            item = self.inbox.get(timeout_s if n == 0 else 0.0)
            if item is None:
                break
            n += 1
            try:
                item.handler(item.message, item.key, item.recv_ns)
            except Exception:  # one bad message must not take the service down: count it and go on
                self.metrics.bad("handler_error")
                log.exception("%s: handling a message on %s failed", self.name, item.key)
        return n

    def _hand_evicted(self) -> None:
        for on_evicted, item in self.inbox.take_evicted():
            if on_evicted is not None:
                on_evicted(item)
        if self.inbox.forgotten:
            self.metrics.drop("inbox_overflow", self.inbox.forgotten)
            self.inbox.forgotten = 0

    def drain_inbox(self) -> int:
        """Handle what is waiting now, without blocking (for long work's safe points, e.g. a pick; a
        camera between frames). All of it: the inbox is bounded, so this is too."""
        return self.dispatch_inbox(0.0, max_items=DRAIN_MAX_ITEMS)

    def key(self, topic: keys.Topic) -> str:
        return topic.key(self.robot, self.camera)

    def report_drop(self, header: m.Header, reason: str, detail: str = "") -> None:
        """Count a dropped frame and tell the end of the line, so the frame is accounted for."""
        self.metrics.drop(reason)
        notice = m.FrameDropped(
            header=m.reply_header(header, m.FrameDropped.SCHEMA),
            stage=self.name,
            reason=reason,
            detail=detail[:200],
        )
        # This service's robot, never the header's: a header cannot choose where things are published.
        self.bus.put(keys.DROPPED, keys.DROPPED.key(self.robot, header.camera), codec.encode(notice))


class Stage(Service):
    """A pipeline stage: one latest-value input topic, processed one message at a time.

    Where the output goes comes from the pipeline description (``deploy/pipeline.toml``): when the stage
    it sends to is scalable, each output goes to one of its live workers. Subclasses implement
    :meth:`process`.
    """

    input_topic: keys.Topic
    output_topic: keys.Topic | None = None

    def setup(self) -> None:
        self.downstream = load_pipeline().dispatch_target(self.name) if self.output_topic else None
        self._dispatcher = Dispatcher(self.bus, self.robot, self.downstream) if self.downstream else None
        if self._dispatcher is not None:
            self._handles.append(self._dispatcher)
        # Sent to this instance by any camera of the robot: the workers are shared by every camera
        # (issue 21); each camera has its own latest slot, so a busy worker drops a camera's older frame
        # for that camera's newer one, never for another camera's.
        key = self.input_topic.worker_key(self.robot, "*", self.instance)
        self.input_channel = self.subscribe(
            self.input_topic,
            key,
            self._process_incoming,
            on_bad=lambda _exc: self.metrics.drop("bad_input"),
            latest=True,
            on_evicted=self._report_stale,
            per_camera=True,
        )
        self.load()

    def load(self) -> None:
        """Load models and other heavy state (called once in setup)."""

    def _report_stale(self, item: Incoming) -> None:
        self.report_drop(item.message.header, "stale", "replaced by a newer message while busy")

    def _process_incoming(self, message, key: str, recv_ns: int) -> None:
        self.metrics.in_progress.labels(self.name, self.instance).inc()
        t0 = time.perf_counter()
        try:
            self.process(message, recv_ns)
        except Exception as exc:  # a bug on one frame must not take the stage down; count and go on
            log.exception("%s: processing frame %s failed", self.name, message.header.frame_id)
            self.report_drop(message.header, "error", f"{type(exc).__name__}: {exc}")
        finally:
            self.metrics.in_progress.labels(self.name, self.instance).dec()
            self.metrics.observe_processing(time.perf_counter() - t0)

    def process(self, message, recv_ns: int) -> None:
        raise NotImplementedError

    def stamp(self, header: m.Header, recv_ns: int, schema: str) -> m.Header:
        """The outgoing header: same frame identity, this stage appended to the timing trail."""
        trail = [
            *header.trail,
            m.StageStamp(stage=self.name, instance=self.instance, recv_ns=recv_ns, pub_ns=time.time_ns()),
        ]
        return m.reply_header(header, schema, trail)

    def publish(self, message, topic: keys.Topic | None = None) -> None:
        """Encode and publish; a dispatched topic goes to one live downstream worker, else it is dropped."""
        topic = topic or self.output_topic
        assert topic is not None
        header: m.Header = message.header
        payload = codec.encode(message)
        # The key's robot is this service's own and the camera one that came in on this robot's key (the
        # input's header was checked against its key): publishers exist only for those.
        base = topic.key(self.robot, header.camera)
        if self._dispatcher is not None and topic is self.output_topic:
            worker = self._dispatcher.choose(header.frame_id, header.camera)
            if worker is None:
                self.bus.put(topic, base, payload)  # observers still see it
                self.report_drop(header, "no_worker", f"no live {self.downstream} instance")
                return
            self.bus.put(topic, topic.worker_key(self.robot, header.camera, worker), payload)
        else:
            self.bus.put(topic, base, payload)
        self.metrics.count_out()
