"""A row of overlapping stations (orchard_sim.row, the tree camera's row_slices): each station's tree
keeps its slice of the row, a frame shows the neighbours' edges, and apples picked before a camera
restart stay picked."""

from __future__ import annotations

import numpy as np

from services.camera_ingest.config import SyntheticSourceConfig
from services.camera_ingest.sources import TreeSource
from services.offline.harvest.row import row_sets


def _source(station: int, removed=()) -> TreeSource:
    cfg = SyntheticSourceConfig(
        mode="tree",
        width=160,
        height=120,
        scene="orchard",
        n_apples=[40, 60],
        seed=5,
        station_spacing_m=0.7,
        n_stations=3,
        row_slices=True,
        station=station,
        removed_ids=list(removed),
    )
    return TreeSource(cfg, clock=lambda: 0.0)


def test_overlapping_stations_see_their_neighbours_edges_and_each_apple_has_one_id():
    src = _source(1)
    truth = src.read().truth
    by_tree = {a.apple_id // 1000 for a in truth.apples if a.visible_fraction > 0.15}
    assert by_tree == {0, 1, 2}  # station 1 sees the edges of stations 0 and 2
    ids = [a.apple_id for a in truth.apples]
    assert len(ids) == len(set(ids))
    for a in truth.apples:  # every apple lies in its own station's slice of the row
        k = a.apple_id // 1000
        assert abs(a.centre_m[1] - (k * 0.7)) <= 0.35 + 1e-9
    # The same apple seen from station 0 is the same apple (id and place) as from station 1.
    t0 = _source(0).read().truth
    common = {a.apple_id for a in t0.apples} & {a.apple_id for a in truth.apples}
    assert common
    a0 = next(a for a in t0.apples if a.apple_id in common)
    a1 = next(a for a in truth.apples if a.apple_id == a0.apple_id)
    assert np.allclose(a0.centre_m, a1.centre_m)


def test_a_restarted_camera_keeps_the_apples_picked_before_off_the_tree():
    first = _source(0).read().truth
    gone = first.apples[0].apple_id
    again = _source(1, removed=[gone]).read().truth
    assert gone not in {a.apple_id for a in again.apples}


def test_row_settings_cover_the_row_with_the_workspace():
    from argparse import Namespace

    from services.pose_consumer.config import WorkspaceConfig

    sets = row_sets(Namespace(row=4, row_spacing_m=0.7), WorkspaceConfig())
    assert "synthetic.row_slices=true" in sets["camera_ingest"]
    hi = WorkspaceConfig().max_xyz_m[1] + 3 * 0.7
    assert (
        any(f"{hi}" in s for s in sets["pose_consumer"]) and sets["pose_consumer"] == sets["arm_controller"]
    )


def test_the_arms_home_moves_with_the_platform_so_a_pick_costs_the_same_at_every_station():
    """The arm's base rides on the platform: at station k its home is shifted k spacings along the row,
    and the same pick relative to the platform takes the same time as at station 0."""
    from argparse import Namespace

    from services.arm_controller.config import ArmControllerConfig
    from services.offline.harvest.row import station_arm_sets
    from services.runtime.config import load_config, parse_set_options
    from services.runtime.gripper import pick_duration_s

    args = Namespace(row=4, row_spacing_m=0.7, seed=100)
    T = np.eye(4)
    T[:3, 3] = [0.9, 0.1, 1.2]
    base = pick_duration_s(T, 0.04, ArmControllerConfig().spec)
    for k in range(4):
        sets = station_arm_sets(k, args)
        cfg = load_config(ArmControllerConfig, None, parse_set_options(sets))  # as the service parses them
        assert abs(cfg.spec.home_xyz_m[1] - ArmControllerConfig().spec.home_xyz_m[1] - k * 0.7) < 1e-9
        assert cfg.sim.seed == 100 + k
        Tk = T.copy()
        Tk[1, 3] += k * 0.7
        assert abs(pick_duration_s(Tk, 0.04, cfg.spec) - base) < 1e-9
    # Without the shift, station 3's pick pays the free move back along the row.
    T3 = T.copy()
    T3[1, 3] += 2.1
    assert pick_duration_s(T3, 0.04, ArmControllerConfig().spec) > base + 10
