"""The torch side of Pomona: networks, training, ONNX export. The only package that imports torch."""
