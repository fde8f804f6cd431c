"""Shared helpers of the deploy tests: paths, free ports, the shipped files rewritten for a temp dir."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
# The camera/arm pairs the test certificates are issued for (per-arm authority: test_zenoh_acl_per_arm.py).
CAMERAS = ("cam0", "cam1")


def free_port() -> int:
    """A free 127.0.0.1 port below the kernel's ephemeral range (services/launcher/ports.py says why)."""
    from services.launcher.ports import free_port as pick

    return pick()


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def need_tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.skip(f"{name} is not installed (Debian: see the Makefile's `system` target)")
    return path


@pytest.fixture(scope="session")
def tls_dir(tmp_path_factory) -> Path:
    """Certificates issued by the shipped deploy/zenoh/hardened/make-certs.sh for ``CAMERAS`` (test-only keys, in tmp)."""
    need_tool("openssl")
    out = tmp_path_factory.mktemp("tls")
    subprocess.run(
        ["sh", str(DEPLOY / "zenoh" / "hardened" / "make-certs.sh"), str(out)],
        env={**os.environ, "CAMERAS": " ".join(CAMERAS)},
        check=True,
        capture_output=True,
        timeout=60,
    )
    return out
