"""Run a Zenoh router in this process (the zenoh library's router mode): the hub services connect to."""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from services.runtime.bus import zenoh_config
from services.runtime.config import BusConfig

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen", action="append", default=None, help=f"endpoint to listen on (default {DEFAULT_LISTEN})"
    )
    p.add_argument("--connect", action="append", default=[], help="other routers to connect to (multi-box)")
    p.add_argument("--config", default="", help="a full zenoh JSON5 router config (wins over the flags)")


def open_router(listen: list[str], connect: list[str] | None = None, config_file: str = ""):
    import zenoh

    cfg = BusConfig(mode="router", listen=listen, connect=list(connect or []), config_file=config_file)
    return zenoh.open(zenoh_config(cfg))


def run(args: argparse.Namespace) -> int:
    listen = args.listen or [DEFAULT_LISTEN]
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = open_router(listen, args.connect, args.config)
    log.info("zenoh router %s listening on %s", session.info.zid(), ", ".join(listen))
    stop.wait()
    session.close()
    return 0
