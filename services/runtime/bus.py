"""The bus every service talks through: Zenoh in production, :class:`FakeBus` in unit tests.

Both implement the same small interface, so service logic is tested without Zenoh:

- ``put(topic, key, payload)``: publish bytes with the topic's QoS (``proto.v1.keys``).
- ``subscribe(key_expr, callback)``: ``callback(key, payload)`` on a bus thread; keep it short.
- ``declare_token(key)``: a liveliness token, gone when the process dies or the token is closed.
- ``watch_liveliness(key_expr, callback)``: ``callback(key, alive)`` for tokens now and later.
"""

from __future__ import annotations

import collections
import functools
import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol

from proto.v1.keys import Delivery, Topic
from services.runtime.config import BusConfig

log = logging.getLogger(__name__)

Callback = Callable[[str, bytes], None]
LivenessCallback = Callable[[str, bool], None]


class Closeable(Protocol):
    def close(self) -> None: ...


class Bus(Protocol):
    def put(self, topic: Topic, key: str, payload: bytes) -> None: ...
    def subscribe(self, key_expr: str, callback: Callback) -> Closeable: ...
    def declare_token(self, key: str) -> Closeable: ...
    def watch_liveliness(self, key_expr: str, callback: LivenessCallback) -> Closeable: ...
    def close(self) -> None: ...


def zenoh_config(cfg: BusConfig):
    """A ``zenoh.Config`` from our BusConfig (explicit endpoints, multicast scouting off by default)."""
    import zenoh

    if cfg.config_file:
        return zenoh.Config.from_file(cfg.config_file)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("transport/link/tx/lease", json.dumps(int(cfg.lease_ms)))
    drop = {
        "wait_before_drop": int(cfg.drop_wait_ms * 1000),
        "max_wait_before_drop_fragments": int(cfg.drop_wait_fragments_ms * 1000),
    }
    conf.insert_json5("transport/link/tx/queue/congestion_control/drop", json.dumps(drop))
    return conf


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters


_big_buffers_kept: bool | None = None


def keep_big_buffers(max_bytes: int = 64 * 1024 * 1024) -> bool:
    """PROCESS-WIDE: let glibc serve payload-sized buffers (a 1.5 MB frame) from its heap and reuse them.

    By default every such ``bytes`` is a fresh mmap: ~400 page faults per frame on each side of a hop,
    about as much time as the copy itself. This changes glibc's allocator for the whole process, so it is
    called once, at a process's start (``services.runtime.entry.service_main``, the bus benchmark), never
    by opening a bus. Returns False where this is not glibc (nothing changes). Idempotent.
    """
    global _big_buffers_kept
    if _big_buffers_kept is not None:
        return _big_buffers_kept
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        _big_buffers_kept = bool(
            libc.mallopt(_M_MMAP_THRESHOLD, max_bytes) and libc.mallopt(_M_TRIM_THRESHOLD, 2 * max_bytes)
        )
    except (OSError, AttributeError):
        _big_buffers_kept = False
    log.info("glibc mallopt (process-wide): mmap threshold %d MiB: %s", max_bytes >> 20, _big_buffers_kept)
    return _big_buffers_kept


class _Handle:
    def __init__(self, close: Callable[[], None]) -> None:
        self._close = close
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close()


# Publishers one session keeps declared (a process publishes on a few keys per camera it serves, and
# serves at most bounds.MAX_CAMERAS): past this the least recently used one is undeclared.
MAX_PUBLISHERS = 256


