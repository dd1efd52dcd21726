"""Swept area of a rectangular footprint along candidate paths, rasterised on a grid, each cell once.

Cell membership (the definition the brute-force reference in ``reference.py`` implements too):

- the footprint is a rectangle of ``length_m`` (along the heading) × ``width_m`` centred on the pose;
- segment k of a path (pose k → pose k+1) sweeps the piece ``H_k = F(θ_k) ⊕ [p_k, p_{k+1}]``: the
  footprint with the segment's heading θ_k translated from p_k to p_{k+1} (the convex hull of the two
  footprints). θ_k is the yaw of pose k for (x, y, yaw) paths, the segment's direction for (x, y)
  paths (zero-length segments take the previous, else the next, non-zero direction);
- the swept region S is the union of the pieces; cell (r, c) is swept when its centre
  ``(x0 + (c+½)·res, y0 + (r+½)·res)`` lies in S (closed set). Cells outside the grid are virtual
  cells of the same lattice and count with the unknown density.

The algorithm is per-row spans: each piece is a centrally symmetric hexagon (the intersection of
three slabs) whose intersection with a grid row is one interval of cell indices, in closed form; the intervals of one path are merged per row into disjoint spans (so
a path that turns on itself sweeps a cell once) and summed with per-row prefix sums, so the cost is
proportional to the rows each piece covers, never to the swept area. The kernel is compiled with
numba (one pass over candidates, no Python loop per cell or point).
"""
from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

#: spans kept per grid row for one path before the exact bitmap fallback is used
MAX_SPANS_PER_ROW = 16


def segment_headings(paths: np.ndarray, n_poses: np.ndarray) -> np.ndarray:
    """Heading θ_k (rad, world frame) of every segment k of every path: (K, P-1).

    (x, y, yaw) paths: the yaw of pose k. (x, y) paths: ``atan2`` of the segment; segments shorter
    than 1e-9 m take the previous non-zero direction (else the next, else 0). Entries past a path's
    ``n_poses - 1`` segments are 0 and unused.
    """
    K, P = paths.shape[:2]
    if P < 2:
        return np.zeros((K, 0))
    if paths.shape[2] == 3:
        th = paths[:, :-1, 2].astype(np.float64).copy()
    else:
        d = np.diff(paths[:, :, :2], axis=1)
        seg_len = np.hypot(d[..., 0], d[..., 1])
        valid = (seg_len > 1e-9) & (np.arange(P - 1)[None, :] < (n_poses[:, None] - 1))
        th = np.arctan2(d[..., 1], d[..., 0])
        idx = np.where(valid, np.arange(P - 1)[None, :], -1)
        fwd = np.maximum.accumulate(idx, axis=1)  # previous valid segment (or -1)
        rev = np.where(valid, np.arange(P - 1)[None, :], P)
        bwd = np.minimum.accumulate(rev[:, ::-1], axis=1)[:, ::-1]  # next valid segment (or P)
        pick = np.where(fwd >= 0, fwd, np.where(bwd < P, bwd, -1))
        rows = np.arange(K)[:, None]
        th = np.where(pick >= 0, th[rows, np.clip(pick, 0, P - 2)], 0.0)
    th[np.arange(P - 1)[None, :] >= (n_poses[:, None] - 1)] = 0.0
    return th


def prefix_sums(density: np.ndarray, unknown_kg_m2: float) -> np.ndarray:
    """Per-row prefix sums (rows, cols+1) float64 of the density layer; non-finite cells = unknown."""
    d = np.where(np.isfinite(density), density, unknown_kg_m2).astype(np.float64)
    out = np.zeros((d.shape[0], d.shape[1] + 1))
    np.cumsum(d, axis=1, out=out[:, 1:])
    return out


