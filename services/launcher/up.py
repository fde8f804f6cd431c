"""``pomona up``: the whole pipeline on this machine with the embedded defaults.

A Zenoh router on 127.0.0.1, then every service as its own process, the synthetic orchard camera last.
A live status line shows fps, end-to-end latency, drops by reason and the live instances; Ctrl-C stops
everything cleanly. With ``--frames N`` it runs N frames, prints a summary and exits.

The pieces: :mod:`.up_args` (the command line), :mod:`.observers` (the monitor and the ROS 2 bridge),
:mod:`.summary` (the end-of-run figures); here, the run itself: start, watch, stop.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from proto.v1 import keys
from services.launcher.boxes import BoxFileError, load_box, systemd_units
from services.launcher.observer import Observer, scrape_accounted
from services.launcher.observers import start_monitor, start_ros2_bridge, stop_child
from services.launcher.pipeline import StartupError, wait_live
from services.launcher.processes import (
    REPO,
    Pipeline,
    PipelineOptions,
    ServiceProcess,
    expected_instances,
    tail,
)
from services.launcher.stages import graph, source
from services.launcher.stations import cpu_share
from services.launcher.summary import print_summary, summary
from services.launcher.supervisor import RestartPolicy, Supervisor
from services.launcher.up_args import (
    add_arguments,
    apply_box,
    expectations,
    options_from_args,
    scene_sets,
    source_sets,
)
from services.runtime.metrics import restarts_counter
from services.runtime.ros2_env import rclpy_missing

__all__ = ["add_arguments", "run"]  # the command module's interface (services/cli.py)


def _say(line: str, tty: bool) -> None:
    print(("\r\033[K" if tty else "") + line, file=sys.stderr, flush=True)


def supervise(pipe: Pipeline, obs: Observer, policy: RestartPolicy, tty: bool, counter) -> Supervisor:
    """Every service instance and the router under one Supervisor."""
    sup = Supervisor(
        policy,
        say=lambda line: _say(line, tty),
        count_restart=lambda name: (
            counter.labels(name.rsplit("-", 1)[0], name).inc() if counter is not None else None
        ),
    )
    sup.add("router", pipe.router, lambda: pipe.start_router(wait=False), always=True)
    for sp in pipe.procs:
        if sp.service == source():
            continue
        sup.add(sp.instance, sp.proc, lambda sp=sp: pipe.respawn(sp))
    return sup


def add_camera(sup: Supervisor, pipe: Pipeline, obs: Observer, cam, rate_hz: float, mode: str) -> None:
    """Supervise the camera. ``fresh``: each life starts from scratch, as systemd starts it (ids from 0
    again; its new epoch keeps the lives apart). ``continue``: the new life's ids follow the old one's."""

    def restart_camera():
        if mode == "fresh":
            return pipe.respawn(cam)
        # Continue after the last known id, leaving room for frames the dead camera sent that have no
        # outcome yet, so old and new frames never share an id.
        camera = cam.camera or obs.camera
        ledger = obs.view(camera).ledger
        heard = [life for life in obs.camera_lives(camera) if life.heard]
        said = heard[-1] if heard else None
        known = max(ledger.highest_known(), said.last_id() if said else -1)
        final = said is not None and said.final and said.last_id() == known
        first = known + 1 + (0 if final else int(2 * rate_hz) + 1)
        ledger.skip(known + 1, first - 1)
        sets = [f"first_frame_id={first}"]
        if first > known + 1:  # the camera says the gap on the bus: every ledger, not only ours, skips it
            sets.append(f"skipped_from_id={known + 1}")
        return pipe.respawn(cam, sets)

    sup.add(cam.instance, cam.proc, restart_camera)


def down_suffix(sup: Supervisor) -> str:
    return " | down " + " ".join(sup.down()) if sup.down() else ""


def show_status(line: str, tty: bool) -> None:
    """The status line: rewritten in place on a terminal, one line per update in a log."""
    print(("\r" + line[:240].ljust(240)) if tty else line, end="" if tty else "\n", flush=True)


def run_box_without_camera(pipe: Pipeline, opts: PipelineOptions, stop: threading.Event, sup_args) -> int:
    """A box with no camera (a compute box): its router and services, supervised, until Ctrl-C; a
    status line of the live instances per box."""
    policy, tty, counter = sup_args
    obs = None
    code = 0
    try:
        print(f"starting box {opts.box} (logs in {opts.log_dir}) ...", flush=True)
        pipe.start_all()
        obs = Observer(pipe.endpoint, opts.robot, opts.camera_names()[0], cameras=opts.camera_names())
        wait_live(pipe, obs, expected_instances(opts, local_only=True), timeout_s=90)
        sup = supervise(pipe, obs, policy, tty, counter)
        print(
            f"box {opts.box}: all its services up; router linked to {opts.router_connect or 'none'}",
            flush=True,
        )
        last_print = 0.0
        while not stop.is_set():
            time.sleep(0.2)
            sup.poll()
            if sup.given_up():
                print(f"\nbox {opts.box} cannot go on without {sup.given_up()[0].name}", file=sys.stderr)
                code = 1
                break
            if time.monotonic() - last_print >= (0.5 if tty else 2.0):
                last_print = time.monotonic()
                up = " ".join(f"{s.split('_')[0]}:{n}" for s, n in sorted(obs.live.items()))
                line = f"box {opts.box} | up {up}{obs.boxes_status()}"
                show_status(line + down_suffix(sup), tty)
    except StartupError as exc:
        print(f"pomona up: {exc}", file=sys.stderr)
        code = 2
    except RuntimeError as exc:
        print(f"pomona up: {exc}", file=sys.stderr)
        code = 1
    finally:
        if obs is not None:
            obs.close()
        codes = pipe.stop()
    killed = sorted(k for k, v in codes.items() if v is None)
    if killed:
        print(f"services that had to be SIGKILLed (did not stop within 5 s): {killed}", file=sys.stderr)
        code = code or 1
    return code


@dataclass
class UpRun:
    """One ``pomona up`` run with a camera: what it started, for the end to stop and sum up."""

    pipe: Pipeline
    t_start: float = field(default_factory=time.monotonic)
    obs: Observer | None = None
    sup: Supervisor | None = None
    monitor: subprocess.Popen | None = None
    bridge: subprocess.Popen | None = None
    cams: list[ServiceProcess] = field(default_factory=list)
    code: int = 0
    camera_cpu_share: float | None = None  # the camera process's CPU s per wall s, read before it stops


def preflight(args: argparse.Namespace) -> tuple[PipelineOptions, dict[str, int], RestartPolicy] | int:
    """Options from the command line, checked before anything starts: an exit code (one line said why,
    or ``--print-units`` printed), else (options, --expect, restart policy)."""
    opts = options_from_args(args)
    expect = expectations(args.expect)
    if args.print_units and not args.box:
        print("pomona up: --print-units needs --box", file=sys.stderr)
        return 2
    for wants_rclpy, flag in (
        (args.ros2 == "dds", "--ros2 dds"),
        (args.source == "ros2-dds", "--source ros2-dds"),
    ):
        if wants_rclpy and rclpy_missing():
            print(f"pomona up {flag}: {rclpy_missing()}", file=sys.stderr)
            return 2
    if args.box:
        try:
            apply_box(opts, args.box)
            if args.print_units:  # e.g. systemctl enable --now $(pomona up --box compute --print-units)
                print("\n".join(systemd_units(load_box(args.box))))
                return 0
        except BoxFileError as exc:
            print(f"pomona up: --box {args.box}: {exc}", file=sys.stderr)
            return 2
    camera = opts.sets.setdefault("camera_ingest", [])
    if args.source:
        camera.extend(source_sets(args.source))
    for service, sets in scene_sets(args.scene, args.source, camera).items():
        opts.sets.setdefault(service, [])[:0] = sets  # before the user's --set values, which win
    try:
        policy = RestartPolicy(mode=args.restart, start_limit_burst=args.start_limit_burst)
    except ValueError as exc:
        print(f"pomona up: {exc}", file=sys.stderr)
        return 2
    return opts, expect, policy


def unreadable_config(opts: PipelineOptions) -> str | None:
    """The line saying which --config-dir file cannot be read, before anything starts (None: all read)."""
    for service, path in opts.configs.items():
        try:
            tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            return f"pomona up: {path} ({service}): {getattr(exc, 'strerror', None) or exc}"
    return None


def launcher_metrics(args: argparse.Namespace):
    """The launcher's own /metrics (pomona_restarts_total): (restart counter or None, error line or None)."""
    if not args.metrics_port:
        return None, None
    from prometheus_client import CollectorRegistry, start_http_server

    registry = CollectorRegistry()
    port = args.metrics_port + args.metrics_offset
    try:
        start_http_server(port, addr="127.0.0.1", registry=registry)
    except OSError as exc:
        return None, f"pomona up: --metrics-port {port}: {exc}"
    return restarts_counter(registry), None


