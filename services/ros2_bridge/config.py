from __future__ import annotations

from dataclasses import dataclass, field

from services.runtime.config import CommonConfig


@dataclass
class Ros2TopicsConfig:
    """ROS 2 topic names; relative names go under ``namespace``, absolute ones (``/tf``) stay."""

    grasps: str = "pomona/grasps"
    fruits: str = "pomona/fruits"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    color_image: str = "pomona/color/image_raw"
    camera_info: str = "pomona/color/camera_info"
    depth_image: str = "pomona/aligned_depth/image_raw"


@dataclass
class Ros2BridgeConfig:
    common: CommonConfig = field(default_factory=CommonConfig)
    # "zenoh": rmw_zenoh's keys on Pomona's own router (no ROS install); "rclpy": a real ROS 2 node
    # through the installed RMW, DDS by default (the ros2 extra; services/ros2_bridge/dds.py).
    transport: str = "zenoh"
    domain_id: int = 0  # ROS_DOMAIN_ID of the ROS 2 side
    namespace: str = ""  # ROS namespace of the node and its relative topics ("" = "/")
    node_name: str = "pomona_bridge"
    # The ROS 2 distribution whose message definitions (and so RIHS01 type hashes) the bridge speaks:
    # rosbags' type store of that name. The zenoh transport needs jazzy or newer (humble has no type
    # hashes and 24-byte GIDs: refused at start).
    ros_distro: str = "jazzy"
    base_frame: str = "base_link"  # the robot base frame of T_base_camera and T_base_grasp
    camera_frame: str = "camera_color_optical_frame"  # Pomona's camera frame is the optical frame
    publish_tf: bool = True
    # rclpy transport: the camera mounting (base_frame -> camera_frame) on topics.tf_static, transient
    # local, sent again only when it changes (a fixed mount); false (a camera on the arm): on topics.tf
    # with every frame. The zenoh transport always sends it on topics.tf.
    static_camera_mount: bool = True
    # Colour, aligned depth and CameraInfo of every frame (about 1.5 MB per 640x480 frame): off by default.
    publish_images: bool = False
    fruit_marker_lifetime_s: float = 1.0  # RViz removes a marker not refreshed within this
    default_fruit_radius_m: float = 0.04  # a tracked fruit whose grasp did not arrive is drawn this size
    topics: Ros2TopicsConfig = field(default_factory=Ros2TopicsConfig)
