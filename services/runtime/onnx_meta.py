"""Read the metadata that ``exporters.onnx_common.write_metadata`` stored in an ONNX file."""

from __future__ import annotations

import json
from pathlib import Path

from services.runtime.model_errors import ModelMetadataError
from services.runtime.onnx_session import create_session

__all__ = ["ModelMetadataError", "pointnet_n_points", "read_metadata", "require", "session_metadata"]


def session_metadata(session) -> dict[str, object]:
    """The custom metadata of an open session, JSON values decoded."""
    raw = session.get_modelmeta().custom_metadata_map
    meta: dict[str, object] = {}
    for key, value in raw.items():
        try:
            meta[key] = json.loads(value)
        except json.JSONDecodeError:
            meta[key] = value
    return meta


def read_metadata(onnx_path: Path) -> dict[str, object]:
    return session_metadata(create_session(Path(onnx_path)))


def require(meta: dict[str, object], path: Path, **expected: object) -> None:
    """Raise ModelMetadataError naming the file and field when ``meta[field] != expected``."""
    for field, want in expected.items():
        if field not in meta:
            raise ModelMetadataError(f"{path}: metadata field '{field}' is missing (expected {want!r})")
        if meta[field] != want:
            raise ModelMetadataError(
                f"{path}: metadata field '{field}' is {meta[field]!r}, expected {want!r}"
            )


def pointnet_n_points(path: Path | None = None) -> int:
    """Points per fruit the PointNet model takes: its metadata ``n_points`` (default model
    ``models_dir() / "pointnet.onnx"``). Cloud processing samples this many; grasp estimation expects it."""
    from services.runtime.paths import models_dir

    path = Path(path) if path is not None else models_dir() / "pointnet.onnx"
    meta = read_metadata(path)
    n = meta.get("n_points")
    if not isinstance(n, int) or n < 1:
        raise ModelMetadataError(f"{path}: metadata field 'n_points' is {n!r}, expected a positive int")
    return n
