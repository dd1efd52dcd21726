"""The map keeper's per-voxel passes, compiled (numba, one thread, no temporaries).

Each kernel does in one loop what the numpy version did in one fancy-index gather and one scatter per
column (8 columns and the (M, C) class scores per cloud), with the same arithmetic in the same
precision and order, so the map and every MapUpdate are bit-identical to it (tests/test_map_kernels.py
compares each with a plain numpy version on random inputs):

- :func:`fold_delta`: :meth:`VoxelMap.apply`'s update of the voxels' columns with one cloud's delta.
- :func:`gather_view`: the columns of a :class:`VoxelView` (copies), the most likely class and the
  summed class scores; :func:`row_sums`: numpy's ``sum(axis=1)`` (its pairwise order) without its
  per-row overhead. The evidence densities' matrix product stays numpy (it goes through BLAS, whose
  summation order a loop does not reproduce).
- :func:`box_positions`: the entries of a sorted key run whose (j, k) lie in a box, within an i range.
- :func:`count_stops`, :func:`miss`: free-space clearing's counters and occupancy decrements.
- :func:`lookup_slots`: the slots of a cloud's sorted keys in the index, by galloping search;
  :func:`delete_positions`: removing voxels from an index run.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from common.voxel_index import BIAS, BITS, MASK


@njit(cache=True, nogil=True)
def fold_delta(slot, fresh, count, dmax, dsum, logit_obs, class_sum, stamp_ns, clamp, occ_hit, occ_max,
               hits, dmean, dmx, logodds, class_score, last_seen, occ, misses, stops):  # pragma: no cover - compiled
    """One delta's rows (``count`` … ``class_sum``) into the columns at ``slot`` (unique): hits,
    running mean and max of density, Plants log-odds (clamped to ±``clamp``), class scores, stamp,
    occupancy (+``occ_hit``, at most ``occ_max``). float32 arithmetic like the numpy columns'. The
    rows of ``fresh`` slots (just handed out) are zeroed first, every column (``misses``, ``stops`` too)."""
    C = class_score.shape[1]
    lo, hi = np.float32(-clamp), np.float32(clamp)
    oh, om = np.float32(occ_hit), np.float32(occ_max)
    for n in range(slot.shape[0]):
        s = slot[n]
        if fresh[n]:
            hits[s] = 0
            dmean[s] = 0
            dmx[s] = 0
            logodds[s] = 0
            class_score[s, :] = 0
            last_seen[s] = 0
            occ[s] = 0
            misses[s] = 0
            stops[s] = 0
        h_old = hits[s]
        h_new = np.uint32(h_old + count[n])
        dmean[s] = (dmean[s] * np.float32(h_old) + dsum[n]) / np.float32(h_new)
        a, b = dmx[s], dmax[n]
        dmx[s] = a if (a >= b or a != a) else b  # np.maximum: NaN propagates, ties keep the first
        hits[s] = h_new
        v = logodds[s] + logit_obs[n]
        logodds[s] = hi if v > hi else (lo if v < lo else v)
        for j in range(C):
            class_score[s, j] += class_sum[n, j]
        last_seen[s] = stamp_ns
        o = occ[s] + oh
        occ[s] = o if o < om else om


@njit(cache=True, nogil=True)
def _find_in_run(keys, slots, queries, out):  # pragma: no cover - compiled
    """``out[i] = slots[p]`` where ``keys[p] == queries[i]`` (sorted unique ``keys``). Each search
    starts where the previous one ended and gallops (1, 2, 4, … positions, then bisects), so sorted
    queries cost O(log gap) each instead of O(log len(keys)); a query below the previous one starts
    again from 0 (any order is answered right)."""
    n = keys.shape[0]
    pos = 0
    prev = queries[0] if queries.shape[0] else 0
    for i in range(queries.shape[0]):
        q = queries[i]
        if q < prev:
            pos = 0
        prev = q
        if pos < n and keys[pos] < q:
            lo, hi, step = pos, pos + 1, 1  # keys[lo] < q
            while hi < n and keys[hi] < q:
                lo = hi
                step *= 2
                hi = lo + step
            if hi > n:
                hi = n
            while hi - lo > 1:  # keys[lo] < q <= keys[hi] (or hi == n)
                mid = (lo + hi) // 2
                if keys[mid] < q:
                    lo = mid
                else:
                    hi = mid
            pos = hi
        if pos < n and keys[pos] == q:
            out[i] = slots[pos]


def lookup_slots(runs, queries: np.ndarray, slot_dtype: np.dtype) -> np.ndarray:
    """:meth:`common.voxel_index.SortedIndex.lookup`'s slots (−1 where absent) of ``queries`` in the
    index ``runs`` ((keys, slots) pairs, a key in at most one), galloping through each run
    (:func:`_find_in_run`): for a cloud's sorted keys ~3× fewer probes than a binary search each."""
    out = np.full(len(queries), -1, slot_dtype)
    q = np.ascontiguousarray(queries, np.int64)
    for keys, slots in runs:
        if len(keys) and len(q):
            _find_in_run(keys, slots, q, out)
    return out


@njit(cache=True, nogil=True)
def _delete_sorted(keys, slots, pos, out_keys, out_slots):  # pragma: no cover - compiled
    n = 0
    prev = 0
    for q in range(pos.shape[0]):
        p = pos[q]
        for i in range(prev, p):
            out_keys[n] = keys[i]
            out_slots[n] = slots[i]
            n += 1
        prev = p + 1
    for i in range(prev, keys.shape[0]):
        out_keys[n] = keys[i]
        out_slots[n] = slots[i]
        n += 1


