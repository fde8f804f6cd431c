"""Chaos under ``pomona up``: kill -9 and SIGSTOP of real processes; the supervisor and the bus recover.

One ``pomona up`` (two recognition workers, one of everything else) watched from outside like an operator
would: its stderr lines, and an Observer on the bus. Everything is polled with generous, bounded
deadlines (a loaded 2-core box), no fixed sleeps for outcomes. Run twice: with ``--camera-restart
continue`` (a restarted camera's ids follow its last life's) and ``fresh`` (every life starts from
scratch, ids from 0, as systemd starts it: only the epoch keeps the lives apart). At the end of each run
``pomona up``'s summary must be exact: frames sent (the camera lives' own counts) = frames accounted.
About a minute per run on 2 cores.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.launcher.observer import Observer
from services.launcher.ports import listening
from tests.integration.conftest import REPO, child_env, free_metrics_offset, free_port, require_models

pytestmark = pytest.mark.integration


def wait_for(cond, timeout_s: float, what: str, step_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(step_s)
    raise AssertionError(f"not within {timeout_s} s: {what}")


def pid_of(port: int, instance: str) -> int:
    """The pid of the process serving ``instance`` (or the router) of the pipeline on ``port``."""
    want = f"127.0.0.1:{port}"
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = b" ".join(args).decode(errors="replace")
        if want not in text:
            continue
        if instance == "router" and " router " in text:
            return int(pid)
        if f'common.identity.instance="{instance}"' in text:
            return int(pid)
    raise LookupError(instance)


START_ORDERS = int(os.environ.get("POMONA_START_ORDERS", "20"))  # about 1 min on 2 cores


def test_random_start_orders(tmp_path):
    """The router and the six services started in a random order, 0-0.3 s apart: the pipeline comes up
    (frames processed) every time. Seeded, so a failing order can be replayed."""
    import random

    from services.launcher.processes import Pipeline, PipelineOptions
    from services.launcher.stages import services

    require_models()
    rng = random.Random(13)
    names = ["router", *services()]
    for k in range(START_ORDERS):
        order = rng.sample(names, len(names))
        opts = PipelineOptions(
            router_port=free_port(),
            metrics_offset=free_metrics_offset(19000),
            log_dir=tmp_path / f"order{k}",
            sets={"camera_ingest": ["rate_hz=5"]},
        )
        pipe = Pipeline(opts)
        obs = None
        try:
            for name in order:
                if name == "router":
                    pipe.start_router(wait=False)
                else:
                    pipe.start_service(name)
                time.sleep(rng.uniform(0.0, 0.3))
            wait_for(lambda o=opts: listening(o.router_port), 30, "the router listening")
            obs = Observer(pipe.endpoint, opts.robot, opts.camera)
            wait_for(
                lambda ob=obs: ob.first.n_processed >= 2, 90, f"frames processed with start order {order}"
            )
            assert not pipe.dead(), (order, [p.instance for p in pipe.dead()])
        finally:
            if obs is not None:
                obs.close()
            pipe.stop()


class Up:
    """``pomona up`` as a subprocess; its stderr lines are collected."""

    def __init__(self, tmp: Path, camera_restart: str) -> None:
        self.port = free_port()
        self.offset = free_metrics_offset(21500)  # the services' /metrics (the launcher's own is off)
        self.camera_restart = camera_restart
        self.summary = tmp / "summary.json"
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "up", "--port", str(self.port),
             "--metrics-offset", str(self.offset), "--metrics-port", "0", "--log-dir", str(tmp),
             "--rate-hz", "5", "--workers", "recognition=2", "--set", "recognition.intra_op_threads=1",
             "--no-monitor", "--camera-restart", camera_restart, "--summary", str(self.summary)],
            cwd=REPO, env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.strip())

    def said(self, text: str, since: int = 0) -> bool:
        return any(text in line for line in self.lines[since:])

    def pid(self, instance: str) -> int:
        return wait_for(lambda: _try_pid(self.port, instance), 30, f"{instance} running")

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return -9


def _try_pid(port: int, instance: str) -> int | None:
    try:
        return pid_of(port, instance)
    except LookupError:
        return None


@pytest.fixture(scope="module", params=["continue", "fresh"])
def up(request):
    import tempfile

    require_models()
    # Not tmp_path_factory: a pytest session running beside this one may prune older numbered basetemps
    # (it keeps the last 3) under this long fixture, with the logs and the summary in it.
    tmp = tempfile.TemporaryDirectory(prefix=f"pomona-chaos-{request.param}-")
    request.addfinalizer(tmp.cleanup)
    u = Up(Path(tmp.name), request.param)
    obs = None
    try:
        wait_for(lambda: listening(u.port), 30, "the router listening")
        obs = Observer(f"tcp/127.0.0.1:{u.port}", "harvester1", "cam0")
        wait_for(lambda: obs.first.n_processed >= 5, 120, "the pipeline processing frames")
        yield u, obs
    finally:
        code = u.stop()
        if obs is not None:
            obs.close()
    assert code == 0, (code, u.lines[-20:])
    import json

    s = json.loads(u.summary.read_text())
    # Exact across every fault of the run, the camera's kill -9 included: each frame a camera life sent
    # (by its own count, or up to the highest id answered for the life killed before its final word)
    # is processed, dropped with a reason, or lost.
    assert s["frames_sent"] == s["frames_accounted"], s
    assert s["camera_lives"] == 2 and s["camera_lives_killed"] == 1, s


def by_worker(obs: Observer, since_ns: int) -> dict[str, int]:
    out: dict[str, int] = {}
    for msg in list(obs.first.poses):
        if msg.header.stamp_ns >= since_ns:
            for s in msg.header.trail:
                if s.stage == "recognition":
                    out[s.instance] = out.get(s.instance, 0) + 1
    return out


def test_kill_a_worker_with_a_spare(up):
    u, obs = up
    n0, since = obs.first.n_processed, len(u.lines)
    os.kill(u.pid("recognition-1"), signal.SIGKILL)
    kill_ns = time.time_ns()
    wait_for(lambda: u.said("recognition-1 killed by SIGKILL", since), 5, "the death said")
    # The pipeline goes on: recognition-0 processes frames captured after the kill.
    wait_for(
        lambda: by_worker(obs, kill_ns + 1_500_000_000).get("recognition-0", 0) >= 3,
        20,
        "recognition-0 going on",
    )
    wait_for(lambda: u.said("recognition-1 restarted", since), 15, "the worker restarted")
    assert obs.first.n_processed > n0
    assert obs.first.duplicates == 0, "a frame was processed twice"
    # Frames lost are only those in flight at the dead worker around the kill (at most ~lease * rate).
    assert obs.first.ledger.totals().get("lost", 0) <= 10, obs.first.ledger.totals()


def test_kill_the_only_grasp_worker(up):
    u, obs = up
    since = len(u.lines)
    os.kill(u.pid("grasp_estimation-0"), signal.SIGKILL)
    t_kill = time.monotonic()
    wait_for(lambda: u.said("grasp_estimation-0 killed by SIGKILL", since), 5, "the death said")
    n_at = obs.first.n_processed
    wait_for(lambda: obs.first.n_processed >= n_at + 3, 30, "processing resumed")
    assert time.monotonic() - t_kill <= 10 + 5, "processing resumed too late"
    assert u.said("grasp_estimation-0 restarted", since)


def test_kill_the_router(up):
    u, obs = up
    since = len(u.lines)
    os.kill(u.pid("router"), signal.SIGKILL)
    t_kill = time.monotonic()
    wait_for(lambda: u.said("router killed by SIGKILL", since), 2, "the router's death said at once")
    wait_for(lambda: u.said("router restarted", since), 5, "the router restarted")
    t_restart = time.monotonic()
    n_at = obs.first.n_processed
    wait_for(lambda: obs.first.n_processed >= n_at + 2, 30, "the services rejoined the new router")
    print(f"router: restarted {t_restart - t_kill:.1f} s after the kill, processing again after "
          f"{time.monotonic() - t_kill:.1f} s")  # fmt: skip


def test_sigstop_moves_a_workers_share_and_it_returns(up):
    u, obs = up
    wait_for(lambda: obs.live.get("recognition", 0) == 2, 30, "both workers live")
    pid = u.pid("recognition-0")
    os.kill(pid, signal.SIGSTOP)
    stop_ns = time.time_ns()
    try:
        # After the lease (1 s) the dispatcher sends everything to recognition-1.
        wait_for(
            lambda: by_worker(obs, stop_ns + 1_500_000_000).get("recognition-1", 0) >= 3, 15, "share moved"
        )
        time.sleep(max(0.0, 3.0 - (time.time_ns() - stop_ns) / 1e9))  # the stop lasts 3 s
    finally:
        os.kill(pid, signal.SIGCONT)
    cont_ns = time.time_ns()
    wait_for(lambda: by_worker(obs, cont_ns).get("recognition-0", 0) >= 2, 30, "its share returned")


def lost_at_pose_consumer(u: Up) -> float:
    """``pomona_frames_accounted_total{outcome="lost"}`` of the pipeline's pose consumer (its /metrics)."""
    from urllib.request import urlopen

    from services.launcher.stages import metrics_port
    from services.runtime.metrics import FRAMES_ACCOUNTED

    port = metrics_port("pose_consumer", 0, u.offset)
    text = urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    return sum(
        float(line.rsplit(" ", 1)[1])
        for line in text.splitlines()
        if line.startswith(FRAMES_ACCOUNTED + "{") and 'outcome="lost"' in line
    )


