"""The grid builder's loops, compiled (numba, one thread, no fastmath: the same float arithmetic
as the numpy versions, which tests/test_grid_kernels.py checks them bit-equal against).

- :func:`multiset_update_many`: :func:`~services.grid_publisher.ground_band.multiset_update` and
  :func:`~services.grid_publisher.ground_band.band_of_sorted` of every tile a build touches, one
  compiled call per tile where the numpy versions paid a dozen small calls;
- :func:`reduce_cells`: the per-cell layers of a build's (voxel, cell) pairs
  (``GridBuilder._reduce_numpy`` in one pass over the pairs instead of ~30 numpy passes).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _band_of_sorted(hs, n, floor, cap):  # pragma: no cover - compiled
    """ground_band.band_of_sorted of the ascending hs[:n] (the same float64 arithmetic)."""
    n = np.searchsorted(hs[:n], cap, "right")
    if n < 20:
        return floor
    m = n // 2
    centre = hs[m] if n % 2 else (hs[m - 1] + hs[m]) / 2.0
    j = np.searchsorted(hs[:n], centre, "left")
    spread = 0.0
    if j:
        v = (j - 1) * 0.95
        i0 = math.floor(v)
        if v >= j - 1:
            spread = centre - hs[0]
        else:
            a, b = centre - hs[j - 1 - i0], centre - hs[j - 2 - i0]
            g = v - i0
            d = b - a
            spread = a + d * g if g < 0.5 else b - d * (1 - g)
    x = centre + spread
    return min(max(x, floor), cap)


@njit(cache=True, nogil=True)
def _multiset_update(oh, oR, oC, oK, nh, nR, nC, nK, nsign, floor, cap):  # pragma: no cover - compiled
    """One tile: (ok, band, h, R, C, K) — ground_band.multiset_update and band_of_sorted."""
    a1, nb = len(oh), len(nh)
    # the additions in stable height order, merged after equal old heights
    na = 0
    for q in range(nb):
        if nsign[q] > 0:
            na += 1
    add = np.empty(na, np.int64)
    k = 0
    for q in range(nb):
        if nsign[q] > 0:
            add[k] = q
            k += 1
    if na > 1:
        add = add[np.argsort(nh[add], kind="mergesort")]
    m = a1 + na
    h, R, C, K = np.empty(m), np.empty(m, np.int64), np.empty(m, np.int64), np.empty(m, np.int64)
    i, k, s = 0, 0, 0
    while i < a1 or k < na:
        if k >= na or (i < a1 and oh[i] <= nh[add[k]]):
            h[s], R[s], C[s], K[s] = oh[i], oR[i], oC[i], oK[i]
            i += 1
        else:
            q = add[k]
            h[s], R[s], C[s], K[s] = nh[q], nR[q], nC[q], nK[q]
            k += 1
        s += 1
    # the removals: each the first pair of its height, all different, and matching (else ambiguous)
    if nb > na:
        kill = np.zeros(m, np.bool_)
        for q in range(nb):
            if nsign[q] < 0:
                p = np.searchsorted(h, nh[q], "left")
                if p >= m or kill[p] or h[p] != nh[q] or K[p] != nK[q] or R[p] != nR[q] or C[p] != nC[q]:
                    return False, floor, h[:0], R[:0], C[:0], K[:0]
                kill[p] = True
        s = 0
        for p in range(m):
            if not kill[p]:
                h[s], R[s], C[s], K[s] = h[p], R[p], C[p], K[p]
                s += 1
        h, R, C, K = h[:s].copy(), R[:s].copy(), C[:s].copy(), K[:s].copy()
    return True, _band_of_sorted(h, len(h), floor, cap), h, R, C, K


def multiset_update_many(old: list[tuple[np.ndarray, ...]], h: np.ndarray, R: np.ndarray, C: np.ndarray,
                         key: np.ndarray, sign: np.ndarray, offsets: np.ndarray, floor: float,
                         cap: float) -> tuple[list[tuple[np.ndarray, ...] | None], np.ndarray]:
    """For each tile q: its near-ground multiset ``old[q]`` (h ascending, R, C, voxel key) with the
    pairs ``offsets[q]:offsets[q + 1]`` of (h, R, C, key, sign) added (+1) and removed (−1), as
    :func:`~services.grid_publisher.ground_band.multiset_update` (None where it is ambiguous), and
    its band (:func:`~services.grid_publisher.ground_band.band_of_sorted` with ``floor`` and ``cap``;
    ``floor`` where ambiguous). Returns (multisets, bands). One compiled call per tile, on the tile's
    own arrays: a merge over all tiles' arrays concatenated streamed ~5 MB through memory per build
    and cost more than the numpy calls it saved."""
    h, R, C = np.asarray(h, np.float64), np.asarray(R, np.int64), np.asarray(C, np.int64)
    key, sign = np.asarray(key, np.int64), np.asarray(sign, np.int64)
    floor, cap = float(floor), float(cap)
    res: list[tuple[np.ndarray, ...] | None] = []
    band = np.empty(len(old))
    off = np.asarray(offsets).tolist()
    for q, o in enumerate(old):
        a, b = off[q], off[q + 1]
        ok, band[q], *got = _multiset_update(o[0], o[1], o[2], o[3], h[a:b], R[a:b], C[a:b], key[a:b], sign[a:b],
                                             floor, cap)
        res.append(tuple(got) if ok else None)
    return res, band


@njit(cache=True, nogil=True)
def reduce_cells(cell, ncell, v, h, tol, d_up, wt, pp, cls, thr, stp, vs, local_ground_m, robot_height_m,
                  unclassified, prior_points, geometric_cue, max_perm, min_beams, ev_min_beams, solid_kg,
                  density, known, classified, max_height, p_plants, klass, beams_through,
                  beams_stopped):  # pragma: no cover - compiled
    """GridBuilder._reduce_numpy in one pass over the pairs and one over the cells (the same
    float32 / float64 arithmetic; sums in pair order, as np.bincount; last write wins, as numpy)."""
    n = len(cell)
    hh = h.copy()
    if local_ground_m > 0 and n:
        low = np.full(ncell, np.inf)
        for q in range(n):
            c, x = cell[q], hh[q]
            if not np.isnan(low[c]) and (np.isnan(x) or x < low[c]):
                low[c] = x
        for q in range(n):
            lw = low[cell[q]]
            hh[q] = hh[q] - (lw if (lw > 0) and (lw <= local_ground_m) else 0.0)
    keep = np.zeros(n, np.bool_)
    ob = np.zeros(n, np.bool_)
    ev = np.zeros(n, np.bool_)
    has_ob = np.zeros(ncell, np.bool_)
    wsum, num, ppsum = np.zeros(ncell), np.zeros(ncell), np.zeros(ncell)
    tsum, psum = np.zeros(ncell), np.zeros(ncell)
    top = np.full(ncell, -np.inf, np.float32)
    for q in range(n):
        g = hh[q] <= tol[q]
        o = (not g) and (hh[q] - 0.5 * vs < robot_height_m)
        if not (g or o):
            continue
        keep[q] = True
        c = cell[q]
        known[c] = 1.0
        if not o:
            continue
        ob[q] = True
        has_ob[c] = True
        i = v[q]
        w, d = wt[i], d_up[i]
        if d >= 0:
            ev[q] = True
            wsum[c] += np.float64(w)
            num[c] += np.float64(w * d)
            ppsum[c] += np.float64(w * pp[i])
        tsum[c] += np.float64(thr[i])
        psum[c] += np.float64(stp[i])
        t32 = np.float32(hh[q] + 0.5 * vs)
        if not np.isnan(top[c]) and (np.isnan(t32) or t32 > top[c]):
            top[c] = t32
    for c in range(ncell):
        if known[c] > 0:
            density[c] = 0.0
            max_height[c] = 0.0
            classified[c] = 1.0
        if not has_ob[c]:
            continue
        he = wsum[c] > 0
        if he:
            density[c] = np.float32((num[c] + prior_points * unclassified) / (wsum[c] + prior_points))
            p_plants[c] = np.float32(ppsum[c] / wsum[c])
        else:
            density[c] = np.float32(unclassified)
            classified[c] = 0.0
        beams_through[c] = np.float32(tsum[c])
        beams_stopped[c] = np.float32(psum[c])
        if geometric_cue:
            t, p = tsum[c], psum[c]
            solid = (not he) and (p >= min_beams) and (t <= max_perm * (t + p))
            if ev_min_beams > 0 and he and (p >= ev_min_beams) and (t <= max_perm * (t + p)):
                solid = True
            if solid:
                density[c] = max(density[c], np.float32(solid_kg))
        max_height[c] = top[c]
    # semantics: the class of the heaviest source voxel, the ground's p_plants where no evidence
    best = np.full(ncell, -np.inf)
    for q in range(n):
        if not keep[q]:
            continue
        c = cell[q]
        src = ev[q] if wsum[c] > 0 else not ob[q]
        if src:
            x = np.float64(wt[v[q]])
            if not np.isnan(best[c]) and (np.isnan(x) or x > best[c]):
                best[c] = x
    for q in range(n):
        if not keep[q]:
            continue
        c = cell[q]
        he = wsum[c] > 0
        src = ev[q] if he else not ob[q]
        if src and np.float64(wt[v[q]]) >= best[c]:
            klass[c] = np.float32(cls[v[q]])
            if not he:
                p_plants[c] = pp[v[q]]


@njit(cache=True, nogil=True)
def neighbour_cue_cells(cells, H, W, density_own, classified, thr, stp, density, max_perm, min_beams, ev_min_beams,
                        own_min_beams, core_min_beams, solid_kg):  # pragma: no cover - compiled
    """grid.neighbour_solids on the flat (H × W) box arrays, for the cells within one of ``cells``
    (flat indices) only: their ``density`` from ``density_own`` and the 3 × 3 cue, in place."""
    seen = np.zeros(H * W, np.bool_)
    for q in range(len(cells)):
        r0, c0 = cells[q] // W, cells[q] % W
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                r, c = r0 + dr, c0 + dc
                if r < 0 or r >= H or c < 0 or c >= W:
                    continue
                x = r * W + c
                if seen[x]:
                    continue
                seen[x] = True
                d = density_own[x]
                t, p = np.float64(thr[x]), np.float64(stp[x])
                rim = False
                if p >= own_min_beams and t <= max_perm * (t + p):
                    for er in range(-1, 2):
                        for ec in range(-1, 2):
                            rr, cc = r + er, c + ec
                            if (er == 0 and ec == 0) or rr < 0 or rr >= H or cc < 0 or cc >= W:
                                continue
                            y = rr * W + cc
                            ty, py = np.float64(thr[y]), np.float64(stp[y])
                            if py < core_min_beams:
                                continue
                            if classified[y] > 0.5:
                                if ev_min_beams <= 0 or py < ev_min_beams:
                                    continue
                            elif py < min_beams:
                                continue
                            if ty <= max_perm * (ty + py):
                                rim = True
                if rim:
                    density[x] = max(d, np.float32(solid_kg))
                else:
                    density[x] = d


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels with the types the builder calls them with."""
    e = np.zeros(0)
    ei = np.zeros(0, np.int64)
    multiset_update_many([(np.array([0.0]), np.array([0]), np.array([0]), np.array([0]))], np.array([0.5, 0.0]),
                         np.array([1, 0]), np.array([1, 0]), np.array([1, 0]), np.array([1, -1]),
                         np.array([0, 2]), 0.1, 0.3)
    multiset_update_many([(e, ei, ei, ei)], e, ei, ei, ei, ei, np.array([0, 0]), 0.1, 0.3)
    f32, z = np.zeros(1, np.float32), np.zeros(1, np.int64)
    reduce_cells(z, 1, z, np.zeros(1), np.zeros(1), f32, f32, f32, np.zeros(1, np.uint8), np.zeros(1, np.uint32),
                 np.zeros(1, np.uint32), 0.1, 0.2, 1.0, 250.0, 8.0, True, 0.15, 8, 16, 2400.0,
                 f32.copy(), f32.copy(), f32.copy(), f32.copy(), f32.copy(), f32.copy(), f32.copy(), f32.copy())
    neighbour_cue_cells(z, 1, 1, f32, f32, f32, f32, f32.copy(), 0.15, 8, 16, 4, 32, 2400.0)
