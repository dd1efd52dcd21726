"""The incremental grid build (world-anchored per-cell state, only touched cells recomputed) gives
exactly the layers of the full build (the window recomputed from every voxel), for random MapUpdate
sequences with re-observations (with new cell fields or only new hits), new voxels, evictions, whole tiles appearing and vanishing, ground
refits, hits crossing ``min_hits``, ``full`` updates and a moving robot."""
from __future__ import annotations

import numpy as np
import pytest
from test_grid_store import apply_to_model

from common.frames import MapUpdate
from services.grid_publisher.grid import GridBuilder, GridSettings
from services.grid_publisher.ground import GroundSettings
from services.grid_publisher.layers import LAYERS

CLASSES = ["Grass", "Vegetation", "Track", "Building", "Pedestrian", "Obstacle", "Other"]


def _update(rng, ijk, seq, vs, evicted=None, full=False, hits_max=1) -> MapUpdate:
    ijk = np.asarray(ijk, np.int32).reshape(-1, 3)
    m = len(ijk)
    dens = rng.choice(np.array([0.0, 20.0, 20.0, 2400.0, 700.0], np.float32), m)  # ties on purpose
    return MapUpdate(robot="r1", seq=seq, stamp_ns=seq, frame_id="world", voxel_size_m=vs, ijk=ijk,
                     hits=rng.integers(1, hits_max + 1, m).astype(np.uint32), density_kg_m2=dens, density_raised_kg_m2=dens, spectral_points=np.ones(m, np.float32),
                     density_max_kg_m2=dens,
                     density_mean_kg_m2=dens, p_plants=rng.choice(np.array([0.1, 0.5, 0.9], np.float32), m),
                     class_id=rng.integers(0, len(CLASSES), m).astype(np.uint8), last_seen_ns=np.zeros(m, np.int64),
                     evicted_ijk=np.zeros((0, 3), np.int32) if evicted is None else np.asarray(evicted, np.int32).reshape(-1, 3),
                     class_names=CLASSES, full=full,
                     # beam counts: solid (many stopped) and porous voxels, with and without evidence
                     beam_through=rng.choice(np.array([0, 1, 6], np.uint32), m),
                     beam_stopped=rng.choice(np.array([0, 3, 20], np.uint32), m))


