"""Per-arm authority under the hardened router: pose consumer N puts only arm N's keys (issue 29, item 5).

Real zenoh sessions on 127.0.0.1, as in test_zenoh_acl.py: a hardened router whose per-camera access
control `pomona hardened-acl --cameras cam0 cam1` wrote, and sessions opened from the configs it wrote,
with the certificates make-certs.sh issued for ``CAMERAS="cam0 cam1"``. Also the static checks: every
shipped zenoh config loads, and the shipped hardened files are the generator's output for cam0.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import pytest

from proto.v1 import keys
from services.launcher import hardened_acl
from tests.deploy.conftest import CAMERAS, REPO, child_env
from tests.deploy.test_zenoh_acl import HARDENED, ROBOT, ZENOH, Inbox, Net

pytestmark = pytest.mark.integration


@pytest.fixture
def two_arms(tls_dir, tmp_path):
    """A hardened router with cam0's and cam1's per-camera rules, as the generator writes them."""
    src = tmp_path / "hardened"
    run = subprocess.run(
        [sys.executable, "-m", "services.cli", "hardened-acl", "--cameras", *CAMERAS, "--out", str(src)],
        cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    for f in HARDENED.glob("*.json5"):  # the other services' configs are not per camera
        if not (src / f.name).exists():
            (src / f.name).write_text(f.read_text())
    n = Net(tls_dir, tmp_path, src=src)
    try:
        yield n
    finally:
        n.close()


def refused_and_allowed(net: Net, topic, listener: str, service: str, camera: str, other: str) -> None:
    """``service`` of ``camera`` puts on ``camera``'s key (it arrives); ``service`` of ``other`` puts there
    too, before and after (it never arrives, though its session works: its own camera's put arrives)."""
    inbox = Inbox()
    net.bus(listener).subscribe(topic.any_key(ROBOT, "*"), inbox)
    own = net.bus(hardened_acl.common_name(service, camera))
    rogue = net.bus(hardened_acl.common_name(service, other))
    key, rogue_key = topic.key(ROBOT, camera), topic.key(ROBOT, other)
    for i in range(3):
        rogue.put(topic, key, b"rogue-%d" % i)
    deadline = time.monotonic() + 10
    for putter, k, tag in ((own, key, b"allowed"), (rogue, rogue_key, b"rogue-own-camera")):
        while not inbox.wait_for(tag, timeout_s=0.5):  # the subscriber's declaration may still propagate
            putter.put(topic, k, tag)
            assert time.monotonic() < deadline, f"{service}.{camera}: {tag!r} on {k} never arrived"
    for i in range(3, 6):
        rogue.put(topic, key, b"rogue-%d" % i)
    time.sleep(0.5)  # the rogue's puts, sent before and after, have had ample time to arrive
    got = [(k, p) for k, p in inbox.items]
    assert [p for k, p in got if k == key and p.startswith(b"rogue-")] == [], (
        f"{service}.{other} put on {camera}'s {topic.name}"
    )
    assert {k for k, p in got if p == b"allowed"} == {key}


@pytest.mark.parametrize("camera,other", [("cam0", "cam1"), ("cam1", "cam0")])
@pytest.mark.parametrize("topic", [keys.ARM_COMMAND, keys.ARM_HEARTBEAT], ids=lambda t: t.name)
def test_a_pose_consumer_commands_and_keeps_alive_only_its_own_arm(two_arms, topic, camera, other):
    refused_and_allowed(two_arms, topic, "operator", "pose_consumer", camera, other)


@pytest.mark.parametrize("camera,other", [("cam0", "cam1"), ("cam1", "cam0")])
def test_an_arm_controller_reports_only_its_own_arms_status(two_arms, camera, other):
    refused_and_allowed(two_arms, keys.ARM_STATUS, "operator", "arm_controller", camera, other)


def test_an_arm_controller_cannot_command_its_own_arm(two_arms):
    """The arm controller's certificate is not a pose consumer's: its commands on its own key are refused."""
    inbox = Inbox()
    two_arms.bus("operator").subscribe(keys.ARM_COMMAND.any_key(ROBOT, "*"), inbox)
    own = two_arms.bus(hardened_acl.common_name("pose_consumer", "cam0"))
    arm = two_arms.bus(hardened_acl.common_name("arm_controller", "cam0"))
    key = keys.ARM_COMMAND.key(ROBOT, "cam0")
    deadline = time.monotonic() + 10
    while not inbox.wait_for(b"allowed", timeout_s=0.5):
        arm.put(keys.ARM_COMMAND, key, b"rogue")
        own.put(keys.ARM_COMMAND, key, b"allowed")
        assert time.monotonic() < deadline, "the pose consumer's command never arrived"
    time.sleep(0.5)
    assert b"rogue" not in inbox.payloads()


# -- static checks (no sessions) -----------------------------------------------------------------------


def test_the_shipped_hardened_files_are_the_generators_output_for_cam0():
    files = hardened_acl.render(HARDENED, ["cam0"])
    assert {n: (HARDENED / n).read_text() for n in files} == files
    run = subprocess.run(
        [sys.executable, "-m", "services.cli", "hardened-acl", "--check"],
        cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    # No per-camera service keeps a shared config, certificate or rule set.
    assert not [s for s in hardened_acl.PER_CAMERA if (HARDENED / f"{s}.json5").exists()]


def test_the_generator_refuses_bad_camera_names_and_missing_regions(tmp_path):
    with pytest.raises(ValueError, match="camera names"):
        hardened_acl.render(HARDENED, ["cam.0"])
    with pytest.raises(ValueError, match="camera names"):
        hardened_acl.render(HARDENED, [])
    (tmp_path / "router.json5").write_text("{}")
    (tmp_path / "router-remote.json5").write_text("{}")
    with pytest.raises(ValueError, match="expected one region each"):
        hardened_acl.render(tmp_path, ["cam0"])
    p = argparse.ArgumentParser()
    hardened_acl.add_arguments(p)
    with pytest.raises(SystemExit, match="camera names"):
        hardened_acl.run(p.parse_args(["--cameras", "a b", "--out", str(tmp_path / "x")]))


def test_the_generated_rules_give_each_camera_its_own_subjects(tmp_path):
    import zenoh

    text = hardened_acl.render(HARDENED, ["cam0", "cam1", "left_arm"])["router.json5"]
    acl = json.loads(zenoh.Config.from_json5(text).get_json("access_control"))
    rules = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    subjects = {s["id"]: s.get("cert_common_names") for s in acl["subjects"]}
    for cam in ("cam0", "cam1", "left_arm"):
        assert rules[f"put_arm_command_{cam}"] == [keys.ARM_COMMAND.any_key("*", cam)]
        assert rules[f"put_arm_heartbeat_{cam}"] == [keys.ARM_HEARTBEAT.key("*", cam)]
        assert subjects[f"pose_consumer_{cam}"] == [f"pose_consumer.{cam}"]
        assert subjects[f"arm_controller_{cam}"] == [f"arm_controller.{cam}"]
    assert "put_arm_command" not in rules and "pose_consumer" not in subjects


@pytest.mark.parametrize("path", sorted(ZENOH.rglob("*.json5")), ids=lambda p: str(p.relative_to(ZENOH)))
def test_every_zenoh_config_loads(path):
    import zenoh

    conf = zenoh.Config.from_json5(path.read_text())
    mode = json.loads(conf.get_json("mode"))
    assert mode == (
        "router" if path.name.startswith("router") else path.stem if path.stem == "peer" else "client"
    )
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False, f"{path}: multicast scouting on"
    if path.parent.name == "hardened":
        assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"], f"{path}: not TLS-only"
