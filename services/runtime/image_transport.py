"""Frames that cross a link compressed, as ROS image_transport's "compressed" transport (issue 34).

On one host a frame travels raw, in Zenoh's shared memory (a reference, no copy on the wire). To a worker
on another box a 640x480 RGB-D frame is 1.5 MB, 123 ms on a 100 Mbit/s link; compressed it is the colour
as JPEG (OpenCV's ``cv2.imencode``, libjpeg-turbo; the quality is the camera's ``link.jpeg_quality``) and
the depth lossless, zstd of its raw uint16 (``zstandard``, already the recorder's; on the synthetic and
the Redwood depth about as small as PNG through cv2, and several times faster to encode).

Where a worker is: its instance name, ``<service>-<box>-<k>`` as ``pomona up --box`` names it and
``<service>-<host>-<k>`` as the systemd units do (:func:`place_of_instance`), carried by its liveliness
token. A worker whose place is not the camera's own gets compressed frames; an unnamed place (a one-box
``<service>-<k>``) counts as the camera's own.

Decoding never trusts the input: the JPEG's size is read from its header before it is decoded and must
be the intrinsics', the zstd frame must declare exactly ``height * width * 2`` bytes; anything else is one
:class:`DecodeError` with reason :data:`metrics.BAD_IMAGE`.
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass

import numpy as np

from proto.errors import DecodeError
from proto.v1 import messages as m
from services.runtime import metrics as mn

LINK_COMPRESS = ("remote", "never", "always")
# The largest frame a compressed link frame may decode to unless the deployment says its cameras'
# (common.max_frame_width/height): RealSense's largest colour mode, not the codec's 8192x8192.
MAX_FRAME = (1920, 1080)
# cv2.IMWRITE_JPEG_SAMPLING_FACTOR_* (written out: importing cv2 here would load it for every config)
JPEG_SUBSAMPLING = {"4:2:0": 0x221111, "4:2:2": 0x211111, "4:4:4": 0x111111}


@dataclass
class LinkCompression:
    """``compress``: "remote" (frames to a worker on another box or host), "never", or "always" (tests,
    benchmarks). ``jpeg_quality``: 1-100 (90 with 4:4:4: recall within 0.005 of raw). ``zstd_level``:
    the depth's (1: fastest; higher gains a few per cent for several times the time)."""

    compress: str = "remote"
    jpeg_quality: int = 90
    # Chroma subsampling: "4:4:4" (full-resolution colour), "4:2:2", or "4:2:0" (libjpeg's default, colour
    # at half resolution each way: it cost recall 0.009 on AppleBBCH81 val even at quality 98; 4:4:4 at 90
    # none, docs/deploy.md).
    jpeg_subsampling: str = "4:4:4"
    zstd_level: int = 1

    def __post_init__(self) -> None:
        if self.compress not in LINK_COMPRESS:
            raise ValueError(f"link.compress {self.compress!r}: expected one of {LINK_COMPRESS}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"link.jpeg_quality {self.jpeg_quality}: expected 1..100")
        if self.jpeg_subsampling not in JPEG_SUBSAMPLING:
            raise ValueError(
                f"link.jpeg_subsampling {self.jpeg_subsampling!r}: expected one of {tuple(JPEG_SUBSAMPLING)}"
            )
        if not 1 <= self.zstd_level <= 22:
            raise ValueError(f"link.zstd_level {self.zstd_level}: expected 1..22")


def place_of_instance(service: str, instance: str) -> str:
    """The box or host of ``<service>-<place>-<k>`` ("" for a one-box ``<service>-<k>`` or another form)."""
    rest = instance[len(service) + 1 :] if instance.startswith(service + "-") else ""
    place, _, k = rest.rpartition("-")
    return place if place and k.isdigit() else ""


def is_remote(own_place: str, worker_service: str, worker: str) -> bool:
    """Whether ``worker`` (an instance of ``worker_service``) is on another box or host than ``own_place``."""
    theirs = place_of_instance(worker_service, worker)
    return bool(own_place and theirs and theirs != own_place)


class FrameCodec:
    """Compresses a camera's frames (one per camera process: the zstd context is reused)."""

    def __init__(self, cfg: LinkCompression) -> None:
        import zstandard

        self.cfg = cfg
        self._zstd = zstandard.ZstdCompressor(level=cfg.zstd_level, write_content_size=True)

    def compress(self, frame: m.Frame) -> m.Frame:
        """``frame`` with its pixels as ``color_jpeg`` / ``depth_zstd`` and empty arrays."""
        import cv2

        bgr = cv2.cvtColor(np.ascontiguousarray(frame.color), cv2.COLOR_RGB2BGR)
        params = [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                  JPEG_SUBSAMPLING[self.cfg.jpeg_subsampling]]  # fmt: skip
        ok, jpeg = cv2.imencode(".jpg", bgr, params)
        if not ok:
            raise RuntimeError("cv2.imencode(.jpg) failed")
        depth = np.ascontiguousarray(frame.depth, dtype="<u2")
        z = self._zstd.compress(depth.tobytes())
        return dataclasses.replace(
            frame,
            color=np.empty((0, 0, 3), np.uint8),
            depth=np.empty((0, 0), np.uint16),
            color_jpeg=jpeg.reshape(-1),
            depth_zstd=np.frombuffer(z, np.uint8),
        )


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(data: bytes) -> tuple[int, int, int]:
    """(height, width, components) from a JPEG's start-of-frame marker, without decoding the image."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no SOI marker)")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError(f"JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _SOF:
            if i + 10 > len(data):
                break
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return h, w, data[i + 9]
        if marker == 0xDA or length < 2:
            break
        i += 2 + length
    raise ValueError("no JPEG start-of-frame marker")


def png_size(data: bytes) -> tuple[int, int]:
    """(height, width) from a PNG's IHDR chunk, without decoding the image."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG (no signature)")
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise ValueError("PNG without an IHDR chunk first")
    w, h = struct.unpack(">II", data[16:24])
    return h, w


def image_header(data: bytes) -> tuple[str, int, int]:
    """("jpeg" | "png", height, width) of an encoded image, from its header alone; ValueError for anything
    else (TIFF, WebP, BMP, ...: cv2.imdecode would decode those too)."""
    if data[:2] == b"\xff\xd8":
        try:
            h, w, _ = jpeg_size(data)
        except struct.error:
            raise ValueError("JPEG header cut short") from None
        return "jpeg", h, w
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        h, w = png_size(data)
        return "png", h, w
    raise ValueError("neither a JPEG nor a PNG")


def decompress(frame: m.Frame, limit: tuple[int, int] = MAX_FRAME) -> m.Frame:
    """A compressed frame as raw (a raw one as it is); :class:`DecodeError` (``BAD_IMAGE``) when its
    images are not what its intrinsics say, or larger than ``limit`` (width, height: the deployment's
    cameras), checked before anything is decoded."""
    if not frame.compressed:
        return frame
    import cv2
    import zstandard

    w, h = frame.intrinsics.width, frame.intrinsics.height
    if w > limit[0] or h > limit[1]:
        raise DecodeError(mn.BAD_IMAGE, f"a compressed {w}x{h} frame: larger than {limit[0]}x{limit[1]}")
    jpeg = frame.color_jpeg.tobytes()
    try:
        size = jpeg_size(jpeg)
    except (ValueError, struct.error) as exc:
        raise DecodeError(mn.BAD_IMAGE, f"color_jpeg: {exc}") from None
    if size != (h, w, 3):
        raise DecodeError(mn.BAD_IMAGE, f"color_jpeg is {size}, the intrinsics say {(h, w, 3)}")
    bgr = cv2.imdecode(frame.color_jpeg, cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape != (h, w, 3):
        raise DecodeError(mn.BAD_IMAGE, "color_jpeg does not decode")
    z = frame.depth_zstd.tobytes()
    try:
        declared = zstandard.frame_content_size(z)
        if declared != h * w * 2:
            raise DecodeError(mn.BAD_IMAGE, f"depth_zstd declares {declared} bytes, not {h * w * 2}")
        raw = zstandard.ZstdDecompressor().decompress(z, max_output_size=h * w * 2)
    except (zstandard.ZstdError, ValueError) as exc:
        raise DecodeError(mn.BAD_IMAGE, f"depth_zstd: {exc}") from None
    if len(raw) != h * w * 2:
        raise DecodeError(mn.BAD_IMAGE, f"depth_zstd holds {len(raw)} bytes, not {h * w * 2}")
    return dataclasses.replace(
        frame,
        color=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
        depth=np.frombuffer(raw, "<u2").reshape(h, w),
        color_jpeg=None,
        depth_zstd=None,
    )
