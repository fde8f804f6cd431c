"""Foxglove channels derived from a recording: what Foxglove's Image and 3D panels show without plugins.

Per camera, beside the raw channels (JSON encoding, Foxglove's own schemas):

- ``/foxglove/<robot>/<camera>/image``: ``foxglove.CompressedImage`` (JPEG of the colour frame);
- ``/foxglove/<robot>/<camera>/detections``: ``foxglove.ImageAnnotations``: boxes and mask outlines
  (line loops), scores (texts);
- ``/foxglove/<robot>/<camera>/grasps``: ``foxglove.ImageAnnotations``: grasp points (circles) and the
  approach direction (a line), projected with the camera's intrinsics;
- ``/foxglove/<robot>/<camera>/scene``: ``foxglove.SceneUpdate`` in the camera optical frame
  ``<camera>_optical``: fitted spheres and grasp arrows (the arrow's x axis is the gripper's approach);
- ``/foxglove/<robot>/<camera>/tf``: ``foxglove.FrameTransform`` ``base`` -> ``<camera>_optical`` from the
  frame's ``T_base_camera`` (when the camera sends it), so the 3D panel can show the scene in the base frame.

Every derived message carries the capture time of its frame, so the panels line up.
``pomona export-foxglove IN.mcap --out OUT.mcap`` writes a copy with them; ``pomona record --foxglove``
adds them while recording.
"""

from __future__ import annotations

import argparse
import base64
import json
import sys
from pathlib import Path

import numpy as np

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m
from services.recorder.foxglove_schemas import SCHEMAS
from services.runtime.image_transport import decompress

PREFIX = "/foxglove"
ARROW_M = 0.08
_WHITE = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}
_CLEAR = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}
_YELLOW = {"r": 1.0, "g": 0.9, "b": 0.1, "a": 1.0}
_GREEN = {"r": 0.2, "g": 1.0, "b": 0.3, "a": 1.0}


