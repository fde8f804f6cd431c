"""Frames compressed for a link (issue 34): JPEG colour, lossless zstd depth, chosen by where the worker
is; hostile compressed images are one DecodeError (bad_image), counted, and the stage goes on."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m
from services.camera_ingest.config import CameraIngestConfig, SyntheticSourceConfig
from services.camera_ingest.service import CameraIngest
from services.camera_ingest.sources import SyntheticSource
from services.recognition.config import RecognitionConfig
from services.recognition.service import Recognition
from services.runtime import metrics as mn
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, IdentityConfig
from services.runtime.image_transport import (
    FrameCodec,
    LinkCompression,
    decompress,
    is_remote,
    jpeg_size,
    place_of_instance,
)
from tests.test_services_fakebus import FakeDasnet, collect, common, counter, started

ROBOT = "harvester1"


def synthetic_frame(seed: int = 3) -> m.Frame:
    from services.orchard_sim import CameraConfig, SceneConfig, render_frame

    cam = CameraConfig(width=160, height=120, fx=154.0, fy=154.0, cx=79.5, cy=59.5)
    f = render_frame(SceneConfig(camera=cam), seed)
    return m.Frame(
        header=m.make_header(m.Frame.SCHEMA, ROBOT, "cam0", 7, time.time_ns()),
        color=f.color,
        depth=f.depth_mm.astype(np.uint16),
        intrinsics=m.CameraIntrinsics(fx=154.0, fy=154.0, cx=79.5, cy=59.5, width=160, height=120),
    )


def test_round_trip_depth_exact_colour_close_and_smaller():
    raw = synthetic_frame()
    z = FrameCodec(LinkCompression(jpeg_quality=90)).compress(raw)
    assert z.compressed and z.color.size == 0 and z.depth.size == 0
    wire = codec.encode(z)
    assert len(wire) < len(codec.encode(raw)) / 2
    back = decompress(codec.decode(wire, m.Frame))
    assert not back.compressed
    assert np.array_equal(back.depth, raw.depth)  # lossless
    err = back.color.astype(float) - raw.color
    psnr = 10 * np.log10(255**2 / np.mean(err**2))
    assert psnr > 27, psnr  # q90 on a small, leafy synthetic frame: ~30 dB
    assert decompress(raw) is raw  # a raw frame passes as it is


def test_jpeg_size_read_from_the_header():
    import cv2

    _ok, jpeg = cv2.imencode(".jpg", np.zeros((33, 47, 3), np.uint8))
    assert jpeg_size(jpeg.tobytes()) == (33, 47, 3)
    with pytest.raises(ValueError):
        jpeg_size(b"\x89PNG....")


def _bad(z: m.Frame, **change) -> m.Frame:
    return dataclasses.replace(z, **change)


@pytest.mark.parametrize(
    "mutate",
    [
        lambda z: _bad(z, color_jpeg=z.color_jpeg[:40]),  # truncated before its size
        lambda z: _bad(z, color_jpeg=np.frombuffer(b"\xff\xd8garbage" * 9, np.uint8)),
        lambda z: _bad(z, intrinsics=dataclasses.replace(z.intrinsics, width=320, height=240)),
        lambda z: _bad(z, depth_zstd=z.depth_zstd[:-10]),
        lambda z: _bad(z, depth_zstd=np.frombuffer(b"not zstd at all", np.uint8)),
    ],
)
def test_a_hostile_compressed_frame_is_one_decode_error(mutate):
    z = FrameCodec(LinkCompression()).compress(synthetic_frame())
    with pytest.raises(DecodeError) as e:
        decompress(mutate(z))
    assert e.value.reason == mn.BAD_IMAGE


def test_a_depth_bomb_is_refused_before_it_is_inflated():
    import zstandard

    z = FrameCodec(LinkCompression()).compress(synthetic_frame())
    bomb = zstandard.ZstdCompressor().compress(bytes(64 * 1024 * 1024))
    with pytest.raises(DecodeError, match="declares"):
        decompress(_bad(z, depth_zstd=np.frombuffer(bomb, np.uint8)))


def test_a_half_compressed_frame_is_refused_by_the_codec():
    z = FrameCodec(LinkCompression()).compress(synthetic_frame())
    with pytest.raises(DecodeError):
        codec.decode(codec.encode(_bad(z, depth_zstd=None)), m.Frame)


def test_where_a_worker_is_comes_from_its_instance_name():
    assert place_of_instance("recognition", "recognition-compute-0") == "compute"
    assert place_of_instance("recognition", "recognition-jetson-01-2") == "jetson-01"  # systemd: %l-%i
    assert place_of_instance("recognition", "recognition-0") == ""  # one box
    assert is_remote("sensor", "recognition", "recognition-compute-0")
    assert not is_remote("sensor", "recognition", "recognition-sensor-1")
    assert not is_remote("sensor", "recognition", "recognition-0")
    assert not is_remote("", "recognition", "recognition-compute-0")
    with pytest.raises(ValueError):
        LinkCompression(compress="sometimes")
    with pytest.raises(ValueError):
        LinkCompression(jpeg_subsampling="4:1:1")


@pytest.mark.parametrize(
    ("worker", "how", "compressed"),
    [
        ("recognition-compute-0", "remote", True),
        ("recognition-sensor-0", "remote", False),
        ("recognition-compute-0", "never", False),
        ("recognition-sensor-0", "always", True),
    ],
)
def test_the_camera_compresses_only_for_another_box(worker, how, compressed):
    hub = FakeHub()
    got = collect(hub, keys.FRAME.any_key())
    FakeBus(hub).declare_token(keys.liveliness_key(ROBOT, "recognition", worker))
    ident = IdentityConfig(robot=ROBOT, camera="cam0", instance="camera_ingest-sensor-0")
    cfg = CameraIngestConfig(common=CommonConfig(identity=ident), rate_hz=1000.0, max_frames=2,
                             link=LinkCompression(compress=how))  # fmt: skip
    src = SyntheticSource(SyntheticSourceConfig(width=160, height=120))
    cam = started(CameraIngest(cfg, FakeBus(hub), source=src))
    for _ in range(3):
        cam.step()
        time.sleep(0.002)
    frames = [codec.decode(p, m.Frame) for k, p in got]
    assert len(frames) == 2 and all(k.endswith(f"/to/{worker}") for k, _ in got)
    assert [f.compressed for f in frames] == [compressed] * 2
    cam.close()


def test_recognition_takes_compressed_frames_and_counts_bad_ones():
    hub = FakeHub()
    drops = collect(hub, keys.DROPPED.any_key())
    FakeBus(hub).declare_token(keys.liveliness_key(ROBOT, "cloud_processing", "c1"))
    out = collect(hub, keys.DETECTIONS.worker_key(ROBOT, "cam0", "c1"))
    model = FakeDasnet()
    rec = started(Recognition(RecognitionConfig(common=common("r1")), FakeBus(hub), model=model))
    in_key = keys.FRAME.worker_key(ROBOT, "cam0", "r1")
    raw = synthetic_frame()
    z = FrameCodec(LinkCompression()).compress(raw)
    hub.deliver(in_key, codec.encode(z))
    rec.step()
    det = codec.decode(out[0][1], m.Detections)
    assert (det.image_width, det.image_height) == (160, 120)
    crop = det.instances[0].depth  # the depth under the box: the lossless one, pixel for pixel
    assert np.array_equal(crop.depth, raw.depth[crop.y0 : crop.y0 + crop.depth.shape[0],
                                                 crop.x0 : crop.x0 + crop.depth.shape[1]])  # fmt: skip
    bad = dataclasses.replace(z, color_jpeg=z.color_jpeg[:50])
    bad.header = dataclasses.replace(z.header, frame_id=8)
    hub.deliver(in_key, codec.encode(bad))
    rec.step()
    assert counter(rec, "pomona_bad_messages_total", reason=mn.BAD_IMAGE) == 1
    assert [codec.decode(p, m.FrameDropped).reason for _, p in drops] == [mn.BAD_IMAGE]
    assert model.calls == 1
    rec.close()


def test_a_link_frame_larger_than_the_deployment_s_cameras_is_refused_before_decoding(monkeypatch):
    """Issue 45: a frame whose intrinsics say 8192x8192 decoded to ~540 MB across the stages. The bound is
    the deployment's (common.max_frame_width/height, default 1920x1080), checked before any decoding."""
    import cv2

    intr = m.CameraIntrinsics(fx=500.0, fy=500.0, cx=1000, cy=500, width=2000, height=1000)
    big = dataclasses.replace(
        synthetic_frame(),
        color=np.zeros((1000, 2000, 3), np.uint8),
        depth=np.zeros((1000, 2000), np.uint16),
        intrinsics=intr,
    )
    z = FrameCodec(LinkCompression(compress="always")).compress(big)
    calls = []
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(1))  # never reached
    with pytest.raises(DecodeError, match="larger than 1920x1080") as err:
        decompress(z)
    assert err.value.reason == mn.BAD_IMAGE and calls == []
    small = FrameCodec(LinkCompression(compress="always")).compress(synthetic_frame())  # 160x120
    with pytest.raises(DecodeError, match="larger than 100x100"):
        decompress(small, (100, 100))
