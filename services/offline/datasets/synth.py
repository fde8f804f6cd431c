"""Generate a synthetic RGB-D orchard data set (frames with truth, optional point-cloud sets).

Example: pomona dataset synth --out /tmp/synth --frames 100 --seed 0 --condition all --clouds 500
Writes the format of docs/synthetic-data.md; frame i uses the seed (seed, i), so any frame can be
regenerated alone and sets with different seeds do not overlap.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, help="output directory (created)")
    parser.add_argument(
        "--frames", type=int, default=100, help="number of RGB-D frames (default 100; 0 = none)"
    )
    parser.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    parser.add_argument("--dense-clutter", action="store_true", help="pack apples in touching clusters")
    parser.add_argument(
        "--apples",
        type=int,
        nargs=2,
        metavar=("MIN", "MAX"),
        default=(0, 12),
        help="apples per frame (default 0 12)",
    )
    parser.add_argument("--width", type=int, default=640, help="image width, px (default 640)")
    parser.add_argument("--height", type=int, default=480, help="image height, px (default 480)")
    parser.add_argument("--fx", type=float, default=615.0, help="focal length x, px (default 615)")
    parser.add_argument("--fy", type=float, default=615.0, help="focal length y, px (default 615)")
    parser.add_argument("--cx", type=float, default=None, help="principal point x, px (default width/2)")
    parser.add_argument("--cy", type=float, default=None, help="principal point y, px (default height/2)")
    parser.add_argument(
        "--ideal-depth", action="store_true", help="no sensor model (exact depth, only 1 mm quantisation)"
    )
    parser.add_argument("--save-true-depth", action="store_true", help="also write exact float depth (.npz)")
    parser.add_argument(
        "--condition",
        nargs="*",
        default=[],
        help="point-cloud sets to write: normal noise outlier clutter combined, or all",
    )
    parser.add_argument("--clouds", type=int, default=1000, help="clouds per condition (default 1000)")
    parser.add_argument(
        "--noise-sigma-m",
        type=float,
        default=0.002,
        help="Gaussian sigma of the noise/combined conditions, metres (default 0.002)",
    )
    parser.add_argument("--max-points", type=int, default=None, help="cap on points per cloud (default none)")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.orchard_sim import (
        CONDITIONS,
        CameraConfig,
        CloudSetConfig,
        DepthModelConfig,
        SceneConfig,
        make_fruit_clouds,
    )
    from services.orchard_sim.io import coco_entries, save_clouds, save_frame, write_coco, write_dataset_json
    from services.orchard_sim.render import render_frame

    conds = list(CONDITIONS) if "all" in args.condition else list(args.condition)
    bad = [c for c in conds if c not in CONDITIONS]
    if bad:
        log.error("--condition: unknown %s; choose from %s or all", bad, ", ".join(CONDITIONS))
        return 2
    if args.frames < 0 or args.clouds < 0:
        log.error("--frames and --clouds must be >= 0")
        return 2
    cam = CameraConfig(
        width=args.width,
        height=args.height,
        fx=args.fx,
        fy=args.fy,
        cx=args.width / 2 if args.cx is None else args.cx,
        cy=args.height / 2 if args.cy is None else args.cy,
    )
    depth = DepthModelConfig.off() if args.ideal_depth else DepthModelConfig()
    cfg = SceneConfig(camera=cam, depth=depth, n_apples=tuple(args.apples), dense_clutter=args.dense_clutter)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    n_apples = 0
    for i in tqdm(range(args.frames), desc="frames", unit="frame"):
        seed = args.seed * 1_000_003 + i
        frame = render_frame(cfg, seed)
        save_frame(out, i, frame, save_true_depth=args.save_true_depth)
        img, a = coco_entries(i, frame, len(anns) + 1)
        images.append(img)
        anns.extend(a)
        n_apples += len(frame.apples)
    if args.frames:
        write_coco(out, images, anns)
    ccfg = CloudSetConfig(
        camera=cam, depth=depth, noise_sigma_m=args.noise_sigma_m, max_points=args.max_points
    )
    for cond in conds:
        log.info("clouds %s: %d samples", cond, args.clouds)
        clouds = make_fruit_clouds(args.clouds, cond, args.seed, ccfg, progress=True)
        save_clouds(
            out / f"clouds_{cond}.npz", clouds, {"condition": cond, "seed": args.seed, "config": repr(ccfg)}
        )
    write_dataset_json(
        out,
        {
            "camera": cam.as_dict(),
            "frames": args.frames,
            "seed": args.seed,
            "frame_seed": "seed * 1000003 + index",
            "apples": n_apples,
            "visible_instances": len(anns),
            "scene_config": repr(cfg),
            "cloud_sets": {c: f"clouds_{c}.npz" for c in conds},
            "clouds_per_condition": args.clouds if conds else 0,
        },
    )
    print(
        json.dumps(
            {"out": str(out), "frames": args.frames, "visible_instances": len(anns), "cloud_sets": conds}
        )
    )
    return 0
