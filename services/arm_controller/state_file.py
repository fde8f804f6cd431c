"""The arm's safety state on disk (``state_dir``): what a restarted controller needs to start safe.

Written atomically and durably on every change: the JSON goes to a temporary file that is fsynced,
``os.replace``d over the state file, and then the directory itself is fsynced (a rename is durable only
once its directory is). A missing file is a first start; an unreadable one (truncated, not JSON) starts
disarmed (``state_unreadable``). A temporary file left by a process killed mid-write is never read: the
state file is the last complete one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

STATE_FILE = "arm_safety.json"  # in ``state_dir``
UNREADABLE = "state_unreadable"


class SafetyStateFile:
    def __init__(self, state_dir: str) -> None:
        self.path = Path(state_dir) / STATE_FILE
        self._last: dict | None = None

    def load(self) -> dict | None:
        if not self.path.exists():
            return None
        try:
            data = json.loads(self.path.read_text())
            if not isinstance(data, dict):
                raise ValueError("not a JSON object")
            return data
        except (OSError, ValueError) as exc:
            return {"state": "disarmed", "disarmed_by": UNREADABLE, "error": str(exc)}

    def save(self, data: dict) -> None:
        """Raises OSError when the state could not be made durable (the caller counts it and refuses
        the next pick)."""
        if data == self._last:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w") as fh:
            fh.write(json.dumps(data))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)
        fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        self._last = data