def _time(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _vec(p) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def quaternion_xyzw(R: np.ndarray) -> dict:
    """Unit quaternion (x, y, z, w) of a 3x3 rotation matrix."""
    R = np.asarray(R, float)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    q = np.array(q) / np.linalg.norm(q)
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def image_message(frame: m.Frame, quality: int = 85) -> dict:
    import cv2

    ok, buf = cv2.imencode(".jpg", frame.color[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return {
        "timestamp": _time(frame.header.stamp_ns),
        "frame_id": f"{frame.header.camera}_optical",
        "data": base64.b64encode(buf.tobytes()).decode(),
        "format": "jpeg",
    }


def transform_message(frame: m.Frame) -> dict:
    T = np.asarray(frame.T_base_camera, float)
    return {
        "timestamp": _time(frame.header.stamp_ns),
        "parent_frame_id": "base",
        "child_frame_id": f"{frame.header.camera}_optical",
        "translation": _vec(T[:3, 3]),
        "rotation": quaternion_xyzw(T[:3, :3]),
    }


def _polygon(ts: dict, points, color: dict, kind: int = 2, thickness: float = 2.0) -> dict:
    return {
        "timestamp": ts,
        "type": kind,
        "points": [{"x": float(x), "y": float(y)} for x, y in points],
        "outline_color": color,
        "outline_colors": [],
        "fill_color": _CLEAR,
        "thickness": thickness,
    }


def detections_message(det: m.Detections) -> dict:
    import cv2

    ts = _time(det.header.stamp_ns)
    points, texts = [], []
    for inst in det.instances:
        x0, y0, x1, y1 = (float(v) for v in inst.box_xyxy)
        points.append(_polygon(ts, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)], _GREEN))
        if inst.mask is not None and inst.mask.width and inst.mask.height:
            crop = np.unpackbits(inst.mask.bits, count=inst.mask.width * inst.mask.height)
            crop = crop.reshape(inst.mask.height, inst.mask.width).astype(np.uint8)
            contours, _ = cv2.findContours(crop, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            for c in contours:
                if len(c) >= 3:
                    xy = c[:, 0, :] + (inst.mask.x0, inst.mask.y0)
                    points.append(_polygon(ts, xy, _YELLOW, thickness=1.0))
        texts.append(
            {
                "timestamp": ts,
                "position": {"x": x0, "y": max(y0 - 2.0, 10.0)},
                "text": f"{inst.score:.2f}",
                "font_size": 12.0,
                "text_color": _WHITE,
                "background_color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.5},
            }
        )
    return {"circles": [], "points": points, "texts": texts}


def _project(intr: m.CameraIntrinsics, p) -> tuple[float, float]:
    z = max(float(p[2]), 1e-6)
    return intr.fx * float(p[0]) / z + intr.cx, intr.fy * float(p[1]) / z + intr.cy


def grasp_annotations_message(poses: m.GraspPoses, intr: m.CameraIntrinsics) -> dict:
    ts = _time(poses.header.stamp_ns)
    circles, points = [], []
    for g in poses.grasps:
        p = np.asarray(g.position_m, float)
        u, v = _project(intr, p)
        colour = _YELLOW if g.valid else {"r": 1.0, "g": 0.3, "b": 0.3, "a": 1.0}
        circles.append(
            {
                "timestamp": ts,
                "position": {"x": u, "y": v},
                "diameter": 8.0,
                "thickness": 2.0,
                "fill_color": _CLEAR,
                "outline_color": colour,
            }
        )
        start = _project(intr, p - ARROW_M * np.asarray(g.T_camera_grasp, float)[:3, 0])
        points.append(_polygon(ts, [start, (u, v)], colour, kind=4))
    return {"circles": circles, "points": points, "texts": []}


def scene_message(poses: m.GraspPoses) -> dict:
    ts = _time(poses.header.stamp_ns)
    spheres, arrows = [], []
    for g in poses.grasps:
        colour = (
            {"r": 0.9, "g": 0.2, "b": 0.2, "a": 0.5} if g.valid else {"r": 0.5, "g": 0.5, "b": 0.5, "a": 0.3}
        )
        d = 2 * float(g.radius_m)
        spheres.append(
            {
                "pose": {
                    "position": _vec(g.centre_m),
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
                "size": {"x": d, "y": d, "z": d},
                "color": colour,
            }
        )
        T = np.asarray(g.T_camera_grasp, float)
        start = np.asarray(g.position_m, float) - ARROW_M * T[:3, 0]  # the arrow ends at the grasp point
        arrows.append(
            {
                "pose": {"position": _vec(start), "orientation": quaternion_xyzw(T[:3, :3])},
                "shaft_length": ARROW_M * 0.75,
                "shaft_diameter": 0.006,
                "head_length": ARROW_M * 0.25,
                "head_diameter": 0.014,
                "color": _YELLOW,
            }
        )
    entity = {
        "timestamp": ts,
        "frame_id": f"{poses.header.camera}_optical",
        "id": "grasps",  # one entity per camera, replaced by each frame's
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [{"key": "frame_id", "value": str(poses.header.frame_id)}],
        "arrows": arrows,
        "cubes": [],
        "spheres": spheres,
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }
    return {"deletions": [], "entities": [entity]}


class FoxgloveDeriver:
    """Turns raw Pomona messages into Foxglove messages written beside them (one writer at a time)."""

    def __init__(self) -> None:
        self._writer = None
        self._schema_ids: dict[str, int] = {}
        self.intrinsics: dict[str, m.CameraIntrinsics] = {}  # camera -> latest intrinsics
        self.written = 0
        self.bad = 0

    def bind(self, writer) -> None:
        """Write into this PomonaWriter from now on (a new file when the recorder splits)."""
        self._writer = writer
        self._schema_ids = {}

    def _put(self, key: str, schema: str, message: dict, log_ns: int, stamp_ns: int, seq: int) -> None:
        w = self._writer
        if schema not in self._schema_ids:
            self._schema_ids[schema] = w.writer.register_schema(schema, "jsonschema", SCHEMAS[schema])
        cid = w.channel_id(key, self._schema_ids[schema], "json")
        w.writer.add_message(cid, log_ns, json.dumps(message).encode(), stamp_ns, seq & 0xFFFFFFFF)
        self.written += 1

    def feed(self, topic: keys.Topic, payload: bytes, log_ns: int) -> None:
        if topic not in (keys.FRAME, keys.DETECTIONS, keys.GRASPS):
            return
        try:
            msg = codec.decode(payload, topic.message)
            if topic is keys.FRAME:
                msg = decompress(msg)  # a frame recorded as it crossed a link, compressed
        except DecodeError:
            self.bad += 1  # the raw channel keeps it; there is nothing to draw
            return
        h = msg.header
        base = f"{PREFIX}/{h.robot}/{h.camera}"
        if topic is keys.FRAME:
            self.intrinsics[h.camera] = msg.intrinsics
            self._put(
                f"{base}/image",
                "foxglove.CompressedImage",
                image_message(msg),
                log_ns,
                h.stamp_ns,
                h.frame_id,
            )
            if msg.T_base_camera is not None:
                tf = transform_message(msg)
                self._put(f"{base}/tf", "foxglove.FrameTransform", tf, log_ns, h.stamp_ns, h.frame_id)
        elif topic is keys.DETECTIONS:
            self._put(
                f"{base}/detections",
                "foxglove.ImageAnnotations",
                detections_message(msg),
                log_ns,
                h.stamp_ns,
                h.frame_id,
            )
        else:
            intr = self.intrinsics.get(h.camera)
            if intr is not None:
                self._put(
                    f"{base}/grasps",
                    "foxglove.ImageAnnotations",
                    grasp_annotations_message(msg, intr),
                    log_ns,
                    h.stamp_ns,
                    h.frame_id,
                )
            self._put(
                f"{base}/scene", "foxglove.SceneUpdate", scene_message(msg), log_ns, h.stamp_ns, h.frame_id
            )


def export(src: Path, out: Path, progress: bool = True) -> tuple[int, int]:
    """Copy ``src`` to ``out`` with the Foxglove channels added -> (raw messages, derived messages).

    Raises RecordingDamagedError after writing (and finishing) everything before the damage.
    """
    from tqdm import tqdm

    from services.recorder.mcap_io import PomonaWriter, read_messages, read_metadata

    meta = read_metadata(src)
    writer = PomonaWriter(out, meta)
    fox = FoxgloveDeriver()
    fox.bind(writer)
    n = 0
    try:
        for msg in tqdm(read_messages(src), desc="export-foxglove", unit="msg", disable=not progress):
            writer.add(msg.key, msg.payload, msg.log_ns, msg.publish_ns, msg.sequence)
            n += 1
            topic = keys.topic_for_key(msg.key)
            if topic is not None:
                fox.feed(topic, msg.payload, msg.log_ns)
    finally:
        writer.finish()
    return n, fox.written


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="a pomona recording (MCAP)")
    p.add_argument("--out", type=Path, required=True, help="the MCAP to write (raw + Foxglove channels)")


def run(args: argparse.Namespace) -> int:
    from services.recorder.mcap_io import RecordingDamagedError, RecordingError

    if args.out.resolve() == args.file.resolve():
        print(f"pomona export-foxglove: --out {args.out} is the input file", file=sys.stderr)
        return 2
    try:
        n, derived = export(args.file, args.out, progress=sys.stderr.isatty())
    except RecordingDamagedError as exc:
        print(f"pomona export-foxglove: {exc} ({args.out} holds what came before)", file=sys.stderr)
        return 1
    except RecordingError as exc:
        print(f"pomona export-foxglove: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"pomona export-foxglove: {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: {n} raw message(s), {derived} Foxglove message(s)")
    return 0
