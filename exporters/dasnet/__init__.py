"""Dasnet, the paper's one-stage recognition network: definition, data, training, ONNX export (torch side)."""
