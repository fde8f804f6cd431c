"""Dasnet latency on onnxruntime CPU (2 threads by default): p50/p99 of ``DasnetModel.detect`` (resize to
the model's frame scale + graph, whole or in tiles + threshold/NMS/mask paste) on 640x480, 1280x720 and
1920x1080 frames, and of the graph alone where the frame is one window, fp32 and int8.

Frames: real orchard photos (a 640x480 cut of one; larger frames composed of whole 640x640 crops, as
``pomona eval recognition --canvas`` does) when ``services.runtime.paths.data_dir()`` has them, else
synthetic orchard frames rendered at each size (said in the output).

Models: the shipped ``models/dasnet.onnx`` (+ ``dasnet_int8.onnx`` when present), and, when they are in
``--paper-dir``, the paper's ResNet-50 configuration with random weights (timing only). This command runs
on the box without torch; the ResNet-50 files are made on a training machine by the torch side::

    pomona export dasnet --random-config r50_paper --input-size 416 \
        --out DIR/dasnet_r50_paper_416.onnx --int8 DIR/dasnet_r50_paper_416_int8.onnx --no-val

Writes a JSON with one row per model.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="write the results JSON here")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--runs", type=int, default=50, help="timed runs per model")
    parser.add_argument("--warmup", type=int, default=5, help="untimed runs first")
    parser.add_argument(
        "--model",
        type=Path,
        action="append",
        default=None,
        help="time this ONNX file (repeatable; default: the shipped models)",
    )
    parser.add_argument(
        "--paper-dir",
        type=Path,
        default=Path("/tmp/pomona_bench_dasnet"),
        help="folder with dasnet_r50_paper_<size>[_int8].onnx (see the module doc); rows for absent files are skipped",
    )
    parser.add_argument(
        "--frames",
        default=",".join(f"{w}x{h}" for w, h in FRAME_SIZES),
        help="frame sizes WIDTHxHEIGHT, comma separated",
    )
    parser.add_argument(
        "--inference", choices=("auto", "native", "tiles"), default="auto", help="how frames are run"
    )
    parser.add_argument(
        "--scale",
        default="fixed",
        help="inference scale policies to time, comma separated: fixed, depth, multi (the recognition "
        "service's scale.policy); 'depth' gets a flat canopy at --canopy-m with D435-like intrinsics",
    )
    parser.add_argument(
        "--canopy-m",
        type=float,
        default=0.6,
        help="canopy depth (m) of the depth given to --scale depth (default 0.6, the arm's working distance)",
    )
    parser.add_argument(
        "--depth-source",
        choices=DEPTH_SOURCES,
        default="flat",
        help="what --scale depth sees: flat (a constant canopy at --canopy-m under the photo frames), orchard "
        "(rendered orchard_sim frames at --canopy-m with their own depth: the median lies behind the apples, "
        "as on a real canopy), kinect (the shared Azure Kinect RGB-D frame, resized to each frame size)",
    )
    parser.add_argument(
        "--batch",
        type=int,
        default=1,
        help="also time N frames per session call (DasnetModel.detect_batch, the recognition service's "
        "max_batch) against N single calls, ms per frame, interleaved; --scale fixed rows only",
    )
    parser.add_argument(
        "--paper-sizes",
        default="416,320",
        help="network input sizes of the ResNet-50 configuration to time (comma separated)",
    )


FRAME_SIZES = ((640, 480), (1280, 720), (1920, 1080))
DEPTH_SOURCES = ("flat", "orchard", "kinect")
ORCHARD_SEED = 100010
KINECT_FX_1080P = 913.0  # the nominal Azure Kinect 1080p colour camera (kinect_check's assumption)
# int8 detect p50 targets per frame size (issue #10)
TARGETS_P50_MS = {"640x480": 40.0, "1280x720": 90.0, "1920x1080": 180.0}


def test_frames(sizes=FRAME_SIZES) -> tuple[dict[str, np.ndarray], str]:
    """{'WxH': (H, W, 3) uint8 RGB frame}, and where they come from."""
    from services.runtime.paths import data_dir

    root = data_dir() / "applebbch81" / "images"
    imgs = sorted(root.glob("*.jpg")) if root.is_dir() else []
    frames: dict[str, np.ndarray] = {}
    if imgs:
        import cv2

        from services.offline.recognition.data import compose_canvases

        def rgb(k):
            return np.ascontiguousarray(cv2.cvtColor(cv2.imread(str(imgs[k])), cv2.COLOR_BGR2RGB))

        mid = len(imgs) // 2
        crops = [(rgb(mid + k), np.zeros((0, 4), np.float32)) for k in range(3)]
        for W, H in sizes:
            if crops[0][0].shape[0] > H:  # 640x480: a cut of one photo
                frames[f"{W}x{H}"] = np.ascontiguousarray(crops[0][0][80 : 80 + H, :W])
            else:
                frames[f"{W}x{H}"] = compose_canvases(crops, W, H)[0][0]
        return frames, f"real photos from {root} (larger frames composed of 640x640 crops)"
    from services.orchard_sim import CameraConfig, SceneConfig, render_frame

    for W, H in sizes:
        f_px = 615.0 * W / 640
        cam = CameraConfig(width=W, height=H, fx=f_px, fy=f_px, cx=(W - 1) / 2, cy=(H - 1) / 2)
        frames[f"{W}x{H}"] = render_frame(SceneConfig(camera=cam), 100010).color
    return frames, f"synthetic orchard_sim frames (no real photos under {root})"


def rgbd_frames(source: str, sizes, canopy_m: float) -> tuple[dict[str, tuple], str]:
    """{'WxH': (RGB (H, W, 3) uint8, depth (H, W) uint16 mm, fx px)} with a depth of its own, and where
    they come from: rendered orchard frames whose canopy centre lies at ``canopy_m``, or the Kinect frame."""
    if source == "orchard":
        from services.orchard_sim import CameraConfig, SceneConfig, render_frame

        out = {}
        for W, H in sizes:
            f_px = 615.0 * W / 640
            cam = CameraConfig(width=W, height=H, fx=f_px, fy=f_px, cx=(W - 1) / 2, cy=(H - 1) / 2)
            scene = SceneConfig(camera=cam, canopy_distance_m=(canopy_m - 0.1, canopy_m + 0.1))
            f = render_frame(scene, ORCHARD_SEED)
            out[f"{W}x{H}"] = (f.color, f.depth_mm, f_px)
        return (
            out,
            f"orchard_sim frames (seed {ORCHARD_SEED}, apples at {canopy_m:.2f} +- 0.1 m) with their depth",
        )
    import cv2

    from services.runtime.paths import data_dir

    folder = data_dir() / "rgbd" / "kinect-spheres"
    bgr = cv2.imread(str(folder / "frame0_color.png"), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(folder / "frame0_depth.png"), cv2.IMREAD_UNCHANGED)
    if bgr is None or depth is None:
        raise SystemExit(f"--depth-source kinect: {folder}/frame0_color.png / frame0_depth.png not found")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    out = {}
    for W, H in sizes:
        k = W / rgb.shape[1]
        out[f"{W}x{H}"] = (
            np.ascontiguousarray(cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)),
            cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST),
            KINECT_FX_1080P * k,
        )
    return out, f"the Azure Kinect RGB-D frame {folder}/frame0 resized (fx {KINECT_FX_1080P:g} px at 1080p)"


def cpu_flags() -> dict[str, bool]:
    """The CPU features int8 speed depends on (``lscpu`` flags): avx2, avx512_vnni, amx."""
    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    flags = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            break
    return {
        "avx2": "avx2" in flags,
        "avx512_vnni": "avx512_vnni" in flags or "avx_vnni" in flags,
        "amx": any(f.startswith("amx") for f in flags),
    }


def time_model(
    path: Path,
    frame: np.ndarray,
    threads: int,
    runs: int,
    warmup: int,
    inference: str = "auto",
    policy: str = "fixed",
    canopy_m: float = 0.6,
    depth_fx: tuple[np.ndarray, float] | None = None,
    batch: int = 1,
) -> dict[str, object]:
    from services.offline.recognition.data import FX_BY_WIDTH_PX
    from services.recognition.config import ScalePolicy
    from services.recognition.model import DasnetModel
    from services.recognition.postprocess import resize_to_scale

    model = DasnetModel.load(path, intra_op_threads=threads, inference=inference)
    H, W = frame.shape[:2]
    pol = ScalePolicy(policy=policy)
    if depth_fx is None:
        fx = FX_BY_WIDTH_PX.get(W, 615.0 * W / 640)
        depth = np.full((H, W), round(canopy_m * 1000), np.uint16)
    else:
        depth, fx = depth_fx
    if policy == "fixed":

        def detect():
            return model.detect(frame)

        scales = [model.frame_scale]
    else:

        def detect():
            return model.detect_scaled(frame, pol, depth, 0.001, fx)[0]

        scales = list(model.detect_scaled(frame, pol, depth, 0.001, fx)[1].scales)
    windows = model.plan(frame.shape[:2], scales[0])
    feed = None
    if len(windows) == 1 and policy == "fixed":
        img, _ = resize_to_scale(frame, model.frame_scale)
        if model.mode == "tiles":
            S = model.input_size
            pad = np.full((S, S, 3), 114, np.uint8)
            pad[: min(S, img.shape[0]), : min(S, img.shape[1])] = img[:S, :S]
            img = pad
        feed = {model._input_name: img[None]}
    for _ in range(warmup):
        detect()
    det, graph = [], []
    n = 0
    for _ in range(runs):
        t = time.perf_counter()
        res = detect()
        det.append((time.perf_counter() - t) * 1e3)
        if feed is not None:
            t = time.perf_counter()
            model.session.run(None, feed)
            graph.append((time.perf_counter() - t) * 1e3)
        n = len(res)
    batched = time_batch(model, frame, batch, runs, warmup) if batch > 1 and policy == "fixed" else {}
    return {
        **batched,
        "model": str(path),
        "scale_policy": policy,
        "scales": [round(float(v), 4) for v in scales],
        "canopy_m": canopy_m if policy == "depth" and depth_fx is None else None,
        "depth_median_m": round(float(np.median(depth[depth > 0])) / 1000, 3) if (depth > 0).any() else None,
        "variant": model.metadata.get("variant"),
        "input_size": model.input_size,
        "frame_scale": model.frame_scale,
        "mode": model.mode,
        "windows": len(windows),
        "int8": "quantisation" in model.metadata,
        "size_mb": round(path.stat().st_size / 1e6, 2),
        "detect_p50_ms": float(np.percentile(det, 50)),
        "detect_p99_ms": float(np.percentile(det, 99)),
        "graph_p50_ms": float(np.percentile(graph, 50)) if graph else None,
        "graph_p99_ms": float(np.percentile(graph, 99)) if graph else None,
        "detections": n,
        "runs": runs,
        "threads": threads,
        "frame": f"{W}x{H}",
    }


def time_batch(model, frame: np.ndarray, batch: int, runs: int, warmup: int) -> dict[str, object]:
    """ms per frame of ``batch`` frames in one ``detect_batch`` call against ``batch`` ``detect`` calls,
    the two interleaved run by run (the load of a shared box falls on both alike). The frames are the
    frame and its mirror images (distinct pixels, the same size: one call)."""
    frames = [frame if k % 2 == 0 else np.ascontiguousarray(frame[:, ::-1]) for k in range(batch)]
    for _ in range(warmup):
        model.detect_batch(frames)
    one, many = [], []
    for _ in range(runs):
        t = time.perf_counter()
        for f in frames:
            model.detect(f)
        one.append((time.perf_counter() - t) * 1e3 / batch)
        t = time.perf_counter()
        model.detect_batch(frames)
        many.append((time.perf_counter() - t) * 1e3 / batch)
    return {
        "batch": batch,
        "batched_model": model.batched,
        "singles_per_frame_p50_ms": float(np.percentile(one, 50)),
        "singles_per_frame_p99_ms": float(np.percentile(one, 99)),
        "batched_per_frame_p50_ms": float(np.percentile(many, 50)),
        "batched_per_frame_p99_ms": float(np.percentile(many, 99)),
    }


def parse_frames(text: str) -> list[tuple[int, int]]:
    from services.offline.recognition.data import parse_sizes

    return parse_sizes(text, "--frames")


def paper_models(paper_dir: Path, sizes: list[int]) -> list[Path]:
    """The ResNet-50 random-weight files present in ``paper_dir`` (fp32 and int8 per input size)."""
    names = [f"dasnet_r50_paper_{size}{suffix}.onnx" for size in sizes for suffix in ("", "_int8")]
    found = [paper_dir / n for n in names if (paper_dir / n).is_file()]
    if len(found) < len(names):
        print(
            f"ResNet-50 rows: {len(found)} of {len(names)} files found in {paper_dir} "
            "(export them with the torch side, see `pomona bench recognition --help`)"
        )
    return found


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.runtime.paths import models_dir

    paths = list(args.model or [])
    if not paths:
        paths = [p for p in (models_dir() / "dasnet.onnx", models_dir() / "dasnet_int8.onnx") if p.exists()]
    paper_sizes = [int(v) for v in str(args.paper_sizes).split(",") if v.strip()]
    paper = paper_models(args.paper_dir, paper_sizes)  # timed at 640x480 only
    paths += paper
    load_before = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else []
    sizes = parse_frames(args.frames)
    depth_of: dict[str, tuple[np.ndarray, float]] = {}
    if args.depth_source == "flat":
        frames, source = test_frames(sizes)
    else:
        rgbd, source = rgbd_frames(args.depth_source, sizes, args.canopy_m)
        frames = {k: v[0] for k, v in rgbd.items()}
        depth_of = {k: (v[1], v[2]) for k, v in rgbd.items()}
    policies = [v.strip() for v in str(args.scale).split(",") if v.strip()]
    jobs = [
        (p, key, pol)
        for p in paths
        for pol in policies
        for key in frames
        if not (p in paper and (key != "640x480" or pol != "fixed"))
    ]
    rows = [
        time_model(
            p,
            frames[key],
            args.threads,
            args.runs,
            args.warmup,
            args.inference,
            pol,
            args.canopy_m,
            depth_of.get(key),
            args.batch,
        )
        for p, key, pol in tqdm(jobs, desc="bench", unit="row")
    ]
    flags = cpu_flags()
    load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else []
    print(f"\nDasnet onnxruntime CPU, {args.threads} threads, {args.runs} runs; frames: {source}")
    print(f"load average before: {' '.join(load_before)}, after: {' '.join(load)}")
    print("CPU flags: " + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in flags.items()))
    print(
        f"{'model':<30}{'frame':>11}{'scale':>14}{'mode':>8}{'win':>5}{'MB':>6}{'detect p50':>12}{'p99':>8}"
        f"{'graph p50':>11}{'target':>11}"
    )
    names = [Path(r["model"]).name for r in rows]
    for r in rows:
        name = Path(r["model"]).name
        if names.count(name) > 1 and len({x["model"] for x in rows if Path(x["model"]).name == name}) > 1:
            name = f"{Path(r['model']).parent.name}/{name}"[-30:]
        target = TARGETS_P50_MS.get(r["frame"]) if r["int8"] else None
        g = f"{r['graph_p50_ms']:.1f}" if r["graph_p50_ms"] is not None else "-"
        t = "-" if target is None else (f"{target:.0f} " + ("ok" if r["detect_p50_ms"] <= target else "MISS"))
        sc = r["scale_policy"] + " " + "/".join(f"{v:.2f}" for v in r["scales"])
        print(
            f"{name:<30}{r['frame']:>11}{sc:>14}{r['mode']:>8}{r['windows']:>5}{r['size_mb']:>6.1f}"
            f"{r['detect_p50_ms']:>12.1f}{r['detect_p99_ms']:>8.1f}{g:>11}{t:>11}"
        )
    for r in rows:
        if "batch" in r:
            print(
                f"{Path(r['model']).name} {r['frame']}: {r['batch']} frames per call "
                f"{r['batched_per_frame_p50_ms']:.1f} ms/frame p50 ({r['batched_per_frame_p99_ms']:.1f} p99) vs "
                f"{r['batch']} calls {r['singles_per_frame_p50_ms']:.1f} ({r['singles_per_frame_p99_ms']:.1f})"
                + ("" if r["batched_model"] else "  (file without a batch axis: one call per frame)")
            )
    targets = {"int8_detect_p50_ms": TARGETS_P50_MS}
    print("targets: int8 detect p50 <= " + ", ".join(f"{v:.0f} ms at {k}" for k, v in TARGETS_P50_MS.items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "rows": rows,
                "targets": targets,
                "frames": source,
                "depth_source": args.depth_source,
                "loadavg": [load_before, load],
                "cpu_flags": flags,
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}")
    return 0
