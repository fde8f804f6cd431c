"""Dasnet torch side: shapes, a loss that learns, ONNX parity (onnxruntime vs torch), runtime API, and the
shipped model file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from exporters.dasnet.config import DasnetConfig, NetConfig  # noqa: E402
from exporters.dasnet.data import assign  # noqa: E402
from services.recognition.model import DasnetModel  # noqa: E402
from services.recognition.postprocess import RecognitionResult  # noqa: E402
from services.runtime.onnx_meta import ModelMetadataError  # noqa: E402
from services.runtime.paths import models_dir  # noqa: E402

TINY = NetConfig(
    depth=18, width=8, fpn_channels=16, head_channels=16, mask_size=8, mask_hidden=16, input_size=128
)


def _tiny_cfg() -> DasnetConfig:
    cfg = DasnetConfig(name="tiny", net=TINY)
    cfg.train.synth_frames = 0
    return cfg


def test_resnet_depths_build_and_heads_have_the_right_shapes():
    from exporters.dasnet.model import STRIDES, Dasnet

    torch.manual_seed(0)
    for depth in (18, 34, 50):
        net = Dasnet(
            NetConfig(
                depth=depth,
                width=8,
                fpn_channels=16,
                head_channels=16,
                mask_size=8,
                mask_hidden=16,
                input_size=128,
            )
        ).eval()
        outs = net(torch.zeros(1, 3, 128, 128))
        for (box, cls, mask), s in zip(outs, STRIDES):
            assert box.shape == (1, 5, 128 // s, 128 // s)
            assert cls.shape == (1, 1, 128 // s, 128 // s)
            assert mask.shape == (1, 64, 128 // s, 128 // s)


def test_loss_falls_when_overfitting_one_batch():
    from exporters.dasnet.config import LossConfig
    from exporters.dasnet.loss import dasnet_loss
    from exporters.dasnet.model import STRIDES, Dasnet

    torch.manual_seed(0)
    torch.set_num_threads(1)
    net = Dasnet(TINY)
    img = torch.zeros(2, 3, 128, 128)
    img[0, 0, 30:60, 40:70] = 2.0
    img[1, 0, 70:110, 20:60] = 2.0
    boxes = [np.array([[40, 30, 70, 60]], np.float32), np.array([[20, 70, 60, 110]], np.float32)]
    gt_b = torch.from_numpy(np.concatenate(boxes))
    gt_m = torch.ones(2, 64)
    gt_w = torch.ones(2)
    assigns = assign(boxes, TINY, STRIDES, 3.0)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss, _ = dasnet_loss(net(img), TINY.scaled_anchors_px(), assigns, gt_b, gt_m, gt_w, LossConfig())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0], losses


def test_a_mask_only_leg_changes_nothing_but_the_mask_branch():
    from exporters.dasnet.config import LossConfig
    from exporters.dasnet.loss import dasnet_loss
    from exporters.dasnet.model import STRIDES, Dasnet
    from exporters.dasnet.train import freeze_except

    torch.manual_seed(0)
    torch.set_num_threads(1)
    net = Dasnet(TINY)
    prefixes = [f"heads.{k}.mask" for k in range(len(STRIDES))]
    frozen_norms = freeze_except(net, prefixes)
    assert frozen_norms, "the backbone's batch norms are frozen"
    before = {k: v.clone() for k, v in net.state_dict().items()}
    img = torch.randn(2, 3, 128, 128)
    boxes = [np.array([[40, 30, 70, 60]], np.float32), np.array([[20, 70, 60, 110]], np.float32)]
    assigns = assign(boxes, TINY, STRIDES, 3.0)
    gt_b, gt_m, gt_w = torch.from_numpy(np.concatenate(boxes)), torch.ones(2, 64), torch.ones(2)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=1e-2)
    for _ in range(3):
        net.train()
        for m in frozen_norms:
            m.eval()
        loss, _ = dasnet_loss(net(img), TINY.scaled_anchors_px(), assigns, gt_b, gt_m, gt_w, LossConfig())
        opt.zero_grad()
        loss.backward()
        opt.step()
    changed = {k for k, v in net.state_dict().items() if not torch.equal(v, before[k])}
    assert changed, "the mask branch learned nothing"
    assert all(any(k.startswith(p) for p in prefixes) for k in changed), sorted(changed)
    with pytest.raises(ValueError, match=r"heads\.9"):
        freeze_except(Dasnet(TINY), ["heads.9.mask"])


def test_a_prototype_mask_head_starts_from_sprnet_weights_and_keeps_their_boxes(tmp_path: Path):
    """net.mask_head = "protos": --init from a model with the SPRNet head leaves only the new mask layers
    fresh, boxes and scores are those of the source weights, and the export still matches torch."""
    import dataclasses

    from exporters.dasnet import export
    from exporters.dasnet.model import Dasnet, DasnetExport
    from exporters.dasnet.train import load_init

    torch.manual_seed(0)
    source = Dasnet(TINY).eval()
    conv_cfg = dataclasses.replace(TINY, mask_head="protos", mask_protos=4, mask_channels=8, proto_channels=8)
    net = Dasnet(conv_cfg).eval()
    prefixes = ["protos", "heads.0.mask", "heads.1.mask", "heads.2.mask"]
    fresh = load_init(net, source.state_dict(), prefixes)
    assert fresh and all(any(k.startswith(p) for p in prefixes) for k in fresh), fresh
    x = torch.randn(1, 3, 128, 128)
    with torch.no_grad():
        for (b0, c0, _m0), (b1, c1, m1) in zip(source(x), net(x)):
            assert torch.equal(b0, b1) and torch.equal(c0, c1)
            assert m1.shape[1] == 4  # coefficients per cell
    with pytest.raises(ValueError, match="does not train"):
        load_init(Dasnet(conv_cfg), source.state_dict(), [])  # nothing may start fresh untrained
    wrap = DasnetExport(net).eval()
    path = tmp_path / "proto_mask.onnx"
    export.to_onnx(wrap, 128, path)
    diff = export.parity(wrap, path, 128, n=2)
    assert diff["mask_logits"] < 1e-3 and diff["boxes"] < 1e-2, diff


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(ONNX path, the torch DasnetExport it came from), random weights, with metadata."""
    from exporters.dasnet import export
    from exporters.dasnet.model import Dasnet, DasnetExport
    from exporters.onnx_common import write_metadata

    torch.manual_seed(0)
    cfg = _tiny_cfg()
    wrap = DasnetExport(Dasnet(cfg.net).eval()).eval()
    path = tmp_path_factory.mktemp("dasnet") / "tiny.onnx"
    export.to_onnx(wrap, cfg.net.input_size, path)
    write_metadata(path, export.metadata(cfg, None, 0.0, None))
    return path, wrap


