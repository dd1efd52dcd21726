"""Ground model: one RANSAC plane per square tile of the world (:func:`fit_plane`), docs/design.md §1.6.

Per tile (default 5 m × 5 m, world frame, metres) the plane is fitted on the *lowest* voxel centre
of every (x, y) column in the tile (the lowest with ``min_hits`` returns, where the column has one:
:func:`lowest_reliable_of_sorted`), so canopies and walls do not pull the plane up; a plane whose
normal leans more than ``max_slope_deg`` from vertical is refused. Tiles with fewer than
``min_columns`` columns (or a refused plane) borrow the plane of the nearest fitted tile within
``borrow_rings`` tiles, else use a level plane at the 10th percentile of their lowest points. So
sloped and uneven fields get a piecewise-planar ground. Planes are cached per tile and refitted only
for tiles marked dirty (voxels added or evicted there).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class GroundSettings:
    tile_m: float = 5.0
    distance_m: float = 0.08        # RANSAC inlier distance
    min_columns: int = 30
    max_slope_deg: float = 30.0
    iterations: int = 200
    borrow_rings: int = 2
    seed: int = 0
    refit_change: float = 0.1       # a dirty tile is refitted when its column count changed by this fraction
    #: a column's ground point is its lowest voxel with at least this many returns (hits), else its lowest
    #: (lowest_reliable_of_sorted): a lone return of range noise below the surface is not the ground
    min_hits: int = 2


def lowest_per_column(ijk: np.ndarray) -> np.ndarray:
    """Index of the lowest voxel (smallest k) of every (i, j) column (sort-based, vectorised)."""
    if len(ijk) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
    s = ijk[order]
    first = np.ones(len(s), bool)
    first[1:] = (s[1:, 0] != s[:-1, 0]) | (s[1:, 1] != s[:-1, 1])
    return order[first]


def lowest_of_sorted(ijk: np.ndarray) -> np.ndarray:
    """Index of the lowest voxel of every (i, j) column of voxels in key order (i, j, k ascending):
    the first of each column's run — what :func:`lowest_per_column` gives, without its sort."""
    if not len(ijk):
        return np.zeros(0, np.int64)
    first = np.ones(len(ijk), bool)
    first[1:] = (ijk[1:, 0] != ijk[:-1, 0]) | (ijk[1:, 1] != ijk[:-1, 1])
    return np.flatnonzero(first)


def lowest_reliable_of_sorted(ijk: np.ndarray, hits: np.ndarray, min_hits: int) -> np.ndarray:
    """Index of the ground voxel of every (i, j) column of voxels in key order: the lowest one with at
    least ``min_hits`` hits, or the column's lowest when none has that many (a column seen once, far
    away). The planes were 2-3 cm low on the park scenes without it: range noise puts a lone return
    just below the surface into the voxel under it (docs/benchmarks.md §9.1, "Reliable ground")."""
    first = lowest_of_sorted(ijk)
    if min_hits <= 1 or not len(first):
        return first
    n = len(ijk)
    pos = np.where(np.asarray(hits) >= min_hits, np.arange(n), n)
    best = np.minimum.reduceat(pos, first)  # the first reliable voxel of each column's run, n if none
    return np.where(best < n, best, first)


def percentile10(z: np.ndarray) -> float:
    """``float(np.percentile(z, 10))`` (linear method, the same float64 arithmetic; checked equal on
    100 k random and voxel-lattice cases) off one sort, without its ~50 µs of per-call overhead."""
    s = np.sort(z)
    n = len(s)
    v = (n - 1) * 0.1
    i0 = math.floor(v)
    a, b = float(s[i0]), float(s[min(i0 + 1, n - 1)])
    g, d = v - i0, b - a
    return a + d * g if g < 0.5 else b - d * (1 - g)


#: at most this many points score the RANSAC candidates (:func:`fit_plane`)
SCORE_POINTS = 256