def start_up(r: UpRun, args: argparse.Namespace, expect: dict[str, int], sup_args) -> None:
    """Every service, the observers asked for, all live; then the cameras, supervised."""
    pipe, opts = r.pipe, r.pipe.opts
    print(f"starting the pipeline (logs in {opts.log_dir}) ...", flush=True)
    print(
        f"the arm's safety state lives in {opts.arm_state_root().resolve()} (killed mid-pick, an arm "
        "controller restarts disarmed until `pomona arm rearm`)",
        flush=True,
    )
    pipe.start_all()
    if not args.no_monitor:
        r.monitor, note = start_monitor(
            pipe.endpoint,
            args.monitor_port,
            opts.log_dir / "monitor.log",
            REPO,
            pipe.env,
            cameras=opts.cameras,
        )
        print(note, flush=True)
    if args.ros2:  # an observer, like the monitor (docs/ros2.md)
        r.bridge, note = start_ros2_bridge(pipe, args.ros2_domain, "rclpy" if args.ros2 == "dds" else "zenoh")
        print(note, flush=True)
    r.obs = Observer(pipe.endpoint, opts.robot, opts.camera_names()[0], cameras=opts.camera_names())
    want = expected_instances(opts)
    for stage, n in expect.items():
        want[stage] = max(want.get(stage, 0), n)
    wait_live(pipe, r.obs, want, timeout_s=90 if not opts.box else 240)
    for v in r.obs.views.values():
        v.ledger.expect_from(0)
    r.sup = supervise(pipe, r.obs, *sup_args)
    r.cams = pipe.start_cameras([f"max_frames={args.frames}"] if args.frames else [])
    for c in r.cams:
        add_camera(r.sup, pipe, r.obs, c, args.rate_hz or 5.0, args.camera_restart)
    print(
        f"all services up; running {args.frames} frames."
        if args.frames
        else "all services up; the camera is streaming. Ctrl-C stops.",
        flush=True,
    )


