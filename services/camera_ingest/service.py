from __future__ import annotations

import logging
import time

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.camera_ingest.config import CameraIngestConfig
from services.camera_ingest.sources import RawFrame, Source, make_source
from services.runtime.bus import Bus
from services.runtime.service import Dispatcher, Service

log = logging.getLogger(__name__)


def build_frame(
    raw: RawFrame, robot: str, camera: str, frame_id: int, instance: str, T_base_camera: np.ndarray | None
) -> m.Frame:
    trail = [
        m.StageStamp(stage="camera_ingest", instance=instance, recv_ns=raw.stamp_ns, pub_ns=time.time_ns())
    ]
    return m.Frame(
        header=m.make_header(m.Frame.SCHEMA, robot, camera, frame_id, raw.stamp_ns, trail),
        color=raw.color,
        depth=raw.depth,
        depth_scale_m=raw.depth_scale_m,
        intrinsics=raw.intrinsics,
        T_base_camera=T_base_camera,
    )


class CameraIngest(Service):
    name = "camera_ingest"

    def __init__(self, cfg: CameraIngestConfig, bus: Bus | None = None, source: Source | None = None) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.source = source
        self.frame_id = 0
        self.T_base_camera = np.array(cfg.T_base_camera, float) if cfg.T_base_camera else None
        self._next_s = 0.0
        self.exhausted = False

    def setup(self) -> None:
        if self.source is None:
            self.source = make_source(self.cfg.source, self.cfg)
        self.dispatcher = Dispatcher(self.bus, self.robot, "recognition")
        self._handles.append(self.dispatcher)

    def publish_one(self) -> bool:
        raw = self.source.read()
        if raw is None:
            return False
        t0 = time.perf_counter()
        frame = build_frame(raw, self.robot, self.camera, self.frame_id, self.instance, self.T_base_camera)
        self.frame_id += 1
        payload = codec.encode(frame)
        worker = self.dispatcher.choose(frame.header.frame_id)
        if worker is None:
            self.bus.put(keys.FRAME, self.key(keys.FRAME), payload)
            self.report_drop(frame.header, "no_worker", "no live recognition instance")
        else:
            self.bus.put(keys.FRAME, keys.FRAME.worker_key(self.robot, self.camera, worker), payload)
            self.metrics.count_out()
        self.metrics.observe_processing(time.perf_counter() - t0)
        return True

    def step(self) -> None:
        if self.exhausted or (self.cfg.max_frames and self.frame_id >= self.cfg.max_frames):
            self.stop_event.wait(0.1)
            return
        now = time.monotonic()
        if now < self._next_s:
            self.stop_event.wait(min(0.1, self._next_s - now))
            return
        # Fixed-rate schedule; if we fall behind we skip ahead rather than burst.
        self._next_s = max(self._next_s + 1.0 / self.cfg.rate_hz, now)
        if not self.publish_one():
            log.info("source exhausted after %d frames", self.frame_id)
            self.exhausted = True

    def teardown(self) -> None:
        if self.source is not None:
            self.source.close()
