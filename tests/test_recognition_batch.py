"""Recognition batching across cameras (issue #34): the batch axis of the Dasnet export, ``detect_batch``
(one session call gives what single calls give) and the service running the frames waiting in its inbox
in one call, each frame's Detections published as before."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from exporters.dasnet.config import DasnetConfig, NetConfig  # noqa: E402
from proto import codec  # noqa: E402
from proto.v1 import keys  # noqa: E402
from proto.v1 import messages as m  # noqa: E402
from services.recognition.config import RecognitionConfig, ScalePolicy  # noqa: E402
from services.recognition.model import DasnetModel  # noqa: E402
from services.recognition.service import Recognition  # noqa: E402
from services.runtime import metrics as mn  # noqa: E402
from services.runtime.bus import FakeBus, FakeHub  # noqa: E402
from services.runtime.config import CommonConfig, IdentityConfig  # noqa: E402

ROBOT = "harvester1"
TINY = NetConfig(
    depth=18, width=8, fpn_channels=16, head_channels=16, mask_size=8, mask_hidden=16, input_size=128
)


def _export(path: Path, batched: bool, protos: bool = False) -> Path:
    from exporters.dasnet import export
    from exporters.dasnet.model import Dasnet, DasnetExport
    from exporters.onnx_common import write_metadata

    torch.manual_seed(0)
    net_cfg = dataclasses.replace(TINY, image_scale=0.5)
    if protos:
        net_cfg = dataclasses.replace(
            net_cfg, mask_head="protos", mask_protos=4, mask_channels=8, proto_channels=8
        )
    cfg = DasnetConfig(name="tiny", net=net_cfg)
    cfg.train.synth_frames = 0
    wrap = DasnetExport(Dasnet(cfg.net).eval(), batched=batched).eval()
    export.to_onnx(wrap, cfg.net.input_size, path, dynamic=True)
    diff = export.parity(wrap, path, 128, n=2)
    assert diff["scores"] < 1e-4 and diff["boxes"] < 1e-2, diff
    write_metadata(path, export.metadata(cfg, None, 0.3, None))
    return path


@pytest.fixture(scope="module")
def graphs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("batch")
    return {
        "batched": _export(d / "batched.onnx", True),
        "old": _export(d / "old.onnx", False),
        "protos": _export(d / "protos.onnx", True, protos=True),
    }


class CountingSession:
    """The model's onnxruntime session, counting its calls and the batch of each."""

    def __init__(self, session) -> None:
        self.session, self.batches = session, []

    def run(self, names, feed):
        self.batches.append(next(iter(feed.values())).shape[0])
        return self.session.run(names, feed)

    def __getattr__(self, name):
        return getattr(self.session, name)


def _frames(n: int, h: int = 240, w: int = 320) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def _same(a, b) -> None:
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(a.boxes_xyxy, b.boxes_xyxy, atol=1e-3)
    np.testing.assert_allclose(a.scores, b.scores, atol=1e-5)
    assert np.array_equal(a.class_ids, b.class_ids)
    for ma, mb in zip(a.masks, b.masks):
        assert (ma.x0, ma.y0) == (mb.x0, mb.y0) and np.array_equal(ma.mask, mb.mask)


@pytest.mark.parametrize("name", ["batched", "protos"])
def test_a_batch_of_two_gives_what_two_single_calls_give(graphs, name):
    model = DasnetModel.load(graphs[name], intra_op_threads=1, score_threshold=0.0)
    assert model.batched and model.mode == "native"
    frames = _frames(2)
    single = [model.detect(f) for f in frames]
    model.session = CountingSession(model.session)
    got = model.detect_batch(frames)
    assert model.session.batches == [2]  # one call for both
    for a, b in zip(got, single):
        _same(a, b)
    assert not np.array_equal(got[0].scores, got[1].scores)  # two images, not one twice


