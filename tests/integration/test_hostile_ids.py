"""Hostile frame ids, stamps, replies, names and lives against a running ``pomona up`` (issues 23, 30).

The reproduction: one well-formed ``FrameDropped`` with ``frame_id = 10**12`` on ``.../dropped/v1`` made
the pose consumer and ``pomona up`` grow by a gigabyte in 40 s (one ledger object per missing id), froze
the status line and made SIGINT useless. Here that message and its relatives go onto the bus of a real
``pomona up``; every process must stay within +20 MB RSS, the pipeline must keep its rate, and SIGINT
must still stop everything within 8 s.

Issue 30 adds what made memory grow or the count skew after that: 20,000 camera names (each with its own
stage and reason, the label flood) and 1,000 robot names in headers on the real camera's key, FrameDropped
for the real frames with 4 forged epochs, ids stepping up by 9,999, and a frame whose header names another
robot than its key. The real camera's frames must still be counted exactly (processed + dropped + lost =
sent), nothing may be republished under the invented robot, and the pose consumer's /metrics must not
grow label series. Beside the pipeline a real ``pomona record`` takes 100,000 Frames on the camera's own key,
each in an invented camera life: its gap counter keeps at most its bound of lives and says how many it
retired, its RSS stays within the same bound, and SIGINT stops it. The pose consumer's heartbeats keep their
period through the flood (p99 gap below the arm's deadman_s, close to a quiet window's), and the arm never
reports a deadman stop.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.config import ArmControllerConfig
from services.launcher.stages import metrics_port
from services.recorder.record import MAX_GAP_LIVES_PER_CAMERA
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from services.runtime.metrics import BAD_MESSAGES, FRAMES_ACCOUNTED, FRAMES_DROPPED
from tests.integration.conftest import REPO, child_env, free_metrics_offset, free_port, require_models

pytestmark = pytest.mark.integration

ROBOT, CAMERA = "harvester1", "cam0"  # the embedded defaults `pomona up` runs with
RATE_HZ = 5.0
HOSTILE_IDS = [0, 2**31, 2**53, 2**63 - 1, 10**12]
# Two of glibc's ~16 MB heap steps beyond the quiet window's own growth (4 MB on a quiet box, 24.6 MB once on a
# box also training a network). Unbounded stores grow with the corpus: on this one (20,000 camera names, each
# with its own stage and reason) they took 48 MB before issue 30. The issue's own bound is +50 MB.
RSS_GROWTH_LIMIT_MB = 32.0
REACHED = ("services.pose_consumer", "services.camera_ingest", "services.arm_controller", " router")
RECORDER_EPOCHS = 100_000  # invented camera lives on the camera's own frame key (119 MB before issue 30)
STEADY_FRAMES = 100  # a life that keeps sending through that flood, one frame every 1,000 invented lives
DEADMAN_S = ArmControllerConfig().deadman_s  # the arm's, as `pomona up` runs it


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out + [g for c in out for g in _children(c)]


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:120]
    except OSError:
        return "?"


def _processed(port: int) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    return sum(
        s.value
        for fam in text_string_to_metric_families(text)
        for s in fam.samples
        if s.name == FRAMES_ACCOUNTED and s.labels.get("outcome") == "processed"
    )


def _wait_processed(port: int, n: float, timeout_s: float) -> float:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            got = _processed(port)
            if got >= n:
                return got
        except OSError:
            pass
        time.sleep(0.5)
    raise TimeoutError(f"the pose consumer did not reach {n} processed frames in {timeout_s} s")


def _metric_samples(port: int) -> list:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    return [s for fam in text_string_to_metric_families(text) for s in fam.samples]


def _series(port: int) -> int:
    """Label sets exported (a counter's ``_created`` twin not counted twice)."""
    return len([s for s in _metric_samples(port) if not s.name.endswith("_created")])


def _bad_input(port: int) -> float:
    return sum(
        s.value
        for s in _metric_samples(port)
        if s.name == BAD_MESSAGES and s.labels.get("reason") == "bad_input"
    )


def _deadman_stops(port: int) -> float:
    """The arm controller's deadman stops (its FrameDropped counter, reason ``deadman``)."""
    return sum(
        s.value
        for s in _metric_samples(port)
        if s.name == FRAMES_DROPPED and s.labels.get("reason") == "deadman"
    )


class Heartbeats:
    """The pose consumer's heartbeats on the arm's deadman key: each one's send stamp (the sender's loop,
    whatever this process is busy with) and its receipt here."""

    def __init__(self) -> None:
        self.sent_ns: list[int] = []
        self.recv_ns: list[int] = []

    def __call__(self, key: str, payload: bytes) -> None:
        self.recv_ns.append(time.time_ns())
        self.sent_ns.append(codec.decode_header(payload, m.Header).stamp_ns)

    def p99_gap_s(self, start: int, end: int, which: str = "sent_ns") -> float:
        """The 99th percentile of the gaps between heartbeats ``start`` .. ``end`` (indices)."""
        stamps = getattr(self, which)[start:end]
        assert len(stamps) >= 4, f"{len(stamps)} heartbeats in the window: is the pose consumer sending?"
        return float(np.percentile(np.diff(np.array(stamps, np.int64)), 99)) / 1e9


def _start(argv: list[str], name: str) -> tuple[subprocess.Popen, list[bytes], threading.Thread]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", *argv],
        cwd=REPO,
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    output: list[bytes] = []
    reader = threading.Thread(target=lambda: output.extend(proc.stdout), daemon=True, name=name)
    reader.start()
    return proc, output, reader


def _flood_recorder(bus, epoch: int) -> None:
    """Frames on the camera's own key (where nothing but the recorder listens; the real frames go to the
    workers' keys), each in an invented life; a steady life among them; then one life jumping 0 -> 2**62.
    Small payloads, paced in batches so the recorder's writer keeps up."""
    frame = m.Frame(
        header=m.make_header(m.Frame.SCHEMA, ROBOT, CAMERA, 0, time.time_ns(), epoch=epoch),
        color=np.zeros((1, 1, 3), np.uint8),
        depth=np.zeros((1, 1), np.uint16),
        intrinsics=m.CameraIntrinsics(fx=1.0, fy=1.0, cx=0.5, cy=0.5, width=1, height=1),
    )
    raw = codec._encode_value(frame)
    key = keys.FRAME.key(ROBOT, CAMERA)

    def put(frame_id: int, life: int) -> None:
        raw["header"]["frame_id"], raw["header"]["epoch"] = frame_id, life
        bus.put(keys.FRAME, key, msgpack.packb(raw))

    for k in range(RECORDER_EPOCHS):
        put(k, 10**15 + k)
        if k % (RECORDER_EPOCHS // STEADY_FRAMES) == 0:
            put(k // (RECORDER_EPOCHS // STEADY_FRAMES), 10**15 - 1)
        if k % 1_000 == 999:  # about the writer's pace on a loaded 2-core box; past its queue, counted drops
            time.sleep(0.1)
    for frame_id in (0, 2**62, 1):
        put(frame_id, 10**15 - 2)
        time.sleep(0.05)


def _dropped(frame_id: int, epoch: int, stamp_ns: int | None = None) -> m.FrameDropped:
    return m.FrameDropped(
        header=m.make_header(
            m.FrameDropped.SCHEMA, ROBOT, CAMERA, frame_id, stamp_ns or time.time_ns(), epoch=epoch
        ),
        stage="hostile",
        reason="injected",
    )


def _raw_with_id(msg, frame_id: int) -> bytes:
    """``msg`` with a header id no honest encoder writes (negative, or above 2**63 - 1)."""
    raw = codec._encode_value(msg)
    raw["header"]["frame_id"] = frame_id
    return msgpack.packb(raw)


def test_hostile_ids_stamps_and_replies_leave_pomona_up_bounded_and_stoppable(tmp_path):
    require_models()
    port, offset = free_port(), free_metrics_offset(17000)
    pc_port = metrics_port("pose_consumer", 0, offset)
    # A new scene every frame: the processed rate stays flat (on the default row the arm empties the tree,
    # and later frames are dropped as no_fruit).
    args = ["--port", str(port), "--metrics-offset", str(offset), "--no-monitor", "--rate-hz", str(RATE_HZ)]
    args += ["--scene", "random", "--summary", str(tmp_path / "summary.json")]
    up, output, reader = _start(["up", *args, "--log-dir", str(tmp_path / "logs")], "up")
    # The recorder beside it, on the camera's own frame key (see _flood_recorder).
    rec_argv = ["record", keys.FRAME.key(ROBOT, CAMERA), "--out", str(tmp_path / "flood.mcap")]
    rec_argv += ["--connect", f"tcp/127.0.0.1:{port}", "--summary-json", str(tmp_path / "record.json")]
    recorder, rec_output, rec_reader = _start(rec_argv, "record")
    bus = None
    try:
        # Past the services' warm-up: recognition's onnxruntime arenas grow over its first ~30 frames.
        _wait_processed(pc_port, 50, timeout_s=180)
        assert recorder.poll() is None, b"".join(rec_output).decode()[-2000:]
        epochs: list[int] = []
        bus = open_bus(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
        beats, arm_statuses = Heartbeats(), []
        bus.subscribe(keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), beats)
        bus.subscribe(
            keys.ARM_STATUS.any_key(ROBOT, CAMERA),
            lambda key, payload: arm_statuses.append(codec.decode(payload, m.ArmStatus)),
        )
        sub = bus.subscribe(
            keys.GRASPS.any_key(ROBOT, CAMERA),
            lambda key, payload: epochs.append(codec.decode_header(payload, m.Header).epoch),
        )
        deadline = time.monotonic() + 20
        while not epochs and time.monotonic() < deadline:
            time.sleep(0.1)
        sub.close()
        assert epochs, "no GraspPoses seen: cannot learn the camera's epoch"
        epoch = epochs[-1]
        # The rate before, over a window as long as the one after: the box's load sets both.
        processed_0, t_0 = _processed(pc_port), time.monotonic()
        pids = [up.pid, *_children(up.pid), recorder.pid]
        rss_0 = {p: _rss_mb(p) for p in pids}
        beat_0 = len(beats.sent_ns)
        time.sleep(8.0)
        rss_before = {p: _rss_mb(p) for p in pids}
        beat_1 = len(beats.sent_ns)
        processed_before, t0 = _processed(pc_port), time.monotonic()
        rate_before_hz = (processed_before - processed_0) / (t0 - t_0)

        dk = keys.DROPPED.key(ROBOT, CAMERA)
        for frame_id in HOSTILE_IDS:
            for e in (0, epoch, 777):  # no epoch, the camera's own, a life that never was
                bus.put(keys.DROPPED, dk, codec.encode(_dropped(frame_id, e)))
        for bad_id in (-1, 2**64 - 1):  # refused by the decoder, counted as bad
            bus.put(keys.DROPPED, dk, _raw_with_id(_dropped(0, epoch), bad_id))
        year_ns = 365 * 24 * 3600 * 10**9
        for stamp_ns in (1, time.time_ns() + 10 * year_ns):  # far past, far future
            bus.put(keys.DROPPED, dk, codec.encode(_dropped(2**53, epoch, stamp_ns)))
        # A FrameDropped for a frame never sent, just ahead of the camera; a status for a command never sent.
        bus.put(keys.DROPPED, dk, codec.encode(_dropped(int(processed_before) + 40, epoch)))
        status = m.ArmStatus(
            header=m.make_header(m.ArmStatus.SCHEMA, ROBOT, CAMERA, 10**9, time.time_ns()),
            command_id=10**9,
            state="succeeded",
        )
        bus.put(keys.ARM_STATUS, keys.ARM_STATUS.key(ROBOT, CAMERA), codec.encode(status))
        time.sleep(8.0)
        rate_hz = (_processed(pc_port) - processed_before) / (time.monotonic() - t0)
        # Issue 30: names, labels, lives, stepping ids, a header that disagrees with its key.
        republished: list[str] = []
        elsewhere = bus.subscribe("pomona/x/**", lambda key, payload: republished.append(key))
        series_before = _series(pc_port)
        beat_2 = len(beats.sent_ns)
        n = int(processed_before)
        for k in range(20_000):  # each its own camera, stage and reason, on the real camera's key
            d = _dropped(n + k % 50, epoch)
            d.header.camera, d.stage, d.reason = f"cam{k + 1}", f"stage{k}", f"reason{k}"
            bus.put(keys.DROPPED, dk, codec.encode(d))
        for k in range(1_000):
            d = _dropped(n + k % 50, epoch)
            d.header.robot = f"robot{k}"
            bus.put(keys.DROPPED, dk, codec.encode(d))
        for e in range(4):  # the real frames, in lives that never were (they closed the real life)
            for k in range(10):
                bus.put(keys.DROPPED, dk, codec.encode(_dropped(n + 20 + k, 10**18 + e)))
        for step in range(1, 11):  # up by 9,999 at a time, past max_jump in ten steps
            bus.put(keys.DROPPED, dk, codec.encode(_dropped(n + 100 + step * 9_999, epoch)))
        frame = m.Frame(
            header=m.make_header(m.Frame.SCHEMA, "x", CAMERA, 10**6, time.time_ns(), epoch=epoch),
            color=np.zeros((4, 4, 3), np.uint8),
            depth=np.zeros((4, 4), np.uint16),
            intrinsics=m.CameraIntrinsics(fx=1.0, fy=1.0, cx=2.0, cy=2.0, width=4, height=4),
        )
        for worker in ("recognition-0", "recognition-1"):
            bus.put(keys.FRAME, keys.FRAME.worker_key(ROBOT, CAMERA, worker), codec.encode(frame))
        _flood_recorder(bus, epoch)  # while the pose consumer still works through the flood above

        deadline = time.monotonic() + 90
        while _bad_input(pc_port) < 21_000 and time.monotonic() < deadline:
            time.sleep(0.5)
        time.sleep(2.0)  # what the router still forwards to the other subscribers
        beat_3 = len(beats.sent_ns)
        quiet_p99_s, flood_p99_s = beats.p99_gap_s(beat_0, beat_1), beats.p99_gap_s(beat_2, beat_3)
        print(
            f"heartbeat p99 gap {quiet_p99_s:.3f} s quiet, {flood_p99_s:.3f} s in the flood (sent stamps); "
            f"{beats.p99_gap_s(beat_0, beat_1, 'recv_ns'):.3f} / {beats.p99_gap_s(beat_2, beat_3, 'recv_ns'):.3f}"
            f" s received here; {beat_3 - beat_2} heartbeats in the flood"
        )
        # The deadman's input keeps its period: well under deadman_s, and near the quiet window's.
        assert flood_p99_s < DEADMAN_S and flood_p99_s <= quiet_p99_s + 0.5, (quiet_p99_s, flood_p99_s)
        stops = [(s.state, s.reason) for s in arm_statuses if s.reason in ("deadman", "disarmed")]
        assert stops == [], stops[:5]
        assert _deadman_stops(metrics_port("arm_controller", 0, offset)) == 0
        elsewhere.close()
        assert republished == [], republished[:5]
        bad = _bad_input(pc_port)
        assert bad >= 21_000, f"pomona_bad_messages_total{{reason=bad_input}} at the pose consumer: {bad}"
        grown = _series(pc_port) - series_before
        assert grown <= 10, f"{grown} new series on the pose consumer's /metrics (9,796 before issue 30)"
        # The processes the hostile messages reach (subscribers of dropped/ and arm/status, and the
        # router): the stages upstream never see them, and their own warm-up (onnxruntime arenas grow
        # in steps over a loaded box's first minute) is not what this test is about.
        reached = [p for p in pids if p in (up.pid, recorder.pid) or any(s in _cmdline(p) for s in REACHED)]
        assert len(reached) >= 5, [_cmdline(p) for p in pids]
        # Growth beyond what the same process grew in the quiet window before (glibc's heap grows in
        # steps of ~16 MB now and then, hostile input or not).
        growth = {
            p: _rss_mb(p) - rss_before[p] - max(0.0, rss_before[p] - rss_0[p])
            for p in reached
            if _rss_mb(p) > 0
        }
        assert up.poll() is None, b"".join(output).decode()[-3000:]
        assert all(_rss_mb(p) > 0 for p in pids), "a process died"
        worst = max(growth, key=growth.get)
        print(
            f"processed {rate_before_hz:.2f} frames/s before the injection, {rate_hz:.2f} after; "
            f"worst RSS growth {growth[worst]:.1f} MB ({_cmdline(worst)[:60]}); the recorder's "
            f"{growth[recorder.pid]:.1f} MB"
        )
        assert growth[worst] <= RSS_GROWTH_LIMIT_MB, (
            f"{_cmdline(worst)} grew {growth[worst]:.1f} MB: {growth}"
        )
        # The pipeline keeps its rate: a hung or thrashing ledger shows as a rate near 0.
        assert rate_hz >= 0.6 * rate_before_hz, f"{rate_before_hz:.2f} -> {rate_hz:.2f} frames/s processed"
    finally:
        if bus is not None:
            bus.close()
        t_stop = time.monotonic()
        for proc in (up, recorder):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in (up, recorder):
            try:
                proc.wait(timeout=max(0.1, t_stop + 8.0 - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
                pytest.fail(f"SIGINT did not stop {proc.args[3]} within 8 s")
        stop_s = time.monotonic() - t_stop
        reader.join(2)
        rec_reader.join(2)
    assert stop_s <= 8.0
    text = b"".join(output).decode(errors="replace")
    assert "frames sent" in text, text[-3000:]
    _check_the_recorders_bounds(tmp_path / "record.json", recorder, b"".join(rec_output).decode())
    # Every real frame counted once, whatever was said about it (the launcher's ledger, the one ledger).
    import json

    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["frames_sent"] == s["processed"] + s["dropped"] + s["lost"], {
        k: s[k] for k in ("frames_sent", "processed", "dropped", "lost", "drops_by_reason")
    }


def _check_the_recorders_bounds(summary: Path, recorder: subprocess.Popen, report: str) -> None:
    """Its gap counter kept at most its bound of lives for the flooded camera and says how many it retired;
    no frame id jump reported 4.6e18 missed frames."""
    import json

    assert recorder.returncode == 0, report[-3000:]
    s = json.loads(summary.read_text())
    camera = f"{ROBOT}/{CAMERA}"
    got = s["channels"].get(keys.FRAME.key(ROBOT, CAMERA), 0)
    gaps = s["gaps"]
    behind = s["dropped_behind"]
    print(
        f"recorder: {got} of {RECORDER_EPOCHS + STEADY_FRAMES + 3} frames recorded, {behind} dropped behind "
        f"its writer; gaps {gaps}"
    )
    # The flood reached it (frames are latest-value: congestion may drop some), and what its writer could
    # not keep up with was dropped and counted, past MAX_QUEUED_MESSAGES (on a loaded 2-core box, most of
    # the flood): the gap counter still saw far more lives than its bound.
    assert got + behind >= 0.8 * RECORDER_EPOCHS, (got, behind, report[-2000:])
    assert got >= 5_000, (got, report[-2000:])  # 300 times the lives it keeps per camera
    assert gaps["lives_kept_by_camera"][camera] <= MAX_GAP_LIVES_PER_CAMERA, gaps
    lives = gaps["cameras"][camera]["lives"]
    assert lives >= got - STEADY_FRAMES - 3 and gaps["lives_retired"] == lives - gaps["lives_kept"], gaps
    assert gaps["refused"].get("frame_id_jump", 0) >= 1, gaps  # ids 0 then 2**62 in one life
    assert gaps["cameras"][camera]["missed"] <= STEADY_FRAMES, gaps  # at most the steady life's drops
    assert "camera lives retired" in report, report[-2000:]
