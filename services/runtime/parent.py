"""A process ``pomona up`` or ``pomona eval`` started ends with it, however it ended (issue 43).

Each child starts in its own session (a Ctrl-C in the terminal reaches the launcher only, which stops
them in order), so a launcher killed with SIGKILL, or by an unhandled SIGTERM, used to leave its router
and services running: an eval stopped this way kept six services busy for an hour. The launcher puts its
pid in the child's environment (``PARENT_ENV``); the child asks the kernel for SIGTERM when its parent
dies (``prctl(PR_SET_PDEATHSIG)``) and, should the parent be gone already, stops at once. A service stops
cleanly on SIGTERM (``services.runtime.service``); one that cannot (its main thread blocked in a call to a
router that died too) is ended ``GRACE_S`` later.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PARENT_ENV = "POMONA_PARENT_PID"
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
GRACE_S = 5.0  # a child's time to stop on SIGTERM once its launcher is gone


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
    if os.getppid() != int(pid):  # the launcher died before the request: nothing started yet to stop
        os._exit(128 + signal.SIGTERM)
    threading.Thread(target=_end_after_grace, args=(int(pid),), name="parent-watch", daemon=True).start()


def _end_after_grace(parent_pid: int) -> None:
    """The kernel's SIGTERM stops a running service cleanly; one that cannot take it (still starting, its
    main thread blocked in a call to the router that died with the launcher) ends ``GRACE_S`` later."""
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    time.sleep(GRACE_S)
    os.kill(os.getpid(), signal.SIGKILL)
