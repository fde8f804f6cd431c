"""Frame sources. Each ``read()`` returns a :class:`RawFrame`, None when the source is exhausted, or
raises :class:`MissedFrameError` when this one frame did not come (a live camera's timeout or incomplete
frameset: the source goes on)."""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import numpy as np

from proto.v1 import messages as m
from services.camera_ingest.config import FolderSourceConfig, RealSenseSourceConfig, SyntheticSourceConfig
from services.camera_ingest.frames import MissedFrameError, RawFrame, Source, SourceError

log = logging.getLogger(__name__)


def rendered_frame(f, camera, stamp_ns: int, **extra) -> RawFrame:
    """A frame of the synthetic orchard (depth in mm) as a source hands it on; ``extra``: RawFrame fields."""
    c = camera
    intrinsics = m.CameraIntrinsics(fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy, width=c.width, height=c.height)
    return RawFrame(f.color, f.depth_mm, 0.001, intrinsics, stamp_ns, **extra)


def synthetic_scene(cfg: SyntheticSourceConfig):
    """The orchard_sim SceneConfig the synthetic camera renders (tests rebuild the truth with it)."""
    from services.orchard_sim import CameraConfig, SceneConfig

    scale = cfg.width / 640.0
    camera = CameraConfig(
        width=cfg.width,
        height=cfg.height,
        fx=615.0 * scale,
        fy=615.0 * scale,
        cx=cfg.width / 2,
        cy=cfg.height / 2,
    )
    if cfg.scene == "orchard":
        from services.orchard_sim import TREE_CONDITIONS, orchard_tree

        if cfg.condition not in TREE_CONDITIONS:
            raise SourceError(
                f"camera_ingest: synthetic.condition {cfg.condition!r} is not in {TREE_CONDITIONS}"
            )
        return orchard_tree(camera, cfg.condition, tuple(cfg.n_apples))
    if cfg.scene != "frame":
        raise SourceError(f"camera_ingest: synthetic.scene {cfg.scene!r} is not frame or orchard")
    return SceneConfig(camera=camera, n_apples=tuple(cfg.n_apples), dense_clutter=cfg.dense_clutter)


class SyntheticSource:
    """The synthetic orchard (services.orchard_sim); frame k is ``render_frame(scene, cfg.seed + k)``."""

    def __init__(self, cfg: SyntheticSourceConfig) -> None:
        from services.orchard_sim import warm_up

        self.scene = synthetic_scene(cfg)
        self.camera = self.scene.camera
        warm_up(self.camera)  # bake the textures now, so the first frame is not a second late
        self.seed = cfg.seed
        self.index = 0

    def read(self) -> RawFrame:
        from services.orchard_sim import render_frame

        t0 = time.perf_counter()
        f = render_frame(self.scene, self.seed + self.index)
        stamp_ns = time.time_ns()  # the image exists when rendering ends (a sensor's exposure)
        self.index += 1
        return rendered_frame(f, self.camera, stamp_ns, source_s=time.perf_counter() - t0)

    def close(self) -> None:
        pass


