"""The rig's link is a link (issue 34): a frame that goes from the sensor box to the compute box crosses
the veth pair as its bytes, and pays at least its size over the link's configured rate.

Before issue 34 both boxes saw the host's one /dev/shm, so their Zenoh sessions handed each other
shared-memory buffers: a 1.5 MB frame crossed the "100 Mbit/s" link as a reference of a few hundred bytes,
and arrived faster than the wire allows. The shared rig is kept as a strict xfail: the test must fail
there. Real Zenoh routers (one per box, linked router-to-router over the pair) and clients, as
``pomona up --box`` runs them; skipped, with the reason, where namespaces cannot be made."""

from __future__ import annotations

import re
import sys

import pytest

from services.launcher.netns import SENSOR_ADDR, Link, TwoBoxes, why_not
from tests.integration.conftest import REPO
from tests.integration.test_boxes import wait_for

FRAMES, RATE_HZ = 4, 1.0  # one frame a second: each crosses an idle link, its own size its only cost
RATE_BIT_S = 100e6
LINK = Link("100mbit", "100mbit", 0.0)
TBF_BURST_BYTES = 256 * 1024  # what tbf (the rate where netem is missing) lets through at line speed


@pytest.fixture(params=[False, pytest.param(True, marks=pytest.mark.xfail(strict=True, reason=(
    "the rig before issue 34: one /dev/shm for both boxes, frames skip the link")))],
    ids=["own-shm", "shared-shm"])  # fmt: skip
def rig(request):
    reason = why_not()
    if reason:
        pytest.skip(f"network boxes: {reason}")
    boxes = TwoBoxes(private_shm=not request.param)
    try:
        boxes.up()
        yield boxes
    finally:
        boxes.down()


def test_a_frame_across_the_link_pays_its_size_over_the_rate(rig, tmp_path):
    shaped = rig.shape(LINK)
    cli = [sys.executable, "-m", "services.cli", "--log-level", "INFO", "router"]
    local = "tcp/127.0.0.1:7447"
    rs = rig.popen("sensor", [*cli, "--listen", local, "--listen", f"tcp/{SENSOR_ADDR}:7447"],
                   tmp_path / "rs.out", cwd=REPO)  # fmt: skip
    wait_for(tmp_path / "rs.out", "listening", 60, rs)
    rc = rig.popen("compute", [*cli, "--listen", local, "--connect", f"tcp/{SENSOR_ADDR}:7447"],
                   tmp_path / "rc.out", cwd=REPO)  # fmt: skip
    wait_for(tmp_path / "rc.out", "listening", 60, rc)
    node = [sys.executable, "-m", "tests.integration.boxes_node"]
    sub = rig.popen("compute", [*node, "frames-in", local], tmp_path / "in.out", cwd=REPO)
    wait_for(tmp_path / "in.out", "subscribed", 60, sub)
    tx0 = rig.tx_bytes()
    pub = rig.popen("sensor", [*node, "frames-out", local, str(FRAMES), str(RATE_HZ)], tmp_path / "out.out",
                    cwd=REPO)  # fmt: skip
    assert pub.wait(60) == 0, (tmp_path / "out.out").read_text()
    wait_for(tmp_path / "in.out", rf"frame {FRAMES - 1} ", 30, sub)
    sent = rig.tx_bytes()["sensor"] - tx0["sensor"]
    got = [(int(i), int(n), float(s)) for i, n, s in re.findall(r"frame (\d+) (\d+) ([\d.]+)",
                                                             (tmp_path / "in.out").read_text())]  # fmt: skip
    # Frame 0 may be the one the subscription's routes were still forming for; the rest must all come.
    assert {i for i, _, _ in got} >= set(range(1, FRAMES)), got
    size = got[0][1]
    assert size > 1_000_000  # 640x480 RGB + 16-bit depth
    # What the wire allows: the bytes past tbf's burst at the configured rate (netem: no burst at all).
    floor_s = (size - (0 if shaped["netem"] else TBF_BURST_BYTES)) * 8 / RATE_BIT_S
    assert sent >= len(got) * size, f"{sent} bytes left the sensor box for {len(got)} frames of {size}"
    slow = [s for _, _, s in got]
    assert min(slow) >= floor_s, f"frames arrived in {slow} s; the link needs >= {floor_s:.3f} s each"
