"""Grid core on synthetic MapUpdates: sloped ground removed, obstacle column max taken, unknown = mass."""
from __future__ import annotations

import numpy as np
import pytest

from common.codec import FrameError
from common.frames import MapUpdate
from services.grid_publisher.grid import GridBuilder, GridSettings
from services.grid_publisher.layers import fill_value
from services.grid_publisher.voxel_store import VoxelStore

VS = 0.1


def update(ijk, density, seq=0, p_plants=None, class_id=None, evicted=None, full=False, vs=VS) -> MapUpdate:
    ijk = np.asarray(ijk, np.int32).reshape(-1, 3)
    m = len(ijk)
    density = np.broadcast_to(np.asarray(density, np.float32), (m,)).copy()
    return MapUpdate(robot="r1", seq=seq, stamp_ns=seq, frame_id="world", voxel_size_m=vs, ijk=ijk,
                     hits=np.ones(m, np.uint32), density_kg_m2=density, density_raised_kg_m2=density,
                     spectral_points=np.ones(m, np.float32), density_max_kg_m2=density, density_mean_kg_m2=density,
                     p_plants=np.broadcast_to(np.float32(0.5 if p_plants is None else p_plants), (m,)).copy(),
                     class_id=np.broadcast_to(np.uint8(0 if class_id is None else class_id), (m,)).copy(),
                     last_seen_ns=np.zeros(m, np.int64),
                     evicted_ijk=np.zeros((0, 3), np.int32) if evicted is None else np.asarray(evicted, np.int32).reshape(-1, 3),
                     class_names=["Grass", "Vegetation", "Track", "Building", "Pedestrian", "Obstacle", "Other"], full=full)


def sloped_ground(x0, x1, y0, y1, slope_x=0.15, slope_y=-0.08, rng=None):
    """Voxels of a sloped, slightly bumpy field: z = slope_x x + slope_y y (+ noise), world metres."""
    i, j = np.meshgrid(np.arange(int(x0 / VS), int(x1 / VS)), np.arange(int(y0 / VS), int(y1 / VS)), indexing="ij")
    x, y = (i.ravel() + 0.5) * VS, (j.ravel() + 0.5) * VS
    z = slope_x * x + slope_y * y
    if rng is not None:
        z = z + rng.normal(scale=0.01, size=z.shape)
    k = np.floor(z / VS).astype(int)
    return np.stack([i.ravel(), j.ravel(), k], axis=1), x, y


def test_sloped_ground_is_removed_an_obstacle_column_takes_its_evidence_and_unknown_is_the_mass():
    rng = np.random.default_rng(0)
    ground, gx, gy = sloped_ground(-8, 8, -8, 4, rng=rng)  # y in [4, 8) never observed
    # a tree at (2.05, 1.05): a column from the ground to 3 m; trunk 2400, canopy above 1 m ignored
    zg = 0.15 * 2.05 - 0.08 * 1.05
    kg = int(np.floor(zg / VS))
    col = np.array([[20, 10, k] for k in range(kg + 1, kg + 30)])
    dens = np.full(len(col), 2400.0)  # a solid trunk
    dens[25:] = 9999.0  # canopy above the robot's height: must be ignored
    grass = np.array([[-30, -20, int(np.floor((0.15 * -2.95 - 0.08 * -1.95) / VS)) + 2]])  # 15-25 cm above ground
    # one spectral point per voxel here: the evidence alone (no prior) so the figures are the classes'
    b = GridBuilder(GridSettings(size_m=12.0, resolution_m=0.1, robot_height_m=1.5, unknown_kg_m2=250.0,
                                 evidence_prior_points=0.0))
    b.apply(update(ground, 0.0, seq=0, class_id=2))
    b.apply(update(col, dens, seq=1, class_id=1, p_plants=0.9))
    b.apply(update(grass, 20.0, seq=2, class_id=0, p_plants=0.95))
    origin, L = b.build(np.array([0.0, 0.0]))
    assert L["density_kg_m2"].shape == (120, 120)
    np.testing.assert_allclose(origin, [-6.0, -6.0])

    def cell(x, y):
        return int(np.floor((y - origin[1]) / 0.1)), int(np.floor((x - origin[0]) / 0.1))

    d = L["density_kg_m2"]
    assert d[cell(2.05, 1.05)] == pytest.approx(2400.0)          # the column's evidence, canopy ignored
    assert d[cell(-2.95, -1.95)] == pytest.approx(20.0)           # grass above the ground tolerance
    assert L["class"][cell(2.05, 1.05)] == 1 and L["p_plants"][cell(-2.95, -1.95)] == pytest.approx(0.95)
    assert 1.0 < L["max_height"][cell(2.05, 1.05)] <= 1.5 + VS
    # every other observed cell is bare ground on the slope (ground removed at 15 % / 8 % slopes)
    seen = L["known"] > 0
    others = seen.copy()
    others[cell(2.05, 1.05)] = others[cell(-2.95, -1.95)] = False
    assert others.sum() > 0.9 * 120 * 100 and np.all(d[others] == 0.0)
    assert np.all(L["class"][others] == 2)
    # the unobserved band y >= 4 keeps the robot mass as density
    r_unseen = cell(0.0, 5.0)[0]
    assert np.all(d[r_unseen:, :] == 250.0) and np.all(L["known"][r_unseen:, :] == 0)
    assert np.all(L["class"][r_unseen:, :] == -1)
    # the ground model follows the slope
    r, c = cell(-5.0, -5.0)
    assert L["ground_z"][r, c] == pytest.approx(0.15 * -4.95 - 0.08 * -4.95, abs=0.06)


