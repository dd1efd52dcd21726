"""Brute-force reference of the swept-cell sums: a per-cell loop over the exact swept set.

Same definition as ``swept.py`` (read its docstring), computed the slow and obvious way: for every
cell of the path's bounding box (inside or outside the grid), the cell centre is tested against each
piece ``H_k = F(θ_k) ⊕ [p_k, p_{k+1}]`` by asking whether some t ∈ [0, 1] puts the centre inside the
footprint at ``p_k + t (p_{k+1} − p_k)`` (an interval intersection in the footprint's frame). A cell
is counted once however many pieces contain it. Used by the tests and by ``tta bench paths`` on a
subset (it is slow: seconds per path on a 0.1 m grid).
"""
from __future__ import annotations

import math

import numpy as np

from services.path_scorer.swept import segment_headings


def _in_piece(qx: float, qy: float, px: float, py: float, dx: float, dy: float, theta: float,
              half_len: float, half_wid: float) -> bool:
    """Is (qx, qy) in the footprint (half extents, heading theta) swept from (px, py) by (dx, dy)?"""
    c, s = math.cos(theta), math.sin(theta)
    ex, ey = qx - px, qy - py
    qu, qv = ex * c + ey * s, -ex * s + ey * c
    du, dv = dx * c + dy * s, -dx * s + dy * c
    t_lo, t_hi = 0.0, 1.0
    for q, d, h in ((qu, du, half_len), (qv, dv, half_wid)):
        # need |q - t d| <= h
        if abs(d) < 1e-300:
            if abs(q) > h:
                return False
            continue
        a, b = (q - h) / d, (q + h) / d
        if a > b:
            a, b = b, a
        t_lo, t_hi = max(t_lo, a), min(t_hi, b)
        if t_lo > t_hi:
            return False
    return True


def reference_sums(paths: np.ndarray, n_poses: np.ndarray | None, origin_xy: np.ndarray, resolution_m: float,
                   density: np.ndarray, width_m: float, length_m: float,
                   unknown_kg_m2: float) -> tuple[np.ndarray, np.ndarray]:
    """Σ density over swept cells and swept cell count per path, cell by cell (outside = unknown)."""
    paths = np.asarray(paths, np.float64)
    K, P = paths.shape[:2]
    n = np.full(K, P, np.int64) if n_poses is None else np.asarray(n_poses, np.int64)
    theta = segment_headings(paths, n)
    rows, cols = density.shape
    res = float(resolution_m)
    hl, hw = 0.5 * length_m, 0.5 * width_m
    rad = math.hypot(hl, hw)
    sums = np.zeros(K)
    cells = np.zeros(K, np.int64)
    for k in range(K):
        pts = paths[k, : n[k], :2]
        c_lo = math.floor((pts[:, 0].min() - rad - origin_xy[0]) / res) - 1
        c_hi = math.ceil((pts[:, 0].max() + rad - origin_xy[0]) / res) + 1
        r_lo = math.floor((pts[:, 1].min() - rad - origin_xy[1]) / res) - 1
        r_hi = math.ceil((pts[:, 1].max() + rad - origin_xy[1]) / res) + 1
        total, count = 0.0, 0
        for r in range(r_lo, r_hi + 1):
            qy = origin_xy[1] + (r + 0.5) * res
            for c in range(c_lo, c_hi + 1):
                qx = origin_xy[0] + (c + 0.5) * res
                inside = False
                for s in range(n[k] - 1):
                    px, py = pts[s]
                    if abs(qx - px) > rad + abs(pts[s + 1, 0] - px) or abs(qy - py) > rad + abs(pts[s + 1, 1] - py):
                        continue
                    if _in_piece(qx, qy, px, py, pts[s + 1, 0] - px, pts[s + 1, 1] - py, theta[k, s], hl, hw):
                        inside = True
                        break
                if not inside:
                    continue
                count += 1
                if 0 <= r < rows and 0 <= c < cols and np.isfinite(density[r, c]):
                    total += float(density[r, c])
                else:
                    total += unknown_kg_m2
        sums[k], cells[k] = total, count
    return sums, cells
