"""``pomona up``: the whole pipeline on this machine with the embedded defaults.

A Zenoh router on 127.0.0.1, then every service as its own process, the synthetic orchard camera last.
A live status line shows fps, end-to-end latency, drops by reason and the live instances; Ctrl-C stops
everything cleanly. With ``--frames N`` it runs N frames, prints a summary and exits.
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
from pathlib import Path

from proto.v1 import keys
from services.launcher.boxes import BoxFileError, load_box, systemd_units
from services.launcher.pipeline import (
    REPO,
    Observer,
    Pipeline,
    PipelineOptions,
    StartupError,
    camera_names,
    expected_instances,
    graph,
    scrape_accounted,
    services,
    source,
    tail,
    wait_live,
)
from services.launcher.supervisor import RestartPolicy, Supervisor
from services.monitor.launch import start_monitor, stop_child
from services.ros2_bridge.launch import default_domain, start_bridge
from services.runtime.metrics import BUDGET_S, restarts_counter


def start_ros2_bridge(pipe, domain_id: int | None, transport: str = "zenoh") -> tuple[subprocess.Popen, str]:
    """The bridge on ``pomona up``'s router, with its identity, log folder and /metrics port (the
    description's, plus --metrics-offset)."""
    o = pipe.opts
    port = graph().observer("ros2_bridge").metrics_port + o.metrics_offset
    return start_bridge(
        pipe.endpoint,
        o.log_dir / "ros2_bridge-0.log",
        REPO,
        pipe.env,
        o.robot,
        o.camera,
        default_domain() if domain_id is None else domain_id,
        port,
        transport=transport,
    )


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--workers",
        action="append",
        default=[],
        metavar="STAGE=N",
        help="workers of a scalable stage, e.g. --workers recognition=2 (repeatable)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SERVICE.KEY=VALUE",
        help="config override for one service, e.g. --set camera_ingest.rate_hz=8",
    )
    p.add_argument(
        "--config-dir",
        type=Path,
        default=None,
        help="folder of <service>.toml configs (e.g. deploy/config); missing files use defaults",
    )
    p.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (default 7447)")
    p.add_argument("--metrics-offset", type=int, default=0, help="added to every /metrics port (default 0)")
    p.add_argument(
        "--rate-hz", type=float, default=None, help="camera frame rate (default from its config: 5)"
    )
    p.add_argument("--log-dir", type=Path, default=Path("runs/logs"), help="service logs (default runs/logs)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument(
        "--frames", type=int, default=0, help="run this many frames, print a summary, exit (0: until Ctrl-C)"
    )
    p.add_argument("--summary", type=Path, default=None, help="also write the summary as JSON here")
    p.add_argument(
        "--source",
        default=None,
        help="camera source: synthetic, folder, realsense, ros2 (a ROS 2 camera on rmw_zenoh keys), ros2-dds "
        "(the same through rclpy: DDS), or a FILE.mcap recording to re-process",
    )
    p.add_argument(
        "--scene",
        choices=tuple(SCENE_SETS),
        default="row",
        help="the synthetic camera's world: row (default: persistent trees along a row, the platform stops "
        "at each and the arm picks; the closed loop) or random (a new scene every frame: throughput)",
    )
    p.add_argument("--no-monitor", action="store_true", help="do not start the monitor web page")
    p.add_argument(
        "--ros2",
        nargs="?",
        const="zenoh",
        choices=("zenoh", "dds"),
        default=None,
        help="also start the ROS 2 bridge: grasps, fruits, tf; zenoh (default: rmw_zenoh keys on this "
        "router, no ROS install) or dds (a real rclpy node through the installed RMW: the ros2 extra)",
    )
    p.add_argument(
        "--ros2-domain", type=int, default=None, help="ROS domain of --ros2 (default $ROS_DOMAIN_ID, else 0)"
    )
    p.add_argument(
        "--monitor-port", type=int, default=8080, help="port of the monitor page on 127.0.0.1 (default 8080)"
    )
    p.add_argument(
        "--restart",
        choices=("on-failure", "never"),
        default="on-failure",
        help="restart a service that fails, with backoff (default), or stop the pipeline (never); "
        "the router is always restarted",
    )
    p.add_argument(
        "--camera-restart",
        choices=("continue", "fresh"),
        default="continue",
        help="a restarted camera continues its frame ids (default), or starts from scratch as systemd "
        "starts it (fresh: ids from 0 in a new epoch)",
    )
    p.add_argument(
        "--start-limit-burst",
        type=int,
        default=RestartPolicy.start_limit_burst,
        metavar="N",
        help="give up on a service started N times within the start-limit interval "
        f"({RestartPolicy.start_limit_interval_s:g} s), as systemd's StartLimitBurst "
        f"(default {RestartPolicy.start_limit_burst})",
    )
    p.add_argument(
        "--cameras",
        type=int,
        default=1,
        metavar="N",
        help="camera/arm pairs cam0..cam{N-1}: a camera, pose consumer and arm controller each; the "
        "recognition, cloud and grasp workers are shared by all (default 1)",
    )
    p.add_argument(
        "--box",
        default=None,
        metavar="NAME|FILE",
        help="run only this box's stages (deploy/boxes/NAME.toml, or a .toml path), with the box's own "
        "router linked to the other boxes' routers as the file says (docs/deploy.md, Boxes)",
    )
    p.add_argument(
        "--print-units",
        action="store_true",
        help="with --box: print the systemd units (deploy/systemd) that run this box's stages, and exit",
    )
    p.add_argument(
        "--expect",
        action="append",
        default=[],
        metavar="STAGE=N",
        help="wait for N live instances of STAGE, on any box, before the camera starts (repeatable)",
    )
    p.add_argument(
        "--metrics-port",
        type=int,
        default=9100,
        help="the launcher's own /metrics (pomona_restarts_total), plus --metrics-offset; 0: off",
    )


