"""A RealSense-like ROS 2 camera in its own process: rclpy from PyPI's wheels, messages built as rclpy's own
objects (not with Pomona's code), the oracle of the ROS camera tests.

``python -m tests.integration.ros2_camera --out FILE [--compressed] [--rate-hz 2.5]`` publishes rendered
orchard frames on realsense2_camera's topic names (``/camera/camera/color/image_raw``,
``.../aligned_depth_to_color/image_raw``, ``.../color/camera_info``; with ``--compressed`` the colour as
``sensor_msgs/CompressedImage`` jpeg on ``.../color/image_raw/compressed``), colour ``rgb8`` and ``bgr8``
and depth ``16UC1`` (mm) and ``32FC1`` (m) in turn, a plumb_bob CameraInfo with distortion. One JSON line
per frame sent: its stamp, seed and encodings. Runs until SIGTERM. Start it with ``ros2_env.rclpy_env``.
"""

from __future__ import annotations

import argparse
import array
import json
import signal
import sys
import threading
import time

DISTORTION = [0.02, -0.01, 0.001, -0.0005, 0.002]
SEEDS = (3, 4, 5)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="JSON lines, one per frame sent")
    p.add_argument("--compressed", action="store_true", help="colour as CompressedImage (jpeg)")
    p.add_argument("--rate-hz", type=float, default=2.5, help="frames per second (default 2.5)")
    args = p.parse_args(argv)

    import cv2
    import numpy as np
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image

    from services.orchard_sim import SceneConfig, render_frame

    frames = [render_frame(SceneConfig(n_apples=(5, 5)), seed=s) for s in SEEDS]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    out = open(args.out, "w", buffering=1)  # noqa: SIM115 - line-buffered until the process ends

    rclpy.init()
    node = rclpy.create_node("camera", namespace="/camera", start_parameter_services=False)
    qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)  # realsense2_camera's default
    ns = "/camera/camera"
    color_pub = (
        node.create_publisher(CompressedImage, f"{ns}/color/image_raw/compressed", qos)
        if args.compressed
        else node.create_publisher(Image, f"{ns}/color/image_raw", qos)
    )
    depth_pub = node.create_publisher(Image, f"{ns}/aligned_depth_to_color/image_raw", qos)
    info_pub = node.create_publisher(CameraInfo, f"{ns}/color/camera_info", qos)

    def header(msg, stamp_ns: int) -> None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.header.frame_id = "camera_color_optical_frame"

    k = 0
    try:
        while not stop.is_set():
            f = frames[k % len(frames)]
            h, w = f.depth_mm.shape
            stamp = time.time_ns()
            c = f.camera
            info = CameraInfo()
            header(info, stamp)
            info.height, info.width = h, w
            info.distortion_model = "plumb_bob"
            info.d = array.array("d", DISTORTION)
            info.k = [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0]
            info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
            info.p = [c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
            if args.compressed:
                color = CompressedImage()
                header(color, stamp)
                color.format = "rgb8; jpeg compressed bgr8"  # image_transport's spelling
                ok, jpeg = cv2.imencode(".jpg", f.color[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
                assert ok
                color.data = array.array("B", jpeg.tobytes())
                color_encoding = "jpeg"
            else:
                color = Image()
                header(color, stamp)
                color_encoding = "rgb8" if k % 2 == 0 else "bgr8"
                pixels = f.color if color_encoding == "rgb8" else f.color[:, :, ::-1]
                color.height, color.width, color.encoding, color.step = h, w, color_encoding, 3 * w
                color.data = array.array("B", np.ascontiguousarray(pixels).tobytes())
            depth = Image()
            header(depth, stamp)
            depth_encoding = "16UC1" if k % 4 < 2 else "32FC1"
            if depth_encoding == "16UC1":
                values, bpp = np.ascontiguousarray(f.depth_mm, "<u2"), 2
            else:  # metres, 0 where there is no reading
                values, bpp = np.ascontiguousarray(f.depth_mm.astype("<f4") / 1000.0, "<f4"), 4
            depth.height, depth.width, depth.encoding, depth.step = h, w, depth_encoding, bpp * w
            depth.data = array.array("B", values.tobytes())
            info_pub.publish(info)
            color_pub.publish(color)
            depth_pub.publish(depth)
            out.write(
                json.dumps(
                    {
                        "stamp_ns": stamp,
                        "seed": SEEDS[k % len(SEEDS)],
                        "color": color_encoding,
                        "depth": depth_encoding,
                        "matched": color_pub.get_subscription_count(),
                    }
                )
                + "\n"
            )
            k += 1
            stop.wait(1.0 / args.rate_hz)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
