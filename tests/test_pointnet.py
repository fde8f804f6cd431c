"""PointNet: the network's activations, the augmentations' geometry, training smoke, export parity, the
runtime estimator on onnxruntime and the shipped model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from exporters.pointnet.augment import AugmentConfig, augment_batch
from exporters.pointnet.pool import sample_points
from services.runtime import geometry
from services.runtime.paths import models_dir
from tests.clouds import sphere_cap

torch = pytest.importorskip("torch")


def cap_set(n, rng, n_points=200):
    c = np.stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.6, 1.2, n)], 1)
    r = rng.uniform(0.03, 0.05, n)
    pts = np.stack([sphere_cap(ci, ri, n_points, rng) for ci, ri in zip(c, r)])
    th, ph = geometry.approach_angles(pts.mean(axis=1), c)
    return pts, c, r, th, ph


def test_model_activations_and_permutation_invariance():
    from exporters.pointnet.model import PointNetGrasp, PointNetModelConfig

    torch.manual_seed(0)
    m = PointNetGrasp(PointNetModelConfig(conv_widths=(16, 32), fc_widths=(32,))).eval()
    x = torch.randn(5, 200, 3) * 0.03
    y = m(x)
    assert y.shape == (5, 6)
    assert (y[:, 3] > 0).all() and (y[:, 4:].abs() <= 1).all()
    perm = torch.randperm(200)
    torch.testing.assert_close(m(x[:, perm]), y, atol=1e-5, rtol=1e-5)


def test_augment_keeps_the_truth_consistent():
    rng = np.random.default_rng(0)
    pts, c, r, th, ph = cap_set(16, rng)
    cfg = AugmentConfig(noise_prob=0.0, outlier_prob=0.0)
    p2, c2, r2, th2, ph2 = augment_batch(pts, c, r, th, ph, cfg, rng)
    # Every point stays on the (scaled, moved) sphere, and the new angles are those of the rotated cloud.
    dist = np.linalg.norm(p2 - c2[:, None, :], axis=2)
    np.testing.assert_allclose(dist, np.broadcast_to(r2[:, None], dist.shape), atol=2e-6)
    th_chk, ph_chk = geometry.approach_angles(p2.mean(axis=1), c2)
    np.testing.assert_allclose(th_chk, th2, atol=1e-4)
    np.testing.assert_allclose(ph_chk, ph2, atol=1e-4)
    assert (np.abs(th2) <= np.pi / 4 + 1e-9).all() and (np.abs(ph2) <= np.pi / 4 + 1e-9).all()
    assert not np.allclose(th2, th) and (r2 / r).min() >= 0.8 - 1e-9 and (r2 / r).max() <= 1.2 + 1e-9


def test_augment_noise_and_outliers_change_points():
    rng = np.random.default_rng(1)
    pts, c, r, th, ph = cap_set(8, rng)
    cfg = AugmentConfig(
        noise_prob=1.0,
        noise_sigma_m=(0.004, 0.004),
        outlier_prob=1.0,
        rotate_deg=0.0,
        scale=(1.0, 1.0),
        translate_m=0.0,
    )
    p2, c2, *_ = augment_batch(pts, c, r, th, ph, cfg, rng)
    resid = np.abs(np.linalg.norm(p2 - c2[:, None, :], axis=2) - r[:, None])
    assert np.median(resid) > 0.001  # noise
    assert (resid > 0.02).sum(axis=1).min() >= 1  # at least one outlier per cloud


@pytest.mark.parametrize("frame", ["camera", "ray"])
def test_unit_targets_are_the_decoders_inverse(frame):
    from services.grasp_estimation.estimators import decode_pointnet, network_input, unit_targets

    rng = np.random.default_rng(2)
    pts, c, r, th, ph = cap_set(6, rng)
    centred, cc = network_input(pts, frame)
    np.testing.assert_allclose(centred.mean(axis=1), 0, atol=1e-6)
    unit = unit_targets(cc, c, r, th, ph, 0.05, frame)
    g = decode_pointnet(unit, cc, 0.05, input_frame=frame)
    np.testing.assert_allclose(g.centre_m, c, atol=1e-6)
    np.testing.assert_allclose(g.radius_m, r, atol=1e-6)
    np.testing.assert_allclose(g.theta_rad, th, atol=1e-5)
    np.testing.assert_allclose(g.phi_rad, ph, atol=1e-5)


def test_ray_frame_looks_straight_ahead():
    from services.grasp_estimation.estimators import network_input, ray_rotation, unit_targets

    rng = np.random.default_rng(5)
    pts, c, r, _, _ = cap_set(5, rng)
    R = ray_rotation(pts.mean(axis=1))
    np.testing.assert_allclose(
        R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    u = pts.mean(axis=1) / np.linalg.norm(pts.mean(axis=1), axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, u), np.tile([0, 0, 1.0], (5, 1)), atol=1e-7)
    # An unoccluded fruit is approached along its viewing ray (its visible centre lies on the ray to its
    # centre): in the ray frame its angles are 0 and its offset is straight ahead.
    v = c * 0.97
    th_v, ph_v = geometry.approach_angles(v, c)
    unit = unit_targets(v, c, r, th_v, ph_v, 0.05, "ray")
    np.testing.assert_allclose(unit[:, [0, 1, 4, 5]], 0, atol=1e-6)
    assert (unit[:, 2] > 0).all()
    assert network_input(pts, "ray")[0].shape == pts.shape


def test_sample_points_draws_real_points_without_repeats():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(4, 300, 3)).astype(np.float32)
    counts = np.array([300, 250, 200, 220])
    pts[1, 250:] = 99.0  # padding must never be drawn
    out = sample_points(pts, counts, 200, rng)
    assert out.shape == (4, 200, 3) and (out[1] != 99.0).all()
    for b in range(4):
        assert len(np.unique(out[b], axis=0)) == 200


def _fake_pool(n, rng):
    pts, c, r, th, ph = cap_set(n, rng, n_points=260)
    data = {
        "points": pts,
        "counts": np.full(n, 260, np.int32),
        "centre": c,
        "radius": r,
        "theta": th,
        "phi": ph,
        "visible_centre": pts.mean(axis=1),
    }
    return data


def test_train_and_export_smoke(tmp_path, monkeypatch):
    """A few steps on a fake pool, then export: ONNX parity with torch, metadata, the runtime estimator."""
    import exporters.pointnet.pool as pool_mod
    from exporters.pointnet.export import export
    from exporters.pointnet.train import DEFAULT_CONFIG, load_config, train
    from services.grasp_estimation.estimators import make_estimator

    rng = np.random.default_rng(4)
    fake = {"train": _fake_pool(64, rng), "val": {"normal": _fake_pool(16, rng)}}
    monkeypatch.setattr(pool_mod, "build_pool", lambda cfg, pre=None: fake)
    cfg = load_config(DEFAULT_CONFIG)
    cfg["train"].update(out_dir=str(tmp_path / "run"), max_steps=6, eval_every=3, batch_size=16)
    best = train(cfg)
    assert best.is_file() and (tmp_path / "run" / "log.jsonl").read_text().count("\n") == 2
    onnx_path = tmp_path / "pointnet.onnx"
    res = export(best, onnx_path)
    assert res["max_abs_diff"] < 1e-4 and res["bytes"] < 5 * 1024 * 1024
    est = make_estimator("pointnet", model_path=onnx_path)
    assert est.scale_m == pytest.approx(0.05) and est.n_points == 200
    for n in (1, 7):
        g = est.estimate(fake["val"]["normal"]["points"][:n, :200])
        assert g.centre_m.shape == (n, 3) and g.T_camera_grasp.shape == (n, 4, 4) and g.method == "pointnet"


def test_estimator_refuses_a_foreign_model(tmp_path):
    from exporters.onnx_common import write_metadata
    from exporters.pointnet.export import export
    from exporters.pointnet.model import PointNetGrasp, PointNetModelConfig
    from services.grasp_estimation.estimators import make_estimator
    from services.runtime.onnx_meta import ModelMetadataError

    model = PointNetGrasp(PointNetModelConfig(conv_widths=(8,), fc_widths=(8,)))
    ckpt = tmp_path / "c.pt"
    from dataclasses import asdict

    torch.save({"state_dict": model.state_dict(), "model_cfg": asdict(model.cfg), "n_points": 200}, ckpt)
    path = tmp_path / "m.onnx"
    export(ckpt, path)
    write_metadata(path, {"model": "dasnet"})
    with pytest.raises(ModelMetadataError, match="model"):
        make_estimator("pointnet", model_path=path)


SHIPPED = models_dir() / "pointnet.onnx"


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f"{SHIPPED} not present")
def test_shipped_model_size_metadata_and_quality():
    """The shipped model on fresh generator clouds (seeds outside the training pool)."""
    from services.grasp_estimation.estimators import make_estimator
    from services.offline.grasp.evaluate import preprocess_set, score_estimate
    from services.orchard_sim import make_fruit_clouds
    from services.runtime.onnx_meta import read_metadata

    assert SHIPPED.stat().st_size <= 5 * 1024 * 1024
    meta = read_metadata(SHIPPED)
    assert meta["model"] == "pointnet_grasp" and meta["n_points"] == 200 and "git_revision" in meta
    raw = make_fruit_clouds(40, "normal", seed=2_500_000)
    pts, rows, _ = preprocess_set(raw["points"], raw["counts"], 0)
    g = make_estimator("pointnet").estimate(pts)
    s = score_estimate(g, *(np.asarray(raw[k])[rows] for k in ("centre", "radius", "theta", "phi")))
    assert s["iou3d"] > 0.85 and s["orientation_error_deg"] < 5.0, s


def test_model_card_exists_when_model_shipped():
    if not SHIPPED.is_file():
        pytest.skip(f"{SHIPPED} not present")
    card = Path(SHIPPED).with_suffix(".md")
    assert card.is_file(), f"{card}: the model card is missing"