def delete_positions(keys: np.ndarray, slots: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.delete(keys, pos), np.delete(slots, pos)`` in one pass over both (no mask, no boolean
    index); ``pos`` sorted and unique, in range (else numpy's own)."""
    pos = np.asarray(pos, np.int64)
    if len(pos) and (pos[0] < 0 or pos[-1] >= len(keys) or (len(pos) > 1 and not (pos[1:] > pos[:-1]).all())):
        return np.delete(keys, pos), np.delete(slots, pos)
    out_keys = np.empty(len(keys) - len(pos), keys.dtype)
    out_slots = np.empty(len(slots) - len(pos), slots.dtype)
    _delete_sorted(keys, slots, pos, out_keys, out_slots)
    return out_keys, out_slots


#: the longest row :func:`_pairwise` sums as numpy does (numpy splits longer ones in halves, recursively)
PAIRWISE_MAX = 128


@njit(cache=True, nogil=True, inline="always")
def _pairwise(a, lo, n, zero):  # pragma: no cover - compiled
    """numpy's sum of ``a[lo:lo + n]``, ``n`` ≤ :data:`PAIRWISE_MAX` (its pairwise summation,
    numpy/_core/src/umath/loops_utils.h.src, in ``a``'s precision from ``zero``): below 8 values one
    after the other, else in 8 running sums combined as ((0+1)+(2+3))+((4+5)+(6+7)), then the rest.
    So a row sum is bit-identical to ``sum(axis=1)``."""
    if n < 8:
        res = zero
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True, nogil=True)
def _row_sums(s, zero):  # pragma: no cover - compiled
    M, C = s.shape
    flat = s.reshape(M * C)
    out = np.empty(M, s.dtype)
    for n in range(M):
        out[n] = _pairwise(flat, n * C, C, zero)
    return out


def row_sums(s: np.ndarray) -> np.ndarray:
    """``s.sum(axis=1)`` of an (M, C) float array, bit for bit (:func:`_pairwise`; numpy's own beyond
    :data:`PAIRWISE_MAX` columns), without numpy's overhead per row (~20× faster for C = 7)."""
    s = np.ascontiguousarray(s)
    if s.shape[1] > PAIRWISE_MAX:
        return s.sum(axis=1)
    return _row_sums(s, s.dtype.type(0))


@njit(cache=True, nogil=True)
def gather_view(s, hits, dmax, dmean, logodds, class_score, last_seen, misses, stops, unknown):  # pragma: no cover - compiled
    """The columns at slots ``s`` (new arrays), the class scores (M, C), their row sums (as numpy's
    ``sum(axis=1)``, C ≤ :data:`PAIRWISE_MAX`) and the most likely class (the first maximum;
    ``unknown`` where the scores sum to 0)."""
    M, C = s.shape[0], class_score.shape[1]
    h = np.empty(M, hits.dtype)
    dx = np.empty(M, dmax.dtype)
    dm = np.empty(M, dmean.dtype)
    lo = np.empty(M, logodds.dtype)
    ls = np.empty(M, last_seen.dtype)
    mi = np.empty(M, misses.dtype)
    st = np.empty(M, stops.dtype)
    sc = np.empty((M, C), class_score.dtype)
    tot = np.empty(M, np.float32)
    cls = np.empty(M, np.uint8)
    flat = sc.reshape(M * C)
    zero = np.float32(0.0)
    for n in range(M):
        q = s[n]
        h[n], dx[n], dm[n], lo[n] = hits[q], dmax[q], dmean[q], logodds[q]
        ls[n], mi[n], st[n] = last_seen[q], misses[q], stops[q]
        best, arg = class_score[q, 0], 0
        for j in range(C):
            v = class_score[q, j]
            sc[n, j] = v
            if v > best:
                best, arg = v, j
        t = _pairwise(flat, n * C, C, zero)
        tot[n] = t
        cls[n] = arg if t > 0 else unknown
    return h, dx, dm, lo, ls, mi, st, sc, tot, cls


@njit(cache=True, nogil=True)
def box_positions(keys, a, b, j_lo, j_hi, k_lo, k_hi):  # pragma: no cover - compiled
    """Positions p in [a, b) of the sorted keys whose j and k fields lie in [j_lo, j_hi] × [k_lo, k_hi]."""
    out = np.empty(max(b - a, 0), np.int64)
    n = 0
    for p in range(a, b):
        k = keys[p]
        j = ((k >> BITS) & MASK) - BIAS
        z = (k & MASK) - BIAS
        if j >= j_lo and j <= j_hi and z >= k_lo and z <= k_hi:
            out[n] = p
            n += 1
    return out[:n]


@njit(cache=True, nogil=True)
def count_stops(slots, stops):  # pragma: no cover - compiled
    """``stops`` + 1 at ``slots``."""
    for n in range(slots.shape[0]):
        stops[slots[n]] += 1


@njit(cache=True, nogil=True)
def miss(slots, occ, misses, last_seen, l_miss, l_remove, hit_before_ns, check_age):  # pragma: no cover - compiled
    """Occupancy −``l_miss`` (float32) and ``misses`` + 1 at ``slots``; returns the mask of those now at or
    below ``l_remove`` (and, with ``check_age``, last hit before ``hit_before_ns``)."""
    gone = np.zeros(slots.shape[0], np.bool_)
    dl, rm = np.float32(l_miss), np.float32(l_remove)  # numpy compares a float32 column with a float in float32
    for n in range(slots.shape[0]):
        q = slots[n]
        o = occ[q] - dl
        occ[q] = o
        misses[q] += 1
        gone[n] = o <= rm and (not check_age or last_seen[q] < hit_before_ns)
    return gone
