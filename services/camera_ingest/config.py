from __future__ import annotations

from dataclasses import dataclass, field

from services.camera_ingest.ros2_source import Ros2SourceConfig
from services.runtime.config import CommonConfig
from services.runtime.image_transport import LinkCompression


@dataclass
class SyntheticSourceConfig:
    """``mode = "random"`` (default): frame k is ``render_frame(scene, seed + k)``, a new scene every frame
    (throughput, benchmarks). ``mode = "tree"``: one persistent tree per station (scene seed ``seed + k``
    for station k) seen over many frames with camera jitter, optionally from a platform driving along
    the row; the Frame carries the camera's pose, the camera publishes the truth on ``sim/truth`` and
    takes an apple off the tree when the arm reports its pick succeeded (the closed loop)."""

    seed: int = 0  # frame k is render_frame(scene, seed + k): reproducible, so tests can rebuild the truth
    width: int = 640
    height: int = 480
    n_apples: list[int] = field(default_factory=lambda: [5, 7])  # the paper's benchmark frames hold 5-7
    dense_clutter: bool = False
    mode: str = "random"  # random | tree
    jitter_rot_rad: float = 0.003  # tree mode: camera shake per frame (std per axis)
    jitter_shift_m: float = 0.002
    # Tree mode: the shake takes this many poses at a platform stop, each rendered once per state of the
    # tree (a pick changes it) and replayed after; the camera then costs what a driver costs, not a
    # renderer (issue 40: 65-76 % of a core at 5 Hz). 0: a new shake and a new render every frame.
    view_pool: int = 8
    platform_speed_m_s: float = 0.0  # tree mode: 0 = parked at station 0
    station_spacing_m: float = 2.0  # along the row (base +y), one tree per station
    station_dwell_s: float = 60.0
    n_stations: int = 1
    # A parked platform (platform_speed_m_s 0) stands at this station (the eval's row restarts the
    # camera at each station in turn).
    station: int = 0
    # Stations overlap (orchard_sim.row): each station's tree keeps its own slice of the row
    # (station_spacing_m wide) and a frame shows the neighbouring slices too.
    row_slices: bool = False
    removed_ids: list[int] = field(default_factory=list)  # apples picked before this camera started
    pick_match_m: float = 0.03  # a succeeded pick removes the apple whose surface is this near its position
    # "frame": the benchmark frame (n_apples, dense_clutter as set); "orchard": a fruiting-wall tree
    # (orchard_sim.orchard_tree: n_apples apples in clusters, leaves in front of most) under
    # ``condition`` (normal | noise | outlier | clutter | combined, orchard_sim.TREE_CONDITIONS).
    scene: str = "frame"
    condition: str = "normal"


@dataclass
class FolderSourceConfig:
    """``<path>/color/*.{png,jpg}`` and ``<path>/depth/*.png`` (uint16 mm), paired by sorted name.

    Intrinsics from ``intrinsics_file`` (JSON with fx, fy, cx, cy, width, height; relative to ``path``) or,
    when that is empty, from the fields below.
    """

    path: str = ""
    intrinsics_file: str = "intrinsics.json"
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    depth_scale_m: float = 0.001
    loop: bool = True
    preload: bool = False  # decode every pair at start; read() then costs what a camera driver costs


@dataclass
class RealSenseSourceConfig:
    width: int = 640
    height: int = 480
    fps: int = 15
    serial: str = ""
    max_sensor_age_s: float = 1.0  # a sensor timestamp older than this at arrival is not trusted


@dataclass
class McapSourceConfig:
    """Frames of a ``pomona record`` file (re-processing a session with today's models).

    ``camera``: only frames of this camera (empty: every camera in the file). Frames are re-stamped with
    the time they are read, like a live capture.
    """

    path: str = ""
    camera: str = ""
    loop: bool = False


@dataclass
class CameraIngestConfig:
    common: CommonConfig = field(default_factory=CommonConfig)
    source: str = "synthetic"  # synthetic | folder | realsense | mcap | ros2
    rate_hz: float = 5.0
    max_frames: int = 0  # 0: run until stopped
    # At start, wait this long for a live recognition worker before the first frame (their liveliness
    # tokens arrive just after the camera's session opens): frame 0 is not dropped as no_worker.
    first_worker_wait_s: float = 2.0
    # The camera's mounting, sent with every frame (the one place it is configured); empty: the default.
    T_base_camera: list[list[float]] = field(default_factory=list)  # empty: geometry.default_T_base_camera()
    synthetic: SyntheticSourceConfig = field(default_factory=SyntheticSourceConfig)
    # The id of the first frame: a camera restarted by the launcher continues after its last life's ids,
    # so the frame ledger does not mistake the new frames for old ones.
    first_frame_id: int = 0
    # Ids skipped_from_id..first_frame_id-1 were never sent (the launcher leaves that gap when it restarts
    # the camera); the camera says so once on frames/skipped, so every frame ledger skips them. -1: none.
    skipped_from_id: int = -1
    folder: FolderSourceConfig = field(default_factory=FolderSourceConfig)
    realsense: RealSenseSourceConfig = field(default_factory=RealSenseSourceConfig)
    mcap: McapSourceConfig = field(default_factory=McapSourceConfig)
    ros2: Ros2SourceConfig = field(default_factory=Ros2SourceConfig)  # a ROS 2 camera on rmw_zenoh keys
    # Frames to a worker on another box or host: JPEG colour, zstd depth (services/runtime/image_transport).
    link: LinkCompression = field(default_factory=LinkCompression)
