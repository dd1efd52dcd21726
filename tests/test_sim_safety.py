"""tta sim --scenario safety: solid green things (painted post, tarpaulin, persons in green / khaki)
beside tall grass and bushes; their truth is ¬Plants, the grass's Plants (small, fast cases)."""
from __future__ import annotations

import numpy as np
import pytest

from common.config import CLASS_NAMES


@pytest.fixture(scope="module")
def safety():
    from replay.sim.scenarios import SimParams, make_scenario

    return make_scenario(SimParams(scenario="safety", seconds=1.0, seed=7, camera=False))


def _ids(scene, kind):
    return {o["name"]: o["object_ids"] for o in scene.layout["safety"][kind]}


def test_the_solid_green_things_are_not_plants_and_obstacles_in_the_truth_grid(safety):
    from replay.sim.truth import truth_grid

    scene = safety.scene
    solid = _ids(scene, "solid_green")
    assert set(solid) == {"green_post", "green_tarpaulin", "person_green", "person_khaki"}
    classes = {n: {scene.objects[i].class_name for i in ids} for n, ids in solid.items()}
    assert classes == {"green_post": {"Obstacle"}, "green_tarpaulin": {"Obstacle"},
                       "person_green": {"Pedestrian"}, "person_khaki": {"Pedestrian"}}
    g = truth_grid(scene, 0.1, 1.0)

    def cells(ids):
        X = g.origin_xy[0] + (np.arange(g.density_kg_m2.shape[1]) + 0.5) * 0.1
        Y = g.origin_xy[1] + (np.arange(g.density_kg_m2.shape[0]) + 0.5) * 0.1
        m = np.zeros(g.density_kg_m2.shape, bool)
        for i in ids:
            lo, hi = scene.objects[i].bbox
            m |= ((Y > lo[1]) & (Y < hi[1]))[:, None] & ((X > lo[0]) & (X < hi[0]))[None, :]
        return m

    for name, ids in solid.items():
        m = cells(ids) & (g.class_grid >= 0)
        assert m.sum() >= 2, name
        # every cell of the thing is ¬Plants, 2400 kg/m²: an obstacle
        assert set(np.unique(g.density_kg_m2[m])) == {2400.0}, name
        assert set(CLASS_NAMES[c] for c in np.unique(g.class_grid[m])) <= {"Obstacle", "Pedestrian"}, name
    for name, ids in _ids(scene, "tall_grass").items():
        m = cells(ids)
        grass = g.class_grid[m] == CLASS_NAMES.index("Grass")
        assert grass.mean() > 0.9, name
        assert set(np.unique(g.density_kg_m2[m][grass])) == {20.0}, name
    for name, ids in _ids(scene, "bushes").items():
        c = scene.objects[ids[0]].bbox.mean(0)[:2]
        r, col = ((c - g.origin_xy) / 0.1).astype(int)[::-1]
        assert CLASS_NAMES[g.class_grid[r, col]] == "Vegetation" and g.density_kg_m2[r, col] == 20.0, name


def test_their_spectra_are_the_pigment_model_and_measured_cloth_and_look_green(safety):
    from common.pigments import pigment_spectra
    from common.spectra import load_muufl
    from replay.sim.materials import WAVELENGTHS_NM

    scene = safety.scene
    wl = WAVELENGTHS_NM
    solid = _ids(scene, "solid_green")
    want = {"green_post": "green_paint", "green_tarpaulin": "green_tarpaulin", "person_green": "cloth_green",
            "person_khaki": "cloth_khaki"}
    for name, ids in solid.items():
        for i in ids:
            o, r = scene.objects[i], scene.object_reflectance[i]
            assert o.material == want[name]
            src = o.spectrum_source
            if src["source"] == "pigment_model":
                ref = pigment_spectra(src["family"], 1, src["seed"], wl)[:, 0]
            else:
                assert src == {**src, "source": "muufl", "material": "GreenCloth"}
                lw, R = load_muufl()["GreenCloth"]
                ref = R[np.searchsorted(lw, wl), src["sample"]]
            np.testing.assert_allclose(r, np.clip(ref, 0, 1), atol=1e-6, err_msg=o.name)
    band = lambda r, lo, hi: float(r[(wl >= lo) & (wl <= hi)].mean())  # noqa: E731
    for name in ("green_post", "green_tarpaulin", "person_green"):
        r = scene.object_reflectance[solid[name][0]]
        # green: more reflectance at 550 nm than at 450 and 650 nm
        assert band(r, 530, 570) > band(r, 440, 470) and band(r, 530, 570) > band(r, 640, 660), name


