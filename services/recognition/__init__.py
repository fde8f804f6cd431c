"""Recognition: Dasnet (ONNX, onnxruntime on the CPU) finds and segments apples in each colour frame.

Input: ``frame`` (its worker key: frames are dispatched, each to one worker). Output: ``detections``
dispatched to one live cloud-processing worker. A frame with no apple is reported dropped (``no_fruit``).
"""
