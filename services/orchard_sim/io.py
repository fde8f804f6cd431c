"""On-disk format of a synthetic data set (docs/synthetic-data.md) and its loader.

DIR/
  dataset.json              format name/version, camera intrinsics, depth_scale_m, seeds, configs
  color/NNNNNN.png          RGB uint8 (stored as a normal 8-bit colour PNG)
  depth/NNNNNN.png          uint16 depth in millimetres, 0 = no reading (sensor model applied)
  instances/NNNNNN.png      uint16 instance ids: 0 = not an apple, i + 1 = apples[i] of that frame
  annotations/NNNNNN.json   per-frame truth: camera, seed, apples (AppleTruth fields, metres/radians)
  depth_true/NNNNNN.npz     optional (--save-true-depth): exact float32 depth in metres, 0 = none
  instances_coco.json       COCO instances (category "apple"; uncompressed RLE masks; bbox x, y, w, h)
  clouds_<condition>.npz    optional point-cloud sets (make_fruit_clouds arrays)
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from services.runtime.config import from_dict

from .config import CameraConfig
from .render import AppleTruth, SynthFrame

FORMAT_NAME = "pomona-synth"
FORMAT_VERSION = 1


def frame_name(index: int) -> str:
    return f"{index:06d}"


def apple_to_json(a: AppleTruth) -> dict:
    d = asdict(a)
    for k, v in d.items():
        if isinstance(v, np.ndarray):
            d[k] = [float(x) for x in v]
        elif isinstance(v, np.floating | float):
            d[k] = float(v)
        elif isinstance(v, np.integer):
            d[k] = int(v)
        elif isinstance(v, np.bool_):
            d[k] = bool(v)
    if not np.isfinite(d["disc_area_px"]):
        d["disc_area_px"] = None
    return d


def apple_from_json(d: dict, where: str) -> AppleTruth:
    try:
        return AppleTruth(
            centre_m=np.asarray(d["centre_m"], np.float64),
            radius_m=float(d["radius_m"]),
            visible_fraction=float(d["visible_fraction"]),
            box_xyxy=np.asarray(d["box_xyxy"], np.float64),
            visible_centre_m=np.asarray(d["visible_centre_m"], np.float64),
            theta_rad=float(d["theta_rad"]),
            phi_rad=float(d["phi_rad"]),
            variety=str(d["variety"]),
            n_visible_px=int(d["n_visible_px"]),
            angles_clipped=bool(d.get("angles_clipped", False)),
            disc_area_px=float("inf") if d.get("disc_area_px") is None else float(d["disc_area_px"]),
        )
    except KeyError as exc:
        raise ValueError(f"{where}: apple entry lacks field {exc}") from exc


def _rle(mask: np.ndarray) -> dict:
    """COCO uncompressed RLE (column-major run lengths, starting with a run of zeros)."""
    flat = mask.T.ravel().astype(np.uint8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0] == 1:
        runs = [0, *runs]
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": runs}


def rle_decode(rle: dict) -> np.ndarray:
    """(H, W) bool mask of a COCO uncompressed RLE."""
    h, w = rle["size"]
    vals = np.zeros(h * w, np.uint8)
    pos, val = 0, 0
    for run in rle["counts"]:
        vals[pos : pos + run] = val
        pos += run
        val ^= 1
    return vals.reshape(w, h).T.astype(bool)


def save_frame(out_dir: Path, index: int, frame: SynthFrame, save_true_depth: bool = False) -> None:
    import cv2

    out_dir = Path(out_dir)
    name = frame_name(index)
    for sub in ("color", "depth", "instances", "annotations"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_dir / "color" / f"{name}.png"), cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {out_dir / 'color' / name}.png")
    cv2.imwrite(str(out_dir / "depth" / f"{name}.png"), frame.depth_mm)
    cv2.imwrite(str(out_dir / "instances" / f"{name}.png"), frame.instance_ids.astype(np.uint16))
    ann = {
        "index": index,
        "seed": frame.seed,
        "camera": frame.camera.as_dict(),
        "depth_scale_m": frame.depth_scale_m,
        "apples": [apple_to_json(a) for a in frame.apples],
        "meta": frame.meta,
    }
    (out_dir / "annotations" / f"{name}.json").write_text(json.dumps(ann, indent=1))
    if save_true_depth and frame.depth_true_m is not None:
        (out_dir / "depth_true").mkdir(exist_ok=True)
        np.savez_compressed(out_dir / "depth_true" / f"{name}.npz", depth_true_m=frame.depth_true_m)


def coco_entries(index: int, frame: SynthFrame, ann_id0: int) -> tuple[dict, list[dict]]:
    """COCO image entry and annotation entries (visible apples only) of one frame."""
    name = frame_name(index)
    image = {
        "id": index,
        "file_name": f"color/{name}.png",
        "depth_file_name": f"depth/{name}.png",
        "width": frame.camera.width,
        "height": frame.camera.height,
    }
    anns = []
    for i, a in enumerate(frame.apples):
        if a.n_visible_px == 0:
            continue
        x0, y0, x1, y1 = (float(v) for v in a.box_xyxy)
        anns.append(
            {
                "id": ann_id0 + len(anns),
                "image_id": index,
                "category_id": 1,
                "iscrowd": 0,
                "area": int(a.n_visible_px),
                "bbox": [x0, y0, x1 - x0, y1 - y0],
                "segmentation": _rle(frame.instance_ids == i + 1),
                "instance_id": i + 1,
                "centre_m": [float(v) for v in a.centre_m],
                "radius_m": float(a.radius_m),
                "visible_fraction": float(a.visible_fraction),
                "visible_centre_m": [float(v) for v in a.visible_centre_m],
                "theta_rad": float(a.theta_rad),
                "phi_rad": float(a.phi_rad),
                "variety": a.variety,
            }
        )
    return image, anns


def write_dataset_json(out_dir: Path, meta: dict) -> None:
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "depth_scale_m": 0.001, **meta}
    (Path(out_dir) / "dataset.json").write_text(json.dumps(meta, indent=1, default=str))


def write_coco(out_dir: Path, images: list[dict], annotations: list[dict]) -> None:
    coco = {
        "info": {"description": "Pomona synthetic orchard", "format": FORMAT_NAME, "version": FORMAT_VERSION},
        "categories": [{"id": 1, "name": "apple", "supercategory": "fruit"}],
        "images": images,
        "annotations": annotations,
    }
    (Path(out_dir) / "instances_coco.json").write_text(json.dumps(coco))


def dataset_size(root: Path) -> int:
    """Number of frames in a data set directory (from its color/ folder)."""
    return len(sorted((Path(root) / "color").glob("*.png")))


def load_frame(root: str | Path, index: int) -> SynthFrame:
    """Read frame ``index`` of a data set written by ``pomona dataset synth`` back into a SynthFrame."""
    import cv2

    root = Path(root)
    name = frame_name(index)
    paths = {k: root / k / f"{name}.png" for k in ("color", "depth", "instances")}
    ann_path = root / "annotations" / f"{name}.json"
    for p in [*paths.values(), ann_path]:
        if not p.exists():
            raise FileNotFoundError(f"load_frame: {p} does not exist (frame {index} of {root})")
    bgr = cv2.imread(str(paths["color"]), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(paths["depth"]), cv2.IMREAD_UNCHANGED)
    inst = cv2.imread(str(paths["instances"]), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.dtype != np.uint16:
        raise ValueError(f"load_frame: {paths['depth']} is not a 16-bit depth PNG")
    if inst is None or inst.dtype != np.uint16:
        raise ValueError(f"load_frame: {paths['instances']} is not a 16-bit instance PNG")
    ann = json.loads(ann_path.read_text())
    try:
        cam = from_dict(CameraConfig, ann["camera"], f"{ann_path}: camera")
    except KeyError:
        raise ValueError(f"load_frame: {ann_path} has no 'camera'") from None
    apples = [apple_from_json(a, str(ann_path)) for a in ann.get("apples", [])]
    true_path = root / "depth_true" / f"{name}.npz"
    depth_true = np.load(true_path)["depth_true_m"] if true_path.exists() else None
    return SynthFrame(
        color=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
        depth_mm=depth,
        instance_ids=inst.astype(np.int32),
        apples=apples,
        camera=cam,
        depth_true_m=depth_true,
        seed=ann.get("seed"),
        meta=ann.get("meta", {}),
    )


def save_clouds(path: Path, clouds: dict, meta: dict) -> None:
    np.savez_compressed(path, **clouds, meta=np.array(json.dumps(meta, default=str)))


def load_clouds(path: str | Path) -> dict:
    """A clouds_<condition>.npz back as the dict make_fruit_clouds returns (plus "meta": dict)."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files if k != "meta"}
        if "meta" in z.files:
            out["meta"] = json.loads(str(z["meta"]))
    return out
