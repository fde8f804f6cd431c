"""A pipeline up and live: start every service, wait until each instance's liveliness token is up (or say,
in one line, why one would not start), and an :class:`Observer` counting from frame 0.

The pieces: :mod:`.stages` (the description's tables), :mod:`.processes` (spawning and stopping),
:mod:`.observer` (watching the bus).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

from services.launcher.observer import Observer
from services.launcher.processes import Pipeline, PipelineOptions, expected_instances, tail


class StartupError(RuntimeError):
    """A service refused to start because of its configuration (exit 2): one line says why."""


def wait_live(pipe: Pipeline, obs: Observer, expected: dict[str, int], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        missing = {s: n for s, n in expected.items() if obs.live.get(s, 0) < n}
        if not missing:
            return
        dead = pipe.dead()
        if dead:
            p = dead[0]
            if p.proc.returncode == 2:  # the service said what is wrong in one line: pass it on
                said = [
                    ln for ln in tail(p.log_path, 50).splitlines() if "cannot start:" in ln or "error:" in ln
                ]
                if said:
                    reason = said[-1].split("cannot start:", 1)[-1].strip()
                    raise StartupError(f"{p.instance} cannot start: {reason} (log: {p.log_path})")
            raise RuntimeError(f"{p.instance} exited with code {p.proc.returncode}:\n{tail(p.log_path)}")
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"services not up after {timeout_s:.0f} s: {missing}; logs in {pipe.opts.log_dir}"
            )
        time.sleep(0.1)


@contextmanager
def pipeline_running(
    opts: PipelineOptions, live_timeout_s: float = 120.0
) -> Iterator[tuple[Pipeline, Observer]]:
    """Router and every service but the camera up and live, an Observer counting from frame 0; then the
    caller starts the camera. Everything is stopped on exit."""
    pipe = Pipeline(opts)
    obs = None
    try:
        pipe.start_all()
        obs = Observer(pipe.endpoint, opts.robot, opts.camera_names()[0], cameras=opts.camera_names())
        wait_live(pipe, obs, expected_instances(opts), timeout_s=live_timeout_s)
        for v in obs.views.values():
            v.ledger.expect_from(0)
        yield pipe, obs
    finally:
        if obs is not None:
            obs.close()
        pipe.stop()
