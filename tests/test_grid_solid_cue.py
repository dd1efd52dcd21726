"""The LiDAR-geometry cue of columns without spectral evidence (services/grid_publisher/grid.py
``solid_columns``, the keeper's beam counts of services/map_keeper/clearing.py): a solid post seen only
by the LiDAR stops the beams aimed at it and is an obstacle; a grass tuft seen only by the LiDAR lets a
good part of them through and stays unclassified; with spectral evidence, a column that stops enough
beams is a solid still (a green-painted post), and a porous one keeps what its spectrum says."""
from __future__ import annotations

import numpy as np

from common.config import PAPER_CLASSES
from common.frames import DensityCloud, MapUpdate
from common.voxel_index import pack_ijk, unpack_keys
from services.grid_publisher.grid import GridBuilder, GridSettings, neighbour_solids, solid_columns
from services.map_keeper.clearing import STOPPED, THROUGH, ClearingSettings, RangeImage
from services.map_keeper.keeper import KeeperSettings, MapKeeper

C = len(PAPER_CLASSES)
NAMES = [c.name for c in PAPER_CLASSES]
FLOOR = -1.05  # the floor, 1.05 m below the sensor (LiDAR frame = world frame but for x)
POST_XY, POST_R = (6.0, -0.5), 0.06  # a wooden post, 6 cm radius, 1.35 m tall
TUFT = ((6.0, 6.4), (0.6, 1.0), (FLOOR, FLOOR + 0.6))  # a tall-grass tuft, 0.4 × 0.4 × 0.6 m
TUFT_TRANSMISSION, TUFT_DEPTH = 0.55, 0.3  # the simulator's tall grass: a beam entering it passes with 0.55


def _beams(rng: np.random.Generator) -> np.ndarray:
    """Unit directions of an XT-32-like scan (rings 1° apart, 0.18° azimuth steps, ±25° round +x,
    a random azimuth phase per scan as a spinning sensor has)."""
    az0 = rng.uniform(0.0, 0.18)
    az, el = np.meshgrid(np.radians(np.arange(-25.0, 25.0, 0.18) + az0), np.radians(np.arange(-16.0, 15.5, 1.0)))
    return np.column_stack([(np.cos(el) * np.cos(az)).ravel(), (np.cos(el) * np.sin(az)).ravel(), np.sin(el).ravel()])


def _box(o: np.ndarray, d: np.ndarray, box) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit range of rays ``o + t d`` through an axis-aligned box (inf, inf where they miss it)."""
    lo, hi = np.array([b[0] for b in box]), np.array([b[1] for b in box])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    tn, tf = np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tf >= tn) & (tf > 0)
    return np.where(hit, np.maximum(tn, 0), np.inf), np.where(hit, tf, np.inf)


def _scan(x_sensor: float, rng: np.random.Generator, post: bool = True, tuft: bool = True) -> np.ndarray:
    """One scan's returns (LiDAR frame) from a sensor at world (x_sensor, 0, 0): the wall at x = 14 m,
    the floor, the opaque post (first surface), the porous tuft (a beam entering it passes through
    with TUFT_TRANSMISSION, or returns from a blade up to TUFT_DEPTH inside); 2 cm range noise."""
    with np.errstate(invalid="ignore", divide="ignore"):  # rays that miss a shape: inf ranges
        return _trace(np.array([x_sensor, 0.0, 0.0]), _beams(rng), rng, post, tuft)


def _trace(o: np.ndarray, d: np.ndarray, rng: np.random.Generator, post: bool, tuft: bool) -> np.ndarray:
    x_sensor = o[0]
    t = np.minimum((14.0 - x_sensor) / d[:, 0], np.where(d[:, 2] < 0, FLOOR / np.minimum(d[:, 2], -1e-9), np.inf))
    if post:  # ray-cylinder (vertical axis) intersection, the near side, below the post's top
        px, py = o[0] - POST_XY[0], o[1] - POST_XY[1]
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (px * d[:, 0] + py * d[:, 1])
        disc = b * b - 4 * a * (px * px + py * py - POST_R ** 2)
        tc = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        ok = (tc > 0) & (tc * d[:, 2] <= 0.3)
        t = np.where(ok, np.minimum(t, tc), t)
    if tuft:
        tn, tf = _box(o, d, TUFT)
        enters = np.isfinite(tn) & (tn < t)
        blade = enters & (rng.random(len(d)) >= TUFT_TRANSMISSION)
        tb = tn + rng.random(len(d)) * np.minimum(TUFT_DEPTH, np.minimum(tf, t) - tn)
        t = np.where(blade, tb, t)
    t = t + rng.normal(scale=0.02, size=len(t))
    return (d * t[:, None])[np.isfinite(t)]


def _cloud(points: np.ndarray, seq: int, x_sensor: float, spectrum: str | None = None) -> DensityCloud:
    """``points`` (LiDAR frame) without a spectrum, or all with ``spectrum``'s class."""
    n = len(points)
    T = np.eye(4)
    T[0, 3] = x_sensor
    cp = np.zeros((n, C), np.float32)
    if spectrum is not None:
        cp[:, NAMES.index(spectrum)] = 1.0
    return DensityCloud(robot="r1", seq=seq, stamp_ns=seq * 100_000_000, frame_id="lidar",
                        points=points.astype(np.float32), density_kg_m2=np.full(n, 2400.0, np.float32),
                        class_prob=cp, class_names=NAMES, index=np.zeros(n, np.float32),
                        in_fov=np.full(n, spectrum is not None), T_world_lidar=T)


