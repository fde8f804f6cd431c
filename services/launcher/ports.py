"""Local TCP ports for pipelines started on this machine (tests, benchmarks, ``pomona soak``).

A port asked of the kernel with ``bind(("127.0.0.1", 0))`` comes from ``ip_local_port_range``: the same
range every outgoing connection takes its source port from. Between the check and the router's (or the
monitor's) own bind, a Zenoh client socket of the pipeline could take it ("Address already in use", the
flake the /metrics ports had). So ports are picked below that range, where only explicit binds compete.
"""

from __future__ import annotations

import random
import socket
from pathlib import Path

# Where free_port() looks (inclusive low, exclusive high), below the ephemeral range. /metrics offsets of
# test pipelines move 9100-9139 into 28600 and above (tests/integration/conftest.free_metrics_offset), so
# this band stays clear of them.
PORT_BAND = (12000, 19000)


def ephemeral_range() -> tuple[int, int]:
    """The kernel's client port range (Linux ``ip_local_port_range``; the IANA 49152-65535 elsewhere)."""
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[:2]
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 49152, 65535


def listening(port: int, host: str = "127.0.0.1") -> bool:
    """Something accepts connections on ``host:port`` (how a start waits for a child's listener)."""
    with socket.socket() as s:
        return s.connect_ex((host, port)) == 0


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    """Nothing accepts connections on ``host:port`` and it can be bound now."""
    if listening(port, host):
        return False
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(rng: random.Random | None = None) -> int:
    """A free 127.0.0.1 port outside the kernel's ephemeral range (random within :data:`PORT_BAND`, so two
    test processes asking at once rarely pick the same one)."""
    lo_eph, hi_eph = ephemeral_range()
    rng = rng or random.Random()
    candidates = [p for p in range(*PORT_BAND) if not lo_eph <= p <= hi_eph]
    for port in rng.sample(candidates, min(200, len(candidates))):
        if port_free(port):
            return port
    raise RuntimeError(
        f"no free port in {PORT_BAND[0]}-{PORT_BAND[1] - 1} outside the ephemeral range {lo_eph}-{hi_eph}"
    )
