"""Inference scale that follows the camera (issue #19): depth-guided (a 75-mm apple at the canopy's depth
brought to where the network is best), two scales merged by one NMS where there is no depth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.recognition.config import RecognitionConfig, ScalePolicy
from services.recognition.model import DasnetModel
from services.recognition.scales import canopy_depth_m, choose_scales
from services.runtime.config import ConfigError, from_dict
from tests.test_recognition_tiles import META, RedDiskSession, _frame

# Apple sizes (network px) the network is good at: 40-160 px apples of the crops at the trained frame
# scale 0.8 (the shipped model's validation recall is 0.87-0.93 from 45 px up, 0.49 at 30-45 px).
NETWORK_RANGE_PX = (32.0, 128.0)
# D435-like colour intrinsics at each frame size (fx in px)
CAMERAS = {(480, 640): 615.0, (720, 1280): 920.0, (1080, 1920): 1380.0}


def _flat_depth(hw, z_m: float, holes: float = 0.3) -> np.ndarray:
    d = np.full(hw, round(z_m * 1000), np.uint16)
    rng = np.random.default_rng(0)
    d[rng.random(hw) < holes] = 0  # sensor holes
    return d


@pytest.mark.parametrize("hw", sorted(CAMERAS))
@pytest.mark.parametrize("z_m", [0.5, 1.5])
def test_depth_guided_scale_puts_an_apple_at_05_and_15_m_into_the_networks_range(hw, z_m):
    fx = CAMERAS[hw]
    policy = ScalePolicy(policy="depth")
    if hw == (480, 640) and z_m > 1.0:
        # a 75-mm apple 1.5 m away is 31 px on a 640x480 frame: in range only when the frame may be
        # upscaled above the trained scale (off by default: never more compute than "fixed")
        policy = ScalePolicy(policy="depth", above_trained_scale=True)
    choice = choose_scales(policy, 0.8, hw, _flat_depth(hw, z_m), 0.001, fx)
    assert choice.reason == "depth" and choice.canopy_depth_m == pytest.approx(z_m, abs=1e-3)
    apple_frame_px = fx * 0.075 / z_m
    apple_net_px = apple_frame_px * choice.scales[0]
    assert NETWORK_RANGE_PX[0] <= apple_net_px <= NETWORK_RANGE_PX[1], (hw, z_m, apple_net_px)
    # today's fixed scale leaves the near apple on a 1080p frame outside that range (it is 221 px there)
    if hw == (1080, 1920) and z_m == 0.5:
        assert apple_frame_px * 0.8 > NETWORK_RANGE_PX[1]


def test_canopy_depth_is_the_median_of_valid_readings():
    d = np.zeros((100, 100), np.uint16)
    d[:, :50] = 600  # canopy
    d[:, 50:70] = 4500  # beyond depth_max_m: the next row
    assert canopy_depth_m(d, 0.001, 0.2, 3.0, 0.05) == pytest.approx(0.6)
    assert canopy_depth_m(np.zeros((100, 100), np.uint16), 0.001, 0.2, 3.0, 0.05) is None


def test_without_depth_the_fallback_is_two_scales():
    p = ScalePolicy(policy="depth")
    hw = (480, 640)
    assert choose_scales(p, 0.8, hw, None, 0.001, 615.0).scales == (0.8, 0.4)
    empty = np.zeros(hw, np.uint16)
    c = choose_scales(p, 0.8, hw, empty, 0.001, 615.0)
    assert c.scales == (0.8, 0.4) and "valid depth" in c.reason
    assert choose_scales(p, 0.8, hw, np.zeros((10, 10), np.uint16), 0.001, 615.0).reason.startswith("multi (")
    fixed = ScalePolicy(policy="fixed")
    assert choose_scales(fixed, 0.8, hw, _flat_depth(hw, 0.5), 0.001, 615.0).scales == (0.8,)
    # the default is depth-guided, never above the trained scale
    assert ScalePolicy().policy == "depth"
    assert choose_scales(ScalePolicy(), 0.8, hw, _flat_depth(hw, 1.5), 0.001, 615.0).scales == (0.8,)
    up = ScalePolicy(above_trained_scale=True)
    assert choose_scales(up, 0.8, hw, _flat_depth(hw, 1.5), 0.001, 615.0).scales == (1.25,)


def test_scale_setting_is_validated():
    cfg = from_dict(RecognitionConfig, {"scale": {"policy": "depth", "target_net_px": 40.0}}, "x")
    assert cfg.scale.policy == "depth" and cfg.scale.target_net_px == 40.0
    with pytest.raises(ConfigError, match="scale policy"):
        from_dict(RecognitionConfig, {"scale": {"policy": "zoom"}}, "x")


def _model() -> DasnetModel:
    return DasnetModel(RedDiskSession(True), dict(META), Path("stand-in.onnx"), None, "native", 96)


def test_two_scales_one_nms_reports_each_apple_once():
    model = _model()  # frame scale 0.5 (letterbox-era metadata)
    img = _frame(720, 1280, [(300, 300, 160), (900, 200, 14), (1000, 500, 40)])
    p = ScalePolicy(policy="multi", multi_scales=(1.0, 0.5), multi_min_net_px=24.0)
    r, choice = model.detect_scaled(img, p, with_masks=True)
    assert choice.scales == (0.5, 0.25)
    assert len(model.session.calls) == 2
    assert len(r) == 3, r.boxes_xyxy  # big, small and middle disk once each, not twice
    sides = sorted(
        np.sqrt((r.boxes_xyxy[:, 2] - r.boxes_xyxy[:, 0]) * (r.boxes_xyxy[:, 3] - r.boxes_xyxy[:, 1]))
    )
    assert sides[0] == pytest.approx(28, abs=4) and sides[2] == pytest.approx(320, abs=8)
    assert len(r.masks) == 3
    # the 28-px disk is 7 px at the lower scale: left to the full scale
    (b, _s, _c, _m), _ = model.raw(img, 0.25)
    assert any(np.sqrt((bb[2] - bb[0]) * (bb[3] - bb[1])) < 24 for bb in b)


def test_depth_guided_detect_runs_once_at_the_chosen_scale():
    model = _model()
    hw = (1080, 1920)
    img = _frame(*hw, [(600, 500, 110)])  # a 220-px apple: 75 mm at 0.47 m with fx 1380
    r, choice = model.detect_scaled(img, ScalePolicy(policy="depth"), _flat_depth(hw, 0.47), 0.001, 1380.0)
    assert choice.reason == "depth" and len(model.session.calls) == 1
    _h, w = model.session.calls[0]
    assert w <= 1920 * 0.32  # the frame was shrunk (padded to 32 px): fewer network pixels than 0.5 x 1920
    assert len(r) == 1
    side = np.sqrt((r.boxes_xyxy[0, 2] - r.boxes_xyxy[0, 0]) * (r.boxes_xyxy[0, 3] - r.boxes_xyxy[0, 1]))
    assert side == pytest.approx(220, rel=0.08)


def test_near_evaluation_upscales_into_the_frame_and_fills_the_large_size_classes():
    from services.offline.recognition.data import zoom_frames
    from services.offline.recognition.reports import near_report

    img = _frame(640, 640, [(320, 300, 30), (20, 620, 30)])  # a 60-px apple, and one in a corner
    boxes = np.array([[290, 270, 350, 330], [-10, 590, 50, 650]], np.float32).clip(0, 640)
    frame, kept, left_out = zoom_frames(img, boxes, 3.0, 1920, 1080, np.random.default_rng(0))
    assert frame.shape == (1080, 1920, 3)
    assert len(kept) + len(left_out) <= 2 and len(kept) >= 1
    side = np.sqrt((kept[:, 2] - kept[:, 0]) * (kept[:, 3] - kept[:, 1]))
    assert 170 <= side.max() <= 181  # 60 px x 3, in the 180-300 or 120-180 class
    model = _model()
    rep = near_report(
        lambda f, gt, m: model.detect(f, m), [(img, boxes)], [2.0, 3.0], [(1280, 720), (1920, 1080)], 0.5
    )
    assert set(rep) == {"2x_1280x720", "3x_1920x1080"}
    r3 = rep["3x_1920x1080"]
    assert r3["recall"] == 1.0 and r3["precision"] == 1.0
    big = {k: v for k, v in r3["recall_by_size_px"].items() if v["n"]}
    assert set(big) <= {"120-180", "180-300"} and all(v["recall"] == 1.0 for v in big.values())


def test_multi_scale_drops_full_scale_parts_of_an_apple_found_whole_at_the_lower_scale():
    from services.recognition.scales import drop_parts

    whole = np.array([[100, 100, 300, 300]], np.float32)  # a near apple, found at the lower scale
    top = (
        np.array(
            [[120, 110, 250, 190], [400, 400, 440, 440], [90, 90, 310, 310]], np.float32
        ),  # lit top, other, whole
        np.array([0.6, 0.7, 0.8], np.float32),
        np.zeros(3, np.int64),
        np.zeros((3, 4), np.float32),
    )
    lower = [(whole, np.array([0.9], np.float32), np.zeros(1), np.zeros((1, 4)))]
    b, _sc, _c, _m = drop_parts(top, lower, 0.5)
    assert b.tolist() == [[400, 400, 440, 440], [90, 90, 310, 310]]
    # a weak lower-scale box suppresses nothing
    lower_weak = [(whole, np.array([0.3], np.float32), np.zeros(1), np.zeros((1, 4)))]
    assert len(drop_parts(top, lower_weak, 0.5)[0]) == 3
