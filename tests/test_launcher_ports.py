"""free_port() hands out ports outside the kernel's ephemeral range (where a Zenoh client socket of the
pipeline under test could take the port between the check and the router's bind)."""

from __future__ import annotations

import random
import socket

from services.launcher import ports
from tests.deploy.conftest import free_port as deploy_free_port
from tests.integration.conftest import free_port as integration_free_port


def test_free_ports_are_below_the_ephemeral_range_and_bindable():
    lo, hi = ports.ephemeral_range()
    rng = random.Random(3)
    picked = [ports.free_port(rng) for _ in range(20)]
    picked += [integration_free_port() for _ in range(10)] + [deploy_free_port() for _ in range(10)]
    assert all(not lo <= p <= hi for p in picked), (lo, hi, picked)
    assert all(ports.PORT_BAND[0] <= p < ports.PORT_BAND[1] for p in picked)
    for p in picked[:5]:
        with socket.socket() as s:
            s.bind(("127.0.0.1", p))


def test_a_taken_port_is_not_handed_out(monkeypatch):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        monkeypatch.setattr(ports, "PORT_BAND", (port, port + 1))
        monkeypatch.setattr(ports, "ephemeral_range", lambda: (1, 2))
        assert not ports.port_free(port)
        try:
            ports.free_port()
        except RuntimeError as exc:
            assert str(port) in str(exc)
        else:
            raise AssertionError("a listening port was handed out")


def test_listening_sees_a_listener_and_a_bound_port_is_not_free():
    with socket.socket() as bound:
        bound.bind(("127.0.0.1", 0))
        port = bound.getsockname()[1]
        # bound, not listening: nothing accepts, yet a router could not bind it
        assert not ports.listening(port)
        assert not ports.port_free(port)
        bound.listen()
        assert ports.listening(port)
    assert not ports.listening(port)
