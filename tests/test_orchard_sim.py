"""Synthetic orchard generator: reproducibility, truth vs geometry, sensor model, cloud conditions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.orchard_sim import (
    CONDITIONS,
    CameraConfig,
    CloudSetConfig,
    DepthModelConfig,
    SceneConfig,
    make_fruit_clouds,
    render_frame,
)
from services.orchard_sim.depth_model import apply_depth_model
from services.orchard_sim.render import disc_area_px
from services.runtime.geometry import ANGLE_LIMIT_RAD, approach_angles

CAM = CameraConfig()
IDEAL = SceneConfig(depth=DepthModelConfig.off())


def backproject(cam: CameraConfig, z_m: np.ndarray, mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask)
    z = z_m[v, u].astype(np.float64)
    return np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], axis=-1)


def fit_sphere(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic least-squares sphere: |p|^2 = 2 c.p + (r^2 - |c|^2)."""
    A = np.concatenate([2 * p, np.ones((len(p), 1))], axis=1)
    b = np.sum(p * p, axis=1)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = x[:3]
    return c, float(np.sqrt(x[3] + c @ c))


@pytest.fixture(scope="module")
def frames():
    return [render_frame(SceneConfig(), s) for s in range(6)]


def test_shapes_and_dtypes(frames):
    f = frames[0]
    assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
    assert f.depth_mm.shape == (480, 640) and f.depth_mm.dtype == np.uint16
    assert f.instance_ids.shape == (480, 640) and f.instance_ids.dtype == np.int32
    assert f.depth_true_m.dtype == np.float32
    assert f.instance_ids.max() <= len(f.apples)
    n_total = sum(len(x.apples) for x in frames)
    assert n_total > 10  # 0-12 apples per frame
    for x in frames:
        for a in x.apples:
            assert 0.03 <= a.radius_m <= 0.05
            assert 0.5 <= a.centre_m[2] <= 1.5
            assert 0.0 <= a.visible_fraction <= 1.0


def test_reproducible_with_seed():
    a, b = render_frame(SceneConfig(), 42), render_frame(SceneConfig(), 42)
    c = render_frame(SceneConfig(), 43)
    assert np.array_equal(a.color, b.color)
    assert np.array_equal(a.depth_mm, b.depth_mm)
    assert np.array_equal(a.instance_ids, b.instance_ids)
    assert [x.centre_m.tolist() for x in a.apples] == [x.centre_m.tolist() for x in b.apples]
    assert not np.array_equal(a.depth_mm, c.depth_mm)


def test_camera_is_configurable():
    cam = CameraConfig(width=320, height=240, fx=300.0, fy=310.0, cx=161.0, cy=118.0)
    f = render_frame(SceneConfig(camera=cam, depth=DepthModelConfig.off()), 3)
    assert f.color.shape == (240, 320, 3) and f.depth_mm.shape == (240, 320)
    for i, a in enumerate(f.apples):
        m = f.instance_ids == i + 1
        if m.sum() > 50:
            d = np.linalg.norm(backproject(cam, f.depth_true_m, m) - a.centre_m, axis=1)
            assert np.allclose(d, a.radius_m, atol=2e-4)


def test_masks_agree_with_depth(frames):
    """Every mask pixel lies on its apple's sphere and has a sensor depth near it unless dropped out."""
    n_checked = n_read = 0
    for f in frames:
        sigma = DepthModelConfig().noise_sigma_at_1m_m
        for i, a in enumerate(f.apples):
            m = f.instance_ids == i + 1
            if not m.any():
                continue
            p = backproject(f.camera, f.depth_true_m, m)
            assert np.abs(np.linalg.norm(p - a.centre_m, axis=1) - a.radius_m).max() < 2e-4
            z_true = f.depth_true_m[m]
            z_meas = f.depth_mm[m].astype(np.float64) / 1000.0
            got = z_meas > 0
            tol = 5 * sigma * z_true**2 + 0.0006
            assert np.all(np.abs(z_meas[got] - z_true[got]) <= tol[got])
            n_checked += int(m.sum())
            n_read += int(got.sum())
    assert n_checked > 2000
    assert n_read > 0.8 * n_checked  # holes are a minority (a blob hole may still eat most of one apple)