def options_from_args(args: argparse.Namespace) -> PipelineOptions:
    workers = {}
    stages = services()  # the description, read here (not on import)
    for item in args.workers:
        stage, _, n = item.partition("=")
        if stage not in stages or not n.isdigit() or int(n) < 1:
            raise SystemExit(f"--workers {item!r}: expected STAGE=N with STAGE one of {stages}")
        workers[stage] = int(n)
    sets: dict[str, list[str]] = {}
    for item in args.set:
        service, _, rest = item.partition(".")
        if service not in stages or "=" not in rest:
            raise SystemExit(f"--set {item!r}: expected SERVICE.KEY=VALUE with SERVICE one of {stages}")
        sets.setdefault(service, []).append(rest)
    if args.rate_hz:
        sets.setdefault("camera_ingest", []).append(f"rate_hz={args.rate_hz}")
    configs = {}
    if args.config_dir:
        for service in stages:
            path = args.config_dir / f"{service}.toml"
            if path.is_file():
                configs[service] = str(path)
    if getattr(args, "cameras", 1) < 1:
        raise SystemExit(f"--cameras {args.cameras}: expected 1 or more")
    cameras = camera_names(args.cameras) if getattr(args, "cameras", 1) > 1 else ()
    return PipelineOptions(
        router_port=args.port,
        metrics_offset=args.metrics_offset,
        workers=workers,
        sets=sets,
        configs=configs,
        log_dir=args.log_dir,
        cameras=cameras,
    )


def apply_box(opts: PipelineOptions, box_arg: str) -> None:
    """``--box``: this box's stages, its instance names and its router's endpoints (raises BoxFileError)."""
    box = load_box(box_arg)
    opts.box, opts.box_stages = box.name, dict(box.stages)
    opts.router_port = box.port()
    opts.router_listen, opts.router_connect = list(box.listen), list(box.connect)


def expectations(items: list[str]) -> dict[str, int]:
    out = {}
    stages = services()
    for item in items:
        stage, _, n = item.partition("=")
        if stage not in stages or not n.isdigit() or int(n) < 1:
            raise SystemExit(f"--expect {item!r}: expected STAGE=N with STAGE one of {stages}")
        out[stage] = int(n)
    return out


WARMUP_FRAMES = 5


def camera_summary(obs: Observer, camera: str, frames_sent: int | None) -> dict:
    """One camera's figures: its own ledger, latencies and counts."""
    v = obs.view(camera)
    totals = v.ledger.totals()
    return {
        "frames_sent": frames_sent,  # this run's camera lives' own counts (camera/status on the bus)
        "frames_accounted": sum(totals.values()),
        "processed": totals.get("processed", 0),
        "dropped": totals.get("dropped", 0),
        "lost": totals.get("lost", 0),
        "lost_ids": sorted(v.lost_ids),  # the last ones (the Observer's window), each named
        "drops_by_reason": v.ledger.drops_by_reason(),
        "grasps_valid": v.n_grasps,
        "arm": dict(v.arm),
        "e2e_s": obs.e2e_percentiles(camera=camera),
        # The same without the first WARMUP_FRAMES processed frames (model warm-up): benchmarks use it.
        "e2e_after_warmup_s": obs.e2e_percentiles(camera=camera, skip=WARMUP_FRAMES),
        "e2e_window_frames": len(v.e2e_s),
        "over_budget": v.over_budget,
        "fps_processed": round(obs.processed_fps(camera), 3),
        "processed_by": dict(sorted(v.by_instance.items())),  # frames per stage instance (their trails)
        "last_frame_by": dict(sorted(v.last_id_by_instance.items())),  # the newest frame id each took
    }


