"""``ros2_bridge``: Pomona's results as ROS 2 topics: on the same Zenoh as rmw_zenoh speaks them
(``transport = "zenoh"``, below), or as a real rclpy node through the installed RMW, DDS
(``transport = "rclpy"``, ``dds.py``: the same messages and CDR, ``/tf_static`` transient local).

An observer (like the monitor): it only listens to the Pomona bus and re-publishes in ROS 2's form; no
stage waits for it. A ROS 2 node running ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` against the same Zenoh
router sees it as the node ``pomona_bridge`` (liveliness tokens) and receives CDR messages (serialised by
``rosbags``) on rmw_zenoh's key expressions (``keys.py``), with its attachment (sequence number, source
timestamp, GID).

Inputs (Pomona, ``proto/v1/keys.py``): ``grasps`` (GraspPoses), ``fruit/tracks`` (FruitTracks),
``clouds`` (FruitClouds: the camera pose for tf), and ``frame`` only when images are on.
Outputs (ROS 2, names relative to ``namespace``; see docs/ros2.md):

- ``pomona/grasps``      geometry_msgs/msg/PoseArray: the valid grasps of each frame, in ``base_frame``;
- ``pomona/fruits``      visualization_msgs/msg/MarkerArray: a sphere and a text label per tracked fruit,
                         its marker id the track id;
- ``/tf``                tf2_msgs/msg/TFMessage: ``base_frame`` -> ``camera_frame`` (T_base_camera);
- ``pomona/color/image_raw``, ``pomona/color/camera_info``, ``pomona/aligned_depth/image_raw``
                         sensor_msgs/msg/Image and CameraInfo (off by default: bandwidth).

Config: ``config.py`` (``deploy/config/ros2_bridge.toml``). Metrics: ``pomona_ros2_published_total``,
``pomona_ros2_published_bytes_total`` (by ROS topic) and ``pomona_ros2_skipped_total`` (by reason).
"""
