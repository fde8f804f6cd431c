"""What the deployment exposes: compose publishes every port on the host's loopback only, except the
router under compose.hardened.yaml (TLS + access control), where every service then connects with its
own certificate. (No image is built here; tests/deploy/test_zenoh_acl.py runs the hardened router.)"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from services.launcher import hardened_acl
from services.launcher.stages import services as stage_names
from tests.deploy.conftest import DEPLOY, REPO, child_env

CONTAINER = DEPLOY / "container"
HARDENED = DEPLOY / "zenoh" / "hardened"


def load(name: str) -> dict:
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed (pip install pyyaml)")

    class ComposeLoader(yaml.SafeLoader):
        pass

    # Compose's merge tags: !override replaces the base file's value, !reset drops it.
    ComposeLoader.add_constructor("!override", lambda loader, node: loader.construct_sequence(node))
    ComposeLoader.add_constructor("!reset", lambda loader, node: None)
    return yaml.load((CONTAINER / name).read_text(), Loader=ComposeLoader)


def published(service: dict) -> list[str]:
    return [str(p) for p in service.get("ports", [])]


def test_compose_publishes_every_port_on_loopback_only():
    for name, service in load("compose.yaml")["services"].items():
        for port in published(service):
            assert port.startswith("127.0.0.1:"), f"compose.yaml: {name} publishes {port} beyond this host"


def test_only_the_hardened_router_is_published_beyond_the_host():
    text = (CONTAINER / "compose.hardened.yaml").read_text()
    assert re.search(r"^    ports: !override$", text, re.M), "the router's loopback mapping must be replaced"
    services = load("compose.hardened.yaml")["services"]
    router = services["router"]
    assert router["command"] == [
        "services.cli",
        "router",
        "--config",
        "/etc/pomona/zenoh/hardened/router.json5",
    ]
    assert published(router) == ["7447:7447"]
    for name, service in services.items():
        if name != "router":
            assert all(p.startswith("127.0.0.1:") for p in published(service)), name


@pytest.mark.parametrize("service", [*stage_names(), "monitor"])
def test_every_hardened_container_connects_with_its_own_certificate(service):
    cmd = load("compose.hardened.yaml")["services"][service]["command"]
    own = "operator" if service == "monitor" else service
    if service in hardened_acl.PER_CAMERA:  # compose runs one camera/arm pair: cam0's certificates
        own = hardened_acl.common_name(service, "cam0")
    config = f"/etc/pomona/zenoh/compose/{own}.json5"
    assert not [a for a in cmd if "bus.connect" in a or a.startswith("--connect")], cmd
    if service == "monitor":
        assert f"--zenoh-config={config}" in cmd
        return
    assert f'--set=common.bus.config_file="{config}"' in cmd
    # The command line is accepted by the service's entry point (with this checkout's config).
    args = [
        a.replace("/etc/pomona/", f"{DEPLOY / 'config'}/", 1) if a.startswith("--config=") else a for a in cmd
    ]
    out = subprocess.run(
        [sys.executable, "-m", *args, "--print-config"],
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert config in out.stdout


def test_the_container_copies_of_the_client_configs_connect_to_the_router_container():
    """The one-shot zenoh-configs service's sed, applied to each shipped hardened client config."""
    import zenoh

    script = load("compose.hardened.yaml")["services"]["zenoh-configs"]["command"][0]
    (expr,) = re.findall(r"sed '([^']+)'", script)
    old, new = expr.removeprefix("s#").removesuffix("#").split("#")
    for path in sorted(HARDENED.glob("*.json5")):
        if path.stem.startswith("router"):
            continue
        conf = zenoh.Config.from_json5(path.read_text().replace(old, new))
        assert json.loads(conf.get_json("connect/endpoints")) == ["tls/router:7447"], path.name