def summary(
    obs: Observer,
    frames_sent: int | None,
    elapsed_s: float,
    restarts: dict[str, int],
    sent_by_camera: dict[str, int | None] | None = None,
    boxes: dict[str, int] | None = None,
) -> dict:
    """The first camera's figures at the top level (as with one camera), every camera's under
    ``cameras``; with several cameras ``frames_sent`` and the counts at the top are the first camera's."""
    sent_by_camera = sent_by_camera or {obs.camera: frames_sent}
    cams = {c: camera_summary(obs, c, sent_by_camera.get(c)) for c in obs.cameras}
    first = cams[obs.camera]
    return {
        **{k: first[k] for k in ("frames_sent", "frames_accounted", "processed", "dropped", "lost")},
        "drops_by_reason": first["drops_by_reason"],
        "grasps_valid": first["grasps_valid"],
        "arm": first["arm"],
        "e2e_s": first["e2e_s"],
        "e2e_window_frames": first["e2e_window_frames"],
        "over_budget": first["over_budget"],
        "budget_s": BUDGET_S,
        "restarts": restarts,
        "elapsed_s": elapsed_s,
        "cameras": cams,
        "boxes": obs.boxes() if boxes is None else boxes,  # live instances per box at the end
    }


def print_summary(s: dict) -> None:
    print("\n--- pomona summary ---")
    cams = s.get("cameras", {})
    if len(cams) > 1:
        for name, c in cams.items():
            e = c["e2e_s"]
            lat = f"e2e p50 {e['p50']:.3f} s p99 {e['p99']:.3f} s" if e else "e2e -"
            print(
                f"{name}: frames sent {c['frames_sent']}, accounted {c['frames_accounted']}: processed "
                f"{c['processed']}, dropped {c['dropped']}, lost {c['lost']}; {lat}; "
                f"{c['fps_processed']:.2f} frames/s; arm {c['arm'] or 'no picks finished'}"
            )
            for reason, n in sorted(c["drops_by_reason"].items()):
                print(f"  dropped {reason}: {n}")
        if s["restarts"]:
            print("restarts: " + ", ".join(f"{k} {v}" for k, v in sorted(s["restarts"].items())))
        return
    sent = "unknown (the camera could not report)" if s["frames_sent"] is None else s["frames_sent"]
    if s.get("camera_lives_killed"):
        sent = (
            f"{sent} ({s['camera_lives_killed']} camera life killed before its final count: counted from "
            "its last status and the outcomes seen)"
        )
    print(
        f"frames sent {sent}, accounted {s['frames_accounted']}: processed {s['processed']}, "
        f"dropped {s['dropped']}, lost {s['lost']} (no outcome within the deadline)"
    )
    for reason, n in sorted(s["drops_by_reason"].items()):
        print(f"  dropped {reason}: {n}")
    print(f"valid grasp poses {s['grasps_valid']}; arm {s['arm'] or 'no picks finished'}")
    if s["e2e_s"]:
        e = s["e2e_s"]
        print(
            f"capture-to-pose latency p50 {e['p50']:.3f} s, p95 {e['p95']:.3f} s, p99 {e['p99']:.3f} s "
            f"(last {s['e2e_window_frames']} frames); {s['over_budget']} frame(s) over the "
            f"{s['budget_s']} s budget"
        )
    if s["restarts"]:
        print("restarts: " + ", ".join(f"{k} {v}" for k, v in sorted(s["restarts"].items())))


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


# What ``pomona up --scene`` gives the synthetic camera. "row" is the harvester's job: the pick rule needs
# several agreeing views of one fruit (pose_consumer.min_views), which a new scene every frame never gives,
# so with "random" the arm has nothing to pick. The row's trees are the eval's orchard trees (60-120
# apples in clusters behind leaves: `pomona eval harvest`), so every frame holds fruit; the platform
# stays 180 s at each (some 15 picks at the shipped UR timing), then drives 2 m (4 s) to the next.
SCENE_SETS: dict[str, list[str]] = {
    "row": [
        'synthetic.mode="tree"',
        'synthetic.scene="orchard"',
        "synthetic.n_apples=[60, 120]",
        "synthetic.platform_speed_m_s=0.5",
        "synthetic.station_dwell_s=180.0",
        "synthetic.n_stations=100",
    ],
    "random": ['synthetic.mode="random"'],
}