class TreeSource:
    """The closed-loop synthetic camera: persistent trees (one per platform station, scene seed
    ``seed + k``), rendered each frame from a jittered camera pose, with the truth of every frame.

    ``remove_picked`` (called from bus threads) takes the apple nearest a succeeded pick off the tree.
    ``clock`` gives seconds since the start (the platform's schedule); tests inject one.
    """

    def __init__(
        self, cfg: SyntheticSourceConfig, T_base_camera: np.ndarray | None = None, clock=None
    ) -> None:
        from services.orchard_sim import warm_up
        from services.orchard_sim.tree import Platform
        from services.runtime.geometry import default_T_base_camera

        self.cfg = cfg
        self.scene = synthetic_scene(cfg)
        self.camera = self.scene.camera
        warm_up(self.camera)
        self.mount = (
            np.asarray(T_base_camera, float) if T_base_camera is not None else default_T_base_camera()
        )
        self.platform = Platform(
            cfg.platform_speed_m_s, cfg.station_spacing_m, cfg.station_dwell_s, cfg.n_stations
        )
        self.trees: dict[int, object] = {}
        self.rng = np.random.default_rng(cfg.seed)
        self.version = 0  # the trees' state: a pick changes it, and the pooled views with it
        self._views: dict[tuple, tuple[np.ndarray, object, np.ndarray]] = {}  # key -> (T, frame, ids)
        self.renders = 0  # frames rendered (the rest were replayed from the view pool)
        self._lock = threading.Lock()
        t0 = time.monotonic()
        self.clock = clock or (lambda: time.monotonic() - t0)
        self.index = 0

    def _station_pose(self, k: int) -> np.ndarray:
        T = self.mount.copy()
        T[1, 3] += k * self.platform.spacing_m
        return T

    def tree(self, k: int):
        from services.orchard_sim.tree import make_tree

        if k not in self.trees:
            tree = make_tree(self.scene, self.cfg.seed + k, self._station_pose(k))
            tree.apple_ids += 1000 * k  # unique over the row
            if self.cfg.row_slices:
                from services.orchard_sim.row import crop_tree

                y = self._station_pose(k)[1, 3]
                half = self.platform.spacing_m / 2
                tree = crop_tree(tree, y - half, y + half)
            for apple_id in self.cfg.removed_ids:
                tree.remove(apple_id)
            self.trees[k] = tree
        return self.trees[k]

    def view_tree(self, k: int):
        """What the camera at station ``k`` sees: its tree, and with ``row_slices`` its neighbours'."""
        if not self.cfg.row_slices:
            return self.tree(k)
        from services.orchard_sim.row import merge_trees

        ks = [j for j in (k - 1, k, k + 1) if 0 <= j < max(self.platform.n_stations, 1)]
        return merge_trees([self.tree(j) for j in ks], self.tree(k))

    def read(self) -> RawFrame:

        t0 = time.perf_counter()
        y_m, station = self.platform.at(self.clock())
        if self.platform.speed_m_s <= 0:  # parked at the configured station
            station = self.cfg.station
            y_m = station * self.platform.spacing_m
        nearest = min(max(round(y_m / self.platform.spacing_m), 0), max(self.platform.n_stations - 1, 0))
        T0 = self.mount.copy()
        T0[1, 3] += y_m
        with self._lock:
            tree = self.view_tree(nearest)
            T, f, ids = self._view(tree, T0, nearest, y_m)
        stamp_ns = time.time_ns()  # the image exists when rendering ends
        source_s = time.perf_counter() - t0
        self.index += 1
        R, t = T[:3, :3], T[:3, 3]
        apples = []
        for apple_id, a in zip(ids, f.apples):
            c = R @ a.centre_m + t
            v = R @ a.visible_centre_m + t
            d = c - v
            apples.append(
                m.TrueApple(
                    apple_id=int(apple_id),
                    centre_m=c,
                    radius_m=float(a.radius_m),
                    grasp_position_m=v,
                    approach=d / max(float(np.linalg.norm(d)), 1e-12),
                    visible_fraction=float(a.visible_fraction),
                    n_visible_px=int(a.n_visible_px),
                    angles_clipped=bool(a.angles_clipped),
                )
            )
        truth = m.SimTruth(
            header=m.make_header(m.SimTruth.SCHEMA, "", "", 0, stamp_ns),
            scene_seed=int(tree.seed),
            station=int(station),
            T_base_camera=T,
            apples=apples,
        )
        return rendered_frame(f, self.camera, stamp_ns, T_base_camera=T, truth=truth, source_s=source_s)

    def _view(self, tree, T0: np.ndarray, station: int, y_m: float):
        """The frame of this platform pose (under the lock): with a view pool, the pool's next shaken pose,
        rendered once for the tree's present state and replayed after; else a new shake, a new render."""
        from services.orchard_sim.tree import jitter_pose, render_tree

        pool = self.cfg.view_pool
        if pool <= 0:
            T = jitter_pose(T0, self.rng, self.cfg.jitter_rot_rad, self.cfg.jitter_shift_m)
            self.renders += 1
            return T, render_tree(tree, T, self.scene, self.rng), tree.apple_ids.copy()
        slot = self.index % pool
        key = (station, round(y_m, 4), self.version, slot)
        if key not in self._views:
            if any(k[:3] != key[:3] for k in self._views):
                self._views.clear()  # the platform moved or the tree changed: the pool is old
            # The slot's shake and sensor noise are its own: a replayed view is the same frame.
            rng = np.random.default_rng([self.cfg.seed, station, self.version, slot])
            T = jitter_pose(T0, rng, self.cfg.jitter_rot_rad, self.cfg.jitter_shift_m)
            self._views[key] = (T, render_tree(tree, T, self.scene, rng), tree.apple_ids.copy())
            self.renders += 1
        return self._views[key]

    def remove_picked(self, p_base_m: np.ndarray) -> int | None:
        """Take off the apple (of any tree) whose surface is within ``pick_match_m`` of the point."""
        with self._lock:
            for tree in self.trees.values():
                apple_id = tree.nearest(p_base_m, self.cfg.pick_match_m)
                if apple_id is not None:
                    tree.remove(apple_id)
                    self.version += 1
                    return apple_id
        return None

    def close(self) -> None:
        pass


