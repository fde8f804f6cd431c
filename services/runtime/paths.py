"""Where Pomona finds its shipped models and the shared real data.

- Models: ``$POMONA_MODELS_DIR`` or ``<repo>/models``.
- Real data: ``$POMONA_DATA_DIR`` or ``../shared/data`` next to the repository (never copied in).
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def models_dir() -> Path:
    return Path(os.environ.get("POMONA_MODELS_DIR", REPO_ROOT / "models"))


def data_dir() -> Path:
    return Path(os.environ.get("POMONA_DATA_DIR", REPO_ROOT.parent / "shared" / "data"))