@pytest.fixture(scope="module")
def tiny_onnx(tiny) -> Path:
    return tiny[0]


def test_onnx_matches_torch_on_random_inputs(tiny):
    from exporters.dasnet import export

    path, wrap = tiny
    diff = export.parity(wrap, path, 128, n=3)
    assert diff["scores"] < 1e-4 and diff["boxes"] < 1e-2 and diff["mask_logits"] < 1e-3, diff


def test_runtime_api_on_a_640x480_frame(tiny_onnx: Path):
    model = DasnetModel.load(tiny_onnx, intra_op_threads=1, score_threshold=0.0)
    assert model.metadata["model"] == "dasnet" and model.input_size == 128
    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    res = model.detect(frame)
    assert isinstance(res, RecognitionResult)
    k = len(res)
    assert 0 < k <= model.max_detections
    assert res.boxes_xyxy.shape == (k, 4) and res.boxes_xyxy.dtype == np.float32
    assert res.scores.dtype == np.float32 and res.class_ids.dtype == np.int32
    assert len(res.masks) == k and all(bm.mask.dtype == bool for bm in res.masks)
    assert all(bm.y0 + bm.height <= 480 and bm.x0 + bm.width <= 640 for bm in res.masks)
    assert (res.boxes_xyxy[:, [0, 2]] <= 640).all() and (res.boxes_xyxy[:, [1, 3]] <= 480).all()
    assert (np.diff(res.scores) <= 0).all()