def _drive(spectrum: str | None = None, scans: int = 30, seed: int = 0) -> MapKeeper:
    """The sensor drives from x = 0 towards the post and the tuft at 1 m/s (10 Hz scans)."""
    rng = np.random.default_rng(seed)
    k = MapKeeper(KeeperSettings(), list(PAPER_CLASSES))
    for s in range(scans):
        xs = 0.1 * s
        k.ingest(_cloud(_scan(xs, rng), s, xs, spectrum))
    return k


def _update(k: MapKeeper) -> MapUpdate:
    v = k.map.everything()
    return MapUpdate(robot="r1", seq=0, stamp_ns=0, frame_id="world", voxel_size_m=0.1, ijk=v.ijk, hits=v.hits,
                     density_kg_m2=v.density_kg_m2, density_raised_kg_m2=v.density_raised_kg_m2,
                     spectral_points=v.spectral_points, density_max_kg_m2=v.density_max_kg_m2,
                     density_mean_kg_m2=v.density_mean_kg_m2, p_plants=v.p_plants, class_id=v.class_id,
                     last_seen_ns=v.last_seen_ns, beam_through=v.beam_through, beam_stopped=v.beam_stopped,
                     evicted_ijk=np.zeros((0, 3), np.int32), class_names=NAMES)


def _grid(up: MapUpdate, **settings) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    b = GridBuilder(GridSettings(robot_height_m=1.0, **settings))
    b.apply(up)
    return b.build(np.array([5.0, 0.0]))


def _cells(origin: np.ndarray, layers: dict, x: tuple[float, float], y: tuple[float, float]) -> dict[str, np.ndarray]:
    """The layers' values in the cells whose centres lie in [x0, x1] × [y0, y1] (world metres)."""
    n = layers["known"].shape[0]
    cx, cy = origin[0] + (np.arange(n) + 0.5) * 0.1, origin[1] + (np.arange(n) + 0.5) * 0.1
    r, c = np.flatnonzero((cy >= y[0]) & (cy <= y[1])), np.flatnonzero((cx >= x[0]) & (cx <= x[1]))
    return {k: a[np.ix_(r, c)].ravel() for k, a in layers.items()}


def _post(origin, layers):
    return _cells(origin, layers, (POST_XY[0] - 0.1, POST_XY[0] + 0.1), (POST_XY[1] - 0.1, POST_XY[1] + 0.1))


def _tuft(origin, layers):
    return _cells(origin, layers, TUFT[0], TUFT[1])


def test_the_beam_test_sees_through_the_air_in_front_of_a_wall_and_stops_at_its_surface():
    T = np.eye(4)
    T[2, 3] = 0.05  # voxels k = 0 on the horizontal ring
    rng = np.random.default_rng(1)
    d = _beams(rng)
    pts = d * ((15.0 / d[:, 0]))[:, None]
    img = RangeImage(pts, ClearingSettings())
    # 5 m in front of the wall at x = 15: through; the voxels holding its surface (centres 14.95,
    # 15.05): stopped; 2 m behind it: hidden, nothing learnt
    got = img.beam_test(pack_ijk(np.array([[50, 0, 0], [149, 0, 0], [150, 0, 0], [170, 0, 0]])), 0.1, T)
    assert got.tolist() == [THROUGH, STOPPED, STOPPED, 0]


