"""All fruit of a frame pre-processed at once (``cloud_processing.grouped``) give what one fruit at a time
gives: open3d's voxel means fruit by fruit, the same outlier cut, the same counts and reasons."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from proto.v1 import messages as m
from services.cloud_processing.core import fruit_clouds
from services.cloud_processing.grouped import reject_outliers_grouped, voxel_downsample_grouped
from services.cloud_processing.preprocess import PreprocessConfig, preprocess_groups
from tests.clouds import sphere_cap


def clouds_of(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        centre = [0.1 * (i % 7) - 0.3, 0.08 * (i // 7) - 0.2, 0.7 + 0.03 * i]
        cap = sphere_cap(centre, 0.03 + 0.002 * (i % 5), 800 + 100 * (i % 4), rng)
        out.append(np.concatenate([cap, rng.normal(centre, 0.3, (5, 3)).astype(np.float32)]))
    return out


def test_grouped_voxels_are_open3ds_fruit_by_fruit():
    clouds = clouds_of(12)
    labels = np.concatenate([np.full(len(c), i) for i, c in enumerate(clouds)])
    vox, vox_labels = voxel_downsample_grouped(np.concatenate(clouds), labels, len(clouds), 0.003)
    for i, c in enumerate(clouds):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.astype(np.float64)))
        theirs = np.asarray(pcd.voxel_down_sample(0.003).points)
        mine = vox[vox_labels == i]
        assert len(mine) == len(theirs)
        np.testing.assert_allclose(
            mine[np.lexsort(mine.T)], theirs[np.lexsort(theirs.T)], atol=1e-6
        )  # the same voxels (open3d's order is its hash map's)


def test_grouped_outlier_cut_is_the_one_cloud_cut():
    clouds = clouds_of(6, seed=3)
    labels = np.concatenate([np.full(len(c), i) for i, c in enumerate(clouds)])
    keep = reject_outliers_grouped(np.concatenate(clouds), labels, len(clouds), 2.0, 3)
    for i, c in enumerate(clouds):
        alone = reject_outliers_grouped(c, np.zeros(len(c), np.int64), 1, 2.0, 3)
        np.testing.assert_array_equal(keep[labels == i], alone)
        assert 0 < alone.sum() < len(c)  # the far points went, the cap stayed


@pytest.mark.parametrize("n", [1, 5, 40])
def test_a_frame_at_once_equals_fruit_by_fruit(n):
    clouds = clouds_of(n, seed=n)
    clouds[0] = np.zeros((0, 3), np.float32)  # a fruit with no depth
    labels = np.concatenate([np.full(len(c), i) for i, c in enumerate(clouds)])
    cfg = PreprocessConfig()
    together = preprocess_groups(np.concatenate(clouds), labels, n, cfg, None)
    for c, res in zip(clouds, together):
        alone = preprocess_groups(c, np.zeros(len(c), np.int64), 1, cfg, None)[0]
        assert (res.n_raw, res.n_filtered, res.n_voxel, res.reject_reason) == (
            alone.n_raw,
            alone.n_filtered,
            alone.n_voxel,
            alone.reject_reason,
        )
        if res.points is not None:
            np.testing.assert_allclose(res.points, alone.points, atol=1e-6)
    assert together[0].reject_reason == "no_depth"
    picked = preprocess_groups(np.concatenate(clouds), labels, n, cfg, np.random.default_rng(1))
    for res in picked:
        if res.points is not None:
            assert (
                res.points.shape == (cfg.n_points, 3) and len(np.unique(res.points, axis=0)) == cfg.n_points
            )


def test_fruit_clouds_keeps_detection_order_and_reasons():
    depth = np.full((40, 60), 800, np.uint16)
    mask = m.PackedMask.from_crop(np.ones((20, 20), bool), 5, 5)
    empty = m.PackedMask.from_crop(np.zeros((0, 0), bool), 0, 0)
    crop = m.DepthCrop(x0=0, y0=0, depth=depth)
    inst = [
        m.Instance(
            box_xyxy=np.array([5, 5, 25, 25], np.float32), score=0.9, class_id=0, mask=mask, depth=crop
        ),
        m.Instance(
            box_xyxy=np.array([0, 0, 1, 1], np.float32), score=0.9, class_id=0, mask=empty, depth=crop
        ),
        m.Instance(
            box_xyxy=np.array([5, 5, 25, 25], np.float32), score=0.8, class_id=0, mask=mask, depth=None
        ),
    ]
    intr = m.CameraIntrinsics(fx=500.0, fy=500.0, cx=30.0, cy=20.0, width=60, height=40)
    det = m.Detections(
        header=m.make_header(m.Detections.SCHEMA, "r", "c", 0, 1),
        image_width=60,
        image_height=40,
        instances=inst,
        model="x",
        depth_scale_m=0.001,
        intrinsics=intr,
    )
    clouds, rejected = fruit_clouds(
        det, PreprocessConfig(n_points=10, min_points=10), np.random.default_rng(0)
    )
    assert [c.detection_index for c in clouds] == [0]
    assert [(r.detection_index, r.reason) for r in rejected] == [(1, "empty_mask"), (2, "no_depth")]
    assert clouds[0].n_raw == 400 and np.allclose(clouds[0].points[:, 2], 0.8)
