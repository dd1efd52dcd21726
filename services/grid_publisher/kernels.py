"""The grid builder's per-tile loops, compiled (numba, one thread): one call per build for all the
tiles a MapUpdate touched, where the numpy versions paid a dozen small calls per tile.

- :func:`multiset_update_many`: :func:`~services.grid_publisher.ground_band.multiset_update` and
  :func:`~services.grid_publisher.ground_band.band_of_sorted` for many tiles at once (tests check
  them equal on random and tie-heavy cases, tests/test_grid_kernels.py).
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
def _multiset_update_many(oh, oR, oC, oK, ooff, nh, nR, nC, nK, nsign, noff, floor, cap,
                          out_h, out_R, out_C, out_K, out_off, ok, band):  # pragma: no cover - compiled
    nt = len(ooff) - 1
    w = 0
    for t in range(nt):
        out_off[t] = w
        a0, a1 = ooff[t], ooff[t + 1]
        b0, b1 = noff[t], noff[t + 1]
        # the additions in stable height order, merged after equal old heights
        na = 0
        for q in range(b0, b1):
            if nsign[q] > 0:
                na += 1
        add = np.empty(na, np.int64)
        k = 0
        for q in range(b0, b1):
            if nsign[q] > 0:
                add[k] = q
                k += 1
        if na > 1:
            add = add[np.argsort(nh[add], kind="mergesort")]
        i, k, s = a0, 0, w
        while i < a1 or k < na:
            if k >= na or (i < a1 and oh[i] <= nh[add[k]]):
                out_h[s], out_R[s], out_C[s], out_K[s] = oh[i], oR[i], oC[i], oK[i]
                i += 1
            else:
                q = add[k]
                out_h[s], out_R[s], out_C[s], out_K[s] = nh[q], nR[q], nC[q], nK[q]
                k += 1
            s += 1
        m = s - w
        # the removals: each the first pair of its height, all different, and matching (else ambiguous)
        nr = (b1 - b0) - na
        good = True
        if nr:
            hs = out_h[w:s]
            kill = np.zeros(m, np.bool_)
            for q in range(b0, b1):
                if nsign[q] < 0:
                    p = np.searchsorted(hs, nh[q], "left")
                    if p >= m or kill[p]:
                        good = False
                        break
                    if hs[p] != nh[q] or out_K[w + p] != nK[q] or out_R[w + p] != nR[q] or out_C[w + p] != nC[q]:
                        good = False
                        break
                    kill[p] = True
            if good:
                s2 = w
                for p in range(m):
                    if not kill[p]:
                        out_h[s2], out_R[s2], out_C[s2], out_K[s2] = out_h[w + p], out_R[w + p], out_C[w + p], out_K[w + p]
                        s2 += 1
                m = s2 - w
        ok[t] = good
        if good:
            band[t] = _band_of_sorted(out_h[w:w + m], m, floor, cap)
            w += m
        else:
            band[t] = floor
    out_off[nt] = w


def multiset_update_many(old: list[tuple[np.ndarray, ...]], h: np.ndarray, R: np.ndarray, C: np.ndarray,
                         key: np.ndarray, sign: np.ndarray, offsets: np.ndarray, floor: float,
                         cap: float) -> tuple[list[tuple[np.ndarray, ...] | None], np.ndarray]:
    """For each tile q: its near-ground multiset ``old[q]`` (h ascending, R, C, voxel key) with the
    pairs ``offsets[q]:offsets[q + 1]`` of (h, R, C, key, sign) added (+1) and removed (−1), as
    :func:`~services.grid_publisher.ground_band.multiset_update` (None where it is ambiguous), and
    its band (:func:`~services.grid_publisher.ground_band.band_of_sorted` with ``floor`` and ``cap``;
    ``floor`` where ambiguous). Returns (multisets, bands)."""
    nt = len(old)
    lens = np.fromiter((len(o[0]) for o in old), np.int64, nt)
    ooff = np.zeros(nt + 1, np.int64)
    np.cumsum(lens, out=ooff[1:])
    cat = [np.concatenate([o[c] for o in old]) if nt else np.zeros(0) for c in range(4)]
    oh = np.ascontiguousarray(cat[0], np.float64)
    oR, oC, oK = (np.ascontiguousarray(a, np.int64) for a in cat[1:])
    size = len(oh) + int((sign > 0).sum())
    out_h, out_R, out_C, out_K = np.empty(size), np.empty(size, np.int64), np.empty(size, np.int64), np.empty(size, np.int64)
    out_off = np.empty(nt + 1, np.int64)
    ok, band = np.empty(nt, np.bool_), np.empty(nt)
    _multiset_update_many(oh, oR, oC, oK, ooff, np.ascontiguousarray(h, np.float64), np.ascontiguousarray(R, np.int64),
                          np.ascontiguousarray(C, np.int64), np.ascontiguousarray(key, np.int64),
                          np.ascontiguousarray(sign, np.int64), np.asarray(offsets, np.int64), float(floor), float(cap),
                          out_h, out_R, out_C, out_K, out_off, ok, band)
    res: list[tuple[np.ndarray, ...] | None] = []
    for q in range(nt):
        if ok[q]:
            a, b = out_off[q], out_off[q + 1]
            res.append((out_h[a:b].copy(), out_R[a:b].copy(), out_C[a:b].copy(), out_K[a:b].copy()))
        else:
            res.append(None)
    return res, band


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels with the types the builder calls them with."""
    e = np.zeros(0)
    ei = np.zeros(0, np.int64)
    multiset_update_many([(np.array([0.0]), np.array([0]), np.array([0]), np.array([0]))], np.array([0.5, 0.0]),
                         np.array([1, 0]), np.array([1, 0]), np.array([1, 0]), np.array([1, -1]),
                         np.array([0, 2]), 0.1, 0.3)
    multiset_update_many([(e, ei, ei, ei)], e, ei, ei, ei, ei, np.array([0, 0]), 0.1, 0.3)