def given_up_code(r: UpRun, policy: RestartPolicy) -> int | None:
    """The exit code when the supervisor gave up on a service the pipeline cannot go on without."""
    if not r.sup.given_up():
        return None
    c = r.sup.given_up()[0]
    sp = next((p for p in r.pipe.procs if p.instance == c.name), None)
    if c.last_exit == 2:
        said = [ln for ln in tail(sp.log_path, 50).splitlines() if "error" in ln] if sp else []
        print(f"\npomona up: {c.name} cannot start: {said[-1] if said else 'exit 2'}", file=sys.stderr)
        return 2
    if c.last_exit != 0 or policy.mode == "never":
        print(f"\nthe pipeline cannot go on without {c.name}:\n", file=sys.stderr)
        if sp is not None:
            print(tail(sp.log_path), file=sys.stderr)
        return 1
    return None


def frames_code(r: UpRun, frames: int) -> int | None:
    """With ``--frames N``: 0 once every camera's N frames are accounted, 1 on time-out, else None."""
    obs = r.obs
    if all(sum(v.ledger.totals().values()) >= frames for v in obs.views.values()):
        return 0
    for c in obs.cameras:
        newest = obs.newest_life(c)
        if newest is not None and newest.frames_sent >= frames:
            obs.expect_sent(c)  # the camera's own word that its N frames are out
    if time.monotonic() - r.t_start > 90 + frames * 2:
        print("\ntimed out waiting for frames", file=sys.stderr)
        return 1
    return None


