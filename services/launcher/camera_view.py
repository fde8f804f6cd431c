"""What an :class:`~services.launcher.observer.Observer` knows of one camera: its lives and its view."""

from __future__ import annotations

from collections import Counter, OrderedDict, deque
from dataclasses import dataclass

from proto.v1 import messages as m
from services.runtime.camera_ledgers import CameraLedgers

MAX_CAMERA_LIVES = 256  # camera lives remembered by an Observer (a run has a handful)


@dataclass
class CameraLife:
    """One camera life (epoch) as the bus told this Observer: the camera's own CameraStatus, and the
    highest frame id an outcome named (a life killed outright sent frames after its last status)."""

    epoch: int
    first_frame_id: int = 0
    next_frame_id: int = 0  # ids first_frame_id..next_frame_id - 1 were sent, by the last status
    frames_sent: int = 0
    final: bool = False  # the life said its last count (it stopped cleanly)
    heard: bool = False  # a CameraStatus came: only the camera's own lives count (not a stray epoch)
    max_seen_id: int = -1
    ended: bool = False  # its end told to the ledger (its ids up to last_id() exist)

    def sent(self) -> int:
        """Frames this life sent: its own count, or for a life killed before its final word, at least up to
        the highest id anyone answered."""
        if self.final:
            return self.frames_sent
        return max(self.frames_sent, self.max_seen_id + 1 - self.first_frame_id)

    def last_id(self) -> int:
        return self.first_frame_id + self.sent() - 1


class CameraView:
    """What an :class:`Observer` knows of one camera: its ledger, its lives, its latencies and counts."""

    def __init__(self, ledgers: CameraLedgers, camera: str, window: int) -> None:
        self.camera = camera
        self.ledger = ledgers.for_camera(camera)
        self.e2e_s: deque[float] = deque(maxlen=window)
        self.stage_s: dict[str, deque[float]] = {}
        self.processed_at: deque[float] = deque(maxlen=window)
        self.poses: deque[m.GraspPoses] = deque(maxlen=window)
        self.lost_ids: deque[int] = deque(maxlen=window)  # frames declared lost, latest last
        self.n_processed = 0
        self.over_budget = 0
        self.n_grasps = 0
        self.duplicates = 0  # outcomes for a frame already resolved: a frame processed twice would show here
        self.arm: Counter = Counter()
        self.by_instance: Counter = Counter()  # processed frames per stage instance (from their trails)
        self.last_id_by_instance: dict[str, int] = {}  # the newest processed frame id each instance took
        self.first_processed_s: float | None = None  # monotonic times of the first and last processed frame
        self.last_processed_s: float | None = None
        # The camera's lives this Observer heard of, first heard first (its count, per life, on the bus).
        self.lives: OrderedDict[int, CameraLife] = OrderedDict()
