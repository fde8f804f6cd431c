"""deploy/systemd: the units parse, point at real modules and configs, and pass `systemd-analyze verify`."""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.launcher import stages
from services.launcher.stages import metrics_port
from services.launcher.supervisor import unit_policy
from tests.deploy.conftest import DEPLOY, REPO, child_env, need_tool

UNITS = DEPLOY / "systemd"
VENV_PYTHON = "/opt/pomona/.venv/bin/python"


def unit_name(service: str) -> str:
    stem = "pomona-" + service.replace("_", "-")
    return f"{stem}@.service" if service in stages.scalable() else f"{stem}.service"


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """systemd's INI dialect: [Section] / Key=Value, repeated keys kept in order, ``\\`` continues a line."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    pending = ""
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            assert line.endswith("]"), f"{path}:{n}: bad section header"
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{path}:{n}: key outside a section"
        assert "=" in line, f"{path}:{n}: expected Key=Value"
        key, value = line.split("=", 1)
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(unit: dict, section: str, key: str) -> str:
    values = unit.get(section, {}).get(key)
    assert values, f"[{section}] {key}= missing"
    return values[-1]


def expand(text: str, instance: str, env: dict[str, str]) -> str:
    text = text.replace("%i", instance).replace("%l", "testhost")
    return re.sub(r"\$\{(\w+)\}", lambda mt: env[mt.group(1)], text)


def test_one_unit_per_service_and_a_target():
    names = sorted(p.name for p in UNITS.iterdir())
    expected = sorted(
        [
            *(unit_name(s) for s in stages.services()),
            "pomona-router.service",
            "pomona-monitor.service",
            "pomona-ros2-bridge.service",  # an observer, not in pomona.target
            "pomona.target",
        ]
    )
    assert names == expected


@pytest.mark.parametrize("service", stages.services())
def test_service_unit(service):
    unit = parse_unit(UNITS / unit_name(service))
    # Restart with backoff and a start limit; watchdog fed from the loop; clean stop.
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    assert one(unit, "Service", "WatchdogSec").endswith("s")
    assert one(unit, "Service", "KillSignal") == "SIGTERM"
    assert float(one(unit, "Service", "TimeoutStopSec").rstrip("s")) > 2.0  # the runtime stops within 2 s
    assert one(unit, "Unit", "PartOf") == "pomona.target"
    assert "pomona-router.service" in one(unit, "Unit", "After")
    assert one(unit, "Install", "WantedBy") == "pomona.target"
    if service in stages.scalable():
        assert one(unit, "Install", "DefaultInstance") == "0"

    argv = shlex.split(one(unit, "Service", "ExecStart"))
    assert argv[:3] == [VENV_PYTHON, "-m", stages.graph().stage(service).module]
    assert importlib.util.find_spec(f"{stages.graph().stage(service).module}.__main__") is not None
    config = argv[argv.index("--config") + 1]
    assert config == f"/etc/pomona/{service}.toml"
    assert (DEPLOY / "config" / f"{service}.toml").is_file()

    # The metrics port each instance gets is the launcher's (and prometheus targets') scheme.
    port_value = next(v for v in unit["Service"]["Environment"] if v.startswith("METRICS_PORT="))
    for k in range(4 if service in stages.scalable() else 1):
        port = int(expand(port_value.split("=", 1)[1], str(k), {}))
        assert port == metrics_port(service, k), f"{service} worker {k}"


@pytest.mark.parametrize("service", stages.services())
def test_exec_start_runs(service):
    """The unit's exact command line, with this checkout's paths, is accepted by the service's entry point."""
    unit = parse_unit(UNITS / unit_name(service))
    env = {"METRICS_PORT": str(stages.metrics_ports()[service] + 10)}
    argv = shlex.split(expand(one(unit, "Service", "ExecStart"), "1", env))
    argv[0] = sys.executable
    argv[argv.index("--config") + 1] = str(DEPLOY / "config" / f"{service}.toml")
    out = subprocess.run(
        [*argv, "--print-config"], cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert f"port={env['METRICS_PORT']}" in out.stdout
    assert f"instance='{service}-testhost-" in out.stdout


RESTART_KEY = re.compile(r"^(Restart\w*|StartLimit\w+|SuccessExitStatus)$")


@pytest.mark.parametrize(
    "name",
    [
        *(unit_name(s) for s in stages.services()),
        "pomona-monitor.service",
        "pomona-ros2-bridge.service",
        "pomona-router.service",
    ],
)
def test_restart_policy_is_the_supervisor_s(name):
    """One restart policy: services/launcher/supervisor.py RestartPolicy. Every unit carries exactly its
    keys (exit 2, "cannot start", never restarted; backoff and start limit as `pomona up`'s)."""
    unit = parse_unit(UNITS / name)
    want = unit_policy()["router" if name == "pomona-router.service" else "service"]
    got = {
        section: {k: v[-1] for k, v in unit.get(section, {}).items() if RESTART_KEY.match(k)}
        for section in want
    }
    assert got == want


def test_router_unit():
    unit = parse_unit(UNITS / "pomona-router.service")
    env = dict(v.split("=", 1) for v in unit["Service"]["Environment"])
    argv = shlex.split(expand(one(unit, "Service", "ExecStart"), "", env))
    assert argv[:5] == [VENV_PYTHON, "-m", "services.cli", "router", "--config"]
    shipped = Path(argv[5].replace("/etc/pomona/zenoh", str(DEPLOY / "zenoh")))
    assert shipped.is_file(), f"ROUTER_CONFIG {argv[5]} is not a file of deploy/zenoh"
    assert one(unit, "Service", "Restart") == "always"
    assert one(unit, "Unit", "PartOf") == "pomona.target"


def monitor_argv(unit: dict, env: dict[str, str]) -> list[str]:
    """The monitor unit's ExecStart as systemd runs it: ``$VAR`` split into words, ``${VAR}`` one word."""
    line = one(unit, "Service", "ExecStart")
    line = re.sub(r"\$(\w+)(?![\w}])", lambda mt: env[mt.group(1)], line)
    return shlex.split(expand(line, "", env))


def unit_env(unit: dict) -> dict[str, str]:
    return dict(shlex.split(v)[0].split("=", 1) for v in unit["Service"]["Environment"])


def test_monitor_unit_binds_loopback_and_is_hardened():
    from services.cli import build_parser

    unit = parse_unit(UNITS / "pomona-monitor.service")
    assert one(unit, "Service", "Type") == "exec"  # no sd_notify in `pomona monitor`
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Unit", "PartOf") == "pomona.target"
    assert "pomona-router.service" in one(unit, "Unit", "After")
    assert one(unit, "Install", "WantedBy") == "pomona.target"
    for key, value in [("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                       ("PrivateTmp", "yes"), ("User", "pomona")]:  # fmt: skip
        assert one(unit, "Service", key) == value, key
    env = unit_env(unit)
    argv = monitor_argv(unit, env)
    assert argv[:4] == [VENV_PYTHON, "-m", "services.cli", "monitor"]
    args = build_parser(argv[3:]).parse_args(argv[3:])
    assert (args.host, args.port, args.connect) == ("127.0.0.1", 8080, ["tcp/127.0.0.1:7447"])
    # The hardened box's setting (its comment says it): the operator's shipped config.
    hardened = "--zenoh-config /etc/pomona/zenoh/hardened/operator.json5"
    assert hardened in (UNITS / "pomona-monitor.service").read_text()
    hard_argv = monitor_argv(unit, env | {"MONITOR_BUS_ARGS": hardened})[3:]
    args = build_parser(hard_argv).parse_args(hard_argv)
    assert (DEPLOY / "zenoh" / args.zenoh_config.removeprefix("/etc/pomona/zenoh/")).is_file()


def test_monitor_unit_exec_start_serves_the_page(tmp_path):
    """The unit's command line, with this checkout's python, against a real router: the page answers on
    127.0.0.1, and SIGTERM stops it within TimeoutStopSec."""
    import json
    import signal
    from urllib.request import urlopen

    from services.runtime.router import open_router
    from tests.deploy.conftest import free_port

    router_port, http_port = free_port(), free_port()
    router = open_router([f"tcp/127.0.0.1:{router_port}"])
    unit = parse_unit(UNITS / "pomona-monitor.service")
    env = unit_env(unit) | {
        "MONITOR_PORT": str(http_port),
        "MONITOR_BUS_ARGS": f"--connect tcp/127.0.0.1:{router_port}",
    }
    argv = monitor_argv(unit, env)
    argv[0] = sys.executable
    proc = subprocess.Popen(argv, cwd=REPO, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, proc.stdout.read().decode()[-2000:]
            try:
                state = json.loads(urlopen(f"http://127.0.0.1:{http_port}/api/state", timeout=2).read())
                break
            except OSError:
                assert time.monotonic() < deadline, "the monitor never answered"
                time.sleep(0.2)
        assert isinstance(state, dict)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(float(one(unit, "Service", "TimeoutStopSec").rstrip("s"))) is not None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        router.close()


def test_target_wants_every_unit():
    target = parse_unit(UNITS / "pomona.target")
    wants = " ".join(target["Unit"]["Wants"]).split()
    expected = ["pomona-router.service", "pomona-monitor.service"]
    expected += [unit_name(s).replace("@.", "@0.") for s in stages.services()]
    assert sorted(wants) == sorted(expected)


def test_systemd_analyze_verify(tmp_path):
    """`systemd-analyze verify` on the units, with this machine's python for the venv's (it checks that
    ExecStart is executable) and templates instantiated as @0."""
    tool = need_tool("systemd-analyze")
    version = int(
        re.search(
            r"systemd (\d+)", subprocess.run([tool, "--version"], capture_output=True, text=True).stdout
        )[1]
    )
    files = []
    for src in UNITS.iterdir():
        name = src.name.replace("@.service", "@0.service")
        dst = tmp_path / name
        dst.write_text(src.read_text().replace(VENV_PYTHON, sys.executable))
        files.append(str(dst))
    out = subprocess.run(
        [tool, "verify", "--man=no", *sorted(files)], capture_output=True, text=True, timeout=120
    )
    problems = []
    for line in (out.stdout + out.stderr).splitlines():
        # Backoff keys arrived in systemd 254; older versions warn and ignore them (documented in the units).
        if version < 254 and re.search(r"Unknown key '(RestartSteps|RestartMaxDelaySec)'", line):
            continue
        if line.strip():
            problems.append(line)
    assert out.returncode == 0 and not problems, "\n".join(problems)


def test_notify_protocol_the_units_rely_on(tmp_path):
    """Type=notify + WatchdogSec: a service run the way systemd runs it sends READY=1, then WATCHDOG=1
    from its loop, and STOPPING=1 with exit code 0 within TimeoutStopSec of SIGTERM."""
    import signal
    import socket

    from services.runtime.router import open_router
    from tests.deploy.conftest import free_port

    port = free_port()
    router = open_router([f"tcp/127.0.0.1:{port}"])
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(0.5)
    env = child_env() | {"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "1000000"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.arm_controller",
            "--config",
            str(DEPLOY / "config" / "arm_controller.toml"),
            "--set",
            f'common.bus.connect=["tcp/127.0.0.1:{port}"]',
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    got: list[tuple[float, str]] = []

    def receive_until(state: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                got.append((time.monotonic(), sock.recv(4096).decode()))
            except TimeoutError:
                continue
            if got[-1][1] == state:
                return
        raise AssertionError(f"no {state} within {timeout_s} s; got {[s for _, s in got]}")

    try:
        receive_until("READY=1", 60)
        t_ready = got[-1][0]
        receive_until("WATCHDOG=1", 5)
        receive_until("WATCHDOG=1", 5)
        kicks = [t for t, s in got if s == "WATCHDOG=1"]
        # Kicked at about half the watchdog period, after READY.
        assert kicks[0] >= t_ready and kicks[1] - kicks[0] < 1.0  # within WatchdogSec
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        receive_until("STOPPING=1", 5)
        assert proc.wait(5) == 0
        assert time.monotonic() - t_term < 5.0  # the units' TimeoutStopSec
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        sock.close()
        router.close()
