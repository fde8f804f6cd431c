"""The one error a decoder raises."""

from __future__ import annotations


class DecodeError(ValueError):
    """A message could not be decoded. ``reason`` is a short, low-cardinality label for metrics.

    Reasons: ``not_msgpack``, ``too_large``, ``wrong_type``, ``missing_field``, ``bad_array``,
    ``bad_shape``, ``non_finite``, ``bad_value``, ``wrong_schema``.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