@njit(cache=True, nogil=True)
def _insert_span(lo_a, hi_a, cnt, r, lo, hi):
    """Insert [lo, hi] into row r's sorted disjoint spans, merging overlaps/adjacency.
    Returns False when the row is full (caller falls back to the bitmap)."""
    n = cnt[r]
    i = 0
    while i < n and hi_a[i, r] < lo - 1:
        i += 1
    j = i
    while j < n and lo_a[j, r] <= hi + 1:
        if lo_a[j, r] < lo:
            lo = lo_a[j, r]
        if hi_a[j, r] > hi:
            hi = hi_a[j, r]
        j += 1
    removed = j - i
    if removed == 0:
        if n >= lo_a.shape[0]:
            return False
        for t in range(n, i, -1):
            lo_a[t, r] = lo_a[t - 1, r]
            hi_a[t, r] = hi_a[t - 1, r]
        lo_a[i, r] = lo
        hi_a[i, r] = hi
        cnt[r] = n + 1
        return True
    lo_a[i, r] = lo
    hi_a[i, r] = hi
    shift = removed - 1
    if shift:
        for t in range(i + 1, n - shift):
            lo_a[t, r] = lo_a[t + shift, r]
            hi_a[t, r] = hi_a[t + shift, r]
        cnt[r] = n - shift
    return True


@njit(cache=True, nogil=True, inline="always")
def _slab(nx, ny, w):
    """Slab |nx·(x−mx) + ny·(y−my)| ≤ w as x-interval centre slope t and half-width h: for a row at
    dy = y − my, x − mx ∈ [t·dy − h, t·dy + h]. A slab whose normal is vertical constrains rows only
    (already enforced by the piece's exact y-extent): t = 0, h = ∞."""
    if abs(nx) < 1e-12:
        return 0.0, np.inf
    return -ny / nx, abs(w / nx)


@njit(cache=True, nogil=True, inline="always")
def _piece_params(x0, y0, dx, dy, c, s, half_len, half_wid):
    """The piece H = F(θ) ⊕ [0, d] (F at (x0, y0), heading cos c / sin s), in cell units: H is a
    centrally symmetric hexagon = the intersection of three slabs (normals u, v and the normal of
    d). Returns its centre, the three slabs as (t, h) (see :func:`_slab`) and its exact y half-extent."""
    mx = x0 + 0.5 * dx
    my = y0 + 0.5 * dy
    ud = c * dx + s * dy
    vd = -s * dx + c * dy
    t1, h1 = _slab(c, s, half_len + 0.5 * abs(ud))
    t2, h2 = _slab(-s, c, half_wid + 0.5 * abs(vd))
    t3, h3 = 0.0, np.inf
    dn = np.sqrt(dx * dx + dy * dy)
    if dn > 1e-12:
        nx = -dy / dn
        ny = dx / dn
        nu = nx * c + ny * s
        nv = -nx * s + ny * c
        if abs(nu) > 1e-12 and abs(nv) > 1e-12:  # otherwise the slab repeats the u or v slab
            t3, h3 = _slab(nx, ny, half_len * abs(nu) + half_wid * abs(nv))
    hy = half_len * abs(s) + half_wid * abs(c) + 0.5 * abs(dy)
    return mx, my, t1, h1, t2, h2, t3, h3, hy


@njit(cache=True, nogil=True)
def _piece_rows(x0, y0, dx, dy, c, s, half_len, half_wid, plo, phi, r0):
    """Row slices (cell units) of one piece into plo/phi[r − r0] for its rows ra..rb; returns (ra, rb)."""
    mx, my, t1, h1, t2, h2, t3, h3, hy = _piece_params(x0, y0, dx, dy, c, s, half_len, half_wid)
    ra = int(np.ceil(my - hy))
    rb = int(np.floor(my + hy))
    for r in range(ra, rb + 1):
        e = r - my
        a1 = t1 * e
        a2 = t2 * e
        a3 = t3 * e
        plo[r - r0] = max(a1 - h1, max(a2 - h2, a3 - h3)) + mx
        phi[r - r0] = min(a1 + h1, min(a2 + h2, a3 + h3)) + mx
    return ra, rb


