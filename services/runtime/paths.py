"""Where Pomona finds its shipped models and the shared real data.

- Models: ``$POMONA_MODELS_DIR`` or ``<repo>/models``.
- Real data: ``$POMONA_DATA_DIR`` or ``../shared/data`` next to the repository (never copied in).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def models_dir() -> Path:
    return Path(os.environ.get("POMONA_MODELS_DIR", REPO_ROOT / "models"))


def data_dir() -> Path:
    return Path(os.environ.get("POMONA_DATA_DIR", REPO_ROOT.parent / "shared" / "data"))


def git_revision(repo: Path | None = None) -> str:
    """Short hash of the checkout's HEAD, with ``-dirty`` for uncommitted tracked changes; ``unknown``
    outside a git checkout. Stored in model metadata, evaluation reports and recordings."""
    cwd = repo or REPO_ROOT
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd, capture_output=True, text=True
        ).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
