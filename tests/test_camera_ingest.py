"""Camera ingest: the three sources and the publishing loop on the fake bus."""

from __future__ import annotations

import json
import time
import types

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.camera_ingest.config import CameraIngestConfig, FolderSourceConfig, RealSenseSourceConfig
from services.camera_ingest.service import CameraIngest
from services.camera_ingest.sources import FolderSource, RealSenseSource, SourceError, SyntheticSource
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, IdentityConfig
from services.runtime.paths import data_dir

REDWOOD = data_dir() / "rgbd" / "redwood"


def test_synthetic_source_is_reproducible():
    from services.camera_ingest.config import SyntheticSourceConfig

    a, b = SyntheticSource(SyntheticSourceConfig(seed=3)), SyntheticSource(SyntheticSourceConfig(seed=3))
    fa, fb = a.read(), b.read()
    assert np.array_equal(fa.color, fb.color) and np.array_equal(fa.depth, fb.depth)
    assert fa.color.shape == (480, 640, 3) and fa.depth.dtype == np.uint16
    assert not np.array_equal(a.read().color, fa.color)  # the next frame is a new scene


def test_folder_replay_of_real_rgbd_frames(tmp_path):
    if not REDWOOD.is_dir():
        pytest.skip(f"{REDWOOD} not found: set POMONA_DATA_DIR to the shared data folder")
    src = FolderSource(
        FolderSourceConfig(path=str(REDWOOD), fx=525.0, fy=525.0, cx=319.5, cy=239.5, loop=False)
    )
    frames = [src.read() for _ in range(5)]
    assert src.read() is None  # once, not looping
    f = frames[0]
    assert f.color.shape == (480, 640, 3) and f.depth.dtype == np.uint16 and f.intrinsics.fx == 525.0
    assert (f.depth > 0).mean() > 0.5  # a real sensor: mostly valid, some holes
    looping = FolderSource(FolderSourceConfig(path=str(REDWOOD), fx=525.0, fy=525.0, cx=319.5, cy=239.5))
    assert all(looping.read() is not None for _ in range(7))


