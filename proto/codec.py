"""The strict msgpack codec shared by every proto version.

A message is a dataclass; its fields' annotations say how each is encoded:

- ``int``, ``float``, ``str``, ``bool``: msgpack scalars (floats must be finite).
- ``np.ndarray``: ``{"dtype": "<u2", "shape": [...], "data": <bin>}``, little-endian raw bytes; the field's
  ``metadata={"array": ArraySpec(...)}`` fixes the allowed dtype and shape (``None`` = any length).
  Never pickle.
- another message dataclass, ``list[Message]``, ``list[str]``, ``X | None``.

Messages are msgpack maps keyed by field name. Fields are only ever added at the end with a default;
an old decoder ignores keys it does not know (bounded), a new decoder fills defaults for keys that an
old encoder did not write. Decoding never trusts the input: size limits on the unpacker, no extension
types, type/dtype/shape/finiteness checks, and every failure is one :class:`DecodeError`.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass
from functools import cache

import msgpack
import numpy as np

from proto.errors import DecodeError

# Limits: a 1920x1080 RGB-D frame is about 10 MiB; anything far beyond that is hostile.
MAX_MESSAGE_BYTES = 48 * 1024 * 1024
MAX_BIN_BYTES = 32 * 1024 * 1024
MAX_STR_LEN = 4096
MAX_ARRAY_LEN = 4096
MAX_MAP_LEN = 64
MAX_ARRAY_ELEMENTS = 16 * 1024 * 1024

ALLOWED_DTYPES = {"|u1", "|b1", "<u2", "<i4", "<u4", "<f4", "<f8", "<i8"}


@dataclass(frozen=True)
class ArraySpec:
    """Allowed dtype (numpy string, little-endian) and shape; ``None`` in shape means any length."""

    dtype: str
    shape: tuple[int | None, ...]


def array_field(dtype: str, shape: tuple[int | None, ...], **kwargs: typing.Any) -> typing.Any:
    return dataclasses.field(metadata={"array": ArraySpec(np.dtype(dtype).str, shape)}, **kwargs)


# ---------------------------------------------------------------- encoding


def _encode_value(value: typing.Any) -> typing.Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _encode_value(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        # A memoryview packs as bin without an extra copy of the array (a 640x480 frame is 1.5 MB).
        return {
            "dtype": arr.dtype.str,
            "shape": list(arr.shape),
            "data": memoryview(arr.reshape(-1)).cast("B"),
        }
    if isinstance(value, list | tuple):
        return [_encode_value(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(message: typing.Any) -> bytes:
    """Message dataclass -> msgpack bytes. Validates first, so a bad message never leaves the process."""
    tree = _encode_value(message)
    _decode_message(tree, type(message), "")
    return msgpack.packb(tree, use_bin_type=True)


# ---------------------------------------------------------------- decoding


@cache
def _hints(cls: type) -> dict[str, typing.Any]:
    return typing.get_type_hints(cls)


def _decode_array(raw: typing.Any, spec: ArraySpec | None, where: str) -> np.ndarray:
    if not isinstance(raw, dict) or set(raw) != {"dtype", "shape", "data"}:
        raise DecodeError("bad_array", f"{where}: expected an array map with dtype, shape, data")
    dtype, shape, data = raw["dtype"], raw["shape"], raw["data"]
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise DecodeError("bad_array", f"{where}: dtype {dtype!r} not allowed")
    if spec is not None and dtype != spec.dtype:
        raise DecodeError("bad_array", f"{where}: dtype {dtype} where {spec.dtype} is expected")
    if (
        not isinstance(shape, list)
        or len(shape) > 8
        or not all(
            isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= MAX_ARRAY_ELEMENTS for n in shape
        )
    ):
        raise DecodeError("bad_shape", f"{where}: shape {shape!r} is not a list of sizes")
    n_elements = math.prod(shape)
    if n_elements > MAX_ARRAY_ELEMENTS:
        raise DecodeError("too_large", f"{where}: {n_elements} elements exceed {MAX_ARRAY_ELEMENTS}")
    if spec is not None:
        if len(shape) != len(spec.shape) or any(w is not None and w != n for w, n in zip(spec.shape, shape)):
            raise DecodeError("bad_shape", f"{where}: shape {tuple(shape)} does not fit {spec.shape}")
    if not isinstance(data, bytes | memoryview):  # memoryview: validating an outgoing message
        raise DecodeError("bad_array", f"{where}: data is not bin")
    np_dtype = np.dtype(dtype)
    if len(data) != n_elements * np_dtype.itemsize:
        raise DecodeError(
            "bad_shape",
            f"{where}: {len(data)} bytes for shape {tuple(shape)} of {dtype} "
            f"(needs {n_elements * np_dtype.itemsize})",
        )
    arr = np.frombuffer(data, dtype=np_dtype).reshape(shape)
    if np_dtype.kind == "f" and not np.isfinite(arr).all():
        raise DecodeError("non_finite", f"{where}: NaN or infinity in a float array")
    return arr


def _decode_value(raw: typing.Any, hint: typing.Any, spec: ArraySpec | None, where: str) -> typing.Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if raw is None:
            return None
        return _decode_value(raw, args[0], spec, where)
    if hint is np.ndarray:
        return _decode_array(raw, spec, where)
    if dataclasses.is_dataclass(hint):
        return _decode_message(raw, hint, where)
    if origin is list:
        (item_hint,) = typing.get_args(hint)
        if not isinstance(raw, list):
            raise DecodeError("wrong_type", f"{where}: expected a list, got {type(raw).__name__}")
        return [_decode_value(v, item_hint, None, f"{where}[{i}]") for i, v in enumerate(raw)]
    if hint is bool:
        if not isinstance(raw, bool):
            raise DecodeError("wrong_type", f"{where}: expected bool, got {type(raw).__name__}")
        return raw
    if hint is int:
        if not isinstance(raw, int) or isinstance(raw, bool):
            raise DecodeError("wrong_type", f"{where}: expected int, got {type(raw).__name__}")
        return raw
    if hint is float:
        if not isinstance(raw, int | float) or isinstance(raw, bool):
            raise DecodeError("wrong_type", f"{where}: expected float, got {type(raw).__name__}")
        if not math.isfinite(raw):
            raise DecodeError("non_finite", f"{where}: {raw} is not finite")
        return float(raw)
    if hint is str:
        if not isinstance(raw, str):
            raise DecodeError("wrong_type", f"{where}: expected str, got {type(raw).__name__}")
        return raw
    raise TypeError(f"unsupported annotation {hint!r} at {where}")  # a schema bug, not bad input


def _decode_message(raw: typing.Any, cls: type, where: str) -> typing.Any:
    if not isinstance(raw, dict):
        raise DecodeError("wrong_type", f"{where or cls.__name__}: expected a map, got {type(raw).__name__}")
    hints = _hints(cls)
    kwargs: dict[str, typing.Any] = {}
    for f in dataclasses.fields(cls):
        path = f"{where}.{f.name}" if where else f"{cls.__name__}.{f.name}"
        if f.name not in raw:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise DecodeError("missing_field", f"{path} is missing")
            continue
        kwargs[f.name] = _decode_value(raw[f.name], hints[f.name], f.metadata.get("array"), path)
    message = cls(**kwargs)
    check = getattr(message, "check", None)
    if check is not None:
        try:
            check()
        except ValueError as exc:
            raise DecodeError("bad_value", f"{where or cls.__name__}: {exc}") from None
    return message


def decode(payload: bytes | bytearray | memoryview, cls: type) -> typing.Any:
    """msgpack bytes -> a ``cls`` message, or :class:`DecodeError`. Never anything else."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise DecodeError("too_large", f"{len(payload)} bytes exceed {MAX_MESSAGE_BYTES}")
    try:
        raw = msgpack.unpackb(
            payload,
            raw=False,
            use_list=True,
            strict_map_key=True,
            max_bin_len=MAX_BIN_BYTES,
            max_str_len=MAX_STR_LEN,
            max_array_len=MAX_ARRAY_LEN,
            max_map_len=MAX_MAP_LEN,
            max_ext_len=0,
        )
    except (
        ValueError,
        msgpack.UnpackException,
        TypeError,
        OverflowError,
        MemoryError,
        RecursionError,
    ) as exc:
        # ExtraData, FormatError, StackError and "exceeds max_*_len" are all ValueError subclasses.
        raise DecodeError("not_msgpack", f"{type(exc).__name__}: {exc}"[:300]) from None
    header = raw.get("header") if isinstance(raw, dict) else None
    schema = getattr(cls, "SCHEMA", None)
    if schema is not None and isinstance(header, dict) and header.get("schema") != schema:
        raise DecodeError("wrong_schema", f"schema {header.get('schema')!r} where {schema!r} is expected")
    try:
        return _decode_message(raw, cls, "")
    except RecursionError:
        raise DecodeError("wrong_type", "nesting too deep") from None


def validate(message: typing.Any) -> None:
    """Round-trip-free check of an outgoing message (types, dtypes, shapes, finiteness, ``check()``)."""
    _decode_message(_encode_value(message), type(message), "")