def test_bad_metadata_is_refused(tiny_onnx: Path, tmp_path: Path):
    import shutil

    from exporters.onnx_common import write_metadata

    bad = tmp_path / "bad.onnx"
    shutil.copy(tiny_onnx, bad)
    write_metadata(bad, {"model": "pointnet", "format_version": 1})
    with pytest.raises(ModelMetadataError, match="model"):
        DasnetModel.load(bad)
    with pytest.raises(ModelMetadataError, match="not found"):
        DasnetModel.load(tmp_path / "missing.onnx")


def test_shipped_model_is_small_and_complete():
    path = models_dir() / "dasnet.onnx"
    if not path.exists():
        pytest.skip(f"{path} not built yet (pomona export dasnet)")
    assert path.stat().st_size <= 25e6
    model = DasnetModel.load(path)
    meta = model.metadata
    for field in (
        "input_size",
        "classes",
        "anchors_px",
        "normalisation",
        "training_data",
        "metrics",
        "git_revision",
        "split",
    ):
        assert field in meta, field
    assert not set(meta["split"]["train_photos"]) & set(meta["split"]["val_photos"])
    res = model.detect(np.zeros((480, 640, 3), np.uint8))
    assert len(res.masks) == len(res)
    assert all(bm.y0 + bm.height <= 480 and bm.x0 + bm.width <= 640 for bm in res.masks)


def test_dynamic_export_runs_whole_frames_at_the_model_scale(tmp_path: Path):
    from exporters.dasnet import export
    from exporters.dasnet.model import Dasnet, DasnetExport
    from exporters.onnx_common import write_metadata

    torch.manual_seed(0)
    cfg = _tiny_cfg()
    cfg.net.image_scale = 0.8
    wrap = DasnetExport(Dasnet(cfg.net).eval()).eval()
    path = tmp_path / "tiny_dynamic.onnx"
    export.to_onnx(wrap, cfg.net.input_size, path, dynamic=True)
    diff = export.parity(wrap, path, 128, n=2)  # the second image is 64 x 224
    assert diff["scores"] < 1e-4 and diff["boxes"] < 1e-2, diff
    write_metadata(path, export.metadata(cfg, None, 0.0, None))
    model = DasnetModel.load(path, intra_op_threads=1, score_threshold=0.0)
    assert model.mode == "native" and model.frame_scale == pytest.approx(0.8)
    res = model.detect(np.zeros((720, 1280, 3), np.uint8), with_masks=True)
    assert len(res.masks) == len(res)
    assert all(bm.y0 + bm.height <= 720 and bm.x0 + bm.width <= 1280 for bm in res.masks)
    assert (res.boxes_xyxy[:, [0, 2]] <= 1280).all() and (res.boxes_xyxy[:, [1, 3]] <= 720).all()


def test_prototype_masks_are_sampled_alike_in_training_and_at_runtime():
    """The loss's torch sampler and the runtime's numpy one give the same M x M logits (a box partly
    outside the prototype map included), so what training fits is what the service pastes."""
    from exporters.dasnet.model import proto_grid_logits
    from services.recognition.postprocess import grid_logits_from_protos

    rng = np.random.default_rng(0)
    K, Hp, Wp, M = 5, 24, 32, 16
    protos = rng.normal(size=(1, K, Hp, Wp)).astype(np.float32)
    boxes = np.array(
        [[10, 12, 70, 60], [100, 5, 140, 90], [-8, 80, 20, 110], [3.5, 4.25, 9.0, 11.5]], np.float32
    )
    coeffs = rng.normal(size=(len(boxes), K)).astype(np.float32)
    ref = proto_grid_logits(
        torch.from_numpy(protos),
        torch.zeros(len(boxes), dtype=torch.int64),
        torch.from_numpy(boxes),
        torch.from_numpy(coeffs),
        M,
    ).numpy()
    got = grid_logits_from_protos(boxes, coeffs, protos[0], 4, M)
    assert got.shape == (len(boxes), M * M) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=1e-4)
    assert grid_logits_from_protos(boxes[:0], coeffs[:0], protos[0], 4, M).shape == (0, M * M)


