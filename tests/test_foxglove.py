"""Foxglove channels: every derived message decodes with the mcap reader and validates against the
JSON schema its channel declares; the content matches the raw messages it came from."""

from __future__ import annotations

import base64
import json

import jsonschema
import numpy as np
import pytest

pytest.importorskip("mcap", reason="the mcap package is needed: pip install -e '.[dev]'")
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader

from proto import codec
from proto.v1 import keys
from services.recorder.foxglove import export, quaternion_xyzw
from services.recorder.record import Recorder
from services.runtime import geometry
from services.runtime.bus import FakeBus
from tests.test_monitor import C, R, detections, frame, grasps


class JsonSchemaDecoder(DecoderFactory):
    """Decodes ``json`` messages and validates each against its channel's declared JSON schema."""

    def __init__(self) -> None:
        self.validated = 0

    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json" or schema is None or schema.encoding != "jsonschema":
            return None
        validator = jsonschema.Draft202012Validator(json.loads(schema.data))

        def decode(data: bytes):
            obj = json.loads(data)
            validator.validate(obj)
            self.validated += 1
            return obj

        return decode


def make_recording(path, foxglove: bool):
    bus = FakeBus()
    rec = Recorder(bus, path, foxglove=foxglove)
    rec.start()
    for fid in range(3):
        bus.put(keys.FRAME, keys.FRAME.key(R, C), codec.encode(frame(fid)))
        bus.put(keys.DETECTIONS, keys.DETECTIONS.key(R, C), codec.encode(detections(fid)))
        bus.put(keys.GRASPS, keys.GRASPS.key(R, C), codec.encode(grasps(fid)))
    rec.stop()
    return rec


def derived(path):
    factory = JsonSchemaDecoder()
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[factory])
        topics = [c.topic for c in reader.get_summary().channels.values() if c.message_encoding == "json"]
        out = [
            (ch.topic, sch.name, obj) for sch, ch, _msg, obj in reader.iter_decoded_messages(topics=topics)
        ]
    assert factory.validated == len(out) > 0
    return out


@pytest.mark.parametrize("how", ["record --foxglove", "export-foxglove"])
def test_derived_messages_validate_against_their_declared_schemas(tmp_path, how):
    if how == "record --foxglove":
        make_recording(tmp_path / "out.mcap", foxglove=True)
    else:
        make_recording(tmp_path / "raw.mcap", foxglove=False)
        n_raw, n_derived = export(tmp_path / "raw.mcap", tmp_path / "out.mcap", progress=False)
        assert (n_raw, n_derived) == (9, 12)
    msgs = derived(tmp_path / "out.mcap")
    by_topic = {}
    for topic, schema, obj in msgs:
        by_topic.setdefault((topic, schema), []).append(obj)
    base = f"/foxglove/{R}/{C}"
    assert {k: len(v) for k, v in by_topic.items()} == {
        (f"{base}/image", "foxglove.CompressedImage"): 3,
        (f"{base}/detections", "foxglove.ImageAnnotations"): 3,
        (f"{base}/grasps", "foxglove.ImageAnnotations"): 3,
        (f"{base}/scene", "foxglove.SceneUpdate"): 3,
    }
    import cv2

    img = by_topic[(f"{base}/image", "foxglove.CompressedImage")][0]
    pixels = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert pixels.shape == (120, 160, 3) and img["format"] == "jpeg"
    f0 = frame(0)
    assert (
        img["timestamp"]["sec"] * 10**9 + img["timestamp"]["nsec"] // 10**6 * 10**6
        <= f0.header.stamp_ns + 10**9
    )
    det = by_topic[(f"{base}/detections", "foxglove.ImageAnnotations")][0]
    box = det["points"][0]["points"]
    assert [(p["x"], p["y"]) for p in box] == [(70, 40), (90, 40), (90, 60), (70, 60)]
    outline = np.array([(p["x"], p["y"]) for p in det["points"][1]["points"]])  # the mask's outline
    assert outline.min(axis=0).tolist() == [70, 40] and outline.max(axis=0).tolist() == [89, 59]
    scene = by_topic[(f"{base}/scene", "foxglove.SceneUpdate")][0]["entities"][0]
    g = grasps(0).grasps[0]
    sphere = scene["spheres"][0]
    assert np.allclose([sphere["pose"]["position"][a] for a in "xyz"], g.centre_m)
    assert sphere["size"]["x"] == pytest.approx(2 * g.radius_m)
    arrow = scene["arrows"][0]
    q = arrow["pose"]["orientation"]
    x_axis = rotate([q["x"], q["y"], q["z"], q["w"]], [1.0, 0.0, 0.0])
    tip = np.array([arrow["pose"]["position"][a] for a in "xyz"]) + x_axis * (
        arrow["shaft_length"] + arrow["head_length"]
    )
    assert np.allclose(tip, g.position_m, atol=1e-6)  # the arrow ends at the grasp point
    assert np.allclose(x_axis, g.T_camera_grasp[:3, 0], atol=1e-6)


def test_the_camera_pose_becomes_a_frame_transform(tmp_path):
    T = geometry.T_camera_grasp(np.array([0.3, -0.1, 1.2]), 0.4, -0.2)  # any rigid pose will do
    f = frame(0)
    f.T_base_camera = T
    bus = FakeBus()
    rec = Recorder(bus, tmp_path / "tf.mcap", foxglove=True)
    rec.start()
    bus.put(keys.FRAME, keys.FRAME.key(R, C), codec.encode(f))
    rec.stop()
    (tf,) = [
        obj for topic, schema, obj in derived(tmp_path / "tf.mcap") if schema == "foxglove.FrameTransform"
    ]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("base", f"{C}_optical")
    assert np.allclose([tf["translation"][a] for a in "xyz"], T[:3, 3])
    q = [tf["rotation"][k] for k in "xyzw"]
    assert np.allclose(rotate(q, [0.0, 0.0, 1.0]), T[:3, 2], atol=1e-9)


def rotate(q, v):
    x, y, z, w = q
    u = np.array([x, y, z])
    v = np.asarray(v, float)
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


@pytest.mark.parametrize("theta,phi", [(0.0, 0.0), (0.5, -0.3), (-0.7, 0.7)])
def test_quaternion_matches_the_rotation(theta, phi):
    T = geometry.T_camera_grasp(np.zeros(3), theta, phi)
    q = quaternion_xyzw(T[:3, :3])
    for axis in np.eye(3):
        assert np.allclose(rotate([q[k] for k in "xyzw"], axis), T[:3, :3] @ axis, atol=1e-9)
