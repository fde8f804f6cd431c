"""What every camera source hands the camera loop, whatever the camera: the frame, the source protocol and
its two errors (its own module, so that each source imports it without importing the others)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from proto.v1 import messages as m

__all__ = ["MissedFrameError", "RawFrame", "Source", "SourceError"]


@dataclass
class RawFrame:
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) uint16, aligned to colour; 0 = no reading
    depth_scale_m: float
    intrinsics: m.CameraIntrinsics
    stamp_ns: int  # capture time: when the image exists (sensor timestamp, end of rendering)
    T_base_camera: np.ndarray | None = None  # (4, 4) the camera's pose at capture when the source knows it
    truth: m.SimTruth | None = None  # simulation only (header filled in by the service)
    source_s: float = 0.0  # time the source spent making the image (rendering, decoding), before stamp_ns


class Source(Protocol):
    def read(self) -> RawFrame | None: ...
    def close(self) -> None: ...


class SourceError(ValueError):
    pass


class MissedFrameError(Exception):
    """No frame this time, but the source is not exhausted (the camera loop counts it and reads on)."""