def test_solid_columns_pool_the_beams_of_a_column_and_need_enough_of_them():
    cell = np.array([0, 0, 1, 1, 2, 3])
    through = np.array([0, 1, 3, 2, 0, 0])
    stopped = np.array([4, 5, 3, 2, 2, 9])
    # column 0: 1 of 10 through (solid), 1: 5 of 10 (porous), 2: too few beams, 3: solid, 4: no voxel
    assert solid_columns(cell, through, stopped, 5, 0.2, 4).tolist() == [True, False, False, True, False]


def test_a_post_seen_only_by_the_lidar_is_an_obstacle_and_a_grass_tuft_is_not():
    k = _drive()
    v = k.map.everything()
    assert np.isnan(v.density_kg_m2).all()  # nothing had a spectrum
    up = _update(k)
    origin, layers = _grid(up)
    post, tuft = _post(origin, layers), _tuft(origin, layers)
    assert post["density_kg_m2"].max() >= 1000.0 and post["classified"].max() == 0.0
    seen = (tuft["known"] > 0) & (tuft["max_height"] > 0.2)
    assert seen.sum() >= 8  # the tuft is in the grid, above the ground ...
    assert (tuft["density_kg_m2"][seen] < 1000.0).all()  # ... and unclassified, not an obstacle
    assert (tuft["density_kg_m2"][seen] == 250.0).mean() > 0.8
    # without the cue the post is unclassified too
    origin, layers = _grid(up, geometric_cue=False)
    assert _post(origin, layers)["density_kg_m2"].max() == 250.0


def test_a_post_with_a_plant_spectrum_is_still_a_solid_and_a_grass_tuft_with_one_stays_light():
    # every point with a Grass spectrum (a green-painted post beside real grass): the post's column
    # stops the beams like a surface, so it is a solid whatever its spectrum says; the tuft lets them
    # through, so its spectral evidence decides
    origin, layers = _grid(_update(_drive(spectrum="Grass")))
    post, tuft = _post(origin, layers), _tuft(origin, layers)
    assert post["classified"].max() == 1.0 and post["density_kg_m2"].max() >= 1000.0
    seen = (tuft["known"] > 0) & (tuft["max_height"] > 0.2)
    assert seen.sum() >= 8 and (tuft["density_kg_m2"][seen] < 1000.0).all()
    # with solid_evidence_min_beams 0 the spectrum decides: the painted post reads as grass
    origin, layers = _grid(_update(_drive(spectrum="Grass")), solid_evidence_min_beams=0)
    assert _post(origin, layers)["density_kg_m2"].max() < 1000.0


def test_an_update_without_beam_counts_leaves_every_column_as_before():
    up = _update(_drive())
    bare = up.model_copy(update={"beam_through": None, "beam_stopped": None})
    origin, layers = _grid(bare)
    ref_origin, ref = _grid(up, geometric_cue=False)
    assert np.array_equal(origin, ref_origin)
    assert np.array_equal(layers["density_kg_m2"], ref["density_kg_m2"])


def _replicate(ratio: float, scans: int = 30) -> tuple[MapKeeper, GridBuilder]:
    """The keeper's map updates, one per cloud as the service sends them, applied to a grid's store."""
    rng = np.random.default_rng(3)
    k = MapKeeper(KeeperSettings(beam_send_ratio=ratio), list(PAPER_CLASSES))
    b = GridBuilder(GridSettings(robot_height_m=1.0))
    for s in range(scans):
        xs = 0.1 * s
        k.ingest(_cloud(_scan(xs, rng), s, xs))
        v, evicted = k.take_changes()
        b.apply(MapUpdate(robot="r1", seq=s, stamp_ns=0, frame_id="world", voxel_size_m=0.1, ijk=v.ijk, hits=v.hits,
                          density_kg_m2=v.density_kg_m2, density_raised_kg_m2=v.density_raised_kg_m2,
                          spectral_points=v.spectral_points, density_max_kg_m2=v.density_max_kg_m2,
                          density_mean_kg_m2=v.density_mean_kg_m2, p_plants=v.p_plants, class_id=v.class_id,
                          last_seen_ns=v.last_seen_ns, beam_through=v.beam_through, beam_stopped=v.beam_stopped,
                          evicted_ijk=unpack_keys(evicted), class_names=NAMES))
    return k, b


