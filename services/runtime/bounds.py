"""What values from the network may make a service keep, and how much (issue 30).

Every dict, set, deque or label set whose keys come off the bus is bounded here or by a constant named
next to it, and what is refused past a bound is counted (``pomona_bad_messages_total{reason}``, the reasons
in ``services.runtime.metrics``). docs/deploy.md has the table of bounds.

- Names: a header's ``robot`` and ``camera`` are key chunks, so ``[A-Za-z0-9_-]{1,64}``, and equal to the
  key the message came on (``pomona/<robot>/<camera>/...``); else the message is ``bad_input``.
- Cameras: a shared worker serves the cameras that speak, at most :data:`MAX_CAMERAS` at a time; one
  silent for :data:`CAMERA_IDLE_S` makes room (:class:`BoundedNames`).
"""

from __future__ import annotations

import re
import threading
import time
from collections import OrderedDict

from proto.v1 import keys

NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")

MAX_CAMERAS = 32  # cameras one process accounts for or serves at a time (a robot has a handful)
CAMERA_IDLE_S = 60.0  # a camera silent this long gives its place to another
MAX_LIVE_TOKENS = 1024  # liveliness tokens one process keeps (a robot runs a few dozen instances)
MAX_TRAIL_NAMES = 64  # distinct stage instances a process keeps figures for (the launcher's per-instance)


def valid_name(name: object) -> bool:
    return isinstance(name, str) and NAME_RE.fullmatch(name) is not None


def key_names(key: str) -> tuple[str, str] | None:
    """``(robot, camera)`` of a ``pomona/<robot>/<camera>/...`` key, or None when the key is not one."""
    parts = key.split("/", 3)
    if len(parts) < 4 or parts[0] != keys.PREFIX:
        return None
    return parts[1], parts[2]


def header_fault(header, key: str) -> str | None:
    """Why a message's header may not be taken as it came on ``key`` (None: it may). The names must be
    valid and be the key's own: a frame put on harvester1's key naming robot ``x`` would otherwise be
    republished under ``pomona/x/...`` and open a ledger, a publisher and label series for ``x``."""
    robot, camera = getattr(header, "robot", None), getattr(header, "camera", None)
    if not valid_name(robot) or not valid_name(camera):
        return f"header names robot={str(robot)[:70]!r} camera={str(camera)[:70]!r} are not [A-Za-z0-9_-]{{1,64}}"
    names = key_names(key)
    if names is not None and names != (robot, camera):
        return f"header says {robot}/{camera}, the key {names[0]}/{names[1]}"
    return None


class BoundedNames:
    """At most ``max_names`` names, each kept while it keeps coming (``idle_s``): a new name past the
    bound takes the place of the longest-silent one if that one is idle, else it is refused. So a flood
    of invented names costs ``max_names`` entries, and never pushes out a name still in use."""

    def __init__(self, max_names: int = MAX_CAMERAS, idle_s: float = CAMERA_IDLE_S) -> None:
        self.max_names, self.idle_s = max_names, idle_s
        self._seen: OrderedDict[str, float] = OrderedDict()  # name -> last seen (monotonic s), oldest first
        self._lock = threading.Lock()
        self.refused = 0

    def admit(self, name: str, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        with self._lock:
            if name in self._seen:
                self._seen[name] = now
                self._seen.move_to_end(name)
                return True
            if len(self._seen) >= self.max_names:
                oldest, seen = next(iter(self._seen.items()))
                if now - seen < self.idle_s:
                    self.refused += 1
                    return False
                del self._seen[oldest]
            self._seen[name] = now
            return True

    def __contains__(self, name: str) -> bool:
        with self._lock:
            return name in self._seen

    def __len__(self) -> int:
        with self._lock:
            return len(self._seen)

    def names(self) -> list[str]:
        with self._lock:
            return list(self._seen)


def bounded_key(store: dict, key, max_keys: int, other="other"):
    """``key`` if ``store`` has it or has room for it, else ``other`` (a fixed catch-all)."""
    return key if key in store or len(store) < max_keys else other
