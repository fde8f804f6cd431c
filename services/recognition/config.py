from __future__ import annotations

from dataclasses import dataclass, field

from services.runtime.config import CommonConfig

SCALE_POLICIES = ("fixed", "depth", "multi")


@dataclass
class ScalePolicy:
    """How ``DasnetModel.detect_scaled`` picks the network px per frame px (issue #19).

    - "fixed": the model's frame scale (what the model was trained at), whatever the camera.
    - "depth": the scale that brings a ``apple_diameter_m`` apple at the canopy's depth (the median valid
      depth of the frame, within [depth_min_m, depth_max_m]) to ``target_net_px`` network px, clamped to
      [scale_min, scale_max]. Near the canopy that shrinks the frame (faster, and the apples land where
      the network is best); a frame without enough valid depth falls back to "multi".
    - "multi": two scales, the model's frame scale times each of ``multi_scales``, merged by one NMS.
    """

    policy: str = "depth"
    apple_diameter_m: float = 0.075
    # where the network is best: the shipped model (trained at 0.8) finds the crops' 60-80 and 80-120 px
    # apples (48-96 network px) with recall 0.93-0.94, 45-60 px (36-48) with 0.86, 30-45 px with 0.47.
    # 48, not the middle of 48-96: the median valid depth lies behind the apples (leaves, the next row), so
    # the apples come out larger than the target (on a synthetic 1080p frame at 0.6 m: median 0.9 m, the
    # near apples at ~80 network px); 64 put several of them over 100 px, where boxes shrink to the lit top
    target_net_px: float = 48.0
    scale_min: float = 0.15
    scale_max: float = 1.25
    # False: never more network px per frame px than the model was trained at, so the depth-guided scale
    # only shrinks frames (near canopies) and never costs more than "fixed". True lets a far canopy be
    # upscaled up to scale_max (a 75-mm apple 1.5 m away on a 640x480 frame, 31 px, to 38 network px at
    # 1.25, for 2.4x the network pixels of the trained scale 0.8).
    above_trained_scale: bool = False
    depth_min_m: float = 0.2
    depth_max_m: float = 3.0
    min_valid_fraction: float = 0.05  # of the frame's pixels, else the depth is not trusted
    multi_scales: tuple[float, float] = (1.0, 0.5)  # times the model's frame scale
    multi_min_net_px: float = 24.0

    def __post_init__(self) -> None:
        if self.policy not in SCALE_POLICIES:
            raise ValueError(f"scale policy {self.policy!r}: expected one of {SCALE_POLICIES}")
        if not 0 < self.scale_min <= self.scale_max:
            raise ValueError(f"scale_min={self.scale_min}, scale_max={self.scale_max}: need 0 < min <= max")
        if not 0 < self.depth_min_m < self.depth_max_m:
            raise ValueError("need 0 < depth_min_m < depth_max_m")
        if not self.multi_scales or any(r <= 0 for r in self.multi_scales):
            raise ValueError(f"multi_scales={self.multi_scales}: need positive factors")


@dataclass
class RecognitionConfig:
    common: CommonConfig = field(default_factory=CommonConfig)
    model_path: str = ""  # empty: models/dasnet_int8.onnx (fp32: models/dasnet.onnx)
    intra_op_threads: int = 2
    allow_spinning: bool = False  # onnxruntime threads busy-waiting between operators (CPU for no gain)
    score_threshold: float = -1.0  # < 0: the threshold stored in the model's metadata
    max_age_s: float = 1.0  # a frame older than this on arrival is dropped as stale
    # Any frame size: the frame is resized by the scale the model was trained at (model metadata), then
    # "native" runs it whole (dynamic-shape models), "tiles" in overlapping input_size tiles merged by one
    # NMS; "auto" = native when the model allows it, else tiles.
    inference: str = "auto"
    tile_overlap_px: int = 96  # network px shared by neighbouring tiles (>= the largest apple there)
    # Inference scale (network px per frame px): "fixed" (the model's), "depth" (from the frame's depth and
    # intrinsics; "multi" without depth) or "multi" (two scales, one NMS). See ScalePolicy.
    scale: ScalePolicy = field(default_factory=ScalePolicy)
    # The frame's depth decimated to every n-th pixel goes with the detections (Detections.scene_depth):
    # the canopy around the boxes for the pose consumer's occupancy check. 4 on 640x480: 160x120 samples,
    # 38 kB, a sample per 6-7 mm at 1 m. 0: not sent (the approach is checked against tracked fruit only).
    scene_stride_px: int = 4
    # Frames waiting from other cameras when one is taken (each camera has its own latest slot) run with
    # it in one model call, up to max_batch frames (those of the same network size; a batched model
    # file). 1: one frame per call. docs/deploy.md ("Several cameras") has the measurement behind it.
    max_batch: int = 1

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch={self.max_batch}: need >= 1")