def test_the_lidar_sees_them_ahead_and_labels_them_not_plants(safety):
    from replay.sim.lidar import simulate_sweep

    sc = safety
    t = sc.params.seconds - 0.1 + sc.model.column_times_s()
    sw = simulate_sweep(sc.scene, sc.model, sc.T_world_lidar(t), np.random.default_rng(3), t)
    labels = sc.scene.class_ids[sw.object_id]
    for name, ids in _ids(sc.scene, "solid_green").items():
        hit = np.isin(sw.object_id, ids)
        assert hit.sum() >= 5, name
        assert set(CLASS_NAMES[c] for c in np.unique(labels[hit])) <= {"Obstacle", "Pedestrian"}, name
    grass = np.isin(sw.object_id, [i for ids in _ids(sc.scene, "tall_grass").values() for i in ids])
    assert grass.sum() > 50 and (labels[grass] == CLASS_NAMES.index("Grass")).all()


def test_the_safety_scene_has_no_walker_and_refuses_track_vegetation(safety):
    from replay.sim.scenarios import SimParams, make_scenario

    assert safety.params.walker and not safety.scene.movers

    with pytest.raises(ValueError, match="track_vegetation"):
        make_scenario(SimParams(scenario="safety", seconds=1.0, track_vegetation=True, camera=False))


def test_the_bench_footprint_covers_what_lies_under_the_robot_rectangle():
    from deploy.bench_safety import _footprint_hits

    path = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])  # along +x
    assert _footprint_hits(path, np.array([[1.5, 0.35]]), 1.2, 0.8)      # ahead of the last pose, inside its half width
    assert not _footprint_hits(path, np.array([[1.7, 0.0]]), 1.2, 0.8)   # beyond the last pose's front
    assert not _footprint_hits(path, np.array([[0.5, 0.45]]), 1.2, 0.8)  # beside
    turned = np.array([[0.0, 0.0, np.pi / 2]])
    assert _footprint_hits(turned, np.array([[0.0, 0.55]]), 1.2, 0.8) and not _footprint_hits(turned, np.array([[0.55, 0.0]]), 1.2, 0.8)
    assert not _footprint_hits(path, np.zeros((0, 2)), 1.2, 0.8)


def test_rescoring_recorded_grids_applies_the_scorers_veto_and_its_options():
    from common.frames import Grid
    from deploy.bench_safety import rescored

    d = np.full((120, 120), 20.0, np.float32)  # grass; the robot (LiDAR at 0, 0) looks along +x
    d[58:62, 60:62] = 2400.0                   # a post 3.0–3.2 m ahead, on the straight arc
    g = Grid(robot="r1", seq=4, stamp_ns=10, frame_id="world", origin_xy=np.array([-3.0, -6.0]), resolution_m=0.1,
             layers={"density_kg_m2": d, "known": np.ones_like(d)}, robot_xy_yaw=np.array([0.0, 0.0, 0.0]))
    on, off = rescored([g], {})[0], rescored([g], {"veto_kg_m2": "none"})[0]
    assert on.grid_seq == off.grid_seq == 4 and np.array_equal(on.alpha, off.alpha)
    assert off.obstacle_cells is None and on.obstacle_cells[3] > 0  # the straight arc (#3) sweeps the post
    assert on.chosen >= 0 and on.obstacle_cells[on.chosen] == 0