def test_no_apple_pixels_outside_masks(frames):
    """Pixels outside every mask are not on any apple sphere's visible front."""
    f = frames[1]
    outside = f.instance_ids == 0
    p = backproject(f.camera, f.depth_true_m, outside & (f.depth_true_m > 0))
    for a in f.apples:
        d = np.abs(np.linalg.norm(p - a.centre_m, axis=1) - a.radius_m)
        assert np.count_nonzero(d < 1e-5) < 20  # only grazing coincidences


def test_sphere_fit_on_noiseless_visible_points():
    n = 0
    for s in range(4):
        f = render_frame(IDEAL, 100 + s)
        for i, a in enumerate(f.apples):
            m = f.instance_ids == i + 1
            if m.sum() < 300:
                continue
            for z in (f.depth_true_m, f.depth_mm.astype(np.float64) / 1000.0):  # exact, then 1 mm quantised
                c, r = fit_sphere(backproject(f.camera, z, m & (z > 0)))
                if z is f.depth_true_m:
                    assert np.linalg.norm(c - a.centre_m) < 0.001 and abs(r - a.radius_m) < 0.001
                n += 1
    assert n >= 6


def test_sphere_fit_quantised_depth_within_1mm_for_large_caps():
    errs = []
    for s in range(4):
        f = render_frame(IDEAL, 200 + s)
        for i, a in enumerate(f.apples):
            m = (f.instance_ids == i + 1) & (f.depth_mm > 0)
            if m.sum() < 1500 or a.visible_fraction < 0.7:
                continue
            c, r = fit_sphere(backproject(f.camera, f.depth_mm.astype(np.float64) / 1000.0, m))
            errs.append(max(np.linalg.norm(c - a.centre_m), abs(r - a.radius_m)))
    assert errs, "no large unoccluded apple drawn"
    assert np.median(errs) < 0.001


def test_visible_centre_box_and_angles(frames):
    for f in frames:
        for i, a in enumerate(f.apples):
            m = f.instance_ids == i + 1
            assert a.n_visible_px == int(m.sum())
            assert abs(a.theta_rad) <= ANGLE_LIMIT_RAD + 1e-9 and abs(a.phi_rad) <= ANGLE_LIMIT_RAD + 1e-9
            if not m.any():
                continue
            v = backproject(f.camera, f.depth_true_m, m).mean(axis=0)
            assert np.allclose(v, a.visible_centre_m, atol=1e-5)
            ys, xs = np.nonzero(m)
            assert a.box_xyxy.tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
            th, ph = approach_angles(a.visible_centre_m, a.centre_m)
            if not a.angles_clipped:
                assert np.isclose(th, a.theta_rad) and np.isclose(ph, a.phi_rad)
            else:
                assert max(abs(th), abs(ph)) > ANGLE_LIMIT_RAD


def test_visible_fraction_of_a_lone_apple_is_one():
    cfg = SceneConfig(
        n_apples=(1, 1), n_leaves=(0, 0), n_branches=(0, 0), n_twigs=(0, 0), depth=DepthModelConfig.off()
    )
    seen = 0
    for s in range(12):
        f = render_frame(cfg, s)
        a = f.apples[0]
        x0, y0, x1, y1 = a.box_xyxy
        if x0 <= 0 or y0 <= 0 or x1 >= f.camera.width or y1 >= f.camera.height:
            continue  # cut by the image border
        assert a.visible_fraction == pytest.approx(1.0, abs=0.03)
        assert a.n_visible_px == pytest.approx(a.disc_area_px, rel=0.03)
        seen += 1
    assert seen >= 3


def test_disc_area_formula_on_axis():
    # On the optical axis the projection is a circle of radius f tan(asin(r / d)).
    d, r = 1.0, 0.05
    rad = 615.0 * np.tan(np.arcsin(r / d))
    assert disc_area_px(CAM, np.array([0.0, 0.0, d]), r) == pytest.approx(np.pi * rad**2, rel=1e-9)


def test_leaves_occlude(frames):
    partly = [a for f in frames for a in f.apples if 0.05 < a.visible_fraction < 0.9]
    assert partly, "no partly occluded apple in 6 frames"