@njit(cache=True, nogil=True, error_model="numpy")
def _swept_kernel(px, py, theta, n_poses, half_len, half_wid, prefix, unknown, out_sum, out_cells, k_start=0, k_stop=-1):
    """px, py: (K, P) pose centres in cell units (cell (r, c) centre at X=c, Y=r); theta: (K, P-1).
    half_len/half_wid: footprint half extents in cells. Writes Σ density and swept cell counts."""
    K = px.shape[0] if k_stop < 0 else k_stop
    rows = prefix.shape[0]
    cols = prefix.shape[1] - 1
    rad = np.sqrt(half_len * half_len + half_wid * half_wid)
    cap = 64
    lo_a = np.empty((MAX_SPANS_PER_ROW, cap), np.int64)
    hi_a = np.empty((MAX_SPANS_PER_ROW, cap), np.int64)
    cnt = np.zeros(cap, np.int64)
    plo = np.empty(cap)
    phi = np.empty(cap)
    cos_t = np.cos(theta[k_start:K])
    sin_t = np.sin(theta[k_start:K])
    for k in range(k_start, K):
        n = n_poses[k]
        ymin = 1e300
        ymax = -1e300
        for i in range(n):
            if py[k, i] < ymin:
                ymin = py[k, i]
            if py[k, i] > ymax:
                ymax = py[k, i]
        r0 = int(np.ceil(ymin - rad)) - 1
        r1 = int(np.floor(ymax + rad)) + 1
        nr = r1 - r0 + 1
        if nr > lo_a.shape[1]:
            cap = 2 * nr
            lo_a = np.empty((MAX_SPANS_PER_ROW, cap), np.int64)
            hi_a = np.empty((MAX_SPANS_PER_ROW, cap), np.int64)
            cnt = np.zeros(cap, np.int64)
            plo = np.empty(cap)
            phi = np.empty(cap)
        cnt[:nr] = 0
        overflow = False
        for s in range(n - 1):
            mx, my, t1, h1, t2, h2, t3, h3, hy = _piece_params(
                px[k, s], py[k, s], px[k, s + 1] - px[k, s], py[k, s + 1] - py[k, s], cos_t[k - k_start, s], sin_t[k - k_start, s],
                half_len, half_wid)
            ra = int(np.ceil(my - hy))
            rb = int(np.floor(my + hy))
            for r in range(ra, rb + 1):  # closed-form slices, branch-free (vectorised by LLVM)
                e = r - my
                a1 = t1 * e
                a2 = t2 * e
                a3 = t3 * e
                xlo = max(a1 - h1, max(a2 - h2, a3 - h3)) + mx
                xhi = min(a1 + h1, min(a2 + h2, a3 + h3)) + mx
                plo[r - r0] = np.ceil(xlo)
                phi[r - r0] = np.floor(xhi)
            for r in range(ra, rb + 1):
                i = r - r0
                if not plo[i] <= phi[i]:  # empty slice (also NaN-safe)
                    continue
                clo = int(plo[i])
                chi = int(phi[i])
                ni = cnt[i]
                if ni == 0:
                    lo_a[0, i] = clo
                    hi_a[0, i] = chi
                    cnt[i] = 1
                    continue
                if ni == 1 and clo <= hi_a[0, i] + 1 and chi >= lo_a[0, i] - 1:  # common case: extend
                    if clo < lo_a[0, i]:
                        lo_a[0, i] = clo
                    if chi > hi_a[0, i]:
                        hi_a[0, i] = chi
                    continue
                if not _insert_span(lo_a, hi_a, cnt, i, clo, chi):
                    overflow = True
                    break
            if overflow:
                break
        if overflow:
            total, ncell = _bitmap_fallback(px, py, cos_t[k - k_start], sin_t[k - k_start], k, n, half_len, half_wid,
                                            prefix, unknown)
            out_sum[k] = total
            out_cells[k] = ncell
            continue
        total = 0.0
        ncell = 0
        for i in range(nr):
            r = r0 + i
            for j in range(cnt[i]):
                lo = lo_a[j, i]
                hi = hi_a[j, i]
                count = hi - lo + 1
                ncell += count
                if r < 0 or r >= rows:
                    total += count * unknown
                    continue
                cl = lo if lo > 0 else 0
                ch = hi if hi < cols - 1 else cols - 1
                inside = 0
                if cl <= ch:
                    total += prefix[r, ch + 1] - prefix[r, cl]
                    inside = ch - cl + 1
                total += (count - inside) * unknown
        out_sum[k] = total
        out_cells[k] = ncell


