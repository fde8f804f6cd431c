"""The synthetic tree camera renders each shaken view once per state of the tree and replays it (issue 40:
the camera costs what a camera driver costs, not two thirds of a core)."""

from __future__ import annotations

import numpy as np

from services.camera_ingest.config import SyntheticSourceConfig
from services.camera_ingest.sources import TreeSource


def source(pool: int) -> TreeSource:
    cfg = SyntheticSourceConfig(mode="tree", width=160, height=120, seed=3, n_apples=[5, 7], view_pool=pool)
    return TreeSource(cfg, clock=lambda: 0.0)


def test_views_are_rendered_once_per_tree_state_and_replayed():
    cam = source(4)
    frames = [cam.read() for _ in range(12)]
    assert cam.renders == 4  # the pool's four shaken poses, then replays
    assert len({f.T_base_camera.tobytes() for f in frames}) == 4  # the camera still shakes
    np.testing.assert_array_equal(frames[1].depth, frames[5].depth)  # slot 1 replayed as it was
    assert frames[1].T_base_camera.tobytes() == frames[9].T_base_camera.tobytes()
    # A pick changes the tree: every view is rendered again, without the picked apple.
    picked = frames[0].truth.apples[0]
    assert cam.remove_picked(picked.grasp_position_m) == picked.apple_id
    after = [cam.read() for _ in range(4)]
    assert cam.renders == 8
    assert all(picked.apple_id not in [a.apple_id for a in f.truth.apples] for f in after)


def test_without_a_pool_every_frame_is_a_new_render():
    cam = source(0)
    frames = [cam.read() for _ in range(3)]
    assert cam.renders == 3 and len({f.T_base_camera.tobytes() for f in frames}) == 3