def test_folder_source_errors_name_the_problem(tmp_path):
    with pytest.raises(SourceError, match="not a directory"):
        FolderSource(FolderSourceConfig(path=str(tmp_path / "nope")))
    (tmp_path / "color").mkdir()
    (tmp_path / "depth").mkdir()
    with pytest.raises(SourceError, match="0 images"):
        FolderSource(FolderSourceConfig(path=str(tmp_path)))
    import cv2

    cv2.imwrite(str(tmp_path / "color" / "0.png"), np.zeros((4, 6, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "depth" / "0.png"), np.zeros((4, 6), np.uint16))
    with pytest.raises(SourceError, match="intrinsics"):
        FolderSource(FolderSourceConfig(path=str(tmp_path)))
    (tmp_path / "intrinsics.json").write_text(
        json.dumps({"fx": 5, "fy": 5, "cx": 3, "cy": 2, "width": 6, "height": 4})
    )
    assert FolderSource(FolderSourceConfig(path=str(tmp_path))).read().intrinsics.width == 6


class FakeRealSense:
    """The surface of pyrealsense2 that RealSenseSource uses, with a 4x6 device."""

    stream = types.SimpleNamespace(color="color", depth="depth")
    format = types.SimpleNamespace(rgb8="rgb8", z16="z16")

    def __init__(self, script=()):
        self.enabled = []
        self.started = self.stopped = False
        self.aligned_to = None
        self.script = list(script)  # per wait_for_frames: "ok", "no_depth" or "timeout"; then "ok"

    def config(self):
        fake = self

        class Config:
            def enable_stream(self, *a):
                fake.enabled.append(a)

            def enable_device(self, serial):
                fake.enabled.append(("device", serial))

        return Config()

    def pipeline(self):
        fake = self

        class Frame:
            def __init__(self, data):
                self.data = data

            def get_data(self):
                return self.data

            def __bool__(self):
                return True

        class Frames:
            def __init__(self, with_depth=True):
                self.with_depth = with_depth

            def get_color_frame(self):
                return Frame(np.full((4, 6, 3), 7, np.uint8))

            def get_depth_frame(self):
                return Frame(np.full((4, 6), 1234, np.uint16)) if self.with_depth else None

        class Profile:
            def get_device(self):
                return types.SimpleNamespace(
                    first_depth_sensor=lambda: types.SimpleNamespace(get_depth_scale=lambda: 0.001)
                )

            def get_stream(self, s):
                intr = types.SimpleNamespace(
                    fx=600.0, fy=601.0, ppx=3.0, ppy=2.0, width=6, height=4, coeffs=[0.0] * 5
                )
                return types.SimpleNamespace(
                    as_video_stream_profile=lambda: types.SimpleNamespace(get_intrinsics=lambda: intr)
                )

        class Pipeline:
            def start(self, config):
                fake.started = True
                return Profile()

            def wait_for_frames(self):
                step = fake.script.pop(0) if fake.script else "ok"
                if step == "timeout":
                    raise RuntimeError("Frame didn't arrive within 5000")
                return Frames(with_depth=step != "no_depth")

            def stop(self):
                fake.stopped = True

        return Pipeline()

    def align(self, to):
        self.aligned_to = to
        return types.SimpleNamespace(process=lambda frames: frames)


def test_realsense_source_with_a_fake_device():
    rs = FakeRealSense()
    src = RealSenseSource(RealSenseSourceConfig(width=6, height=4, fps=30, serial="123"), rs=rs)
    f = src.read()
    assert rs.started and rs.aligned_to == "color"  # depth aligned to colour
    assert ("device", "123") in rs.enabled and ("color", 6, 4, "rgb8", 30) in rs.enabled
    assert f.depth_scale_m == 0.001 and f.intrinsics.fx == 600.0 and f.intrinsics.cy == 2.0
    assert f.color.shape == (4, 6, 3) and int(f.depth[0, 0]) == 1234
    src.close()
    assert rs.stopped


def test_a_missed_realsense_frame_is_counted_and_the_camera_goes_on():
    """A frameset without depth, or a timeout, is one missed frame, not the end of the stream."""
    rs = FakeRealSense(script=["ok", "no_depth", "timeout", "ok"])
    src = RealSenseSource(RealSenseSourceConfig(width=6, height=4, fps=30), rs=rs)
    hub = FakeHub()
    got = []
    hub.subscribers.append((keys.FRAME.any_key(), lambda k, p: got.append(codec.decode(p, m.Frame))))
    FakeBus(hub).declare_token(keys.liveliness_key("harvester1", "recognition", "r0"))
    cfg = CameraIngestConfig(common=CommonConfig(identity=IdentityConfig(instance="cam-1")), rate_hz=1000.0)
    cam = CameraIngest(cfg, FakeBus(hub), source=src)
    cam.start()
    for _ in range(4):
        cam.step()
        time.sleep(0.002)
    assert not cam.exhausted
    assert [f.header.frame_id for f in got] == [0, 1]  # ids stay consecutive: nothing was lost on the bus
    missed = cam.metrics.registry.get_sample_value(
        "pomona_frames_dropped_total",
        {"service": "camera_ingest", "instance": "cam-1", "reason": "camera_missed"},
    )
    assert missed == 2
    cam.close()


def test_camera_publishes_frames_to_live_recognition_workers_only():
    hub = FakeHub()
    got = []
    hub.subscribers.append((keys.FRAME.any_key(), lambda k, p: got.append(k)))
    drops = []
    hub.subscribers.append(
        (keys.DROPPED.any_key(), lambda k, p: drops.append(codec.decode(p, m.FrameDropped)))
    )
    cfg = CameraIngestConfig(common=CommonConfig(identity=IdentityConfig(instance="cam-1")), max_frames=3)
    from services.camera_ingest.config import SyntheticSourceConfig

    cam = CameraIngest(
        cfg, FakeBus(hub), source=SyntheticSource(SyntheticSourceConfig(width=160, height=120))
    )
    cam.start()
    cam.publish_one()  # no recognition worker yet: counted as dropped, visible to observers
    FakeBus(hub).declare_token(keys.liveliness_key("harvester1", "recognition", "r0"))
    FakeBus(hub).declare_token(keys.liveliness_key("harvester1", "recognition", "r1"))
    cam.publish_one()
    cam.publish_one()
    assert [d.reason for d in drops] == ["no_worker"]
    assert got[1].endswith("/to/r1") and got[2].endswith("/to/r0")  # frame 1 -> r1, frame 2 -> r0
    cam.close()