class ZenohBus:
    """A real Zenoh session. Publishers are declared once per key and reused, at most
    :data:`MAX_PUBLISHERS` (the least recently used is undeclared past that)."""

    def __init__(self, cfg: BusConfig) -> None:
        import zenoh

        self._zenoh = zenoh
        # A client started before its router (systemd, the launcher) retries instead of failing at once.
        deadline = time.monotonic() + cfg.open_timeout_s
        conf = zenoh_config(cfg)
        try:
            shm_enabled = json.loads(conf.get_json("transport/shared_memory/enabled"))
        except Exception:  # a zenoh without the key: let the provider decide
            shm_enabled = True
        while True:
            try:
                self.session = zenoh.open(conf)
                break
            except zenoh.ZError as exc:
                if time.monotonic() > deadline:
                    raise ConnectionError(
                        f"could not open a zenoh session ({cfg.mode}, connect={cfg.connect}) within "
                        f"{cfg.open_timeout_s} s: {exc}"
                    ) from None
                time.sleep(0.2)
        self._publishers: collections.OrderedDict[str, object] = collections.OrderedDict()
        self.publishers_undeclared = 0
        self._lock = threading.Lock()
        self.shm_threshold_bytes = cfg.shm_threshold_bytes
        self.shm_provider = self._shm_provider(cfg, shm_enabled)
        self.shm_puts = 0  # payloads sent in a shared-memory buffer
        self.shm_fallbacks = 0  # big payloads that went as plain bytes because the pool was full

    def _shm_provider(self, cfg: BusConfig, enabled: bool):
        """A shared-memory pool, or None (turned off, off in the zenoh config, or not available here)."""
        if cfg.shm_threshold_bytes <= 0:
            return None
        if not enabled:
            log.info("zenoh shared memory is off in the config: frames go as plain bytes")
            return None
        try:
            return self._zenoh.shm.ShmProvider.default_backend(cfg.shm_pool_bytes)
        except Exception as exc:  # no /dev/shm, a zenoh built without shm, ...
            log.warning("no zenoh shared memory (%s): frames go as plain bytes", exc)
            return None

    def _publisher(self, topic: Topic, key: str):
        with self._lock:
            pub = self._publishers.get(key)
            if pub is not None:
                self._publishers.move_to_end(key)
            else:
                z = self._zenoh
                latest = topic.delivery is Delivery.LATEST
                may_drop = latest or topic.delivery is Delivery.OBSERVED
                pub = self.session.declare_publisher(
                    key,
                    congestion_control=z.CongestionControl.DROP if may_drop else z.CongestionControl.BLOCK,
                    priority=getattr(z.Priority, topic.priority),
                    reliability=z.Reliability.BEST_EFFORT if latest else z.Reliability.RELIABLE,
                    express=not latest,
                )
                self._publishers[key] = pub
                while len(self._publishers) > MAX_PUBLISHERS:
                    _, old = self._publishers.popitem(last=False)
                    self.publishers_undeclared += 1
                    try:
                        old.undeclare()
                    except Exception:  # already gone
                        pass
            return pub

    def put(self, topic: Topic, key: str, payload: bytes) -> None:
        try:
            self._put(topic, key, payload)
        except self._zenoh.ZError:
            with self._lock:
                evicted = key not in self._publishers
            if not evicted:
                raise
            self._put(topic, key, payload)  # its publisher was undeclared under us (past MAX_PUBLISHERS)

    def _put(self, topic: Topic, key: str, payload: bytes) -> None:
        pub = self._publisher(topic, key)
        if self.shm_provider is not None and len(payload) >= self.shm_threshold_bytes:
            try:
                # Never blocks: a full pool (slow subscribers holding buffers) means one plain put.
                buf = self.shm_provider.alloc(len(payload), self._zenoh.shm.GarbageCollect())
            except self._zenoh.ZError:
                self.shm_fallbacks += 1
            else:
                buf[:] = payload  # slice assignment from bytes: the one copy (a memoryview is refused)
                pub.put(buf)
                self.shm_puts += 1
                return
        pub.put(payload)

    def subscribe(self, key_expr: str, callback: Callback) -> Closeable:
        def on_sample(sample) -> None:
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # a bug in a callback must not kill zenoh's thread silently
                log.exception("subscriber callback failed on %s", sample.key_expr)

        sub = self.session.declare_subscriber(key_expr, on_sample)
        return _Handle(sub.undeclare)

    def declare_token(self, key: str) -> Closeable:
        token = self.session.liveliness().declare_token(key)
        return _Handle(token.undeclare)

    def watch_liveliness(self, key_expr: str, callback: LivenessCallback) -> Closeable:
        put = self._zenoh.SampleKind.PUT

        def on_sample(sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == put)
            except Exception:
                log.exception("liveliness callback failed on %s", sample.key_expr)

        sub = self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return _Handle(sub.undeclare)

    def close(self) -> None:
        with self._lock:
            for pub in self._publishers.values():
                try:
                    pub.undeclare()
                except Exception:  # already gone at shutdown
                    pass
            self._publishers.clear()
        self.session.close()


