"""Offline tools that run on the box without torch: evaluation, benchmarks, dataset tools, the Kinect check.

They score and time the ONNX models the services serve, through the same code the services call
(``services.recognition.model``, ``services.grasp_estimation.estimators``, ...). No stage package imports
from here; the torch side (``exporters``) may, never the reverse.

| module | command |
|---|---|
| ``eval_recognition`` | ``pomona eval recognition`` |
| ``eval_grasp``, ``kinect_check`` | ``pomona eval grasp`` (``--kinect``) |
| ``bench_bus`` | ``pomona bench bus`` |
| ``bench_recognition`` | ``pomona bench recognition`` |
| ``bench_grasp`` | ``pomona bench grasp`` |
| ``bench_synth`` | ``pomona bench synth`` |
| ``bench_pipeline`` | ``pomona bench pipeline`` |
| ``dataset_synth``, ``dataset_show`` | ``pomona dataset synth``, ``pomona dataset show`` |
| ``datasets`` | readers of the real photo sets (YOLO labels, the by-photo split) |
"""