def down_suffix(sup: Supervisor) -> str:
    return " | down " + " ".join(sup.down()) if sup.down() else ""


def show_status(line: str, tty: bool) -> None:
    """The status line: rewritten in place on a terminal, one line per update in a log."""
    print(("\r" + line[:240].ljust(240)) if tty else line, end="" if tty else "\n", flush=True)


def source_sets(source: str) -> list[str]:
    """camera_ingest --set values for ``--source`` (an ``.mcap`` file: re-process a recording)."""
    if source.endswith(".mcap"):
        if not Path(source).is_file():
            raise SystemExit(f"--source {source}: no such recording")
        return ['source="mcap"', f'mcap.path="{Path(source).resolve()}"']
    if source == "ros2-dds":  # a ROS 2 camera through rclpy and the installed RMW (the ros2 extra)
        return ['source="ros2"', 'ros2.transport="rclpy"']
    return [f'source="{source}"']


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


def run(args: argparse.Namespace) -> int:
    opts = options_from_args(args)
    expect = expectations(args.expect)
    if args.print_units and not args.box:
        print("pomona up: --print-units needs --box", file=sys.stderr)
        return 2
    from services.ros2_bridge.dds import rclpy_missing

    for wants_rclpy, flag in (
        (args.ros2 == "dds", "--ros2 dds"),
        (args.source == "ros2-dds", "--source ros2-dds"),
    ):
        if wants_rclpy and rclpy_missing():  # one line, before anything starts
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
    # before the user's --set values, which win
    camera[:0] = SCENE_SETS[args.scene]
    try:
        policy = RestartPolicy(mode=args.restart, start_limit_burst=args.start_limit_burst)
    except ValueError as exc:
        print(f"pomona up: {exc}", file=sys.stderr)
        return 2
    pipe = Pipeline(opts)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    tty = sys.stdout.isatty()
    t_start = time.monotonic()
    obs = None
    monitor = None
    bridge = None
    sup = None
    code = 0
    counter = None
    if args.metrics_port:
        from prometheus_client import CollectorRegistry, start_http_server

        registry = CollectorRegistry()
        counter = restarts_counter(registry)
        try:
            start_http_server(args.metrics_port + args.metrics_offset, addr="127.0.0.1", registry=registry)
        except OSError as exc:
            print(
                f"pomona up: --metrics-port {args.metrics_port + args.metrics_offset}: {exc}", file=sys.stderr
            )
            return 2
    rate_hz = args.rate_hz or 5.0
    for service, path in opts.configs.items():  # an unreadable config is said before anything starts
        try:
            tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            print(f"pomona up: {path} ({service}): {getattr(exc, 'strerror', None) or exc}", file=sys.stderr)
            return 2
    if opts.box_stages is not None and source() not in opts.box_stages:
        return run_box_without_camera(pipe, opts, stop, (policy, tty, counter))
    cam = None
    cams: list = []
    try:
        print(f"starting the pipeline (logs in {opts.log_dir}) ...", flush=True)
        pipe.start_all()
        if not args.no_monitor:
            monitor, note = start_monitor(
                pipe.endpoint,
                args.monitor_port,
                opts.log_dir / "monitor.log",
                REPO,
                pipe.env,
                cameras=opts.cameras,
            )
            print(note, flush=True)
        if args.ros2:  # an observer, like the monitor (docs/ros2.md)
            transport = "rclpy" if args.ros2 == "dds" else "zenoh"
            bridge, note = start_ros2_bridge(pipe, args.ros2_domain, transport)
            print(note, flush=True)
        obs = Observer(pipe.endpoint, opts.robot, opts.camera_names()[0], cameras=opts.camera_names())
        want = expected_instances(opts)
        for stage, n in expect.items():
            want[stage] = max(want.get(stage, 0), n)
        wait_live(pipe, obs, want, timeout_s=90 if not opts.box else 240)
        camera_sets = [f"max_frames={args.frames}"] if args.frames else []
        for v in obs.views.values():
            v.ledger.expect_from(0)
        sup = supervise(pipe, obs, policy, tty, counter)
        cams = pipe.start_cameras(camera_sets)
        cam = cams[0]
        for c in cams:
            add_camera(sup, pipe, obs, c, rate_hz, args.camera_restart)
        print(
            "all services up; the camera is streaming. Ctrl-C stops."
            if not args.frames
            else f"all services up; running {args.frames} frames.",
            flush=True,
        )
        last_print = 0.0
        while not stop.is_set():
            time.sleep(0.2)
            sup.poll()
            if sup.given_up():
                c = sup.given_up()[0]
                if c.last_exit == 2:
                    sp = next((p for p in pipe.procs if p.instance == c.name), None)
                    said = [ln for ln in tail(sp.log_path, 50).splitlines() if "error" in ln] if sp else []
                    print(
                        f"\npomona up: {c.name} cannot start: {said[-1] if said else 'exit 2'}",
                        file=sys.stderr,
                    )
                    code = 2
                    break
                if c.last_exit != 0 or policy.mode == "never":
                    print(f"\nthe pipeline cannot go on without {c.name}:\n", file=sys.stderr)
                    sp = next((p for p in pipe.procs if p.instance == c.name), None)
                    if sp is not None:
                        print(tail(sp.log_path), file=sys.stderr)
                    code = 1
                    break
            if args.frames:
                if all(sum(v.ledger.totals().values()) >= args.frames for v in obs.views.values()):
                    break
                for c in obs.cameras:
                    newest = obs.newest_life(c)
                    if newest is not None and newest.frames_sent >= args.frames:
                        obs.expect_sent(c)  # the camera's own word that its N frames are out
                if time.monotonic() - t_start > 90 + args.frames * 2:
                    print("\ntimed out waiting for frames", file=sys.stderr)
                    code = 1
                    break
            if time.monotonic() - last_print >= (0.5 if tty else 2.0):
                last_print = time.monotonic()
                line = obs.status_line()
                if sup.restarts():
                    line += " | restarts " + " ".join(f"{k}:{v}" for k, v in sorted(sup.restarts().items()))
                show_status(line + down_suffix(sup), tty)
    except StartupError as exc:
        print(f"pomona up: {exc}", file=sys.stderr)
        code = 2
    except RuntimeError as exc:
        print(f"pomona up: {exc}", file=sys.stderr)
        code = 1
    finally:
        stop_child(monitor)
        # The camera first (its final count comes on the bus); then the frames in flight get their
        # outcome (or are declared lost), then the rest.
        pipe.stop_camera()
        if obs is not None and cam is not None:
            obs.wait_final_status(timeout_s=2.0)
            obs.drain(timeout_s=obs.ledgers.lost_after_s + 1.0)
        # Each camera's pose consumer's own ledger (its /metrics), before it stops: the summary shows
        # both ledgers per camera.
        end_boxes = obs.boxes() if obs is not None else {}  # before this box's router stops
        end_ledgers = {
            sp.camera: scrape_accounted(sp.metrics_port)
            for sp in pipe.procs
            if keys.GRASPS.name in graph().stage(sp.service).inputs and sp.proc.poll() is None
        }
        codes = pipe.stop()
        stop_child(bridge)  # after the stages: it passes on every frame's grasps
        if obs is not None and cam is not None:
            sent = {c: obs.camera_sent(c) for c in obs.cameras}
            restarts = sup.restarts() if sup else {}
            s = summary(obs, sent[obs.camera], time.monotonic() - t_start, restarts, sent, end_boxes)
            s["exit_codes"] = codes
            for c, led in end_ledgers.items():
                if c in s["cameras"]:
                    s["cameras"][c]["pose_consumer_accounted"] = led
            s["camera_lives"] = len([life for life in obs.camera_lives() if life.heard])
            s["camera_lives_killed"] = len(
                [life for life in obs.camera_lives() if life.heard and not life.final]
            )
            print_summary(s)
            if args.summary:
                args.summary.write_text(json.dumps(s, indent=2))
        if obs is not None:
            obs.close()
        killed = sorted(k for k, v in codes.items() if v is None)
        unclean = {k: v for k, v in codes.items() if v not in (0, -signal.SIGTERM, None)}
        if killed:
            print(f"services that had to be SIGKILLed (did not stop within 5 s): {killed}", file=sys.stderr)
            code = code or 1
        if unclean and code != 2:  # exit 2: the one line above already said what is wrong
            print(f"services that did not stop cleanly: {unclean}", file=sys.stderr)
    return code
