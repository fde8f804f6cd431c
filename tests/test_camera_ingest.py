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
    timestamp_domain = types.SimpleNamespace(
        hardware_clock="hardware_clock", system_time="system_time", global_time="global_time"
    )

    def __init__(self, script=()):
        self.enabled = []
        self.domain = "global_time"
        self.sensor_age_s = 0.02  # exposure happened this long before the frame reaches us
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

            def get_timestamp(self):  # ms, in the frame's timestamp domain
                if fake.domain == "hardware_clock":
                    return 12345.678  # ms since the device started
                return (time.time() - fake.sensor_age_s) * 1e3

            def get_frame_timestamp_domain(self):
                return fake.domain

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


@pytest.mark.parametrize(
    ("domain", "age_s", "sensor"),
    [
        ("global_time", 0.02, True),
        ("system_time", 0.05, True),
        ("hardware_clock", 0.0, False),
        ("global_time", -5.0, False),
        ("global_time", 30.0, False),
    ],
    ids=["global_time", "system_time", "hardware_clock", "future", "too_old"],
)
def test_realsense_capture_time_is_the_sensor_timestamp(domain, age_s, sensor):
    rs = FakeRealSense()
    rs.domain, rs.sensor_age_s = domain, age_s
    src = RealSenseSource(RealSenseSourceConfig(width=6, height=4), rs=rs)
    before = time.time_ns()
    f = src.read()
    after = time.time_ns()
    if sensor:  # the exposure time, before the frame arrived
        assert before - int(age_s * 1e9) - 5_000_000 <= f.stamp_ns <= after - int(age_s * 1e9) + 5_000_000
        assert src.arrival_stamps == 0
    else:  # no usable sensor clock: the arrival time, counted
        assert before <= f.stamp_ns <= after and src.arrival_stamps == 1


def test_synthetic_capture_time_is_the_end_of_rendering():
    from services.camera_ingest.config import SyntheticSourceConfig

    src = SyntheticSource(SyntheticSourceConfig(width=160, height=120))
    before = time.time_ns()
    f = src.read()
    assert f.source_s > 0
    assert f.stamp_ns >= before + int(f.source_s * 1e9) - 1_000_000  # stamped after the render, not before


def test_folder_preload_hands_out_decoded_frames(tmp_path):
    import cv2

    (tmp_path / "color").mkdir()
    (tmp_path / "depth").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "color" / f"{i}.png"), np.full((4, 6, 3), i, np.uint8))
        cv2.imwrite(str(tmp_path / "depth" / f"{i}.png"), np.full((4, 6), 1000 + i, np.uint16))
    cfg = FolderSourceConfig(path=str(tmp_path), fx=5.0, cx=3.0, cy=2.0, preload=True)
    src = FolderSource(cfg)
    (tmp_path / "color" / "0.png").unlink()  # preloaded: the files are not read again
    frames = [src.read() for _ in range(4)]
    assert [int(f.depth[0, 0]) for f in frames] == [1000, 1001, 1002, 1000]  # loops


def test_camera_publishes_frames_to_live_recognition_workers_only():
    hub = FakeHub()
    got = []
    hub.subscribers.append((keys.FRAME.any_key(), lambda k, p: got.append(k)))
    drops = []
    hub.subscribers.append(
        (keys.DROPPED.any_key(), lambda k, p: drops.append(codec.decode(p, m.FrameDropped)))
    )
    cfg = CameraIngestConfig(
        common=CommonConfig(identity=IdentityConfig(instance="cam-1")), max_frames=3, first_worker_wait_s=0.0
    )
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


def test_camera_waits_for_a_first_worker_so_frame_0_is_not_dropped():
    import threading

    from services.camera_ingest.config import SyntheticSourceConfig

    hub = FakeHub()
    got = []
    hub.subscribers.append((keys.FRAME.any_key(), lambda k, p: got.append(k)))
    cfg = CameraIngestConfig(common=CommonConfig(identity=IdentityConfig(instance="cam-1")))
    cam = CameraIngest(
        cfg, FakeBus(hub), source=SyntheticSource(SyntheticSourceConfig(width=160, height=120))
    )
    token = threading.Timer(
        0.2, lambda: FakeBus(hub).declare_token(keys.liveliness_key("harvester1", "recognition", "r0"))
    )
    token.start()
    cam.start()  # setup waits (up to first_worker_wait_s) for the token
    token.join()
    cam.publish_one()
    assert got and got[0].endswith("/to/r0")
    cam.close()