def test_a_restarted_camera_is_counted_exactly(up):
    """kill -9 of the camera. ``continue``: its next life starts after a gap of ids (~2 s of frames) and
    says so on frames/skipped, so no ledger counts the gap as lost. ``fresh`` (systemd's way): the next
    life starts again at id 0 in a new epoch; no new frame passes for an old one (no duplicates, its
    grasps arrive), and only frames in flight at the kill can be lost, at the pose consumer and at an
    outside observer (this test's, which the launcher cannot tell anything)."""
    u, obs = up

    seen = []

    def settled() -> tuple[float, int]:  # no frame of an earlier test's faults still expiring
        before = (lost_at_pose_consumer(u), obs.first.ledger.totals().get("lost", 0))
        time.sleep(4.0)
        after = (lost_at_pose_consumer(u), obs.first.ledger.totals().get("lost", 0))
        seen.append((before, after))
        return after if after == before else None

    try:
        consumer_lost0, observer_lost0 = wait_for(settled, 40, "lost counts settled", step_s=0)
    except AssertionError as exc:
        raise AssertionError(f"{exc}: (pose consumer, observer) lost before/after 4 s: {seen}") from None
    duplicates0 = obs.first.duplicates
    old_epochs = {life.epoch for life in obs.camera_lives() if life.heard}
    since = len(u.lines)
    os.kill(u.pid("camera_ingest-0"), signal.SIGKILL)
    wait_for(lambda: u.said("camera_ingest-0 killed by SIGKILL", since), 5, "the death said")
    wait_for(lambda: u.said("camera_ingest-0 restarted", since), 15, "the camera restarted")
    n_at = obs.first.n_processed
    # 25 frames of the new life (5 s at 5 Hz): the gap's ids have been known longer than lost_after_s.
    wait_for(lambda: obs.first.n_processed >= n_at + 25, 60, "the new camera life processed")
    consumer_lost = lost_at_pose_consumer(u) - consumer_lost0
    observer_lost = obs.first.ledger.totals().get("lost", 0) - observer_lost0
    print(f"camera kill ({u.camera_restart}): lost at the pose consumer +{consumer_lost:.0f}, "
          f"at the observer +{observer_lost}")  # fmt: skip
    # A frame the camera was putting when it died may be lost; the gap's 11 ids must not be.
    assert consumer_lost <= 2, consumer_lost
    assert observer_lost <= 2, observer_lost
    assert obs.first.duplicates == duplicates0, "a new life's frame was taken for an old one"
    new = [life for life in obs.camera_lives() if life.heard and life.epoch not in old_epochs]
    assert len(new) == 1 and new[0].sent() >= 25, new
    poses = [p for p in list(obs.first.poses) if p.header.epoch == new[0].epoch]
    assert poses, "no grasps of the new camera life"
    if u.camera_restart == "fresh":
        assert new[0].first_frame_id == 0 and min(p.header.frame_id for p in poses) < 25
    else:
        assert new[0].first_frame_id > 25