def load_intrinsics_json(path: Path) -> m.CameraIntrinsics:
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SourceError(f"{path}: cannot read intrinsics: {exc}") from None
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
    if missing:
        raise SourceError(f"{path}: intrinsics lack {missing}")
    return m.CameraIntrinsics(
        fx=float(d["fx"]),
        fy=float(d["fy"]),
        cx=float(d["cx"]),
        cy=float(d["cy"]),
        width=int(d["width"]),
        height=int(d["height"]),
        distortion=np.asarray(d.get("distortion", [0.0] * 5), float),
    )


class FolderSource:
    """Replays colour/depth pairs from a folder, looping or once.

    With ``preload`` every pair is decoded up front and ``read`` hands out the decoded arrays, as a
    camera driver hands out a buffer: the replay then costs what a real driver costs, not PNG decoding.
    """

    def __init__(self, cfg: FolderSourceConfig) -> None:
        import cv2

        self._cv2 = cv2
        root = Path(cfg.path)
        if not root.is_dir():
            raise SourceError(f"folder source: {root} is not a directory")
        colors = sorted(
            p for p in (root / "color").glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg")
        )
        depths = sorted((root / "depth").glob("*.png"))
        if not colors or len(colors) != len(depths):
            raise SourceError(
                f"folder source: {root}/color has {len(colors)} images, {root}/depth {len(depths)} PNGs"
            )
        self.pairs = list(zip(colors, depths))
        intr_path = root / cfg.intrinsics_file if cfg.intrinsics_file else None
        if intr_path is not None and intr_path.is_file():
            self.intrinsics = load_intrinsics_json(intr_path)
        elif cfg.fx > 0:
            h, w = cv2.imread(str(colors[0]), cv2.IMREAD_UNCHANGED).shape[:2]
            self.intrinsics = m.CameraIntrinsics(
                fx=cfg.fx, fy=cfg.fy or cfg.fx, cx=cfg.cx, cy=cfg.cy, width=w, height=h
            )
        else:
            raise SourceError(f"folder source: no {intr_path} and no fx/fy/cx/cy in the config")
        self.cfg = cfg
        self.index = 0
        self.preloaded = [self._load(c, d) for c, d in self.pairs] if cfg.preload else None

    def read(self) -> RawFrame | None:
        if self.index >= len(self.pairs):
            if not self.cfg.loop:
                return None
            self.index = 0
        t0 = time.perf_counter()
        if self.preloaded is not None:
            color, depth = self.preloaded[self.index]
        else:
            color, depth = self._load(*self.pairs[self.index])
        self.index += 1
        return RawFrame(
            color,
            depth,
            self.cfg.depth_scale_m,
            self.intrinsics,
            time.time_ns(),  # the image is in memory now: its capture time as far as we can tell
            source_s=time.perf_counter() - t0,
        )

    def _load(self, cpath: Path, dpath: Path) -> tuple[np.ndarray, np.ndarray]:
        bgr = self._cv2.imread(str(cpath), self._cv2.IMREAD_COLOR)
        depth = self._cv2.imread(str(dpath), self._cv2.IMREAD_UNCHANGED)
        if bgr is None or depth is None or depth.dtype != np.uint16 or depth.shape != bgr.shape[:2]:
            raise SourceError(
                f"folder source: {cpath.name}/{dpath.name} unreadable or not a uint16 depth of the same size"
            )
        return self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB), depth

    def close(self) -> None:
        pass


