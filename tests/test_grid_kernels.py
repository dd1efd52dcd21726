"""The grid builder's compiled kernels equal the numpy versions they replace, on random inputs."""
from __future__ import annotations

import numpy as np

from services.grid_publisher.ground_band import band_floor, band_of_sorted, multiset_update
from services.grid_publisher.kernels import multiset_update_many

VS, MAX_TOL = 0.1, 0.35


def _tile(rng, n, lattice):
    """A tile's near-ground multiset: n pairs, heights ascending (on the voxel lattice: many ties)."""
    h = (rng.integers(-3, 6, n) + 0.5) * VS - 0.03 if lattice else rng.uniform(-0.35, 0.55, n)
    o = np.argsort(h, kind="stable")
    return (h[o].astype(np.float64), rng.integers(0, 50, n)[o], rng.integers(0, 50, n)[o], rng.integers(0, 10**6, n)[o])


def _changes(rng, near, n_add, n_rm, lattice, bad):
    """Pairs to add (+1) and to remove (−1): removals picked from ``near``, some of them made
    ambiguous or wrong when ``bad`` (a repeated one, one not there, one with another key)."""
    hs, R, C, K = near
    h = [(rng.integers(-3, 6, n_add) + 0.5) * VS - 0.03 if lattice else rng.uniform(-0.35, 0.55, n_add)]
    r, c, k = [rng.integers(0, 50, n_add)], [rng.integers(0, 50, n_add)], [rng.integers(0, 10**6, n_add)]
    s = [np.ones(n_add, np.int64)]
    if len(hs) and n_rm:
        i = rng.choice(len(hs), min(n_rm, len(hs)), replace=False)
        if bad == 1:
            i = np.r_[i, i[:1]]
        ri, rr, rc, rk = hs[i].copy(), R[i].copy(), C[i].copy(), K[i].copy()
        if bad == 2:
            rk[0] += 1
        if bad == 3:
            ri[0] += 1e-3
        h.append(ri)
        r.append(rr)
        c.append(rc)
        k.append(rk)
        s.append(-np.ones(len(i), np.int64))
    h, r, c, k, s = (np.concatenate(a) for a in (h, r, c, k, s))
    p = rng.permutation(len(h))
    return h[p], r[p], c[p], k[p], s[p]


def test_multiset_update_many_equals_the_per_tile_numpy_version():
    rng = np.random.default_rng(5)
    floor = band_floor(VS)
    cap = max(floor, MAX_TOL)
    n_ok = n_amb = n_moved = 0
    for trial in range(60):
        lattice = bool(trial % 2)
        nt = int(rng.integers(1, 12))
        old, parts = [], []
        for _ in range(nt):
            near = _tile(rng, int(rng.choice([0, 5, 30, 200])), lattice)
            old.append(near)
            parts.append(_changes(rng, near, int(rng.integers(0, 40)), int(rng.integers(0, 10)), lattice,
                                  int(rng.integers(0, 6))))
        off = np.r_[0, np.cumsum([len(p[0]) for p in parts])]
        h, R, C, K, S = (np.concatenate([p[j] for p in parts]) for j in range(5))
        got, bands = multiset_update_many(old, h, R, C, K, S, off, floor, cap)
        assert len(got) == nt and len(bands) == nt
        for q in range(nt):
            want = multiset_update(old[q], *parts[q])
            if want is None:
                assert got[q] is None
                n_amb += 1
                continue
            assert got[q] is not None
            for a, b in zip(got[q], want, strict=True):
                assert a.dtype == b.dtype and np.array_equal(a, b)
            band = band_of_sorted(want[0], VS, MAX_TOL)
            assert bands[q] == band  # bit-equal
            n_ok += 1
            n_moved += band != floor
    assert n_ok > 100 and n_amb > 20 and n_moved > 30  # every branch was exercised