def test_dense_clutter_touches():
    cfg = SceneConfig(dense_clutter=True, n_apples=(8, 12))
    touching = 0
    for s in range(3):
        f = render_frame(cfg, s)
        c = np.array([a.centre_m for a in f.apples])
        r = np.array([a.radius_m for a in f.apples])
        gap = np.linalg.norm(c[:, None] - c[None], axis=-1) - (r[:, None] + r[None])
        np.fill_diagonal(gap, np.inf)
        assert gap.min() >= -1e-9  # never interpenetrating
        touching += int(np.sum(gap < 0.0025)) // 2
    assert touching >= 6


def test_varieties_colours():
    def mean_rgb(variety):
        cfg = SceneConfig(varieties=(variety,), n_apples=(6, 8))
        px = [render_frame(cfg, s) for s in range(3)]
        return np.concatenate([f.color[f.instance_ids > 0] for f in px]).astype(float).mean(axis=0)

    gala, granny = mean_rgb("gala"), mean_rgb("granny_smith")
    assert gala[0] > gala[1] * 1.3  # red
    assert granny[1] > granny[0]  # green


def test_depth_noise_grows_with_square_of_distance():
    rng = np.random.default_rng(0)
    cfg = DepthModelConfig(edge_holes=False, dropout=False)
    stds = []
    for z in (0.5, 1.5):
        d = apply_depth_model(np.full((200, 200), z, np.float32), cfg, rng).astype(float) / 1000
        stds.append(d.std())
        assert abs(d.mean() - z) < 0.001
    assert stds[1] / stds[0] == pytest.approx(9.0, rel=0.2)
    assert stds[1] == pytest.approx(cfg.noise_sigma_at_1m_m * 1.5**2, rel=0.1)


def test_depth_model_effects_and_off_switches():
    rng = np.random.default_rng(1)
    z = np.full((100, 200), 2.0, np.float32)
    z[:, :100] = 0.8  # a step: near left half, far right half
    z[0, 0] = np.inf  # sky
    off = apply_depth_model(z, DepthModelConfig.off(), rng)
    assert off[0, 0] == 0 and off[50, 10] == 800 and off[50, 150] == 2000  # 1 mm quantisation only
    edges = apply_depth_model(z, DepthModelConfig(noise=False, dropout=False, edge_drop_prob=1.0), rng)
    assert np.all(edges[:, 100:102] == 0)  # far side of the jump, 2 px band
    assert np.all(edges[:, 110:] == 2000) and np.all(edges[5:, 5:95] == 800)
    drop = apply_depth_model(z, DepthModelConfig(noise=False, edge_holes=False, dropout_prob=0.1), rng)
    assert 0.07 < np.mean(drop == 0) < 0.13
    none = apply_depth_model(z, DepthModelConfig(noise=False, edge_holes=False, dropout=False), rng)
    assert np.count_nonzero(none == 0) == 1
    far = apply_depth_model(np.full((10, 10), 9.0, np.float32), DepthModelConfig(noise=False), rng)
    assert np.all(far == 0)  # beyond max_range_m


def test_depth_model_extra_noise_and_outliers_for_the_table5_conditions():
    rng = np.random.default_rng(2)
    z = np.full((200, 200), 1.0, np.float32)
    base = DepthModelConfig(noise=False, edge_holes=False, dropout=False)
    noisy = apply_depth_model(z, replace(base, extra_noise_sigma_m=0.002), rng).astype(float) / 1000
    assert noisy.std() == pytest.approx(0.002, rel=0.15)
    out = apply_depth_model(z, replace(base, outlier_fraction=(0.03, 0.03)), rng).astype(float) / 1000
    moved = np.abs(out - 1.0) > 0.0015
    assert 0.02 < moved.mean() < 0.04 and np.abs(out - 1.0).max() <= 0.0505


