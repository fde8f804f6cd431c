"""Process supervision for ``pomona up``: restart a child that exits, with backoff and a restart budget.

The same policy as the systemd units in ``deploy/systemd`` (see docs/deploy.md, "Restarts"):

- services: restarted when they fail (``on-failure``: a non-zero exit or a signal other than SIGTERM,
  like systemd's ``Restart=on-failure``), or never (``never``: the old behaviour, the pipeline stops);
- the router: restarted whenever it exits (``Restart=always``), after a short fixed delay, because every
  service depends on it;
- backoff: the first restart after ``backoff_initial_s`` (1 s), each further one doubled, at most
  ``backoff_max_s`` (30 s) (``RestartSec=1s``, ``RestartSteps``, ``RestartMaxDelaySec=30s``); an instance
  that stayed up ``reset_after_s`` starts again from the initial delay;
- budget: more than ``max_restarts`` restarts of one child within ``window_s`` and the supervisor gives
  up on it (``StartLimitBurst`` / ``StartLimitIntervalSec``); ``pomona up`` then stops with exit 1;
- exit code 2 is a configuration error (a bad key, a missing model): restarting cannot help, so it is
  never restarted (``RestartPreventExitStatus=2``).

This module knows nothing about the pipeline's graph: a child is a name and a function that starts it.
"""

from __future__ import annotations

import signal
import subprocess
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

CONFIG_ERROR_EXIT = 2
CLEAN_SIGNALS = (signal.SIGTERM, signal.SIGINT)


@dataclass
class RestartPolicy:
    mode: str = "on-failure"  # on-failure | never
    backoff_initial_s: float = 1.0
    backoff_max_s: float = 30.0
    max_restarts: int = 5  # per window_s
    window_s: float = 60.0
    reset_after_s: float = 30.0
    router_delay_s: float = 0.3  # the router is restarted after this fixed, short delay

    def __post_init__(self) -> None:
        if self.mode not in ("on-failure", "never"):
            raise ValueError(f"restart mode {self.mode!r}: expected on-failure or never")


def describe_exit(code: int | None) -> str:
    if code is None:
        return "running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


def is_failure(code: int) -> bool:
    return code != 0 and -code not in CLEAN_SIGNALS


@dataclass
class Child:
    name: str
    start: Callable[[], subprocess.Popen]  # (re)starts the process and returns it
    proc: subprocess.Popen
    always: bool = False  # restart on any exit (the router)
    on_restart: Callable[[], None] | None = None
    restarts: int = 0
    started_at: float = field(default_factory=time.monotonic)
    backoff_s: float = 0.0
    restart_at: float | None = None  # a restart is due at this monotonic time
    last_exit: int | None = None
    given_up: bool = False
    history: deque = field(default_factory=deque)  # monotonic times of recent restarts


class Supervisor:
    """Call :meth:`poll` often (the launcher's loop does, every 0.2 s). Each event is passed to ``say`` as
    one line; ``count_restart(name)`` is called for every restart (the Prometheus counter)."""

    def __init__(
        self,
        policy: RestartPolicy,
        say: Callable[[str], None],
        count_restart: Callable[[str], None] | None = None,
    ) -> None:
        self.policy = policy
        self.say = say
        self.count_restart = count_restart or (lambda name: None)
        self.children: dict[str, Child] = {}

    def add(
        self,
        name: str,
        proc: subprocess.Popen,
        start: Callable[[], subprocess.Popen],
        always: bool = False,
        on_restart: Callable[[], None] | None = None,
    ) -> Child:
        child = Child(name, start, proc, always=always, on_restart=on_restart)
        self.children[name] = child
        return child

    def restarts(self) -> dict[str, int]:
        return {n: c.restarts for n, c in self.children.items() if c.restarts}

    def given_up(self) -> list[Child]:
        return [c for c in self.children.values() if c.given_up]

    def down(self) -> list[str]:
        """Children not running now (waiting for a restart, or given up)."""
        return [n for n, c in self.children.items() if c.restart_at is not None or c.given_up]

    def poll(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        for c in self.children.values():
            if c.given_up:
                continue
            if c.restart_at is None:
                code = c.proc.poll()
                if code is None:
                    if c.backoff_s and now - c.started_at >= self.policy.reset_after_s:
                        c.backoff_s = 0.0
                    continue
                c.last_exit = code
                self._exited(c, code, now)
            if c.restart_at is not None and now >= c.restart_at:
                c.restart_at = None
                c.proc = c.start()
                c.started_at = now
                c.restarts += 1
                c.history.append(now)
                self.count_restart(c.name)
                self.say(f"{c.name} restarted (restart {c.restarts})")
                if c.on_restart is not None:
                    c.on_restart()

    def _exited(self, c: Child, code: int, now: float) -> None:
        what = f"{c.name} {describe_exit(code)}"
        p = self.policy
        if not c.always and (p.mode == "never" or not is_failure(code) or code == CONFIG_ERROR_EXIT):
            why = (
                "--restart never"
                if p.mode == "never"
                else "a configuration error"
                if code == CONFIG_ERROR_EXIT
                else "it stopped cleanly"
            )
            self.say(f"{what}; not restarted ({why})")
            c.given_up = True
            return
        while c.history and now - c.history[0] > p.window_s:
            c.history.popleft()
        if len(c.history) >= p.max_restarts:
            self.say(f"{what}; giving up: {len(c.history)} restarts within {p.window_s:.0f} s")
            c.given_up = True
            return
        if c.always:
            delay = p.router_delay_s
        else:
            delay = c.backoff_s = (
                p.backoff_initial_s if not c.backoff_s else min(p.backoff_max_s, 2 * c.backoff_s)
            )
        c.restart_at = now + delay
        self.say(f"{what}; restarting in {delay:.1f} s")
