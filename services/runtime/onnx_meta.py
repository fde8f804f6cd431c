"""Read the metadata that ``exporters.onnx_common.write_metadata`` stored in an ONNX file."""

from __future__ import annotations

import json
from pathlib import Path


class ModelMetadataError(ValueError):
    """The model file is missing, unreadable, or its metadata is not what the service expects."""


def read_metadata(onnx_path: Path) -> dict[str, object]:
    import onnxruntime as ort

    path = Path(onnx_path)
    if not path.is_file():
        raise ModelMetadataError(f"{path}: model file not found")
    try:
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises several unrelated types
        raise ModelMetadataError(f"{path}: not a loadable ONNX model: {exc}") from exc
    raw = sess.get_modelmeta().custom_metadata_map
    meta: dict[str, object] = {}
    for key, value in raw.items():
        try:
            meta[key] = json.loads(value)
        except json.JSONDecodeError:
            meta[key] = value
    return meta


def require(meta: dict[str, object], path: Path, **expected: object) -> None:
    """Raise ModelMetadataError naming the file and field when ``meta[field] != expected``."""
    for field, want in expected.items():
        if field not in meta:
            raise ModelMetadataError(f"{path}: metadata field '{field}' is missing (expected {want!r})")
        if meta[field] != want:
            raise ModelMetadataError(
                f"{path}: metadata field '{field}' is {meta[field]!r}, expected {want!r}"
            )
