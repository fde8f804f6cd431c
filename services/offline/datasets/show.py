"""Draw masks, boxes, true sphere outlines and grasp arrows of a synthetic frame into a PNG.

FRAME is a data set directory (with --index), a frame file inside one (e.g. DIR/color/000003.png),
or seed:N to render frame N of the default scene on the fly. The depth colour map is drawn beside
the overlay unless --no-depth. FRAME may also be a clouds_<condition>.npz set (or clouds:SEED to
make all five conditions on the fly): clouds --index .. --index + 3 are drawn, front and side views.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "frame", metavar="FRAME", help="DIR, DIR/color/NNNNNN.png, seed:N, SET.npz or clouds:SEED"
    )
    parser.add_argument("--out", required=True, type=Path, help="PNG to write")
    parser.add_argument("--index", type=int, default=0, help="frame index when FRAME is a directory")
    parser.add_argument("--no-depth", action="store_true", help="overlay only, no depth panel")
    parser.add_argument("--with-color", action="store_true", help="also the plain colour image, on the left")
    parser.add_argument(
        "--scale", type=float, default=1.0, help="resize the picture by this factor (default 1)"
    )
    parser.add_argument(
        "--dense-clutter", action="store_true", help="with seed:N, render a dense-clutter frame"
    )


def load(spec: str, index: int, dense_clutter: bool = False):
    from services.orchard_sim.io import load_frame

    if spec.startswith("seed:"):
        from services.orchard_sim import SceneConfig, render_frame

        return render_frame(SceneConfig(dense_clutter=dense_clutter), int(spec[5:]))
    p = Path(spec)
    if p.is_file():
        try:
            index = int(p.stem)
        except ValueError as exc:
            raise ValueError(f"{p}: frame file names are NNNNNN.png") from exc
        p = p.parent.parent
    if not p.is_dir():
        raise FileNotFoundError(f"{spec}: not a data set directory, frame file or seed:N")
    return load_frame(p, index)


def _clouds_picture(spec: str, index: int):
    from services.orchard_sim.clouds import CONDITIONS, make_fruit_clouds
    from services.orchard_sim.draw import clouds_grid
    from services.orchard_sim.io import load_clouds

    if spec.startswith("clouds:"):
        seed = int(spec[7:])
        sets = {c: make_fruit_clouds(index + 3, c, seed) for c in CONDITIONS}
    else:
        p = Path(spec)
        if not p.exists():
            raise FileNotFoundError(f"{p} does not exist")
        sets = {p.stem: load_clouds(p)}
    sets = {k: {f: (v[index:] if hasattr(v, "shape") else v) for f, v in d.items()} for k, d in sets.items()}
    return clouds_grid(sets), sum(len(d["counts"]) for d in sets.values())


def run(args: argparse.Namespace) -> int:
    import cv2

    from services.orchard_sim.draw import frame_panel

    try:
        if args.frame.startswith("clouds:") or args.frame.endswith(".npz"):
            img, n = _clouds_picture(args.frame, args.index)
            what = f"{n} clouds"
        else:
            frame = load(args.frame, args.index, args.dense_clutter)
            img = frame_panel(frame, with_depth=not args.no_depth, with_color=args.with_color)
            what = f"{len(frame.apples)} apples"
    except (FileNotFoundError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    if args.scale != 1.0:
        if args.scale <= 0:
            log.error("--scale must be positive")
            return 2
        img = cv2.resize(img, None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_AREA)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        log.error("could not write %s", args.out)
        return 1
    print(f"wrote {args.out} ({what})")
    return 0