def fit_plane(points: np.ndarray, s: GroundSettings) -> np.ndarray | None:
    """RANSAC plane ``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, c > 0, |n| = 1, refined by least
    squares on its inliers, or None when there are too few points or the plane is steeper than
    ``max_slope_deg``. The same points always give the same plane: ``iterations`` candidate planes
    through point triples drawn with a generator seeded by ``seed``, all scored at once (numpy);
    the most inliers win, the first on a tie. (Open3D's ``segment_plane`` is not reproducible:
    two fits of the same tile's points differed by up to 10 cm in height, so a restarted grid
    publisher could not rebuild the grid it had published.)"""
    P = np.asarray(points, np.float64)
    n_pts = len(P)
    if n_pts < max(3, s.min_columns):
        return None
    rng = np.random.default_rng(s.seed)
    tri = P[rng.integers(0, n_pts, (max(1, s.iterations), 3))]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return None
    nrm[ok] /= length[ok, None]
    d = -np.einsum("ij,ij->i", nrm, tri[:, 0])
    # candidates scored on at most SCORE_POINTS of the points (a fixed, seeded subset): the best of
    # 200 planes is as clear on 256 points as on a tile's 2 500, at a tenth of the cost
    S = P if n_pts <= SCORE_POINTS else P[rng.choice(n_pts, SCORE_POINTS, replace=False)]
    count = (np.abs(S @ nrm.T + d) < s.distance_m).sum(axis=0)  # (candidates,)
    count[~ok] = -1
    best = int(np.argmax(count))
    if count[best] < 3:
        return None
    Q = P[np.abs(P @ nrm[best] + d[best]) < s.distance_m]
    if len(Q) < 3:
        return None
    c = Q.mean(axis=0)
    normal = np.linalg.svd(Q - c, full_matrices=False)[2][2]  # the direction of least spread
    plane = np.r_[normal, -normal @ c]
    if not np.isfinite(plane).all():
        return None
    if plane[2] < 0:
        plane = -plane
    if plane[2] < math.cos(math.radians(s.max_slope_deg)):
        return None
    return plane


