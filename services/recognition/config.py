from __future__ import annotations

from dataclasses import dataclass, field

from services.runtime.config import CommonConfig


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
