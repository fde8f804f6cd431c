"""JSON schemas of the proto v1 messages, generated from the dataclasses (MCAP ``jsonschema`` schemas).

The payload on the wire is msgpack; the schema describes the same tree (an array is a map of dtype, shape
and ``data`` bytes). Tools that only read schemas (Foxglove, ``mcap info``) see field names and types.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from functools import cache

import numpy as np

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "msgpack"


def _array_schema(spec) -> dict:
    out: dict = {
        "type": "object",
        "properties": {
            "dtype": {"type": "string"},
            "shape": {"type": "array", "items": {"type": "integer"}},
            "data": {"type": "string", "contentEncoding": "binary"},
        },
        "required": ["dtype", "shape", "data"],
    }
    if spec is not None:
        out["properties"]["dtype"]["const"] = spec.dtype
        out["description"] = f"shape {list(spec.shape)} (null: any length), little-endian raw bytes"
    return out


def _value_schema(hint, spec) -> dict:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return {"anyOf": [_value_schema(args[0], spec), {"type": "null"}]}
    if hint is np.ndarray:
        return _array_schema(spec)
    if dataclasses.is_dataclass(hint):
        return _object_schema(hint)
    if origin is list:
        (item,) = typing.get_args(hint)
        return {"type": "array", "items": _value_schema(item, None)}
    return {
        int: {"type": "integer"},
        float: {"type": "number"},
        str: {"type": "string"},
        bool: {"type": "boolean"},
    }[hint]


def _object_schema(cls: type) -> dict:
    hints = typing.get_type_hints(cls)
    props, required = {}, []
    for f in dataclasses.fields(cls):
        props[f.name] = _value_schema(hints[f.name], f.metadata.get("array"))
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(f.name)
    out = {"type": "object", "title": cls.__name__, "properties": props, "required": required}
    if cls.__doc__:
        out["description"] = " ".join(cls.__doc__.split())
    return out


@cache
def json_schema(cls: type) -> bytes:
    """The JSON schema (UTF-8 bytes) of one message dataclass, e.g. ``m.Frame``."""
    return json.dumps(
        {"$schema": "https://json-schema.org/draft/2020-12/schema", **_object_schema(cls)}
    ).encode()


def schema_name(cls: type) -> str:
    return getattr(cls, "SCHEMA", f"pomona.{cls.__name__}")
