"""Dasnet latency on onnxruntime CPU (2 threads by default): p50/p99 of ``DasnetModel.detect`` on a 640x480
frame (letterbox + graph + threshold/NMS/mask paste) and of the graph alone, fp32 and int8.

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
        "--paper-sizes",
        default="416,320",
        help="network input sizes of the ResNet-50 configuration to time (comma separated)",
    )


def test_frame() -> np.ndarray:
    """A 640x480 RGB frame: a real orchard photo cropped when the data is there, else a seeded pattern."""
    from services.runtime.paths import data_dir

    imgs = sorted((data_dir() / "applebbch81" / "images").glob("*.jpg"))
    if imgs:
        import cv2

        bgr = cv2.imread(str(imgs[len(imgs) // 2]))
        return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)[80:560, :640])
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)


def time_model(path: Path, frame: np.ndarray, threads: int, runs: int, warmup: int) -> dict[str, object]:
    from services.recognition.model import DasnetModel, letterbox

    model = DasnetModel.load(path, intra_op_threads=threads)
    img, _ = letterbox(frame, model.input_size)
    feed = {model._input_name: img[None]}
    for _ in range(warmup):
        model.detect(frame)
    det, graph = [], []
    n = 0
    for _ in range(runs):
        t = time.perf_counter()
        res = model.detect(frame)
        det.append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()
        model.session.run(None, feed)
        graph.append((time.perf_counter() - t) * 1e3)
        n = len(res)
    return {
        "model": str(path),
        "variant": model.metadata.get("variant"),
        "input_size": model.input_size,
        "int8": "quantisation" in model.metadata,
        "size_mb": round(path.stat().st_size / 1e6, 2),
        "detect_p50_ms": float(np.percentile(det, 50)),
        "detect_p99_ms": float(np.percentile(det, 99)),
        "graph_p50_ms": float(np.percentile(graph, 50)),
        "graph_p99_ms": float(np.percentile(graph, 99)),
        "detections": n,
        "runs": runs,
        "threads": threads,
        "frame": "640x480",
    }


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
    sizes = [int(v) for v in str(args.paper_sizes).split(",") if v.strip()]
    paths += paper_models(args.paper_dir, sizes)
    frame = test_frame()
    rows = [time_model(p, frame, args.threads, args.runs, args.warmup) for p in tqdm(paths, desc="bench")]
    targets = {"shipped_fp32_p50_ms": 60.0, "r50_int8_p50_ms": 120.0}
    print(f"\nDasnet onnxruntime CPU, {args.threads} threads, 640x480 frame, {args.runs} runs")
    print(f"{'model':<34}{'input':>6}{'MB':>7}{'detect p50':>12}{'p99':>8}{'graph p50':>11}{'p99':>8}")
    for r in rows:
        name = Path(r["model"]).name
        print(
            f"{name:<34}{r['input_size']:>6}{r['size_mb']:>7.1f}{r['detect_p50_ms']:>12.1f}"
            f"{r['detect_p99_ms']:>8.1f}{r['graph_p50_ms']:>11.1f}{r['graph_p99_ms']:>8.1f}"
        )
    print(
        f"targets: shipped <= {targets['shipped_fp32_p50_ms']:.0f} ms p50, ResNet-50 int8 <= "
        f"{targets['r50_int8_p50_ms']:.0f} ms p50 (detect)"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows, "targets": targets}, indent=2))
    print(f"wrote {args.out}")
    return 0
