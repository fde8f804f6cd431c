"""One :class:`~services.runtime.accounting.FrameLedger` per camera, for the pose consumer, the monitor
and the launcher's Observer: frame ids are per camera, and only the deployment's cameras are accounted."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable

from proto.v1 import messages as m
from services.runtime import metrics as mn
from services.runtime.accounting import FrameLedger, Outcome
from services.runtime.bounds import MAX_CAMERAS, valid_name


class CameraLedgers:
    """One :class:`FrameLedger` per camera (frame ids are per camera): only for ``cameras`` when given
    (the deployment's), else for at most ``max_cameras`` valid names; a message about any other camera
    is refused and counted in ``refused`` (a publisher inventing names costs nothing)."""

    def __init__(
        self,
        lost_after_s: float = 3.0,
        cameras: tuple[str, ...] | list[str] | None = None,
        max_cameras: int = MAX_CAMERAS,
        confirm_lives: bool = True,
        on_count: Callable[[str, str, str, str, int], None] | None = None,
    ) -> None:
        self.lost_after_s = lost_after_s
        self.cameras = None if cameras is None else frozenset(cameras)
        self.max_cameras = max_cameras
        self.confirm_lives = confirm_lives
        self.on_count = on_count  # (camera, outcome, stage, reason, n)
        self._ledgers: dict[str, FrameLedger] = {}
        self.refused: Counter = Counter()  # reason -> messages about a camera not taken
        self._lock = threading.Lock()

    def for_camera(self, camera: str) -> FrameLedger:
        led = self.get(camera)
        if led is None:
            raise KeyError(f"camera {camera!r} is not accounted here ({self.refused})")
        return led

    def get(self, camera: str) -> FrameLedger | None:
        """The camera's ledger (made on first use), or None for a camera not taken (counted)."""
        with self._lock:
            led = self._ledgers.get(camera)
            if led is None:
                if self.cameras is not None and camera not in self.cameras:
                    self.refused[mn.BAD_INPUT] += 1
                    return None
                if not valid_name(camera):
                    self.refused[mn.BAD_INPUT] += 1
                    return None
                if len(self._ledgers) >= self.max_cameras:
                    self.refused[mn.TOO_MANY_CAMERAS] += 1
                    return None
                sink = self.on_count
                led = self._ledgers[camera] = FrameLedger(
                    lost_after_s=self.lost_after_s,
                    confirm_lives=self.confirm_lives,
                    on_count=None if sink is None else lambda o, st, r, n: sink(camera, o, st, r, n),
                )
            return led

    def skip(self, msg: m.FramesSkipped) -> None:
        """A restarted camera's announced gap: those ids were never sent, so none of them is lost. Said
        by the camera on its own key when its life starts (at ``header.frame_id``): it confirms the life."""
        led = self.get(msg.header.camera)
        if led is not None:
            if msg.header.epoch:
                led.confirm(msg.header.epoch, msg.header.frame_id, msg.header.frame_id)
            led.skip(msg.first_skipped_id, msg.last_skipped_id, msg.header.epoch or None)

    def camera_status(self, msg: m.CameraStatus) -> bool:
        """The camera's own count of a life (``CameraStatus``): confirms the life and makes its frames
        known. A count that does not add up (ids ``first..next - 1`` are ``frames_sent`` frames) is
        refused (False, counted)."""
        h = msg.header
        led = self.get(h.camera)
        if led is None:
            return False
        if h.frame_id - msg.first_frame_id != msg.frames_sent:
            with self._lock:
                self.refused[mn.BAD_INPUT] += 1
            return False
        return led.confirm(h.epoch, h.frame_id, msg.first_frame_id, final=msg.final)

    def frame_seen(self, header: m.Header) -> None:
        """A frame on the camera's own key (an observer that takes frames): its life exists."""
        led = self.get(header.camera)
        if led is not None:
            led.confirm(header.epoch, header.frame_id + 1)

    def resolve(self, header: m.Header, outcome: str, stage: str = "", reason: str = "") -> Outcome | None:
        led = self.get(header.camera)
        if led is None:
            return None
        return led.resolve(header.frame_id, outcome, stage, reason, epoch=header.epoch)

    def take_refused(self) -> Counter:
        """What was refused (by reason) since the last call, here and in every camera's ledger: for
        ``pomona_bad_messages_total``."""
        with self._lock:
            total = Counter(self.refused)
            ledgers = list(self._ledgers.values())
        for led in ledgers:
            with led._lock:
                total.update(led.refused)
        new = total - getattr(self, "_reported", Counter())
        self._reported = total
        return new

    def expire(self, final: bool = False) -> list[Outcome]:
        with self._lock:
            ledgers = list(self._ledgers.values())
        return [o for led in ledgers for o in led.expire(final=final)]