def test_multiset_update_many_of_no_tiles_and_empty_tiles():
    floor, cap = band_floor(VS), 0.35
    got, bands = multiset_update_many([], np.zeros(0), *(np.zeros(0, np.int64) for _ in range(4)), np.zeros(1, np.int64),
                                      floor, cap)
    assert got == [] and len(bands) == 0
    e = (np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
    got, bands = multiset_update_many([e], np.array([0.1]), np.array([1]), np.array([2]), np.array([3]),
                                      np.array([1]), np.array([0, 1]), floor, cap)
    assert [a.tolist() for a in got[0]] == [[0.1], [1], [2], [3]] and bands[0] == floor


def _random_store_builder(rng, settings):
    from common.frames import MapUpdate
    from services.grid_publisher.grid import GridBuilder

    b = GridBuilder(settings)
    m = 3000
    ijk = np.unique(rng.integers(-40, 40, (m, 3)), axis=0).astype(np.int32)
    m = len(ijk)
    dens = rng.choice([0.5, 30.0, 400.0, 2400.0], m).astype(np.float32)
    dens[rng.random(m) < 0.4] = np.nan  # no spectral evidence
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    up = MapUpdate(robot="r1", seq=0, stamp_ns=0, frame_id="world", voxel_size_m=0.1, ijk=ijk,
                   hits=rng.integers(1, 5, m).astype(np.uint32), density_kg_m2=dens, density_raised_kg_m2=dens.copy(),
                   spectral_points=f32(np.where(rng.random(m) < 0.1, 0.0, rng.uniform(0, 3, m))),
                   density_max_kg_m2=np.nan_to_num(dens), density_mean_kg_m2=np.nan_to_num(dens), p_plants=f32(rng.random(m)),
                   class_id=rng.integers(0, 7, m).astype(np.uint8), last_seen_ns=np.zeros(m, np.int64),
                   evicted_ijk=np.zeros((0, 3), np.int32), beam_through=rng.integers(0, 20, m).astype(np.uint32),
                   beam_stopped=rng.integers(0, 30, m).astype(np.uint32),
                   class_names=["Grass", "Vegetation", "Track", "Building", "Pedestrian", "Obstacle", "Other"])
    b.store.apply(up)
    return b


def test_reduce_kernel_equals_the_numpy_reduce():
    from services.grid_publisher.grid import GridSettings

    rng = np.random.default_rng(3)
    variants = [dict(), dict(local_ground_m=0.0), dict(geometric_cue=False), dict(solid_evidence_min_beams=0),
                dict(unclassified_kg_m2=900.0, solid_min_beams=2), dict(robot_height_m=0.3, evidence_prior_points=0.5)]
    checked = solid = 0
    for trial in range(24):
        s = GridSettings(**variants[trial % len(variants)])
        b = _random_store_builder(rng, s)
        nslot = len(b.store.col("ijk_"))
        ncell = int(rng.integers(1, 300))
        n = int(rng.integers(0, 6000))
        cell = rng.integers(0, ncell, n)
        v = rng.integers(0, nslot, n)
        h = rng.uniform(-0.3, 1.4, n)
        h[rng.random(n) < 0.02] = np.nan
        tol = rng.choice([0.11, 0.2, 0.35], n)
        with np.errstate(invalid="ignore"):  # NaN heights in the numpy reference
            got, want = b._reduce(cell, ncell, v, h, tol), b._reduce_numpy(cell, ncell, v, h, tol)
        assert got.keys() == want.keys()
        for k in want:
            assert got[k].dtype == want[k].dtype and np.array_equal(got[k], want[k], equal_nan=True), k
        checked += n
        solid += int((want["density_kg_m2"] == s.solid_kg_m2).sum())
    assert checked > 50_000 and solid > 0


def test_percentile10_equals_numpy():
    from services.grid_publisher.ground import percentile10

    rng = np.random.default_rng(2)
    for t in range(3000):
        n = int(rng.integers(1, 300))
        z = rng.normal(0, 0.3, n) if t % 2 else (rng.integers(-5, 5, n) + 0.5) * 0.1 - rng.normal()
        assert percentile10(z) == float(np.percentile(z, 10))
