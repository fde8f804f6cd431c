"""The bus options of the operator commands (echo, record, replay, monitor, arm rearm), defined once.

A command adds them with ``add_bus_arguments`` and opens its session with ``open_bus_from_args``, which
prints one line naming what is wrong and returns None (the command then exits 2) instead of a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.runtime.bus import Bus, open_bus
from services.runtime.config import BusConfig


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect", action="append", default=None, help="zenoh endpoint (default tcp/127.0.0.1:7447)"
    )
    p.add_argument("--mode", default="client", help="zenoh mode: client or peer (default client)")
    p.add_argument(
        "--zenoh-config",
        default="",
        metavar="FILE",
        help="a full zenoh JSON5 config (e.g. deploy/zenoh/hardened/operator.json5); wins over --connect/--mode",
    )


def bus_config_from_args(args: argparse.Namespace, **overrides) -> BusConfig:
    return BusConfig(
        mode=args.mode,
        connect=args.connect or BusConfig().connect,
        config_file=args.zenoh_config,
        **overrides,
    )


def open_bus_from_args(args: argparse.Namespace, prog: str, **overrides) -> Bus | None:
    """The session the options ask for, or None after one line on stderr (a missing file, no router)."""
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        print(f"{prog}: --zenoh-config {args.zenoh_config}: no such file", file=sys.stderr)
        return None
    try:
        return open_bus(bus_config_from_args(args, **overrides))
    except ConnectionError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