def _field(rng, x0, x1, y0, y1, vs):
    """Ground voxels of a sloped, bumpy field 1–2 voxels thick, plus obstacle columns on it."""
    i, j = np.meshgrid(np.arange(int(x0 / vs), int(x1 / vs)), np.arange(int(y0 / vs), int(y1 / vs)), indexing="ij")
    i, j = i.ravel(), j.ravel()
    x, y = (i + 0.5) * vs, (j + 0.5) * vs
    z = 0.08 * x - 0.05 * y + 0.1 * np.sin(x / 2.0) + rng.normal(scale=0.04, size=x.shape)
    k = np.floor(z / vs).astype(np.int64)
    g = np.stack([i, j, k], axis=1)
    thick = g[rng.random(len(g)) < 0.4] + [0, 0, 1]
    cols = g[rng.choice(len(g), max(1, len(g) // 40), replace=False)]
    obst = np.concatenate([cols + [0, 0, h] for h in range(2, int(1.6 / vs))])
    obst = obst[rng.random(len(obst)) < 0.7]
    return np.concatenate([g, thick, obst])


def _assert_same(b: GridBuilder, robot) -> None:
    o_inc, inc = b.build(robot)
    o_full, full = b.full_layers(robot)
    np.testing.assert_array_equal(o_inc, o_full)
    for k in LAYERS:
        np.testing.assert_array_equal(inc[k], full[k], err_msg=f"layer {k}")


def _reobserved(b: GridBuilder, sel: np.ndarray, seq: int, hits_add: int = 1, **changes) -> MapUpdate:
    """The voxels ``sel`` (indices in key order) seen again: hits + ``hits_add``, a new last-seen time
    and mean density, and the cell fields as stored unless ``changes`` gives new ones."""
    st = b.store
    f = {"density_kg_m2": st.density[sel], "density_raised_kg_m2": st.density_up[sel], "spectral_points": st.weight[sel],
         "p_plants": st.p_plants[sel], "class_id": st.class_id[sel]}
    f.update({k: np.asarray(v, f[k].dtype) for k, v in changes.items()})
    if "density_kg_m2" in changes:
        f["density_raised_kg_m2"] = f["density_kg_m2"]
    f["density_max_kg_m2"] = f["density_kg_m2"]
    m = len(sel)
    return MapUpdate(robot="r1", seq=seq, stamp_ns=seq, frame_id="world", voxel_size_m=st.voxel_size_m, ijk=st.ijk()[sel],
                     hits=(st.hits[sel] + hits_add).astype(np.uint32), density_mean_kg_m2=np.full(m, 3.0, np.float32),
                     last_seen_ns=np.full(m, 10**9 * seq, np.int64), evicted_ijk=np.zeros((0, 3), np.int32),
                     class_names=CLASSES, beam_through=st.col("through")[sel], beam_stopped=st.col("stopped")[sel], **f)


@pytest.mark.parametrize(("vs", "res", "min_hits", "tol"), [(0.1, 0.1, 1, None), (0.2, 0.1, 1, None),
                                                            (0.1, 0.1, 2, None), (0.1, 0.1, 1, 0.15)])
def test_incremental_layers_equal_the_full_build_for_random_update_sequences(vs, res, min_hits, tol):
    rng = np.random.default_rng(int(vs * 100) + min_hits)
    s = GridSettings(size_m=8.0, resolution_m=res, robot_height_m=1.0, unknown_kg_m2=250.0, ground_tol_m=tol,
                     min_hits=min_hits, ground_refit_s=0.0, solid_core_min_beams=8,  # rims from the random counts
                     ground=GroundSettings(tile_m=2.0, min_columns=15, refit_change=0.02))
    b = GridBuilder(s)
    world = _field(rng, -6, 6, -6, 6, vs)
    hm = 3 if min_hits > 1 else 1
    b.apply(_update(rng, world, 0, vs, hits_max=hm))
    robot = np.array([0.0, 0.0])
    _assert_same(b, robot)
    seq = 1
    for step in range(25):
        have = b.store.ijk().astype(np.int64)
        kind = step % 5
        re = have[rng.random(len(have)) < 0.05]                      # re-observed (new attributes, hits)
        new = _field(rng, *(rng.uniform(-8, 6, 2).repeat(2) + [0, 3, 0, 3]), vs)  # a new patch, maybe a new tile
        new = new[rng.random(len(new)) < 0.5]
        ev = have[rng.random(len(have)) < (0.02 if kind else 0.3)]   # now and then a big eviction
        if kind == 3:  # a whole region vanishes: its tiles lose their planes
            x = (have[:, 0] + 0.5) * vs
            ev = np.concatenate([ev, have[x > 3.0]])
        ev = np.concatenate([ev, [[999, 999, 0]]])                   # evicting an unknown voxel is harmless
        for part in np.array_split(np.concatenate([re, new]), 1 + step % 3):  # several updates per build
            b.apply(_update(rng, part, seq, vs, hits_max=hm))
            seq += 1
        b.apply(_reobserved(b, np.flatnonzero(rng.random(len(b.store)) < 0.1), seq, hits_add=int(rng.integers(0, 2))))
        seq += 1  # seen again, nothing new (hits may cross min_hits)
        b.apply(_update(rng, np.zeros((0, 3)), seq, vs, evicted=ev))
        seq += 1
        robot = robot + rng.uniform(-1.2, 1.2, 2)
        _assert_same(b, robot)
        assert b.cells_recomputed > 0
        if step == 17:  # a full update replaces the map
            b.apply(_update(rng, _field(rng, -4, 4, -4, 4, vs), seq, vs, full=True, hits_max=hm))
            seq += 1
            _assert_same(b, robot)
    assert b.ground.fits > 10  # planes were refitted along the way
    # the neighbours' LiDAR cue took part (rim columns beside solid cores raised above their own density;
    # with 0.2 m voxels on 0.1 m cells a core's neighbours share its voxels: cores themselves)
    assert vs > res or (b.world.a["density_kg_m2"] != b.world.a["density_own"]).any()


def test_a_build_without_changes_recomputes_nothing_and_a_small_update_only_its_cells():
    rng = np.random.default_rng(5)
    b = GridBuilder(GridSettings(size_m=8.0, ground_refit_s=1e9, ground=GroundSettings(tile_m=2.0, min_columns=15)))
    b.apply(_update(rng, _field(rng, -5, 5, -5, 5, 0.1), 0, 0.1))
    b.build(np.zeros(2))
    b.build(np.array([0.3, 0.2]))
    assert b.cells_recomputed == 0
    have = b.store.ijk()
    obst = have[have[:, 2] > 8][:5]  # re-observed obstacle voxels: same set of voxels, bands unchanged
    b.apply(_update(rng, obst, 1, 0.1))
    _assert_same(b, np.array([0.3, 0.2]))
    assert 0 < b.cells_recomputed <= 5


@pytest.mark.parametrize("min_hits", [1, 2])
def test_a_reobservation_that_changes_no_cell_field_recomputes_no_cell(min_hits):
    """Most voxels of a map update were only seen again (hits, last-seen time, mean density): no
    layer reads those, so no cell is recomputed, and the layers stay the full build's. A change of a
    cell field, or hits crossing ``min_hits``, recomputes the cells of that voxel."""
    rng = np.random.default_rng(8)
    # evidence_prior_points=0: the densities below are the pooled evidence exactly, without the prior
    # solid_evidence_min_beams=0: the random beam counts of _update would make some columns solids
    b = GridBuilder(GridSettings(size_m=8.0, min_hits=min_hits, ground_refit_s=0.0, evidence_prior_points=0.0,
                                 solid_evidence_min_beams=0, ground=GroundSettings(tile_m=2.0, min_columns=15)))
    up = _update(rng, _field(rng, -5, 5, -5, 5, 0.1), 0, 0.1)
    up.hits[:] = 5  # all members whatever min_hits is
    b.apply(up)
    robot = np.array([0.2, -0.1])
    b.build(robot)
    fits = b.ground.fits
    everything = np.arange(len(b.store))
    b.apply(_reobserved(b, everything, 1))
    b.build(robot)
    assert b.cells_recomputed == 0 and b.ground.fits == fits  # no cell, no ground tile touched
    _assert_same(b, robot)
    ijk = b.store.ijk()
    x, y, z = ((ijk + 0.5) * 0.1).T
    h = z - b.ground.height(x, y)
    obst = np.flatnonzero((h > 0.4) & (h < 0.8) & (np.hypot(x - robot[0], y - robot[1]) < 3))[:1]  # gets denser
    i, j = ijk[obst[0], :2]
    origin, layers = b.build(robot)
    c, r = np.floor(((np.array([i, j]) + 0.5) * 0.1 - origin) / 0.1).astype(int)
    before = layers["density_kg_m2"][r, c]
    new = before + 1234.0  # denser than the column's pooled evidence was: the column's density rises
    b.apply(_reobserved(b, obst, 2, density_kg_m2=[new]))
    origin, layers = b.build(robot)
    assert 0 < b.cells_recomputed <= 4
    _assert_same(b, robot)
    assert layers["density_kg_m2"][r, c] > before
    if min_hits > 1:  # a dense voxel seen once (not a member: no cell changes), then again (a member)
        gx, gy = robot + 1.05
        k = int(np.floor((float(b.ground.height(np.array([gx]), np.array([gy]))[0]) + 0.6) / 0.1))
        spot = np.array([[int(np.floor(gx / 0.1)), int(np.floor(gy / 0.1)), k]], np.int32)
        one = _update(rng, spot, 3, 0.1)
        one.hits[:], one.density_kg_m2[:] = 1, 2000.0
        b.apply(one)
        origin, layers = b.build(robot)
        _assert_same(b, robot)
        cell = tuple(np.floor(((spot[0, 1::-1] + 0.5) * 0.1 - origin[::-1]) / 0.1).astype(int))  # (row, col)
        assert layers["density_kg_m2"][cell] < 2000.0
        sel = np.flatnonzero((b.store.ijk() == spot[0]).all(axis=1))
        b.apply(_reobserved(b, sel, 4))
        origin, layers = b.build(robot)
        assert b.cells_recomputed > 0 and layers["density_kg_m2"][cell] == 2000.0
        _assert_same(b, robot)


def test_the_voxel_store_matches_a_dictionary_of_voxels_over_random_updates_and_evictions():
    from services.grid_publisher.voxel_store import VoxelStore

    rng = np.random.default_rng(11)
    st, ref = VoxelStore(), {}
    for seq in range(40):
        ijk = rng.integers(-30, 30, (rng.integers(0, 400), 3))  # repeats inside an update: the last wins
        ev = rng.integers(-30, 30, (rng.integers(0, 200), 3))
        full = seq == 25
        up = _update(rng, ijk, seq, 0.1, evicted=ev, full=full, hits_max=4)
        st.apply(up, min_hits=2)
        ref = apply_to_model({} if full else ref, up, ijk, ev)
        assert np.all(np.diff(st.keys) > 0)
        got = {tuple(v): (float(d), float(p), int(c), int(h)) for v, d, p, c, h in
               zip(st.ijk().tolist(), st.density, st.p_plants, st.class_id, st.hits, strict=True)}
        assert got == ref


def test_dirty_ground_tiles_are_refitted_a_few_per_build_nearest_the_robot_first():
    """A refit of every dirty tile at once made one build in ~20 many times slower in the pipeline; the
    queued tiles are refitted ``ground_refit_tiles`` per build, nearest the robot first, until none
    is left, and the layers stay exactly the full build's all along."""
    rng = np.random.default_rng(3)
    b = GridBuilder(GridSettings(size_m=8.0, ground_refit_s=0.0, ground_refit_tiles=2,
                                 ground=GroundSettings(tile_m=2.0, min_columns=15)))
    field = _field(rng, -6, 6, -6, 6, 0.1)
    sparse = field[(field[:, 0] % 3 == 0)]  # a third of the columns first: every tile then gains many
    b.apply(_update(rng, sparse, 0, 0.1))
    b.build(np.zeros(2))
    n_tiles = len(b.ground.columns)
    assert n_tiles == 36
    before = dict(b.ground.columns)
    b.apply(_update(rng, field[(field[:, 0] % 3 != 0)], 1, 0.1))
    fits = b.ground.fits
    _assert_same(b, np.zeros(2))
    refitted = {t for t, n in b.ground.columns.items() if n != before[t]}
    assert b.ground.fits - fits == 2 and refitted <= {(-1, -1), (-1, 0), (0, -1), (0, 0)}  # the 4 around (0, 0)
    builds = 1
    while b.refit.queue:
        fits = b.ground.fits
        _assert_same(b, np.zeros(2))
        assert b.ground.fits - fits <= 2
        builds += 1
    assert builds == n_tiles // 2
    assert all(b.ground.columns[t] != before[t] for t in before)  # every tile got its refit
