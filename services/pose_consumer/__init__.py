"""Pose consumer: checks, de-duplicates and orders grasp poses, and sends pick commands to the arm.

Inputs: ``grasps`` (GraspPoses), ``dropped`` (FrameDropped), ``arm/status`` (ArmStatus).
Outputs: ``arm/command`` (ArmCommand). It is the end of the line, so it also accounts for every frame
and keeps the end-to-end latency metrics.
"""