@njit(cache=True, nogil=True)
def _bitmap_fallback(px, py, cos_k, sin_k, k, n, half_len, half_wid, prefix, unknown):
    """Exact union for one path with more than MAX_SPANS_PER_ROW disjoint spans in a row:
    mark the cells of every piece's row slices in a bitmap of the path's bounding box."""
    rows = prefix.shape[0]
    cols = prefix.shape[1] - 1
    rad = np.sqrt(half_len * half_len + half_wid * half_wid)
    xmin = xmax = px[k, 0]
    ymin = ymax = py[k, 0]
    for i in range(n):
        xmin = min(xmin, px[k, i])
        xmax = max(xmax, px[k, i])
        ymin = min(ymin, py[k, i])
        ymax = max(ymax, py[k, i])
    c0 = int(np.floor(xmin - rad)) - 1
    r0 = int(np.floor(ymin - rad)) - 1
    nc = int(np.ceil(xmax + rad)) + 2 - c0
    nr = int(np.ceil(ymax + rad)) + 2 - r0
    mark = np.zeros((nr, nc), np.bool_)
    plo = np.empty(nr)
    phi = np.empty(nr)
    for s in range(n - 1):
        ra, rb = _piece_rows(px[k, s], py[k, s], px[k, s + 1] - px[k, s], py[k, s + 1] - py[k, s],
                             cos_k[s], sin_k[s], half_len, half_wid, plo, phi, r0)
        for r in range(ra, rb + 1):
            i = r - r0
            if plo[i] <= phi[i]:
                for cc in range(int(np.ceil(plo[i])), int(np.floor(phi[i])) + 1):
                    mark[i, cc - c0] = True
    total = 0.0
    ncell = 0
    for i in range(nr):
        r = r0 + i
        for j in range(nc):
            if mark[i, j]:
                cc = c0 + j
                ncell += 1
                if 0 <= r < rows and 0 <= cc < cols:
                    total += prefix[r, cc + 1] - prefix[r, cc]
                else:
                    total += unknown
    return total, ncell


@njit(cache=True, nogil=True, parallel=True)
def _swept_parallel(px, py, theta, n_poses, half_len, half_wid, prefix, unknown, out_sum, out_cells, n_chunks):
    """The kernel over ``n_chunks`` contiguous blocks of candidates, one thread per block."""
    K = px.shape[0]
    for c in prange(n_chunks):
        a = c * K // n_chunks
        b = (c + 1) * K // n_chunks
        if b > a:
            _swept_kernel(px, py, theta, n_poses, half_len, half_wid, prefix, unknown, out_sum, out_cells, a, b)


def swept_density_sums(paths: np.ndarray, n_poses: np.ndarray | None, origin_xy: np.ndarray, resolution_m: float,
                       prefix: np.ndarray, width_m: float, length_m: float,
                       unknown_kg_m2: float, threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Σ_{c∈S} d_m(c) (kg/m², summed over swept cells) and the swept cell count per path.

    ``paths``: (K, P, 2|3) world metres (and yaw, rad); ``n_poses``: poses used per path (None = P);
    ``origin_xy``, ``resolution_m``: the grid geometry (``common.frames.Grid``); ``prefix``: from
    :func:`prefix_sums`. Multiply the sum by the cell area to get the swept mass in kg.
    ``threads`` > 1 splits the candidates over that many threads (numba; same results).
    """
    paths = np.asarray(paths, np.float64)
    K, P = paths.shape[:2]
    n = np.full(K, P, np.int64) if n_poses is None else np.asarray(n_poses, np.int64)
    theta = segment_headings(paths, n)
    if theta.shape[1] == 0:
        theta = np.zeros((K, 1))
    px = np.ascontiguousarray((paths[:, :, 0] - origin_xy[0]) / resolution_m - 0.5)
    py = np.ascontiguousarray((paths[:, :, 1] - origin_xy[1]) / resolution_m - 0.5)
    out_sum = np.zeros(K)
    out_cells = np.zeros(K, np.int64)
    args = (px, py, np.ascontiguousarray(theta), n, 0.5 * length_m / resolution_m, 0.5 * width_m / resolution_m,
            np.ascontiguousarray(prefix, np.float64), float(unknown_kg_m2), out_sum, out_cells)
    if threads > 1 and K >= 64:
        if numba.config.THREADING_LAYER == "default":  # the TBB found here is too old: numba warns, then skips it
            numba.config.THREADING_LAYER = "workqueue"
        numba.set_num_threads(min(int(threads), numba.config.NUMBA_NUM_THREADS))
        _swept_parallel(*args, 4 * int(threads))
    else:
        _swept_kernel(*args)
    return out_sum, out_cells
