"""Grasp estimation: PointNet (ONNX) — or the RANSAC / Hough sphere baselines — on every fruit cloud of a
frame in one batch, giving each fruit's sphere and grasp pose.

Input: ``clouds`` (its worker key). Output: ``grasps`` (GraspPoses, reliable) in the camera frame and,
with the camera's mounting that came with the frame (``FruitClouds.T_base_camera``), in the robot base
frame too.
"""