def test_orchard_tree_has_an_orchards_load_and_its_conditions_differ():
    from services.orchard_sim import TREE_CONDITIONS, orchard_tree
    from services.orchard_sim.tree import make_tree, render_tree
    from services.runtime.geometry import default_T_base_camera

    small = CameraConfig(width=320, height=240, fx=307.5, fy=307.5, cx=160, cy=120)
    cfg = orchard_tree(small)
    T = default_T_base_camera()
    tree = make_tree(cfg, 100, T)
    assert 30 <= len(tree.apple_ids) <= 120
    f = render_tree(tree, T, cfg, np.random.default_rng(0))
    vis = np.array([a.visible_fraction for a in f.apples])
    assert np.mean(vis < 0.9) > 0.5  # leaves and neighbours hide part of most apples
    assert np.mean(vis == 0) > 0.02  # some hang wholly behind others
    c = tree.scene_base.apples.centre
    r = tree.scene_base.apples.radius
    gap = np.linalg.norm(c[:, None] - c[None], axis=-1) - r[:, None] - r[None]
    np.fill_diagonal(gap, np.inf)
    assert np.mean(gap.min(axis=1) < 0.003) > 0.3  # clusters: many apples touch a neighbour
    assert set(TREE_CONDITIONS) == {"normal", "noise", "outlier", "clutter", "combined"}
    combined = orchard_tree(small, "combined")
    assert combined.depth.extra_noise_sigma_m > 0 and combined.depth.outlier_fraction[1] > 0
    assert combined.cluster_size[0] > cfg.cluster_size[0]
    with pytest.raises(ValueError, match="condition"):
        orchard_tree(small, "fog")


def test_frame_depth_has_edge_holes_and_quantisation():
    f = render_frame(SceneConfig(), 3)
    g = render_frame(SceneConfig(depth=DepthModelConfig(edge_holes=False, dropout=False)), 3)
    assert np.mean(f.depth_mm == 0) > np.mean(g.depth_mm == 0)


@pytest.fixture(scope="module")
def clouds():
    return {c: make_fruit_clouds(40, c, seed=7) for c in CONDITIONS}


def _residual(d, i):
    p = d["points"][i, : d["counts"][i]].astype(np.float64)
    return np.linalg.norm(p - d["centre"][i], axis=1) - d["radius"][i], d["label"][i, : d["counts"][i]]


def test_clouds_shapes_and_truth(clouds):
    for cond, d in clouds.items():
        n, P, _ = d["points"].shape
        assert n == 40 and d["points"].dtype == np.float32
        assert d["counts"].dtype == np.int32 and d["counts"].max() == P
        assert d["counts"].min() >= CloudSetConfig().min_points
        for k in ("centre", "visible_centre"):
            assert d[k].shape == (n, 3) and d[k].dtype == np.float32
        for k in ("radius", "theta", "phi"):
            assert d[k].shape == (n,) and d[k].dtype == np.float32
        assert np.all(np.abs(d["theta"]) <= ANGLE_LIMIT_RAD) and np.all(np.abs(d["phi"]) <= ANGLE_LIMIT_RAD)
        th, ph = approach_angles(d["visible_centre"].astype(np.float64), d["centre"].astype(np.float64))
        assert np.allclose(th, d["theta"], atol=1e-5) and np.allclose(ph, d["phi"], atol=1e-5), cond
        # Padding repeats the row's own points.
        i = int(np.argmin(d["counts"]))
        c = d["counts"][i]
        assert np.array_equal(d["points"][i, c : 2 * c], d["points"][i, : min(c, P - c)])


def test_clouds_reproducible():
    a, b = make_fruit_clouds(5, "combined", seed=3), make_fruit_clouds(5, "combined", seed=3)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    c = make_fruit_clouds(5, "combined", seed=4)
    assert not np.array_equal(a["centre"], c["centre"])


def test_normal_clouds_lie_on_the_sphere(clouds):
    d = clouds["normal"]
    for i in range(len(d["counts"])):
        res, lab = _residual(d, i)
        assert np.all(lab == 0)
        z = d["centre"][i, 2]
        assert np.abs(res).max() < 5 * 0.0015 * (z + 0.05) ** 2 + 0.001
    # Edge holes and dropout blobs eat parts of the surface, so the cloud mean is near, not at, the truth.
    off = [
        np.linalg.norm(d["points"][i, : d["counts"][i]].mean(axis=0) - d["visible_centre"][i])
        for i in range(40)
    ]
    assert np.median(off) < 0.003 and np.max(off) < 0.02


def test_noise_clouds_are_noisier(clouds):
    sd_n = np.mean([np.std(_residual(clouds["normal"], i)[0]) for i in range(40)])
    sd_g = np.mean([np.std(_residual(clouds["noise"], i)[0]) for i in range(40)])
    assert sd_g > sd_n + 0.001  # sigma 2 mm (radial share of an isotropic 3D Gaussian)
    assert np.all(clouds["noise"]["label"] == 0)


