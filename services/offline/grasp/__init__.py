"""Grasp and sizing evaluations: the paper's Tables 1-2, the chain's radius error, the Kinect sphere check."""