class GroundModel:
    """Cached per-tile planes over a voxel map. ``update(centres_lowest, tiles_dirty)`` refits;
    ``height(x, y)`` gives the ground z (NaN where no tile has a plane)."""

    def __init__(self, settings: GroundSettings | None = None):
        self.s = settings or GroundSettings()
        self.fitted: dict[tuple[int, int], np.ndarray] = {}   # tile -> plane from its own points
        self.level: dict[tuple[int, int], float] = {}          # tile -> fallback level z
        self.planes: dict[tuple[int, int], np.ndarray] = {}    # tile -> plane used (own or borrowed)
        self.columns: dict[tuple[int, int], int] = {}          # tile -> column count at the last fit
        self.fits = 0
        self.version = 0  # bumped by every refit
        self.changed: set[tuple[int, int]] = set()  # tiles whose plane (in ``planes``) changed, came or went since take_changed()
        self._lut: tuple | None = None  # (version, x0, y0, lut, P) of height(): planes change only in a refit

    def tile_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.floor(np.asarray(x) / self.s.tile_m).astype(np.int64), np.floor(np.asarray(y) / self.s.tile_m).astype(np.int64)

    def refit(self, lowest_xyz: np.ndarray, tiles: set[tuple[int, int]] | None = None) -> None:
        """Refit the planes of ``tiles`` (all tiles present when None) from the lowest column points
        (N, 3) world metres, then resolve borrowed planes for every known tile."""
        tx, ty = self.tile_of(lowest_xyz[:, 0], lowest_xyz[:, 1])
        key = tx * 1_000_003 + ty
        order = np.argsort(key, kind="stable")
        ks = key[order]
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]]) if len(ks) else np.zeros(0, np.int64)
        ends = np.r_[starts[1:], len(ks)] if len(ks) else np.zeros(0, np.int64)  # no points: no tiles
        present = set()
        touched: set[tuple[int, int]] = set()  # tiles whose own plane or level may have changed
        for a, b in zip(starts, ends, strict=True):  # one Open3D call per tile, not per point
            idx = order[a:b]
            t = (int(tx[idx[0]]), int(ty[idx[0]]))
            present.add(t)
            if tiles is not None and t not in tiles and (t in self.fitted or t in self.level):
                continue
            last = self.columns.get(t)
            if last is not None and abs(len(idx) - last) < max(20, self.s.refit_change * last):
                continue  # the ground of this tile has barely changed: keep its plane
            pts = lowest_xyz[idx]
            touched.add(t)
            self.columns[t] = len(idx)
            plane = fit_plane(pts, self.s)
            self.fits += 1
            if plane is None:
                self.fitted.pop(t, None)
            else:
                self.fitted[t] = plane
            self.level[t] = percentile10(pts[:, 2])
        for t in list(self.level):  # tiles whose voxels are all gone
            if t not in present and (tiles is None or t in tiles):
                self.level.pop(t, None)
                self.fitted.pop(t, None)
                self.columns.pop(t, None)
                touched.add(t)
        self._resolve(None if tiles is None else touched)
        self.version += 1

    def _resolve(self, touched: set[tuple[int, int]] | None = None) -> None:
        """``planes`` from ``fitted`` and ``level``: of every tile (``touched`` None), else of the
        tiles within ``borrow_rings`` of a touched one (the only ones whose borrowed plane can move:
        a full pass over every tile per refit cost a measurable share of the grid publisher's CPU,
        docs/benchmarks.md §9). ``changed``
        gets the tiles whose plane changed (added to those not yet taken)."""
        old = self.planes
        if touched is None:
            todo = set(self.level) | set(old)
            self.planes = {}
        else:
            R = self.s.borrow_rings
            todo = {(x + dx, y + dy) for x, y in touched for dx in range(-R, R + 1) for dy in range(-R, R + 1)}
            todo = {t for t in todo if t in self.level or t in old}
            self.planes = dict(old)
        for t in todo:
            if t not in self.level:
                self.planes.pop(t, None)
                if t in old:
                    self.changed.add(t)
                continue
            p = self._plane_of(t)
            self.planes[t] = p
            q = old.get(t)
            if q is None or not np.array_equal(p, q):
                self.changed.add(t)

    def take_changed(self) -> set[tuple[int, int]]:
        """The tiles whose plane changed since the last call (and forget them)."""
        got, self.changed = self.changed, set()
        return got

    def _plane_of(self, t: tuple[int, int]) -> np.ndarray:
        """The plane a tile uses: its own, else the nearest fitted one within ``borrow_rings``, else level."""
        if t in self.fitted:
            return self.fitted[t]
        for ring in range(1, self.s.borrow_rings + 1):
            cands = [(dx * dx + dy * dy, (t[0] + dx, t[1] + dy)) for dx in range(-ring, ring + 1)
                     for dy in range(-ring, ring + 1) if max(abs(dx), abs(dy)) == ring
                     and (t[0] + dx, t[1] + dy) in self.fitted]
            if cands:
                return self.fitted[min(cands)[1]]
        return np.array([0.0, 0.0, 1.0, -self.level[t]])

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground z (m) at world (x, y) from the plane of the tile containing it; NaN without one."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        out = np.full(x.shape, np.nan)
        if not self.planes:
            return out
        tx, ty = self.tile_of(x, y)
        if self._lut is None or self._lut[0] != self.version:
            keys = np.array(list(self.planes), np.int64).reshape(-1, 2)
            P = np.array(list(self.planes.values()))
            # dense lookup over the bounding box of known tiles, kept until the planes change
            x0, y0 = keys[:, 0].min(), keys[:, 1].min()
            lut = np.full((keys[:, 0].max() - x0 + 1, keys[:, 1].max() - y0 + 1), -1, np.int64)
            lut[keys[:, 0] - x0, keys[:, 1] - y0] = np.arange(len(keys))
            self._lut = (self.version, x0, y0, lut, P)
        _, x0, y0, lut, P = self._lut
        w, h = lut.shape
        ix, iy = tx - x0, ty - y0
        ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        sel = np.full(x.shape, -1, np.int64)
        sel[ok] = lut[ix[ok], iy[ok]]
        has = sel >= 0
        p = P[sel[has]]
        out[has] = -(p[:, 0] * x[has] + p[:, 1] * y[has] + p[:, 3]) / p[:, 2]
        return out
