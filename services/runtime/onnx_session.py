"""The one way Pomona opens an ONNX model: an onnxruntime CPU session with the service's thread counts.

Both served models (Dasnet in ``services.recognition.model``, PointNet in
``services.grasp_estimation.estimators``) and the metadata reader go through :func:`create_session`, so
session options are set in one place.
"""

from __future__ import annotations

from pathlib import Path


def create_session(
    path: Path, intra_op_threads: int = 1, inter_op_threads: int = 1, allow_spinning: bool = False
):
    """An ``onnxruntime.InferenceSession`` on the CPU, every graph optimisation on.

    ``intra_op_threads``: threads inside one operator (0: onnxruntime's default, one per core).
    ``allow_spinning``: onnxruntime's worker threads busy-wait for the next operator (its default). Off
    here: on a shared box spinning roughly doubled Dasnet's CPU time per frame (2 threads) for no
    latency gain, and that CPU is what the other stages need.
    Raises :class:`services.runtime.model_errors.ModelMetadataError` naming the file when it is missing or
    not a loadable model.
    """
    import onnxruntime as ort

    from services.runtime.model_errors import ModelMetadataError

    path = Path(path)
    if not path.is_file():
        raise ModelMetadataError(f"{path}: model file not found")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(intra_op_threads)
    opts.inter_op_num_threads = int(inter_op_threads)
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    spin = "1" if allow_spinning else "0"
    opts.add_session_config_entry("session.intra_op.allow_spinning", spin)
    opts.add_session_config_entry("session.inter_op.allow_spinning", spin)
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises several unrelated types
        raise ModelMetadataError(f"{path}: not a loadable ONNX model: {exc}") from exc