def watch(r: UpRun, args: argparse.Namespace, policy: RestartPolicy, stop: threading.Event, tty: bool) -> int:
    """Supervise and show the status line until Ctrl-C, ``--frames`` done, or a service given up."""
    last_print = 0.0
    while not stop.is_set():
        time.sleep(0.2)
        r.sup.poll()
        code = given_up_code(r, policy)
        if code is None and args.frames:
            code = frames_code(r, args.frames)
        if code is not None:
            return code
        if time.monotonic() - last_print >= (0.5 if tty else 2.0):
            last_print = time.monotonic()
            line = r.obs.status_line()
            if r.sup.restarts():
                line += " | restarts " + " ".join(f"{k}:{v}" for k, v in sorted(r.sup.restarts().items()))
            show_status(line + down_suffix(r.sup), tty)
    return 0


def stop_and_sum_up(r: UpRun, summary_path: Path | None) -> None:
    """Stop everything (the camera first), print the summary, and say what did not stop cleanly."""
    obs, pipe = r.obs, r.pipe
    stop_child(r.monitor)
    if r.cams and r.cams[0].proc.poll() is None:
        r.camera_cpu_share = cpu_share(r.cams[0].proc.pid)
    # The camera first (its final count comes on the bus); then the frames in flight get their outcome
    # (or are declared lost), then the rest.
    pipe.stop_camera()
    if obs is not None and r.cams:
        obs.wait_final_status(timeout_s=2.0)
        obs.drain(timeout_s=obs.ledgers.lost_after_s + 1.0)
    # Each camera's pose consumer's own ledger (its /metrics), before it stops: the summary shows both
    # ledgers per camera.
    end_boxes = obs.boxes() if obs is not None else {}  # before this box's router stops
    end_ledgers = {
        sp.camera: scrape_accounted(sp.metrics_port)
        for sp in pipe.procs
        if keys.GRASPS.name in graph().stage(sp.service).inputs and sp.proc.poll() is None
    }
    codes = pipe.stop()
    stop_child(r.bridge)  # after the stages: it passes on every frame's grasps
    if obs is not None and r.cams:
        write_summary(r, codes, end_boxes, end_ledgers, summary_path)
    if obs is not None:
        obs.close()
    report_exit_codes(r, codes)


def write_summary(r: UpRun, codes: dict, end_boxes: dict, end_ledgers: dict, path: Path | None) -> None:
    obs = r.obs
    sent = {c: obs.camera_sent(c) for c in obs.cameras}
    restarts = r.sup.restarts() if r.sup else {}
    s = summary(obs, sent[obs.camera], time.monotonic() - r.t_start, restarts, sent, end_boxes)
    s["exit_codes"] = codes
    for c, led in end_ledgers.items():
        if c in s["cameras"]:
            s["cameras"][c]["pose_consumer_accounted"] = led
    lives = [life for life in obs.camera_lives() if life.heard]
    s["camera_lives"] = len(lives)
    s["camera_lives_killed"] = len([life for life in lives if not life.final])
    s["stations"] = obs.stations.summary()
    s["camera_cpu_share"] = r.camera_cpu_share
    print_summary(s)
    if path:
        path.write_text(json.dumps(s, indent=2))


def report_exit_codes(r: UpRun, codes: dict[str, int | None]) -> None:
    killed = sorted(k for k, v in codes.items() if v is None)
    unclean = {k: v for k, v in codes.items() if v not in (0, -signal.SIGTERM, None)}
    if killed:
        print(f"services that had to be SIGKILLed (did not stop within 5 s): {killed}", file=sys.stderr)
        r.code = r.code or 1
    if unclean and r.code != 2:  # exit 2: the one line above already said what is wrong
        print(f"services that did not stop cleanly: {unclean}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    checked = preflight(args)
    if isinstance(checked, int):
        return checked
    opts, expect, policy = checked
    counter, error = launcher_metrics(args)
    error = error or unreadable_config(opts)
    if error:
        print(error, file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    tty = sys.stdout.isatty()
    r = UpRun(Pipeline(opts))
    if opts.box_stages is not None and source() not in opts.box_stages:
        return run_box_without_camera(r.pipe, opts, stop, (policy, tty, counter))
    try:
        start_up(r, args, expect, (policy, tty, counter))
        r.code = watch(r, args, policy, stop, tty)
    except StartupError as exc:
        print(f"pomona up: {exc}", file=sys.stderr)
        r.code = 2
    except RuntimeError as exc:
        print(f"pomona up: {exc}", file=sys.stderr)
        r.code = 1
    finally:
        stop_and_sum_up(r, args.summary)
    return r.code