def test_outlier_clouds_have_1_to_5_percent(clouds):
    d = clouds["outlier"]
    for i in range(40):
        res, lab = _residual(d, i)
        n_out = np.count_nonzero(lab == 2)
        n_real = np.count_nonzero(lab == 0)
        assert 0.01 * n_real - 1 <= n_out <= 0.05 * n_real + 1
        assert np.abs(res[lab == 2]).mean() > 0.01  # really off the surface


def test_clutter_clouds_hold_other_objects(clouds):
    for cond in ("clutter", "combined"):
        d = clouds[cond]
        for i in range(40):
            res, lab = _residual(d, i)
            assert 0.03 * len(lab) <= np.count_nonzero(lab == 1) <= 0.5 * len(lab)
            assert np.median(np.abs(res[lab == 1])) > 0.004  # neighbours and leaves: off the target sphere
    comb = clouds["combined"]["label"]
    assert np.any(comb == 2)


def test_clouds_reject_bad_condition():
    with pytest.raises(ValueError, match="condition"):
        make_fruit_clouds(1, "fog", seed=0)


def test_dataset_round_trip(tmp_path):
    import argparse
    import json

    from services.offline.datasets.synth import add_arguments, run
    from services.orchard_sim import load_clouds, load_frame
    from services.orchard_sim.io import rle_decode

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(
        ["--out", str(tmp_path), "--frames", "2", "--seed", "5", "--condition", "normal", "--clouds", "3"]
    )
    assert run(args) == 0
    f = load_frame(tmp_path, 1)
    g = render_frame(SceneConfig(), 5 * 1_000_003 + 1)
    assert np.array_equal(f.color, g.color) and np.array_equal(f.depth_mm, g.depth_mm)
    assert np.array_equal(f.instance_ids, g.instance_ids)
    assert len(f.apples) == len(g.apples)
    for a, b in zip(f.apples, g.apples):
        assert np.allclose(a.centre_m, b.centre_m) and a.theta_rad == pytest.approx(b.theta_rad)
        assert a.variety == b.variety and a.n_visible_px == b.n_visible_px
    coco = json.loads((tmp_path / "instances_coco.json").read_text())
    ann = [a for a in coco["annotations"] if a["image_id"] == 1]
    assert len(ann) == sum(a.n_visible_px > 0 for a in g.apples)
    for a in ann:
        assert np.array_equal(rle_decode(a["segmentation"]), g.instance_ids == a["instance_id"])
    clouds = load_clouds(tmp_path / "clouds_normal.npz")
    assert clouds["points"].shape[0] == 3 and clouds["meta"]["condition"] == "normal"
    with pytest.raises(FileNotFoundError, match="000009"):
        load_frame(tmp_path, 9)


def test_show_draws_a_picture(tmp_path):
    from services.orchard_sim.draw import draw_frame, frame_panel

    f = render_frame(SceneConfig(n_apples=(4, 4)), 1)
    img = draw_frame(f)
    assert img.shape == f.color.shape and not np.array_equal(img, f.color)
    assert frame_panel(f).shape == (480, 1280, 3)


def test_cli_help_and_bench(tmp_path, capsys):
    import json

    from services.cli import main

    for words in (["dataset", "synth"], ["dataset", "show"], ["bench", "synth"]):
        with pytest.raises(SystemExit) as exc:
            main([*words, "--help"])
        assert exc.value.code == 0
    out = tmp_path / "bench.json"
    assert (
        main(["bench", "synth", "--frames", "3", "--warmup", "1", "--clouds", "2", "--json", str(out)]) == 0
    )
    res = json.loads(out.read_text())
    assert res["stages"]["total"]["median_ms"] > 0 and set(res["clouds"]) == set(CONDITIONS)
    assert main(["dataset", "show", "seed:1", "--out", str(tmp_path / "a.png"), "--scale", "0.5"]) == 0
    assert (tmp_path / "a.png").stat().st_size > 1000
    assert main(["dataset", "show", str(tmp_path / "missing"), "--out", str(tmp_path / "b.png")]) == 2
    assert (
        main(["dataset", "synth", "--out", str(tmp_path / "s"), "--frames", "1", "--condition", "fog"]) == 2
    )
