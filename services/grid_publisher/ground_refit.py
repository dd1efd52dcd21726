"""When the grid's ground planes are refitted, and from which voxels (docs/design.md §1.6).

The grid builder reports the voxels that came or went (:meth:`GroundRefit.touched`: their tiles
become dirty) or that everything changed (:meth:`GroundRefit.everything`); before each build
:meth:`GroundRefit.run` refits tiles never seen at once and the other dirty tiles a few per build,
from the ground voxel of every column of those tiles (its lowest with the ground's ``min_hits``
returns, else its lowest: :func:`services.grid_publisher.ground.lowest_reliable_of_sorted`), found in
the voxel store by key ranges.
"""
from __future__ import annotations

import math
import time

import numpy as np

from common.sorted_keys import concat_ranges
from common.voxel_index import BIAS, pack_ijk
from services.grid_publisher.ground import GroundModel, lowest_reliable_of_sorted
from services.grid_publisher.ground_band import TILE_KEY
from services.grid_publisher.voxel_store import VoxelStore


def due_tiles(queue: set[tuple[int, int]], queued_at: dict[tuple[int, int], int], robot_xy: np.ndarray | None,
              n: int, tile_m: float) -> list[tuple[int, int]]:
    """The ``n`` (at least 1) tiles of ``queue`` to refit now: those waiting since the earliest
    queueing round (``queued_at``) first, nearest ``robot_xy`` (world metres) among those. Nearest
    first alone starved the far tiles: the tiles round a moving robot are dirty again at every round,
    so a far tile kept the plane of its first few columns (docs/benchmarks.md §9.1)."""
    take = sorted(queue)
    n = max(1, int(n))
    if len(take) <= n:
        return take
    c = np.array(take, np.float64) * tile_m + 0.5 * tile_m
    xy = np.zeros(2) if robot_xy is None else np.asarray(robot_xy, np.float64)
    since = np.array([queued_at.get(k, 0) for k in take], np.int64)
    order = np.lexsort((((c - xy) ** 2).sum(axis=1), since))[:n]
    return [take[i] for i in order]


