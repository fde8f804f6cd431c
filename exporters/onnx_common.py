"""What every Pomona ONNX export shares: the pinned opset and the metadata written into the file.

The services read the metadata back with ``services.runtime.onnx_meta.read_metadata`` (no torch, no onnx
package needed) and refuse a model whose metadata does not match what they expect.
"""

from __future__ import annotations

import json
from pathlib import Path

from services.runtime.paths import git_revision  # noqa: F401  (re-exported for the exporters)

# Pinned once for every export (detectron2 style). onnxruntime >= 1.16 runs opset 17.
ONNX_OPSET = 17


def write_metadata(onnx_path: Path, metadata: dict[str, object]) -> None:
    """Store ``metadata`` in the model's ``metadata_props``: each value JSON-encoded under its key."""
    import onnx

    model = onnx.load(str(onnx_path))
    del model.metadata_props[:]
    for key, value in sorted(metadata.items()):
        entry = model.metadata_props.add()
        entry.key = key
        entry.value = json.dumps(value)
    onnx.save(model, str(onnx_path))
