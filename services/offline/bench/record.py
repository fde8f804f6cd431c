"""Recording speed: how fast ``pomona record`` stores 640x480 frames (zstd MCAP) and reads them back.

The live pipeline sends 5 frames/s; the recorder's writer must stay well above that. Frames are real
synthetic renders (noise would not compress like a camera image). Example:
  python -m services.cli bench record --frames 50 --json bench_record.json
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=50, help="frames to write and read back (default 50)")
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed repeats, the median is reported (default 3)"
    )
    parser.add_argument("--json", type=Path, default=None, help="write the results here")


def run(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from proto import codec
    from proto.v1 import keys
    from services.camera_ingest.config import SyntheticSourceConfig
    from services.camera_ingest.service import build_frame
    from services.camera_ingest.sources import SyntheticSource
    from services.recorder.mcap_io import PomonaWriter, read_messages

    src = SyntheticSource(SyntheticSourceConfig())
    payloads = [
        codec.encode(build_frame(src.read(), "harvester1", "cam0", i, "bench", None))
        for i in tqdm(range(args.frames), desc="rendering", unit="frame")
    ]
    key = keys.FRAME.key("harvester1", "cam0")
    write_s, read_s, file_bytes = [], [], 0
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            w = PomonaWriter(path)
            for i, p in enumerate(payloads):
                now = time.time_ns()
                w.add(key, p, now, now, i)
            w.finish()
            write_s.append(time.perf_counter() - t0)
            file_bytes = path.stat().st_size
            t0 = time.perf_counter()
            n = sum(1 for _ in read_messages(path))
            read_s.append(time.perf_counter() - t0)
            assert n == len(payloads)
    raw_mb = sum(len(p) for p in payloads) / 1e6
    res = {
        "frames": len(payloads),
        "frame_mb": raw_mb / len(payloads),
        "file_mb_per_frame": file_bytes / 1e6 / len(payloads),
        "write_frames_per_s": len(payloads) / float(np.median(write_s)),
        "read_frames_per_s": len(payloads) / float(np.median(read_s)),
        "load_average": os.getloadavg(),
    }
    print(f"{'frames':<28}{res['frames']}")
    print(f"{'message size (MB)':<28}{res['frame_mb']:.2f}")
    print(f"{'in the file, zstd (MB)':<28}{res['file_mb_per_frame']:.2f}")
    print(f"{'write (frames/s, median)':<28}{res['write_frames_per_s']:.1f}")
    print(f"{'read back (frames/s)':<28}{res['read_frames_per_s']:.1f}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0
