"""A process ``pomona up`` or ``pomona eval`` started ends with it, however it ended (issue 43).

Each child starts in its own session (a Ctrl-C in the terminal reaches the launcher only, which stops
them in order), so a launcher killed with SIGKILL, or by an unhandled SIGTERM, used to leave its router
and services running: an eval stopped this way kept six services busy for an hour. The launcher puts its
pid in the child's environment (``PARENT_ENV``); the child asks the kernel for SIGTERM when its parent
dies (``prctl(PR_SET_PDEATHSIG)``) and, should the parent be gone already, stops at once. A service stops
cleanly on SIGTERM (``services.runtime.service``).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PARENT_ENV = "POMONA_PARENT_PID"
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def child_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` for a child that must end with this process."""
    return {**env, PARENT_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """In a child started with ``child_env``: SIGTERM to this process when the launcher dies. The variable
    is taken out of the environment, so what this process starts in turn is not tied to the launcher."""
    pid = os.environ.pop(PARENT_ENV, "")
    if not pid.isdigit() or not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != int(pid):  # the launcher died before the request: nobody will send it
        os.kill(os.getpid(), signal.SIGTERM)