def realsense_distortion_model(name: str) -> str:
    """librealsense's ``rs2_distortion`` name (``distortion.inverse_brown_conrady``) -> ours."""
    name = name.rsplit(".", 1)[-1]
    if name in ("none", "brown_conrady"):
        return "plumb_bob"
    if name == "inverse_brown_conrady":
        return name
    raise ValueError(f"realsense: the colour stream's lens model {name!r} is not supported")


class RealSenseSource:
    """Intel RealSense through pyrealsense2 (optional extra ``realsense``), depth aligned to colour.

    ``rs`` is the pyrealsense2 module; tests pass a fake with the same surface.
    """

    def __init__(self, cfg: RealSenseSourceConfig, rs=None) -> None:
        if rs is None:
            try:
                import pyrealsense2 as rs
            except ImportError:
                raise SourceError(
                    "realsense source: pyrealsense2 is not installed (pip install 'pomona[realsense]')"
                ) from None
        self.rs = rs
        self.pipeline = rs.pipeline()
        config = rs.config()
        if cfg.serial:
            config.enable_device(cfg.serial)
        config.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
        config.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        profile = self.pipeline.start(config)
        self.depth_scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self.align = rs.align(rs.stream.color)
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = m.CameraIntrinsics(
            fx=float(intr.fx),
            fy=float(intr.fy),
            cx=float(intr.ppx),
            cy=float(intr.ppy),
            width=int(intr.width),
            height=int(intr.height),
            distortion=np.asarray(list(intr.coeffs), float),
            distortion_model=realsense_distortion_model(str(getattr(intr, "model", "none"))),
        )
        self.max_sensor_age_ns = int(cfg.max_sensor_age_s * 1e9)
        self.arrival_stamps = 0

    def read(self) -> RawFrame:
        """The next aligned frameset; a live camera is never exhausted, so never None."""
        try:
            frames = self.align.process(self.pipeline.wait_for_frames())
        except RuntimeError as exc:  # pyrealsense2: "Frame didn't arrive within 5000"
            raise MissedFrameError(f"realsense: {exc}") from None
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            raise MissedFrameError("realsense: a frameset without its colour or depth frame")
        arrival_ns = time.time_ns()
        return RawFrame(
            np.asanyarray(color.get_data()).copy(),
            np.asanyarray(depth.get_data()).copy(),
            self.depth_scale_m,
            self.intrinsics,
            self.sensor_stamp_ns(color, arrival_ns),
        )

    def sensor_stamp_ns(self, color, arrival_ns: int) -> int:
        """The colour frame's capture time on the host clock (ns since the epoch).

        librealsense gives ms in the frame's timestamp domain: ``global_time`` (device clock mapped to the
        host's) and ``system_time`` (host clock) are used; a ``hardware_clock`` stamp (ms since the device
        started) or one that is implausible (after arrival, or over ``max_sensor_age_s`` before it) is
        replaced by the arrival time, counted in ``arrival_stamps``.
        """
        domain = color.get_frame_timestamp_domain()
        td = self.rs.timestamp_domain
        if domain in (td.global_time, td.system_time):
            stamp_ns = int(color.get_timestamp() * 1e6)
            if arrival_ns - self.max_sensor_age_ns <= stamp_ns <= arrival_ns:
                return stamp_ns
        if self.arrival_stamps == 0:
            log.warning("realsense: no usable sensor timestamp (domain %s): stamping at arrival", domain)
        self.arrival_stamps += 1
        return arrival_ns

    def close(self) -> None:
        self.pipeline.stop()