def _column_update(density, weight, seq, x_i=0, density_raised=None):
    """A column of voxels at (x_i, 0), 0.3 m and more above a flat ground at z = 0, one per value."""
    up = update([[x_i, 0, 3 + k] for k in range(len(density))], np.nan_to_num(np.asarray(density, np.float32), nan=2400.0),
                seq=seq)
    w = np.asarray(weight, np.float32)
    raised = np.asarray(density if density_raised is None else density_raised, np.float32)
    return up.model_copy(update={"spectral_points": w, "density_kg_m2": np.asarray(density, np.float32),
                                 "density_raised_kg_m2": raised})


def test_a_column_is_judged_on_its_pooled_spectral_evidence_and_points_without_one_add_only_geometry():
    """Eq. 4 on the column's pooled evidence, with the unclassified density as a prior worth
    ``evidence_prior_points`` spectral points (8 by default; 0 = the evidence alone)."""
    ground, _, _ = sloped_ground(-4, 4, -4, 4, slope_x=0.0, slope_y=0.0)
    nan = np.nan
    columns = [
        # tall grass with one voxel whose two spectra read as solid: 18 spectral points
        ([20.0] * 8 + [2400.0], [2.0] * 9, None, 5),
        # a post: every voxel solid, 18 spectral points
        ([2400.0] * 9, [2.0] * 9, None, 10),
        # seen only by points without a spectrum: unclassified
        ([nan] * 6, [0.0] * 6, None, 15),
        # grass whose upper voxels had no spectrum: the evidence there wins over the missing evidence
        ([20.0] + [nan] * 5, [3.0] + [0.0] * 5, None, 20),
        # a voxel above the ground whose spectra read as track (soil seen through a gap): set aside up there
        ([2400.0, 20.0], [2.0, 2.0], [nan, 20.0], 25),
        # a grass top whose only two spectra were mixed pixels reading solid (the pixel saw what lay behind)
        ([2400.0], [2.0], None, -20),
    ]

    def build(k: float, unclassified: float | None = None):
        b = GridBuilder(GridSettings(size_m=6.0, resolution_m=0.1, robot_height_m=1.5, unknown_kg_m2=250.0,
                                     unclassified_kg_m2=unclassified, evidence_prior_points=k))
        b.apply(update(ground, 0.0, seq=0, class_id=2))
        for seq, (dens, w, raised, x_i) in enumerate(columns, start=1):
            b.apply(_column_update(dens, w, seq=seq, x_i=x_i, density_raised=raised))
        return b.build(np.zeros(2))

    origin, L = build(0.0)

    def at(i):
        return int(np.floor((0.05 - origin[1]) / 0.1)), int(np.floor((i * 0.1 + 0.05 - origin[0]) / 0.1))

    d, cl = L["density_kg_m2"], L["classified"]
    assert d[at(5)] == pytest.approx((8 * 20.0 + 2400.0) / 9) and d[at(5)] < 1000.0 and cl[at(5)] == 1.0
    assert d[at(10)] == pytest.approx(2400.0) and cl[at(10)] == 1.0
    assert d[at(15)] == pytest.approx(250.0) and cl[at(15)] == 0.0
    assert d[at(20)] == pytest.approx(20.0) and cl[at(20)] == 1.0
    assert d[at(25)] == pytest.approx(20.0)
    assert d[at(-20)] == pytest.approx(2400.0)  # the evidence alone: two mixed pixels make an obstacle
    assert d[at(-10)] == 0.0 and cl[at(-10)] == 1.0  # bare ground: seen, nothing to hit
    # the default prior: 8 points' worth of the unclassified density beside the evidence
    _, L = build(8.0)
    d, cl = L["density_kg_m2"], L["classified"]

    def post(num: float, w: float) -> float:
        return (num + 8 * 250.0) / (w + 8)

    assert d[at(5)] == pytest.approx(post(16 * 20.0 + 2 * 2400.0, 18)) and cl[at(5)] == 1.0
    assert d[at(10)] == pytest.approx(post(18 * 2400.0, 18)) and d[at(10)] >= 1000.0  # the post stays an obstacle
    assert d[at(15)] == pytest.approx(250.0) and cl[at(15)] == 0.0
    assert d[at(20)] == pytest.approx(post(3 * 20.0, 3))
    assert d[at(25)] == pytest.approx(post(2 * 20.0, 2))
    assert d[at(-20)] == pytest.approx(post(2 * 2400.0, 2)) and d[at(-20)] < 1000.0 and cl[at(-20)] == 1.0
    # an explicit unclassified density is the prior too
    _, L2 = build(8.0, unclassified=1500.0)
    assert L2["density_kg_m2"][at(15)] == pytest.approx(1500.0)
    assert L2["density_kg_m2"][at(-20)] == pytest.approx((2 * 2400.0 + 8 * 1500.0) / 10)


