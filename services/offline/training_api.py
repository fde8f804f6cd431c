"""What the torch side (``exporters/``) takes from the offline floor: the photo sets, the scoring it trains
and selects against, the look-alikes it pastes as negatives. ``exporters`` imports the offline floor only
here (an import-linter contract in pyproject.toml holds it), so a move inside the floor touches one file.
"""

from services.offline.datasets.photos import (
    committed_test_photos,
    list_yolo_pairs,
    photo_id,
    read_rgb,
    read_yolo_labels,
    split_by_photo,
    split_sets,
)
from services.offline.grasp.evaluate import score_estimate
from services.offline.recognition.lookalikes import paste_hard_negatives
from services.offline.recognition.scoring import PAPER_TABLE3, Tally, box_iou

__all__ = [
    "PAPER_TABLE3",
    "Tally",
    "box_iou",
    "committed_test_photos",
    "list_yolo_pairs",
    "paste_hard_negatives",
    "photo_id",
    "read_rgb",
    "read_yolo_labels",
    "score_estimate",
    "split_by_photo",
    "split_sets",
]
