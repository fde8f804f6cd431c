"""Two network boxes on this machine (issue 21's test rig): two Linux network namespaces joined by a veth
pair, with ``tc netem`` shaping the link, and every process of a box pinned to one core (``taskset``).

Addresses exist only inside the namespaces: 169.254.77.1 (the sensor box) and 169.254.77.2 (the
compute box) on the pair, and each namespace's own loopback. Nothing is added to the host's network.
Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN): :func:`why_not` says in one line why a rig cannot be made.

    with TwoBoxes() as rig:
        rig.shape(GIGABIT)
        p = rig.popen("sensor", ["python", "-m", "services.cli", "up", "--box", "sensor", ...])
        rig.link(False)   # the cable pulled
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

SENSOR_ADDR, COMPUTE_ADDR = "169.254.77.1", "169.254.77.2"
PREFIX_LEN = 30  # exactly the two addresses above on the pair


@dataclass(frozen=True)
class Link:
    """netem shaping of each direction of the pair."""

    name: str
    rate: str  # tc rate (e.g. 1gbit)
    delay_ms: float  # one-way, each direction
    loss_pct: float = 0.0


GIGABIT = Link("gigabit", "1gbit", 0.2)
POOR = Link("poor", "100mbit", 2.0, 1.0)


def _run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, check=check, timeout=20)


def why_not() -> str | None:
    """None when network namespaces can be made here; else the one-line reason."""
    for tool in ("ip", "tc", "taskset"):
        if shutil.which(tool) is None:
            return f"no `{tool}` on this machine (iproute2 / util-linux)"
    if os.geteuid() != 0:
        return "network namespaces need root (`ip netns add` is not permitted for this user)"
    name = f"pomona-probe-{os.getpid()}"
    r = _run("ip", "netns", "add", name, check=False)
    if r.returncode != 0:
        return f"`ip netns add` is not permitted here: {r.stderr.strip() or r.returncode}"
    _run("ip", "netns", "del", name, check=False)
    if (os.cpu_count() or 1) < 2:
        return "one core only: the boxes need one core each"
    return None


class TwoBoxes:
    """The rig: namespaces ``pomona-sensor-<tag>`` and ``pomona-compute-<tag>``, veth ends ``pmS<tag>`` /
    ``pmC<tag>``. Made on :meth:`up`, removed on :meth:`down` (which never raises; a context manager and
    the tests' fixtures call it even on failure)."""

    BOXES = ("sensor", "compute")

    def __init__(
        self, tag: str | None = None, cores: tuple[int | str, int | str] = (0, 1), private_shm: bool = True
    ) -> None:
        tag = tag or str(os.getpid() % 100000)
        # Each box's own /dev/shm (issue 34): ``ip netns exec`` gives a process a mount namespace, but
        # with the host's /dev/shm in it, so two boxes' Zenoh sessions could hand each other shared-memory
        # buffers and a frame "crossed" the link as a few bytes of reference. A box's processes see
        # /dev/shm/pomona-rig-<tag>-<box> (a folder of the host's tmpfs) bind-mounted at /dev/shm instead.
        self.private_shm = private_shm
        self.shm_dir = {box: Path(f"/dev/shm/pomona-rig-{tag}-{box}") for box in self.BOXES}
        self.ns = {"sensor": f"pomona-sensor-{tag}", "compute": f"pomona-compute-{tag}"}
        self.dev = {"sensor": f"pmS{tag}"[:15], "compute": f"pmC{tag}"[:15]}
        self.addr = {"sensor": SENSOR_ADDR, "compute": COMPUTE_ADDR}
        self.cores = dict(zip(self.BOXES, cores, strict=True))
        self.procs: list[subprocess.Popen] = []
        self.made = False
        self._lossy: set[str] = set()
        self.shaped: dict = {}

    def __enter__(self) -> TwoBoxes:
        self.up()
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def up(self) -> None:
        reason = why_not()
        if reason:
            raise RuntimeError(reason)
        self.made = True
        for box in self.BOXES:
            _run("ip", "netns", "add", self.ns[box])
            if self.private_shm:
                self.shm_dir[box].mkdir(mode=0o1777, exist_ok=True)
        _run("ip", "link", "add", self.dev["sensor"], "type", "veth", "peer", "name", self.dev["compute"])
        for box in self.BOXES:
            ns, dev = self.ns[box], self.dev[box]
            _run("ip", "link", "set", dev, "netns", ns)
            _run("ip", "-n", ns, "addr", "add", f"{self.addr[box]}/{PREFIX_LEN}", "dev", dev)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
            _run("ip", "-n", ns, "link", "set", dev, "up")

    def shape(self, link: Link) -> dict:
        """netem on both ends: ``link.delay_ms`` each way, ``link.rate``, ``link.loss_pct`` % loss.

        A kernel without sch_netem ("Specified qdisc kind is unknown", as in the Firecracker VM this was
        written on) gets what it has: the rate from ``tbf``, the loss from iptables' ``statistic`` match
        (where the iptables command exists), and no added delay. Returns what was applied, and why not
        the rest, for the benchmark's JSON."""
        applied: dict = {"link": link.name, "netem": True, "rate": link.rate, "delay_ms": link.delay_ms,
                         "loss_pct": link.loss_pct, "not_applied": []}  # fmt: skip
        for box in self.BOXES:
            self._unshape(box)
            args = ["delay", f"{link.delay_ms}ms", "rate", link.rate]
            if link.loss_pct:
                args += ["loss", f"{link.loss_pct}%"]
            cmd = ["tc", "qdisc", "replace", "dev", self.dev[box], "root"]
            r = _run("ip", "netns", "exec", self.ns[box], *cmd, "netem", *args, check=False)
            if r.returncode == 0:
                continue
            applied["netem"] = False
            self.exec_(box, *cmd, "tbf", "rate", link.rate, "burst", "256kb", "latency", "50ms")
            if link.loss_pct:
                if shutil.which("iptables") is None:
                    applied["loss_pct"] = 0.0
                else:
                    self.exec_(box, *self._loss_rule(self.dev[box], link.loss_pct))
                    self._lossy.add(box)
        if not applied["netem"]:
            applied["delay_ms"] = 0.0
            applied["not_applied"].append("delay: no sch_netem in this kernel (tc: unknown qdisc netem)")
            if link.loss_pct and not applied["loss_pct"]:
                applied["not_applied"].append("loss: no netem and no iptables command")
            elif link.loss_pct:
                applied["loss_by"] = "iptables -m statistic --mode random (each direction)"
            applied["rate_by"] = "tbf"
        self.shaped = applied
        return applied

    @staticmethod
    def _loss_rule(dev: str, loss_pct: float) -> list[str]:
        return ["iptables", "-A", "OUTPUT", "-o", dev, "-m", "statistic", "--mode", "random",
                "--probability", f"{loss_pct / 100:.4f}", "-j", "DROP"]  # fmt: skip

    def _unshape(self, box: str) -> None:
        _run(
            "ip",
            "netns",
            "exec",
            self.ns[box],
            "tc",
            "qdisc",
            "del",
            "dev",
            self.dev[box],
            "root",
            check=False,
        )
        if box in self._lossy:
            _run("ip", "netns", "exec", self.ns[box], "iptables", "-F", "OUTPUT", check=False)
            self._lossy.discard(box)

    def link(self, up: bool) -> None:
        """Pull (False) or plug back (True) the cable: the sensor end of the pair goes down or up."""
        _run("ip", "-n", self.ns["sensor"], "link", "set", self.dev["sensor"], "up" if up else "down")

    def partition(self, on: bool) -> None:
        """A partition with the link still up: every packet between the boxes dropped (iptables, both
        directions, both ends), then let through again. Needs the iptables command."""
        op = "-I" if on else "-D"
        for box in self.BOXES:
            for chain, flag in (("OUTPUT", "-o"), ("INPUT", "-i")):
                _run(
                    "ip",
                    "netns",
                    "exec",
                    self.ns[box],
                    "iptables",
                    op,
                    chain,
                    flag,
                    self.dev[box],
                    "-j",
                    "DROP",
                )

    def exec_(self, box: str, *args: str) -> subprocess.CompletedProcess:
        return _run("ip", "netns", "exec", self.ns[box], *args)

    def command(self, box: str, args: list[str]) -> list[str]:
        """``args`` run inside ``box``'s namespace, pinned to its core (children inherit both), with the
        box's own /dev/shm where ``private_shm`` (the bind mount stays in the mount namespace that
        ``ip netns exec`` made for this command: the host's /dev/shm is untouched)."""
        pinned = ["taskset", "-c", str(self.cores[box]), *args]
        if not self.private_shm:
            return ["ip", "netns", "exec", self.ns[box], *pinned]
        mount = f'mount --bind {self.shm_dir[box]} /dev/shm && exec "$@"'
        return ["ip", "netns", "exec", self.ns[box], "sh", "-c", mount, "sh", *pinned]

    def shm_across_boxes(self) -> bool:
        """Whether the boxes share one /dev/shm (Zenoh's shared memory could then skip the link)."""
        return not self.private_shm

    def tx_bytes(self) -> dict[str, int]:
        """Bytes each box's end of the pair has sent (the kernel's counters): what crossed the link."""
        out = {}
        for box in self.BOXES:
            r = _run("ip", "-n", self.ns[box], "-j", "-s", "link", "show", "dev", self.dev[box])
            out[box] = int(json.loads(r.stdout)[0]["stats64"]["tx"]["bytes"])
        return out

    def popen(self, box: str, args: list[str], log_path: Path, **kw) -> subprocess.Popen:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "a") as fh:
            p = subprocess.Popen(
                self.command(box, args), stdout=fh, stderr=subprocess.STDOUT, start_new_session=True, **kw
            )
        self.procs.append(p)
        return p

    def down(self) -> None:
        import signal

        for p in self.procs:  # only the processes this rig started
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait()
        self.procs.clear()
        if self.made:
            for box in self.BOXES:  # the veth pair goes with its namespaces
                _run("ip", "netns", "del", self.ns[box], check=False)
                shutil.rmtree(self.shm_dir[box], ignore_errors=True)
            self.made = False
