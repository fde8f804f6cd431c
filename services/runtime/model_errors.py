"""The error every model loader raises: a missing, unloadable or mis-described ONNX file (its own module, so
that the session factory and the metadata reader both use it without importing each other)."""

from __future__ import annotations


class ModelMetadataError(ValueError):
    """The model file is missing, unreadable, or its metadata is not what the service expects."""