def test_frames_are_grouped_by_their_network_size(graphs):
    model = DasnetModel.load(graphs["batched"], intra_op_threads=1, score_threshold=0.0)
    model.session = CountingSession(model.session)
    big = _frames(2, 480, 640)
    frames = [*_frames(1), *big]
    # 320x240 at the model's 0.5 and 640x480 at 0.25 are the same network size: one call; 640x480 at
    # the model's scale is not
    got = model.detect_batch(frames, scales=[None, 0.25, None])
    assert sorted(model.session.batches) == [1, 2]
    _same(got[0], model.detect(frames[0]))
    _same(got[1], model.detect(big[0], scale=0.25))
    _same(got[2], model.detect(big[1]))
    with pytest.raises(ValueError, match="scales"):
        model.detect_batch(frames, scales=[None])


def test_a_file_without_the_batch_axis_still_loads_and_runs_one_frame_per_call(graphs):
    old = DasnetModel.load(graphs["old"], intra_op_threads=1, score_threshold=0.0)
    new = DasnetModel.load(graphs["batched"], intra_op_threads=1, score_threshold=0.0)
    assert not old.batched and new.batched
    old.session = CountingSession(old.session)
    frames = _frames(2)
    got = old.detect_batch(frames)
    assert old.session.batches == [1, 1]
    for a, b in zip(got, new.detect_batch(frames)):  # the same weights in either format
        _same(a, b)


def _frame_msg(camera: str, frame_id: int, color: np.ndarray) -> m.Frame:
    h, w = color.shape[:2]
    return m.Frame(
        header=m.make_header(m.Frame.SCHEMA, ROBOT, camera, frame_id, time.time_ns()),
        color=color,
        depth=np.full((h, w), 900, np.uint16),
        intrinsics=m.CameraIntrinsics(fx=300.0, fy=300.0, cx=w / 2, cy=h / 2, width=w, height=h),
    )


@pytest.mark.parametrize("policy", ["fixed", "depth"])
def test_the_service_runs_waiting_cameras_in_one_call_and_publishes_each(graphs, policy):
    hub = FakeHub()
    FakeBus(hub).declare_token(keys.liveliness_key(ROBOT, "cloud_processing", "c1"))
    out: list[bytes] = []
    hub.subscribers.append((keys.DETECTIONS.any_key(), lambda _k, p: out.append(p)))
    drops: list[bytes] = []
    hub.subscribers.append((keys.DROPPED.any_key(), lambda _k, p: drops.append(p)))
    model = DasnetModel.load(graphs["batched"], intra_op_threads=1, score_threshold=0.0)
    model.session = CountingSession(model.session)
    common = CommonConfig(identity=IdentityConfig(robot=ROBOT, camera="cam0", instance="r1"))
    cfg = RecognitionConfig(common=common, max_batch=2, scale=ScalePolicy(policy=policy))
    rec = Recognition(cfg, FakeBus(hub), model=model)
    rec.start()
    try:
        colors = _frames(3)
        cams = ["cam0", "cam1", "cam2"]
        for k, (cam, color) in enumerate(zip(cams, colors)):
            hub.deliver(keys.FRAME.worker_key(ROBOT, cam, "r1"), codec.encode(_frame_msg(cam, 10 + k, color)))
        rec.step()
        # max_batch 2: two frames in one call, the third in the next one; every frame published
        assert model.session.batches == [2, 1]
        dets = [codec.decode(p, m.Detections) for p in out]
        assert sorted((d.header.camera, d.header.frame_id) for d in dets) == list(zip(cams, [10, 11, 12]))
        assert drops == []
        scale = None if policy == "fixed" else rec.cfg.scale
        for d, color in zip(sorted(dets, key=lambda d: d.header.frame_id), colors):
            depth = np.full(color.shape[:2], 900, np.uint16)
            ref = (
                model.detect(color)
                if scale is None
                else model.detect_scaled(color, scale, depth, 0.001, 300.0)[0]
            )
            assert len(d.instances) == len(ref)
            np.testing.assert_allclose([i.box_xyxy for i in d.instances], ref.boxes_xyxy, atol=1e-3)
        processed = rec.metrics.registry.get_sample_value(
            f"{mn.PROCESSING_SECONDS}_count", {"service": "recognition", "instance": "r1"}
        )
        assert processed == 3.0  # one per frame, batched or not
    finally:
        rec.close()


def test_max_batch_must_be_positive():
    with pytest.raises(ValueError, match="max_batch"):
        RecognitionConfig(max_batch=0)