def test_the_grid_holds_the_keepers_beam_counts_of_voxels_the_beams_crossed_but_no_cloud_hit():
    """A clearing moves the counts of voxels no return fell in (the tuft's blades the beams passed,
    the air before the post): they go in the next update, so the grid's permeability is the keeper's
    (at every change with beam_send_ratio 1; within that ratio of the count by default)."""
    for ratio in (1.0, 1.25):
        k, b = _replicate(ratio)
        v = k.map.everything()
        keys = pack_ijk(v.ijk)
        st = b.store
        assert np.array_equal(st.keys, keys)
        order = st.index.main_slots
        through, stopped = st.col("through")[order], st.col("stopped")[order]
        n_keeper = v.beam_through.astype(np.int64) + v.beam_stopped
        n_grid = through.astype(np.int64) + stopped
        crossed = (n_keeper >= 4) & (v.hits > 0)
        assert crossed.sum() > 50
        if ratio == 1.0:
            assert np.array_equal(through, v.beam_through) and np.array_equal(stopped, v.beam_stopped)
        else:
            assert (n_grid[crossed] * ratio >= n_keeper[crossed]).all()
            assert (n_grid <= n_keeper).all()


def test_a_rim_column_beside_a_solid_core_is_a_solid_and_a_porous_one_or_one_further_off_is_not():
    # 5 × 5 interior (7 × 7 with the ring): a core at the centre (no evidence: 8 beams suffice),
    # rim columns beside it with few beams, opaque or porous, and an opaque one two cells off
    shape = (7, 7)
    t, p = np.zeros(shape), np.zeros(shape)
    d = np.full(shape, 250.0, np.float32)
    cls = np.zeros(shape, np.float32)
    p[3, 3] = 40.0                     # core: 40 stopped, 1 through
    t[3, 3] = 1.0
    p[3, 4], t[3, 4] = 5.0, 0.0        # opaque rim: joins
    p[2, 3], t[2, 3] = 5.0, 4.0        # porous rim (0.44 through): keeps its density
    p[3, 2], t[3, 2] = 2.0, 0.0        # too few beams of its own
    p[3, 5], t[3, 5] = 6.0, 0.0        # opaque but two cells from the core: rims do not spread
    # (the core's own density, its own cue, comes from the column's reduction: density_own here)
    out = neighbour_solids(d, cls, t, p, 0.15, 8, 16, 4, 32, 2400.0)
    want = np.zeros((5, 5), bool)
    want[2, 3] = True                  # the opaque rim (interior row 2, col 3)
    assert np.array_equal(out >= 1000.0, want), (out >= 1000.0).astype(int)
    # a core with spectral evidence needs evidence_min_beams; with 0 there evidence decides
    cls[3, 3] = 1.0
    assert neighbour_solids(d, cls, t, p, 0.15, 8, 16, 4, 32, 2400.0)[2, 3] >= 1000.0
    assert neighbour_solids(d, cls, t, p, 0.15, 8, 0, 4, 32, 2400.0)[2, 3] == 250.0
    p[3, 3] = 20.0  # 20 stopped: a core with evidence, but not seen well enough to make a rim
    assert not (neighbour_solids(d, cls, t, p, 0.15, 8, 16, 4, 32, 2400.0) >= 1000.0).any()
    assert neighbour_solids(d, cls, t, p, 0.15, 8, 16, 4, 16, 2400.0)[2, 3] >= 1000.0
    p[3, 3] = 12.0  # 12 stopped: enough without evidence, not with
    assert not (neighbour_solids(d, cls, t, p, 0.15, 8, 16, 4, 8, 2400.0) >= 1000.0).any()
    cls[3, 3] = 0.0
    assert neighbour_solids(d, cls, t, p, 0.15, 8, 16, 4, 8, 2400.0)[2, 3] >= 1000.0
    d[3, 4] = 3000.0  # a rim denser than a solid keeps its own density
    assert neighbour_solids(d, cls, t, p, 0.15, 8, 16, 4, 8, 2400.0)[2, 3] == 3000.0


def test_the_posts_edge_columns_seen_by_few_beams_join_its_solid_core():
    up = _update(_drive(spectrum="Grass"))
    origin, layers = _grid(up)
    alone_origin, alone = _grid(up, solid_neighbour_min_beams=0)
    post, post_alone = _post(origin, layers), _post(alone_origin, alone)
    raised = post["max_height"] > 0.2
    assert ((post["density_kg_m2"] >= 1000.0) & raised).sum() >= ((post_alone["density_kg_m2"] >= 1000.0) & raised).sum()
    # the tuft beside it is still light
    tuft = _tuft(origin, layers)
    seen = (tuft["known"] > 0) & (tuft["max_height"] > 0.2)
    assert (tuft["density_kg_m2"][seen] < 1000.0).all()
