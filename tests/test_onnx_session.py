"""The one onnxruntime session factory: options applied, bad files named, nobody else opens sessions."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from services.runtime.onnx_meta import ModelMetadataError, read_metadata
from services.runtime.onnx_session import create_session
from services.runtime.paths import models_dir

REPO = Path(__file__).resolve().parents[1]


def test_session_has_the_requested_threads_and_metadata_is_read():
    path = models_dir() / "pointnet.onnx"
    sess = create_session(path, intra_op_threads=1)
    opts = sess.get_session_options()
    assert (opts.intra_op_num_threads, opts.inter_op_num_threads) == (1, 1)
    assert sess.get_providers() == ["CPUExecutionProvider"]
    assert read_metadata(path)["model"] == "pointnet_grasp"


@pytest.mark.parametrize("spin", [False, True])
def test_spinning_is_off_unless_asked_for(spin):
    kwargs = {"allow_spinning": True} if spin else {}
    opts = create_session(models_dir() / "pointnet.onnx", intra_op_threads=2, **kwargs).get_session_options()
    for pool in ("intra_op", "inter_op"):
        assert opts.get_session_config_entry(f"session.{pool}.allow_spinning") == ("1" if spin else "0")


def test_missing_and_broken_files_are_named(tmp_path):
    with pytest.raises(ModelMetadataError, match="not found"):
        create_session(tmp_path / "none.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ModelMetadataError, match=r"junk\.onnx: not a loadable ONNX model"):
        create_session(junk)


def test_no_other_module_opens_a_session():
    pattern = re.compile(r"\bInferenceSession\(|\bSessionOptions\(")
    offenders = [
        str(p.relative_to(REPO))
        for p in sorted((REPO / "services").rglob("*.py"))
        if p.name != "onnx_session.py" and pattern.search(p.read_text())
    ]
    assert offenders == [], f"open sessions through services.runtime.onnx_session: {offenders}"