@functools.lru_cache(maxsize=4096)  # bounded: keys and expressions come from the network and the CLI
def _keyexpr(text: str):
    import zenoh

    return zenoh.KeyExpr(text)


def canonical_key_expr(text: str) -> str:
    """``text`` as a canonical Zenoh key expression (``a/**/**`` -> ``a/**``); ValueError if it is none."""
    import zenoh

    try:
        return str(zenoh.KeyExpr.autocanonize(text))
    except zenoh.ZError as exc:
        raise ValueError(f"not a key expression: {text!r} ({exc})") from None


def key_matches(key_expr: str, key: str) -> bool:
    """Whether a subscriber on ``key_expr`` receives a put on ``key``: Zenoh's own rule (``KeyExpr``
    intersection, ``$*`` included, linear in the chunks), so the fake bus and ``replay --topics`` agree with
    the real bus. Something Zenoh refuses as a key expression matches nothing (it could not be published)."""
    import zenoh

    try:
        return _keyexpr(key_expr).intersects(_keyexpr(key))
    except zenoh.ZError:
        return False


class FakeBus:
    """In-process bus with Zenoh's matching rules, delivering synchronously. For unit tests only.

    Several FakeBus objects made with the same ``hub`` see each other, like sessions on one router.
    """

    def __init__(self, hub: FakeHub | None = None) -> None:
        self.hub = hub or FakeHub()
        self.published: list[tuple[str, bytes]] = []

    def put(self, topic: Topic, key: str, payload: bytes) -> None:
        self.published.append((key, payload))
        self.hub.deliver(key, payload)

    def subscribe(self, key_expr: str, callback: Callback) -> Closeable:
        entry = (key_expr, callback)
        self.hub.subscribers.append(entry)
        return _Handle(lambda: self.hub.subscribers.remove(entry))

    def declare_token(self, key: str) -> Closeable:
        self.hub.set_token(key, True)
        return _Handle(lambda: self.hub.set_token(key, False))

    def watch_liveliness(self, key_expr: str, callback: LivenessCallback) -> Closeable:
        entry = (key_expr, callback)
        self.hub.watchers.append(entry)
        for key in list(self.hub.tokens):
            if key_matches(key_expr, key):
                callback(key, True)
        return _Handle(lambda: self.hub.watchers.remove(entry))

    def close(self) -> None:
        pass


class FakeHub:
    def __init__(self) -> None:
        self.subscribers: list[tuple[str, Callback]] = []
        self.watchers: list[tuple[str, LivenessCallback]] = []
        self.tokens: set[str] = set()

    def deliver(self, key: str, payload: bytes) -> None:
        for key_expr, cb in list(self.subscribers):
            if key_matches(key_expr, key):
                cb(key, payload)

    def set_token(self, key: str, alive: bool) -> None:
        (self.tokens.add if alive else self.tokens.discard)(key)
        for key_expr, cb in list(self.watchers):
            if key_matches(key_expr, key):
                cb(key, alive)


def open_bus(cfg: BusConfig) -> Bus:
    return ZenohBus(cfg)
