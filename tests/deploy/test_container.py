"""deploy/container: the Dockerfile copies what exists, compose runs every service with a valid command
line on its metrics port, and its Prometheus config passes promtool. (No image is built here.)"""

from __future__ import annotations

import glob
import re
import shutil
import subprocess
import sys

import pytest

from services.launcher import stages
from tests.deploy.conftest import DEPLOY, REPO, child_env, need_tool

CONTAINER = DEPLOY / "container"


def compose() -> dict:
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed (pip install pyyaml)")
    return yaml.safe_load((CONTAINER / "compose.yaml").read_text())


def test_dockerfile_copies_existing_paths():
    text = (CONTAINER / "Dockerfile").read_text()
    copies = re.findall(r"^COPY\s+(.+)$", text, re.M)
    assert copies
    for line in copies:
        *sources, _dest = line.split()
        for src in sources:
            if "[" in src:  # an optional file (README.m[d])
                continue
            assert glob.glob(str(REPO / src)), f"Dockerfile: COPY {src}: not in the repository"
    assert "pip install --no-cache-dir ." in text
    code = [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    assert not [ln for ln in code if "torch" in ln or "[train" in ln], (
        "the runtime image must not bring torch"
    )


def test_compose_has_every_service_and_the_monitoring():
    services = compose()["services"]
    assert set(services) == {*stages.services(), "router", "monitor", "prometheus", "grafana"}


@pytest.mark.parametrize("service", stages.services())
def test_compose_command_runs(service):
    """The compose command line, with this checkout's config, is accepted by the service's entry point."""
    cmd = list(compose()["services"][service]["command"])
    assert cmd[0] == stages.graph().stage(service).module
    assert cmd[1] == f"--config=/etc/pomona/{service}.toml"
    assert f"--set=common.metrics.port={stages.metrics_ports()[service]}" in cmd
    cmd[1] = f"--config={DEPLOY / 'config' / f'{service}.toml'}"
    out = subprocess.run(
        [sys.executable, "-m", *cmd, "--print-config"],
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "connect=['tcp/router:7447']" in out.stdout and "host='0.0.0.0'" in out.stdout


def test_compose_prometheus_config(tmp_path):
    need_tool("promtool")
    shutil.copy(CONTAINER / "prometheus.yml", tmp_path / "prometheus.yml")
    shutil.copytree(DEPLOY / "prometheus" / "rules", tmp_path / "rules")
    out = subprocess.run(
        ["promtool", "check", "config", "prometheus.yml"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    text = (CONTAINER / "prometheus.yml").read_text()
    found = dict(re.findall(r"names: \[(\w+)\], type: A, port: (\d+)", text))
    assert {k: int(v) for k, v in found.items()} == stages.metrics_ports()


def test_docker_compose_config():
    docker = shutil.which("docker")
    if docker is None or subprocess.run([docker, "compose", "version"], capture_output=True).returncode != 0:
        pytest.skip("docker compose is not installed")
    out = subprocess.run(
        [docker, "compose", "-f", str(CONTAINER / "compose.yaml"), "config", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
