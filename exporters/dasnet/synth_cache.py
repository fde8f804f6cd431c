"""Pre-render a pool of synthetic orchard frames (true instance masks) for Dasnet training, once, to a cache
folder outside the repository (default /tmp/pomona_synth_cache). Rendering in the training loop would cost
more than the network step.

``python -m exporters.dasnet.synth_cache --frames 600`` writes frame_<seed>.npz with color (H, W, 3) uint8
RGB, instance_ids (H, W) int32 (0 none, i+1 = apple i) and boxes (A, 4) float32 xyxy px (the apple's box as
orchard_sim gives it; training recomputes boxes from the visible pixels).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=600, help="number of frames (seeds first_seed..)")
    p.add_argument("--first-seed", type=int, default=0, help="seeds used for training start here")
    p.add_argument("--out", type=Path, default=Path("/tmp/pomona_synth_cache"), help="cache folder")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    args = p.parse_args(argv)
    from tqdm import tqdm

    from services.orchard_sim import CameraConfig, SceneConfig, render_frame

    args.out.mkdir(parents=True, exist_ok=True)
    f_px = 615.0 * args.width / 640  # D435-like colour intrinsics
    cam = CameraConfig(
        width=args.width,
        height=args.height,
        fx=f_px,
        fy=f_px,
        cx=(args.width - 1) / 2,
        cy=(args.height - 1) / 2,
    )
    for seed in tqdm(range(args.first_seed, args.first_seed + args.frames), desc="render", unit="frame"):
        path = args.out / f"frame_{seed:06d}.npz"
        if path.exists():
            continue
        f = render_frame(SceneConfig(camera=cam), seed)
        boxes = np.asarray([a.box_xyxy for a in f.apples], np.float32).reshape(-1, 4)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, color=f.color, instance_ids=f.instance_ids.astype(np.int32), boxes=boxes)
        tmp.replace(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