def test_a_prototype_mask_model_exports_and_runs_whole_frames(tmp_path: Path):
    import dataclasses

    from exporters.dasnet import export
    from exporters.dasnet.model import Dasnet, DasnetExport
    from exporters.onnx_common import write_metadata

    torch.manual_seed(0)
    cfg = _tiny_cfg()
    cfg.net = dataclasses.replace(
        TINY, image_scale=0.8, mask_head="protos", mask_protos=4, mask_channels=8, proto_channels=8
    )
    wrap = DasnetExport(Dasnet(cfg.net).eval()).eval()
    path = tmp_path / "tiny_protos.onnx"
    export.to_onnx(wrap, cfg.net.input_size, path, dynamic=True)
    diff = export.parity(wrap, path, 128, n=2)
    assert set(diff) == {"boxes", "scores", "class_ids", "mask_logits", "mask_protos"}
    assert diff["mask_protos"] < 1e-3 and diff["mask_logits"] < 1e-3, diff
    write_metadata(path, export.metadata(cfg, None, 0.0, None))
    model = DasnetModel.load(path, intra_op_threads=1, score_threshold=0.0)
    assert model.proto_stride == 4
    (b, s, _c, grid), _ = model.raw(np.zeros((480, 640, 3), np.uint8))
    assert grid.shape == (len(b), 8 * 8) and len(s) == len(b)
    res = model.detect(np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8))
    assert len(res) > 0 and len(res.masks) == len(res)
    assert all(bm.y0 + bm.height <= 480 and bm.x0 + bm.width <= 640 for bm in res.masks)


def test_weights_recovered_from_the_onnx_file_reproduce_it(tmp_path: Path):
    """BN is folded into the convolutions of the ONNX file; recovery must give back the same function
    (eval mode), with BN statistics re-measured so that train mode starts close to it."""
    from exporters.dasnet import export, recover
    from exporters.dasnet.model import Dasnet, DasnetExport
    from exporters.onnx_common import write_metadata

    torch.manual_seed(1)
    cfg = _tiny_cfg()
    net = Dasnet(cfg.net)
    for mod in net.modules():  # non-trivial BN statistics, as after training
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
    wrap = DasnetExport(net.eval()).eval()
    path = tmp_path / "tiny.onnx"
    export.to_onnx(wrap, 128, path)
    write_metadata(path, export.metadata(cfg, None, 0.0, None))
    _, got, _ = recover.load_folded(path)
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for _ in range(3)]
    assert recover.max_abs_diff(got, path, imgs)["scores"] < 1e-4
    recover.calibrate_bn(got, imgs)
    diff = recover.max_abs_diff(got, path, imgs)
    assert diff["scores"] < 1e-4 and diff["boxes"] < 1e-2, diff
    bn = got.net.backbone.stem[0][1]
    assert float(bn.running_var.mean()) != 1.0  # statistics were measured, not left at identity


def test_fp16_weights_keep_the_function_and_the_leg_history(tmp_path: Path):
    from exporters.dasnet import export
    from exporters.dasnet.model import Dasnet

    torch.manual_seed(2)
    cfg = _tiny_cfg()
    net = Dasnet(cfg.net).eval()
    ck = {"epoch": 4, "iters": 50, "split": {"val_photos": ["DSC_1"]}, "history": [{"from": "scratch"}]}
    path = tmp_path / "w.fp16.pt"
    export.write_fp16_weights(net, ck, cfg, path, {"onnx": "x.onnx"})
    saved = torch.load(path, map_location="cpu", weights_only=False)
    assert all(v.dtype == torch.float16 for v in saved["weights_fp16"].values() if v.is_floating_point())
    assert saved["history"] == [{"from": "scratch"}, {"epochs": 5, "train_seconds": None}]
    back = Dasnet(cfg.net).eval()
    back.load_state_dict(
        {k: v.float() if v.is_floating_point() else v for k, v in saved["weights_fp16"].items()}
    )
    x = torch.randn(1, 3, 128, 128)
    with torch.no_grad():
        for (a, _, _), (b, _, _) in zip(net(x), back(x)):
            assert torch.allclose(a, b, atol=5e-2)  # fp16 rounding of the weights only
