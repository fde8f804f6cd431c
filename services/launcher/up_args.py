"""``pomona up``'s command line: its arguments, and the PipelineOptions they give (also used by
``pomona soak`` and ``pomona bench pipeline``, which share the common ones)."""

from __future__ import annotations

import argparse
from pathlib import Path

from services.launcher.boxes import load_box
from services.launcher.processes import PipelineOptions
from services.launcher.stages import camera_names, services
from services.launcher.supervisor import RestartPolicy

# What ``pomona up --scene`` gives the synthetic camera. "row" is the harvester's job: the pick rule needs
# several agreeing views of one fruit (pose_consumer.min_views), which a new scene every frame never gives,
# so with "random" the arm has nothing to pick. The row's trees are the eval's orchard trees (60-120
# apples in clusters behind leaves: `pomona eval harvest`), so every frame holds fruit; the platform
# stays 180 s at each (some 15 picks at the shipped UR timing), then drives 2 m (4 s) to the next.
SCENE_SETS: dict[str, dict[str, list[str]]] = {
    "row": {
        "camera_ingest": [
            'synthetic.mode="tree"',
            'synthetic.scene="orchard"',
            "synthetic.n_apples=[60, 120]",
            "synthetic.platform_speed_m_s=0.5",
            "synthetic.station_dwell_s=180.0",
            "synthetic.n_stations=100",
        ],
        # The arm rides on the platform: its reach (and the simulated arm's home) moves with it from
        # station to station, so every station's fruit is in reach (geometry.platform_travel_m).
        "pose_consumer": ["workspace.follow_platform=true"],
        "arm_controller": ["workspace.follow_platform=true"],
    },
    "random": {"camera_ingest": ['synthetic.mode="random"']},
}


def scene_sets(scene: str, source: str | None, camera_sets: list[str]) -> dict[str, list[str]]:
    """What ``--scene`` gives each service. The reach that follows the platform reads the travel off the
    synthetic camera's pose against the default mounting: only with that camera, mounted by default."""
    sets = dict(SCENE_SETS[scene])
    own_mount = any(s.startswith("T_base_camera") for s in camera_sets)
    if source not in (None, "synthetic") or own_mount:
        sets = {"camera_ingest": sets.get("camera_ingest", [])}
    return sets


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
    p.add_argument(
        "--state-dir",
        type=Path,
        default=None,
        help="the arm controllers' safety state, kept across restarts (default <log-dir>/arm-state)",
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    _run_arguments(p)
    _observer_arguments(p)
    _restart_arguments(p)
    _deployment_arguments(p)


def _run_arguments(p: argparse.ArgumentParser) -> None:
    """How long, from which camera, in which world."""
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


def _observer_arguments(p: argparse.ArgumentParser) -> None:
    """The monitor page and the ROS 2 bridge."""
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


def _restart_arguments(p: argparse.ArgumentParser) -> None:
    """What a failed service gets, and the launcher's own restart counter."""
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
        "--metrics-port",
        type=int,
        default=9100,
        help="the launcher's own /metrics (pomona_restarts_total), plus --metrics-offset; 0: off",
    )


def _deployment_arguments(p: argparse.ArgumentParser) -> None:
    """Cameras on this box, and one box of several."""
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
        state_dir=getattr(args, "state_dir", None),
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


def source_sets(source: str) -> list[str]:
    """camera_ingest --set values for ``--source`` (an ``.mcap`` file: re-process a recording)."""
    if source.endswith(".mcap"):
        if not Path(source).is_file():
            raise SystemExit(f"--source {source}: no such recording")
        return ['source="mcap"', f'mcap.path="{Path(source).resolve()}"']
    if source == "ros2-dds":  # a ROS 2 camera through rclpy and the installed RMW (the ros2 extra)
        return ['source="ros2"', 'ros2.transport="rclpy"']
    return [f'source="{source}"']