def test_evictions_and_changes_are_applied_and_full_replaces_everything():
    s = VoxelStore()
    s.apply(update([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [1.0, 2.0, 3.0]))
    s.apply(update([[1, 0, 0]], [5.0], seq=1, evicted=[[2, 0, 0]]))
    assert len(s) == 2 and dict(zip(map(tuple, s.ijk().tolist()), s.density.tolist(), strict=True)) == {(0, 0, 0): 1.0, (1, 0, 0): 5.0}
    s.apply(update([[7, 7, 7]], [9.0], seq=2, full=True))
    assert s.ijk().tolist() == [[7, 7, 7]]
    with pytest.raises(FrameError, match="beyond"):
        s.apply(update([[1 << 21, 0, 0]], [1.0], seq=3))
    assert s.ijk().tolist() == [[7, 7, 7]]  # a refused update leaves the map as it was


def test_an_evicted_obstacle_leaves_its_cell_and_a_tile_with_few_points_borrows_a_plane():
    ground, _, _ = sloped_ground(0, 10, 0, 5, slope_x=0.1, slope_y=0.0)
    b = GridBuilder(GridSettings(size_m=10.0, robot_height_m=1.0, unknown_kg_m2=300.0, evidence_prior_points=0.0))
    b.apply(update(ground, 0.0))
    # a sparse tile at x in [10, 15): three columns only, on the same slope, plus a box 0.5 m up
    sparse = np.array([[105, 10, int(np.floor(0.1 * 10.55 / VS))], [120, 20, int(np.floor(0.1 * 12.05 / VS))],
                       [140, 30, int(np.floor(0.1 * 14.05 / VS))]])
    box = np.array([[120, 12, int(np.floor((0.1 * 12.05 + 0.5) / VS))]])
    b.apply(update(sparse, 0.0, seq=1))
    b.apply(update(box, 2400.0, seq=2))
    origin, L = b.build(np.array([10.0, 2.5]))
    rc = (int(np.floor((1.25 - origin[1]) / 0.1)), int(np.floor((12.05 - origin[0]) / 0.1)))
    assert L["density_kg_m2"][rc] == 2400.0
    assert L["ground_z"][rc] == pytest.approx(0.1 * 12.05, abs=0.08)  # borrowed the neighbour's slope
    b.apply(update(np.zeros((0, 3)), 0.0, seq=3, evicted=box))
    _, L = b.build(np.array([10.0, 2.5]))
    assert L["density_kg_m2"][rc] == 300.0 and L["known"][rc] == 0  # nothing observed there any more
    assert fill_value("density_kg_m2", 300.0) == 300.0 and np.isnan(fill_value("ground_z", 300.0))


def test_ground_refit_with_no_points_is_a_no_op_not_an_error():
    """A map update that leaves no column points (everything evicted) used to raise in zip()."""
    from services.grid_publisher.ground import GroundModel, GroundSettings

    model = GroundModel(GroundSettings())
    model.refit(np.zeros((0, 3)))
    model.refit(np.zeros((0, 3)), tiles=set())
    assert model.fits == 0


def test_refits_of_some_tiles_leave_the_planes_a_full_resolve_gives_and_report_what_changed():
    """A refit resolves only the tiles near the refitted ones (borrowing reaches ``borrow_rings``
    tiles): after random refits of random tile sets (tiles with enough columns, sparse tiles that
    borrow, tiles that empty), ``planes`` equals a resolve of every tile, ``take_changed`` lists
    exactly the tiles whose plane differs from before, and ``height`` follows the new planes."""
    import copy

    from services.grid_publisher.ground import GroundModel, GroundSettings

    rng = np.random.default_rng(4)
    model = GroundModel(GroundSettings(tile_m=2.0, min_columns=30, borrow_rings=2, refit_change=0.0))
    for step in range(40):
        n = int(rng.integers(0, 4000))
        xy = rng.uniform(-12, 12, (n, 2))
        keep = rng.random(n) < np.where(np.hypot(*xy.T) < 6 + 6 * rng.random(), 1.0, 0.05)  # sparse rims borrow
        xy = xy[keep]
        z = 0.1 * xy[:, 0] * rng.uniform(-1, 1) - 0.05 * xy[:, 1] + rng.normal(scale=0.02, size=len(xy))
        pts = np.column_stack([xy, z])
        present = set(zip(*[a.tolist() for a in model.tile_of(pts[:, 0], pts[:, 1])], strict=True))
        known = sorted(present | set(model.level))
        tiles = None if step % 9 == 0 else {known[i] for i in rng.choice(len(known), min(len(known), 6), replace=False)} if known else set()
        before = {t: p.copy() for t, p in model.planes.items()}
        model.refit(pts, tiles)
        ref = copy.deepcopy(model)
        ref._resolve(None)
        assert set(model.planes) == set(ref.planes), step
        for t in ref.planes:
            np.testing.assert_array_equal(model.planes[t], ref.planes[t], err_msg=f"tile {t} step {step}")
        diff = {t for t in set(before) | set(model.planes)
                if t not in before or t not in model.planes or not np.array_equal(before[t], model.planes[t])}
        assert model.take_changed() == diff, step
        if model.planes:
            t = next(iter(model.planes))
            x, y = (np.array(t, float) + 0.5) * 2.0
            a, b, c, d = model.planes[t]
            assert model.height(np.array([x]), np.array([y]))[0] == pytest.approx(-(a * x + b * y + d) / c)
    assert model.fits > 50


def test_slope_and_step_layers_follow_the_ground_planes():
    """A 15 % / 8 % slope reads as atan(hypot(0.15, 0.08)) everywhere inside a tile; where two tiles'
    planes disagree (one tile lifted 0.3 m) the step layer shows it at their border."""
    ground, gx, gy = sloped_ground(-8, 8, -8, 8)
    b = GridBuilder(GridSettings(size_m=12.0, resolution_m=0.1, robot_height_m=1.5, unknown_kg_m2=250.0))
    b.apply(update(ground, 0.0, seq=0, class_id=2))
    origin, L = b.build(np.array([0.0, 0.0]))
    want = np.degrees(np.arctan(np.hypot(0.15, 0.08)))
    inner = np.isfinite(L["slope_deg"]) & (L["step_m"] < 0.05)
    assert inner.mean() > 0.9 and np.allclose(L["slope_deg"][inner], want, atol=0.5)
    lifted = ground.copy()
    lifted[(ground[:, 0] >= 0) & (ground[:, 0] < 50)] += [0, 0, 3]  # x in [0, 5): the tile column lifted 0.3 m
    b2 = GridBuilder(GridSettings(size_m=12.0, resolution_m=0.1, robot_height_m=1.5, unknown_kg_m2=250.0))
    b2.apply(update(lifted, 0.0, seq=0, class_id=2))
    origin, L2 = b2.build(np.array([0.0, 0.0]))
    col = int(np.floor((0.0 - origin[0]) / 0.1))  # the border x = 0
    assert np.nanmedian(L2["step_m"][:, col - 1:col + 1].max(axis=1)) > 0.2
    assert np.nanmedian(L2["step_m"][:, col + 10]) < 0.05


def test_ground_refit_takes_the_longest_waiting_tiles_first_then_the_nearest():
    """Tiles round a moving robot are dirty again at every queueing round; the far tile queued first
    must still get its turn (nearest first alone starved it for good)."""
    from services.grid_publisher.ground_refit import due_tiles

    far = (8, 8)
    near = [(0, 0), (0, 1), (1, 0), (1, 1), (-1, 0)]
    queue = {far, *near}
    queued_at = {far: 1, **{t: 2 for t in near}}
    got = due_tiles(queue, queued_at, np.array([2.5, 2.5]), 3, 5.0)
    assert got[0] == far and set(got[1:]) <= set(near) and len(got) == 3
    assert got[1] == (0, 0)  # among the same round, nearest the robot first
    assert sorted(due_tiles({far, (0, 0)}, queued_at, None, 8, 5.0)) == sorted([far, (0, 0)])  # few: all of them
