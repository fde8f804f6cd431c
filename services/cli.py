"""The ``pomona`` command.

Every subcommand lives in its own module, imported only when that subcommand runs, so
``pomona --help`` stays fast and a service never pays for another's imports. A command module
provides ``add_arguments(parser)`` and ``run(args) -> int``; its module docstring's first line is
the help text shown in ``pomona --help``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# (command words, module, one-line help). Group words ("eval", "bench", ...) are created on the fly.
COMMANDS: list[tuple[tuple[str, ...], str, str]] = [
    (("up",), "services.launcher.up", "start the whole pipeline on this machine (embedded defaults)"),
    (("router",), "services.runtime.router", "run a Zenoh router (the hub services connect to)"),
    (("echo",), "services.runtime.echo", "subscribe to a key expression and print decoded messages"),
    (("record",), "services.recorder.record", "record the bus into an MCAP file (raw messages, per key)"),
    (("replay",), "services.recorder.replay", "publish an MCAP recording back onto the bus"),
    (
        ("export-foxglove",),
        "services.recorder.foxglove",
        "copy a recording with Foxglove image, annotation and 3D scene channels added",
    ),
    (
        ("export-ros2",),
        "services.recorder.export_ros2",
        "copy a recording as a ROS 2 bag (rosbag2, MCAP, CDR): grasps, fruits, tf[, images]",
    ),
    (("monitor",), "services.monitor.web", "live web page of the running pipeline (127.0.0.1:8080)"),
    (("infer",), "services.infer", "run the whole chain on one RGB-D frame, no bus"),
    (("dataset", "synth"), "services.offline.datasets.synth", "generate a synthetic RGB-D orchard data set"),
    (
        ("dataset", "show"),
        "services.offline.datasets.show",
        "draw masks, boxes, spheres and grasps of a frame",
    ),
    (
        ("eval", "recognition"),
        "services.offline.recognition.evaluate",
        "precision/recall/F1/mask IoU of Dasnet",
    ),
    (("eval", "grasp"), "services.offline.grasp.evaluate", "the paper's Tables 1-2: IoU_3D, orientation"),
    (
        ("eval", "sizing"),
        "services.offline.grasp.sizing",
        "radius error of the whole chain on synthetic orchard frames, per visibility band",
    ),
    (
        ("eval", "harvest"),
        "services.offline.harvest.evaluate",
        "closed-loop harvest of K simulated trees: picks, yield",
    ),
    (("bench", "bus"), "services.offline.bench.bus", "Zenoh hop latency and throughput of a 640x480 Frame"),
    (("bench", "synth"), "services.offline.bench.synth", "synthetic frame generation speed"),
    (
        ("bench", "recognition"),
        "services.offline.bench.recognition",
        "Dasnet onnxruntime CPU latency, fp32 and int8",
    ),
    (
        ("bench", "grasp"),
        "services.offline.bench.grasp",
        "pre-processing, PointNet, RANSAC, Hough timings",
    ),
    (("bench", "record"), "services.offline.bench.record", "pomona record write/read speed, MB per frame"),
    (("bench", "fuzz"), "services.offline.bench.fuzz", "fuzz every message type's decoder (Hypothesis)"),
    (
        ("calibrate", "hand-eye"),
        "services.offline.hand_eye.calibrate",
        "hand-eye calibration: T_base_camera from a ChArUco board and the arm's poses",
    ),
    (
        ("results",),
        "services.offline.results",
        "rewrite docs/results.md's tables from the JSON the evaluations wrote (--check: compare only)",
    ),
    (
        ("hardened-acl",),
        "services.launcher.hardened_acl",
        "write the hardened router's per-camera access control and session configs",
    ),
    (("arm", "rearm"), "services.arm_controller.rearm", "re-arm an arm stopped by its deadman (explicit)"),
    (
        ("soak",),
        "services.offline.bench.soak",
        "run the pipeline for minutes; RSS/fds/threads, latency, accounting",
    ),
    (("bench", "pipeline"), "services.offline.bench.pipeline", "end-to-end latency of the running pipeline"),
    (
        ("bench", "density"),
        "services.offline.bench.density",
        "the running pipeline on trees of 5-100 apples: e2e and per-stage p99 against the apples in view",
    ),
    (
        ("bench", "boxes"),
        "services.offline.bench.boxes",
        "the pipeline on two network boxes made here (namespaces, veth, tc): fps, e2e, failover",
    ),
    (("train", "dasnet"), "exporters.dasnet.train", "train Dasnet (needs the 'train' extra: torch)"),
    (("train", "pointnet"), "exporters.pointnet.train", "train PointNet (needs the 'train' extra: torch)"),
    (("export", "dasnet"), "exporters.dasnet.export", "export a Dasnet checkpoint to ONNX"),
    (("export", "pointnet"), "exporters.pointnet.export", "export a PointNet checkpoint to ONNX"),
]


def _command_words(argv: list[str]) -> tuple[str, ...]:
    """The leading command words of argv, skipping the global options (and their values)."""
    words, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a == "--log-level":
            i += 2
            continue
        if a.startswith("-"):
            i += 1
            continue
        words.append(a)
        i += 1
    return tuple(words)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pomona", description="Pomona: apple recognition and grasping.")
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ... (default INFO)")
    groups: dict[tuple[str, ...], argparse._SubParsersAction] = {
        (): parser.add_subparsers(dest="cmd0", metavar="COMMAND", required=True)
    }
    group_parsers: dict[tuple[str, ...], argparse.ArgumentParser] = {}
    wanted = _command_words(argv)
    for words, module, help_text in COMMANDS:
        for depth in range(1, len(words)):
            prefix = words[:depth]
            if prefix not in groups:
                sub = groups[prefix[:-1]].add_parser(prefix[-1], help=f"{prefix[-1]} commands")
                group_parsers[prefix] = sub
                groups[prefix] = sub.add_subparsers(dest=f"cmd{depth}", metavar="COMMAND", required=True)
        leaf = groups[words[:-1]].add_parser(words[-1], help=help_text, description=help_text)
        leaf.set_defaults(_module=module)
        # Only the chosen command's module is imported (to add its arguments).
        if wanted[: len(words)] == words:
            try:
                mod = importlib.import_module(module)
            except ModuleNotFoundError as exc:
                leaf.set_defaults(_missing=str(exc))
            else:
                mod.add_arguments(leaf)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from services.runtime.parent import die_with_parent

    die_with_parent()  # a router, monitor or recorder pomona up started ends with it
    from services.runtime.graph import PipelineFileError

    try:
        parser = build_parser(argv)
    except PipelineFileError as exc:  # deploy/pipeline.toml is read when a command first needs it
        print(f"pomona: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    from services.runtime.logs import setup_logging

    setup_logging(args.log_level)
    missing = getattr(args, "_missing", None)
    if missing:
        print(f"pomona: this command is not available: {missing}", file=sys.stderr)
        return 2
    mod = importlib.import_module(args._module)
    import tomllib

    from services.runtime.config import ConfigError

    name = "pomona " + " ".join(next(w for w, mod_name, _ in COMMANDS if mod_name == args._module))
    try:
        return int(mod.run(args) or 0)
    except SystemExit as exc:
        if isinstance(exc.code, str):  # raise SystemExit("what is wrong"): one line, exit 2
            print(f"{name}: {exc.code}", file=sys.stderr)
            return 2
        raise
    except (OSError, ConfigError, PipelineFileError, tomllib.TOMLDecodeError, ValueError) as exc:
        # What a user can fix (a missing file or folder, a bad config, a value out of range): one line
        # naming it, exit 2. Anything else is a bug and keeps its traceback.
        what = f"{exc.filename}: {exc.strerror}" if isinstance(exc, OSError) and exc.filename else str(exc)
        print(f"{name}: {what.splitlines()[0] if what else type(exc).__name__}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
