"""Every CLI error a user can fix is one line naming what is wrong, exit 2, no traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.integration.conftest import REPO, child_env, free_port


def pomona(*args: str, timeout_s: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "--log-level", "WARNING", *args],
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def one_line_error(r: subprocess.CompletedProcess, names: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if names in ln]
    assert len(lines) == 1, r.stderr


def test_bad_toml_config(tmp_path):
    (tmp_path / "camera_ingest.toml").write_text("rate_hz = [1,\n")
    r = pomona("up", "--config-dir", str(tmp_path), "--port", str(free_port()), "--no-monitor")
    one_line_error(r, str(tmp_path / "camera_ingest.toml"))


def test_missing_images_folder(tmp_path):
    r = pomona(
        "eval", "recognition", "--images", "/nope", "--labels", "/nope", "--out", str(tmp_path / "x.json")
    )
    one_line_error(r, "/nope")


def test_unknown_stage_and_missing_output_folder():
    one_line_error(pomona("up", "--workers", "bogus=2"), "bogus=2")
    one_line_error(pomona("soak", "--minutes", "1", "--out", "/nope/soak.json"), "/nope")


@pytest.mark.integration
def test_missing_model_under_pomona_up(tmp_path):
    r = pomona(
        "up", "--set", 'recognition.model_path="/nope.onnx"', "--port", str(free_port()), "--no-monitor",
        "--metrics-port", "0", "--metrics-offset", "33000", "--log-dir", str(tmp_path),
    )  # fmt: skip
    one_line_error(r, "/nope.onnx")
