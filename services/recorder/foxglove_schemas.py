"""JSON schemas of the Foxglove message types the derived channels use (written out here, offline).

Field names, types and required lists follow Foxglove's published schemas (foxglove.CompressedImage,
foxglove.ImageAnnotations, foxglove.SceneUpdate, foxglove.FrameTransform); bytes are base64 strings in JSON encoding.
"""

from __future__ import annotations

import json


def _obj(title: str, props: dict, required: list[str] | None = None) -> dict:
    return {"title": title, "type": "object", "properties": props, "required": required or list(props)}


def _arr(item: dict) -> dict:
    return {"type": "array", "items": item}


NUMBER, STRING, BOOL = {"type": "number"}, {"type": "string"}, {"type": "boolean"}
TIME = _obj(
    "time",
    {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
)
DURATION = _obj(
    "duration", {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}
)
COLOR = _obj("foxglove.Color", {"r": NUMBER, "g": NUMBER, "b": NUMBER, "a": NUMBER})
POINT2 = _obj("foxglove.Point2", {"x": NUMBER, "y": NUMBER})
VECTOR3 = _obj("foxglove.Vector3", {"x": NUMBER, "y": NUMBER, "z": NUMBER})
QUATERNION = _obj("foxglove.Quaternion", {"x": NUMBER, "y": NUMBER, "z": NUMBER, "w": NUMBER})
POSE = _obj("foxglove.Pose", {"position": VECTOR3, "orientation": QUATERNION})
KEY_VALUE = _obj("foxglove.KeyValuePair", {"key": STRING, "value": STRING})
POINTS_TYPE = {
    "title": "foxglove.PointsAnnotationType",
    "oneOf": [
        {"title": t, "const": i}
        for i, t in enumerate(("UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP", "LINE_LIST"))
    ],
}

COMPRESSED_IMAGE = _obj(
    "foxglove.CompressedImage",
    {
        "timestamp": TIME,
        "frame_id": STRING,
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": STRING,
    },
)
IMAGE_ANNOTATIONS = _obj(
    "foxglove.ImageAnnotations",
    {
        "circles": _arr(
            _obj(
                "foxglove.CircleAnnotation",
                {
                    "timestamp": TIME,
                    "position": POINT2,
                    "diameter": NUMBER,
                    "thickness": NUMBER,
                    "fill_color": COLOR,
                    "outline_color": COLOR,
                },
            )
        ),
        "points": _arr(
            _obj(
                "foxglove.PointsAnnotation",
                {
                    "timestamp": TIME,
                    "type": POINTS_TYPE,
                    "points": _arr(POINT2),
                    "outline_color": COLOR,
                    "outline_colors": _arr(COLOR),
                    "fill_color": COLOR,
                    "thickness": NUMBER,
                },
            )
        ),
        "texts": _arr(
            _obj(
                "foxglove.TextAnnotation",
                {
                    "timestamp": TIME,
                    "position": POINT2,
                    "text": STRING,
                    "font_size": NUMBER,
                    "text_color": COLOR,
                    "background_color": COLOR,
                },
            )
        ),
    },
)
_ARROW = _obj(
    "foxglove.ArrowPrimitive",
    {
        "pose": POSE,
        "shaft_length": NUMBER,
        "shaft_diameter": NUMBER,
        "head_length": NUMBER,
        "head_diameter": NUMBER,
        "color": COLOR,
    },
)
_SPHERE = _obj("foxglove.SpherePrimitive", {"pose": POSE, "size": VECTOR3, "color": COLOR})
_ANY_PRIMITIVE = {"type": "object"}  # cubes, cylinders, lines, triangles, texts, models: always empty here
SCENE_UPDATE = _obj(
    "foxglove.SceneUpdate",
    {
        "deletions": _arr(
            _obj(
                "foxglove.SceneEntityDeletion",
                {"timestamp": TIME, "type": {"oneOf": [{"const": 0}, {"const": 1}]}, "id": STRING},
            )
        ),
        "entities": _arr(
            _obj(
                "foxglove.SceneEntity",
                {
                    "timestamp": TIME,
                    "frame_id": STRING,
                    "id": STRING,
                    "lifetime": DURATION,
                    "frame_locked": BOOL,
                    "metadata": _arr(KEY_VALUE),
                    "arrows": _arr(_ARROW),
                    "cubes": _arr(_ANY_PRIMITIVE),
                    "spheres": _arr(_SPHERE),
                    "cylinders": _arr(_ANY_PRIMITIVE),
                    "lines": _arr(_ANY_PRIMITIVE),
                    "triangles": _arr(_ANY_PRIMITIVE),
                    "texts": _arr(_ANY_PRIMITIVE),
                    "models": _arr(_ANY_PRIMITIVE),
                },
            )
        ),
    },
)

FRAME_TRANSFORM = _obj(
    "foxglove.FrameTransform",
    {
        "timestamp": TIME,
        "parent_frame_id": STRING,
        "child_frame_id": STRING,
        "translation": VECTOR3,
        "rotation": QUATERNION,
    },
)

SCHEMAS = {
    s["title"]: json.dumps(s).encode()
    for s in (COMPRESSED_IMAGE, IMAGE_ANNOTATIONS, SCENE_UPDATE, FRAME_TRANSFORM)
}
