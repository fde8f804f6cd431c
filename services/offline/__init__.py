"""Offline tools that run on the box without torch: evaluations, benchmarks, data sets, calibration.

They score and time the ONNX models the services serve, through the same code the services call
(``services.recognition.model``, ``services.grasp_estimation.estimators``, ...). No stage package imports
from here; the torch side (``exporters``) may, only through ``training_api``, never the reverse.

| package or module | what | commands |
|---|---|---|
| ``bench`` | benchmarks, the soak, the timing-trail tap | ``pomona bench ...``, ``pomona soak`` |
| ``harvest`` | the closed loop on simulated trees and its scoring | ``pomona eval harvest`` |
| ``recognition`` | Dasnet's figures, scoring, reports, pictures, look-alikes | ``pomona eval recognition`` |
| ``grasp`` | the paper's Tables 1-2, the chain's sizing, the Kinect spheres | ``pomona eval grasp``, ``pomona eval sizing`` |
| ``datasets`` | the real photo sets and their split, the synthetic set | ``pomona dataset synth``, ``pomona dataset show`` |
| ``hand_eye`` | the camera's ``T_base_camera`` from a ChArUco board | ``pomona calibrate hand-eye`` |
| ``training_api`` | what ``exporters`` may use of this floor | |
| ``results`` | docs/results.md's tables from the committed JSON | ``pomona results`` |
| ``infer_demo`` | the inputs of ``pomona infer``'s demo frame | |
"""
