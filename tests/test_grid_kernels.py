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


def test_scatter_min_max_equal_numpy_ufunc_at():
    from services.grid_publisher.kernels import scatter_max, scatter_min
    rng = np.random.default_rng(11)
    changed = 0
    for trial in range(40):
        dt = (np.float64, np.float32)[trial % 2]
        n, m = int(rng.integers(1, 50)), int(rng.integers(0, 400))
        start = rng.normal(size=n).astype(dt)
        start[rng.random(n) < 0.1] = np.nan
        start[rng.random(n) < 0.2] = np.inf if trial % 4 < 2 else -np.inf
        idx = rng.integers(0, n, m)
        vals = rng.normal(size=m).astype(np.float32 if trial % 3 else np.float64)
        vals[rng.random(m) < 0.05] = np.nan
        for ours, ref in ((scatter_min, np.minimum), (scatter_max, np.maximum)):
            a, b = start.copy(), start.copy()
            ours(a, idx, vals)
            with np.errstate(invalid="ignore"):
                ref.at(b, idx, vals.astype(dt))
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
            changed += not np.array_equal(a, start, equal_nan=True)
    assert changed > 40
