"""Every launcher keeps the arm's safety state (issue 41): ``pomona up`` under its run folder by default
(so the supervisor's restart of a controller killed mid-pick starts disarmed), the compose file in a
named volume, the systemd unit in its StateDirectory. The same end to end, with kill -9 under the
default ``pomona up``: tests/integration/test_arm_crash.py."""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

import pytest

from services.launcher.processes import Pipeline
from services.launcher.up_args import add_arguments, options_from_args
from tests.deploy.conftest import DEPLOY


def spawned_args(opts, monkeypatch) -> list[str]:
    got: list[list[str]] = []

    def fake_spawn(self, args, log_path):
        got.append(args)
        return subprocess.Popen(["true"])

    monkeypatch.setattr(Pipeline, "_spawn", fake_spawn)
    sp = Pipeline(opts).start_service("arm_controller", 0)
    sp.proc.wait()
    return got[0]


def sets_of(args: list[str]) -> list[str]:
    return [args[i + 1] for i, a in enumerate(args) if a == "--set"]


def up_options(argv: list[str]):
    p = argparse.ArgumentParser()
    add_arguments(p)
    return options_from_args(p.parse_args(argv))


def test_pomona_up_keeps_the_arm_state_under_its_run_folder_by_default(tmp_path, monkeypatch):
    opts = up_options(["--log-dir", str(tmp_path / "logs")])
    args = spawned_args(opts, monkeypatch)
    want = (tmp_path / "logs" / "arm-state" / "arm_controller-0").resolve()
    assert f'state_dir="{want}"' in sets_of(args)
    # --state-dir moves it; the operator's own --set arm_controller.state_dir=... still wins (it comes last)
    opts = up_options(["--state-dir", str(tmp_path / "s"), "--set", 'arm_controller.state_dir="/x"'])
    sets = sets_of(spawned_args(opts, monkeypatch))
    assert sets.index(f'state_dir="{(tmp_path / "s" / "arm_controller-0").resolve()}"') < sets.index(
        'state_dir="/x"'
    )


def test_the_compose_files_and_the_systemd_unit_persist_the_arm_state():
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed (pip install pyyaml)")
    compose = yaml.safe_load((DEPLOY / "container" / "compose.yaml").read_text())
    arm = compose["services"]["arm_controller"]
    assert '--set=state_dir="/var/lib/pomona/arm_controller"' in arm["command"]
    assert "arm-state:/var/lib/pomona/arm_controller" in arm["volumes"]
    assert "arm-state" in compose["volumes"]
    hardened = yaml.safe_load(
        (DEPLOY / "container" / "compose.hardened.yaml").read_text().replace("!override", "")
    )
    assert any("state_dir=" in a for a in hardened["services"]["arm_controller"]["command"])
    dockerfile = (DEPLOY / "container" / "Dockerfile").read_text()
    assert "install -d -o pomona -g pomona /var/lib/pomona/arm_controller" in dockerfile
    unit = Path(DEPLOY / "systemd" / "pomona-arm-controller.service").read_text()
    assert "StateDirectory=pomona" in unit and 'state_dir="/var/lib/pomona/arm_controller"' in unit