class McapSource:
    """The recorded ``Frame`` messages of an MCAP file, in log-time order, decoded strictly."""

    def __init__(self, cfg) -> None:
        from services.recorder.mcap_io import RecordingError

        self.cfg = cfg
        self.path = Path(cfg.path)
        self._iter = None
        try:
            self._restart()
            self._first = next(self._iter, None)
        except RecordingError as exc:
            raise SourceError(f"mcap source: {exc}") from None
        if self._first is None:
            raise SourceError(
                f"mcap source: {self.path} holds no frames"
                + (f" of camera {cfg.camera}" if cfg.camera else "")
            )

    def _restart(self) -> None:
        from proto import codec
        from proto.errors import DecodeError
        from proto.v1 import keys
        from services.recorder.mcap_io import read_messages
        from services.runtime.image_transport import decompress

        def frames():
            for msg in read_messages(self.path):
                if keys.topic_for_key(msg.key) is not keys.FRAME:
                    continue
                try:
                    frame = decompress(codec.decode(msg.payload, m.Frame))  # a link's compressed one too
                except DecodeError as exc:
                    log.warning("mcap source: %s at log time %d skipped: %s", msg.key, msg.log_ns, exc)
                    continue
                if self.cfg.camera and frame.header.camera != self.cfg.camera:
                    continue
                yield frame

        self._iter = frames()

    def read(self) -> RawFrame | None:
        from services.recorder.mcap_io import RecordingError

        try:
            frame, self._first = self._first or next(self._iter, None), None
            if frame is None and self.cfg.loop:
                self._restart()
                frame = next(self._iter, None)
        except RecordingError as exc:  # damaged: every frame before the damage was sent; stop here
            log.error("mcap source: %s", exc)
            return None
        if frame is None:
            return None
        # The recorded pose of the camera (odometry in tree mode) goes on with the frame, so re-processed
        # grasps land in the base frame they were recorded in; without one the configured mounting applies.
        return RawFrame(
            frame.color,
            frame.depth,
            frame.depth_scale_m,
            frame.intrinsics,
            time.time_ns(),
            T_base_camera=frame.T_base_camera,
        )

    def close(self) -> None:
        if self._iter is not None:
            self._iter.close()


def make_source(kind: str, cfg) -> Source:
    if kind == "synthetic" and cfg.synthetic.mode == "tree":
        return TreeSource(cfg.synthetic, np.array(cfg.T_base_camera, float) if cfg.T_base_camera else None)
    if kind == "synthetic":
        if cfg.synthetic.mode != "random":
            raise SourceError(f"camera_ingest: synthetic.mode {cfg.synthetic.mode!r} is not random or tree")
        return SyntheticSource(cfg.synthetic)
    if kind == "folder":
        return FolderSource(cfg.folder)
    if kind == "realsense":
        return RealSenseSource(cfg.realsense)
    if kind == "mcap":
        return McapSource(cfg.mcap)
    if kind == "ros2":
        from services.camera_ingest.ros2_source import Ros2Source

        return Ros2Source(cfg.ros2, cfg.common.bus)
    raise SourceError(f"camera_ingest: unknown source {kind!r} (synthetic, folder, realsense, mcap or ros2)")
