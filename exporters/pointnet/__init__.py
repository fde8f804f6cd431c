"""PointNet grasp estimation, torch side: network, augmentations, training pool, training, ONNX export."""
