"""``python -m services.<name>``: parse ``--config FILE`` / ``--set KEY=VALUE``, build the service, run it."""

from __future__ import annotations

import argparse
import logging
import sys

from services.runtime.config import ConfigError, load_config, parse_set_options
from services.runtime.logs import setup_logging
from services.runtime.parent import die_with_parent

# The exit codes every service uses (the supervisor and the systemd units act on them):
EXIT_CANNOT_START = 2  # configuration, model or start-up error: restarting would fail the same way
EXIT_RUNTIME_ERROR = 1  # the service was ready and failed: restart it


def service_main(service_cls: type, config_cls: type, argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog=f"python -m {service_cls.__module__.rsplit('.', 1)[0]}",
        description=(service_cls.__doc__ or sys.modules[service_cls.__module__].__doc__ or "").strip()
        or f"Pomona {service_cls.name} service",
    )
    p.add_argument("--config", default="", help="TOML config file (defaults are embedded)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config value, e.g. --set common.metrics.port=9101 (repeatable)",
    )
    p.add_argument("--print-config", action="store_true", help="print the effective config and exit")
    args = p.parse_args(argv)
    die_with_parent()
    try:
        cfg = load_config(config_cls, args.config or None, parse_set_options(args.set))
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return EXIT_CANNOT_START
    if args.print_config:
        print(cfg)
        return 0
    setup_logging(cfg.common.log_level)
    from services.runtime.bus import keep_big_buffers

    keep_big_buffers()  # once, here: it changes glibc's allocator for the whole process
    service = service_cls(cfg)
    try:
        return service.run()
    except (ConfigError, ValueError, FileNotFoundError, ConnectionError) as exc:
        if service.ready:
            # A runtime failure (a source that broke, a decode error in the loop): exit 1, which a
            # supervisor (pomona up, systemd) restarts. 2 is kept for "cannot start", never restarted.
            logging.getLogger(service_cls.name).exception("failed while running: %s", exc)
            return EXIT_RUNTIME_ERROR
        # A model whose metadata does not match, a missing file, no router: say so and exit 2.
        logging.getLogger(service_cls.name).error("cannot start: %s", exc)
        return EXIT_CANNOT_START