def test_a_restarted_camera_says_its_skipped_ids_once_and_a_ledger_skips_them():
    from services.camera_ingest.config import SyntheticSourceConfig
    from services.runtime.camera_ledgers import CameraLedgers

    hub = FakeHub()
    said = []
    hub.subscribers.append(
        (keys.FRAMES_SKIPPED.any_key(), lambda k, p: said.append(codec.decode(p, m.FramesSkipped)))
    )
    cfg = CameraIngestConfig(
        common=CommonConfig(identity=IdentityConfig(instance="cam-1")),
        first_worker_wait_s=0.0,
        first_frame_id=20,
        skipped_from_id=9,
    )
    cam = CameraIngest(
        cfg, FakeBus(hub), source=SyntheticSource(SyntheticSourceConfig(width=160, height=120))
    )
    cam.start()
    cam.publish_one()
    cam.publish_one()
    cam.close()
    assert [(s.first_skipped_id, s.last_skipped_id, s.header.frame_id) for s in said] == [(9, 19, 20)]
    ledgers = CameraLedgers(lost_after_s=0.0)
    ledgers.for_camera("cam0").expect_from(8)
    new_epoch = said[0].header.epoch
    assert new_epoch > 0  # the new life says its epoch
    header = m.make_header(m.GraspPoses.SCHEMA, "harvester1", "cam0", 8, 0, epoch=new_epoch - 1)
    ledgers.for_camera("cam0").confirm(new_epoch - 1, next_frame_id=9, first_frame_id=8)  # its camera's word
    ledgers.resolve(header, "processed")  # the earlier life's last frame
    ledgers.skip(said[0])  # the new life starts at 20
    header.epoch = new_epoch
    header.frame_id = 10  # a gap id that does get an outcome still counts
    ledgers.resolve(header, "processed")
    header.frame_id = 21
    ledgers.resolve(header, "processed")
    lost = ledgers.expire()
    assert [(o.frame_id, o.count) for o in lost] == [(20, 1)]  # not 9, 11..19: never sent
    assert ledgers.for_camera("cam0").totals() == {"processed": 3, "lost": 1}


def test_a_first_camera_life_says_nothing_skipped():
    from services.camera_ingest.config import SyntheticSourceConfig

    hub = FakeHub()
    said = []
    hub.subscribers.append((keys.FRAMES_SKIPPED.any_key(), lambda k, p: said.append(k)))
    cfg = CameraIngestConfig(
        common=CommonConfig(identity=IdentityConfig(instance="cam-1")), first_worker_wait_s=0.0
    )
    cam = CameraIngest(
        cfg, FakeBus(hub), source=SyntheticSource(SyntheticSourceConfig(width=160, height=120))
    )
    cam.start()
    cam.close()
    assert said == []


def test_the_camera_s_publish_stamp_is_after_encoding(monkeypatch):
    """Encoding is the camera's work: the frame's trail says it published after encoding ended, so the
    encode time is in the camera's stage time, not in the bus transit."""
    from services.camera_ingest import service as cam_service
    from services.camera_ingest.config import SyntheticSourceConfig

    hub = FakeHub()
    got = []
    hub.subscribers.append((keys.FRAME.any_key(), lambda k, p: got.append(codec.decode(p, m.Frame))))
    encoded_at = []
    real = codec.encode_mutable

    def slow_encode(msg):
        time.sleep(0.05)  # an encode that takes 50 ms
        out = real(msg)
        encoded_at.append(time.time_ns())
        return out

    monkeypatch.setattr(cam_service.codec, "encode", lambda msg: bytes(slow_encode(msg)))
    monkeypatch.setattr(cam_service.codec, "encode_mutable", slow_encode)
    cfg = CameraIngestConfig(
        common=CommonConfig(identity=IdentityConfig(instance="cam-1")), first_worker_wait_s=0.0
    )
    cam = CameraIngest(
        cfg, FakeBus(hub), source=SyntheticSource(SyntheticSourceConfig(width=160, height=120))
    )
    cam.start()
    cam.publish_one()
    cam.close()
    stamp = got[0].header.trail[0]
    assert stamp.stage == "camera_ingest" and stamp.recv_ns == got[0].header.stamp_ns
    assert stamp.pub_ns >= encoded_at[0]  # stamped after the encode ended
    assert stamp.pub_ns - stamp.recv_ns >= 50_000_000