class GroundRefit:
    """The refit schedule of ``ground``'s tiles from the voxels of ``store``: dirty tiles are queued
    at most every ``refit_s`` seconds and ``refit_tiles`` of the queue, the longest waiting first
    (:func:`due_tiles`), are refitted per build."""

    def __init__(self, ground: GroundModel, store: VoxelStore, refit_s: float, refit_tiles: int):
        self.ground, self.store = ground, store
        self.refit_s, self.refit_tiles = float(refit_s), int(refit_tiles)
        self.dirty: set[tuple[int, int]] | None = None  # tiles whose voxels came or went since their refit
        self.all_dirty = True                           # refit every tile at the next run
        self.last_refit = -1e18                         # time.monotonic() of the last queueing
        self.queue: set[tuple[int, int]] = set()        # dirty tiles due for a refit, a few per build
        self.queued_at: dict[tuple[int, int], int] = {}  # tile -> the queueing round it has waited since
        self.rounds = 0

    def everything(self) -> None:
        """Every tile is refitted at the next :meth:`run` (a new map, a full update)."""
        self.all_dirty = True

    def touched(self, ijk: np.ndarray) -> None:
        """The voxels ``ijk`` (M, 3) were inserted or evicted: their tiles are dirty."""
        if self.all_dirty or not len(ijk):
            return
        vs = self.store.voxel_size_m
        tx, ty = self.ground.tile_of((ijk[:, 0] + 0.5) * vs, (ijk[:, 1] + 0.5) * vs)
        if len(tx) >= 100_000:
            self.all_dirty = True
            return
        u = np.unique(tx * TILE_KEY + ty)  # a few tiles: the set is built from those, not per voxel
        ux = (u + TILE_KEY // 2) // TILE_KEY
        self.dirty = (self.dirty or set()) | set(zip(ux.tolist(), (u - ux * TILE_KEY).tolist(), strict=True))

    def _ground_points(self, slots: np.ndarray) -> np.ndarray:
        """(M, 3) ijk of the ground voxel of every column among the voxels ``slots`` (key order)."""
        ijk = self.store.col("ijk_")[slots]
        return ijk[lowest_reliable_of_sorted(ijk, self.store.col("hits")[slots], self.ground.s.min_hits)]

    def run(self, robot_xy: np.ndarray | None = None) -> None:
        """Refit ground planes: tiles never seen at once; the other dirty tiles every
        ``ground_refit_s``, queued and refitted ``ground_refit_tiles`` per build, the longest
        waiting first and nearest to ``robot_xy`` among those. (Refitting every dirty tile in one build — one RANSAC each, then every
        cell of the tiles whose plane moved — made one build per period many times slower than the
        others, and that build's wait was the pipeline's latency tail; docs/benchmarks.md §9.)"""
        vs = self.store.voxel_size_m
        if self.all_dirty:
            low = self._ground_points(self.store.key_order())  # every voxel (O(map): a refit of every tile)
            self.ground.refit((low + 0.5) * vs, None)
            self.all_dirty = False
            self.dirty, self.queue, self.queued_at = set(), set(), {}
            self.last_refit = time.monotonic()
            return
        dirty = self.dirty or set()
        new_tiles = {t for t in dirty if t not in self.ground.level}
        if new_tiles:  # tiles never seen get a plane at once
            self._refit_tiles(self.tile_slots(new_tiles), new_tiles)
            dirty -= new_tiles
            self.queue -= new_tiles
            for k in new_tiles:
                self.queued_at.pop(k, None)
        now = time.monotonic()
        if dirty and now - self.last_refit >= self.refit_s:
            self.last_refit = now
            self.rounds += 1
            for t in dirty - self.queue:
                self.queued_at[t] = self.rounds
            self.queue |= dirty
            dirty = set()
        self.dirty = dirty
        if not self.queue:
            return
        tiles = set(due_tiles(self.queue, self.queued_at, robot_xy, int(self.refit_tiles), self.ground.s.tile_m))
        self._refit_tiles(self.tile_slots(tiles), tiles)
        self.queue -= tiles
        for k in tiles:
            self.queued_at.pop(k, None)

    def tile_slots(self, tiles: set[tuple[int, int]]) -> np.ndarray:
        """The voxels (slots, key order) whose centres lie in ``tiles``, found by key ranges — one
        (i, j0..j1) run per voxel row i of each tile — so a refit of a few tiles costs O(their
        voxels · log map), not O(map). (In the 10 Hz pipeline the O(map) gather of every voxel for
        each refit was a large share of the grid publisher's CPU; docs/benchmarks.md §9.) Voxels of neighbouring tiles that
        a row run takes along are filtered out in :meth:`_refit_tiles`."""
        vs = self.store.voxel_size_m
        t = self.ground.s.tile_m
        if not tiles:
            return np.zeros(0, np.int64)
        ti = np.array(sorted(tiles), np.int64).reshape(-1, 2)
        # voxel index ranges whose centres (i + 0.5)·vs can fall in each tile (per tile, as floats)
        i0 = np.array([math.floor(tx * t / vs) - 1 for tx in ti[:, 0].tolist()], np.int64)
        i1 = np.array([math.ceil((tx + 1) * t / vs) + 1 for tx in ti[:, 0].tolist()], np.int64)
        j0 = np.array([math.floor(ty * t / vs) - 1 for ty in ti[:, 1].tolist()], np.int64)
        j1 = np.array([math.ceil((ty + 1) * t / vs) + 1 for ty in ti[:, 1].tolist()], np.int64)
        n = i1 - i0 + 1
        ri = concat_ranges(i0, i1 + 1)  # one (i, j0..j1) span per voxel row of each tile
        A, B = np.repeat(j0, n), np.repeat(j1, n)
        o = np.lexsort((B, A, ri))
        ri, A, B = ri[o], A[o], B[o]
        # overlapping or adjacent spans of one row merge (the ranges must be disjoint and sorted): the
        # running max of the span ends within a row, by an offset per row that keeps rows apart
        off = (ri - ri[0]) * (1 << 23)
        top = np.maximum.accumulate(B + off) - off
        start = np.r_[True, (ri[1:] != ri[:-1]) | (A[1:] > top[:-1] + 1)]
        first = np.flatnonzero(start)
        last = np.r_[first[1:] - 1, len(ri) - 1]
        lo_a, hi_a = np.column_stack([ri[first], A[first]]), np.column_stack([ri[first], top[last]])
        k_lo = pack_ijk(np.column_stack([lo_a, np.full(len(lo_a), -BIAS)]))
        k_hi = pack_ijk(np.column_stack([hi_a, np.full(len(hi_a), BIAS - 1)]))
        return self.store.range_slots(k_lo, k_hi)

    def _refit_tiles(self, slots: np.ndarray, tiles: set[tuple[int, int]]) -> None:
        vs = self.store.voxel_size_m
        ijk = self.store.col("ijk_")[slots]
        tx, ty = self.ground.tile_of((ijk[:, 0] + 0.5) * vs, (ijk[:, 1] + 0.5) * vs)
        dirty = np.array(sorted(tiles), np.int64).reshape(-1, 2)
        x0, y0 = dirty.min(axis=0)
        lut = np.zeros(tuple(dirty.max(axis=0) - dirty.min(axis=0) + 1), bool)
        lut[dirty[:, 0] - x0, dirty[:, 1] - y0] = True
        ix, iy = tx - x0, ty - y0
        ok = (ix >= 0) & (ix < lut.shape[0]) & (iy >= 0) & (iy < lut.shape[1])
        m = np.zeros(len(ijk), bool)
        m[ok] = lut[ix[ok], iy[ok]]
        low = self._ground_points(slots[m])
        self.ground.refit((low + 0.5) * vs, tiles)
