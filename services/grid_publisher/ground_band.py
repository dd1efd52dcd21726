"""The ground band of the grid (docs/design.md §1.6): per ground tile, the height above the tile's
ground plane (m) up to which a voxel centre counts as ground (:func:`tile_bands`), and the sorted
multiset of a tile's near-ground (voxel, cell) pairs the grid builder keeps to move a tile's band
incrementally (:func:`multiset_update`, :func:`band_of_sorted`).

The bands are read off the sorted heights by :func:`band_from_sorted` with the same float64
arithmetic as ``np.median`` + ``np.percentile`` (checked bit-equal to numpy on 300 k random and
voxel-lattice tie cases), without their per-call cost (docs/benchmarks.md §9).
"""
from __future__ import annotations

import math

import numpy as np

from common.sorted_keys import merge_positions, merged

#: tile key = tx * TILE_KEY + ty (tile indices of :meth:`~services.grid_publisher.ground.GroundModel.tile_of`)
TILE_KEY = 1_000_003


def band_floor(voxel_size_m: float) -> float:
    """The smallest adaptive band (m): 0.6 voxel + 5 cm (a ground layer is at least a voxel thick)."""
    return 0.6 * voxel_size_m + 0.05


def tile_bands(h: np.ndarray, tkey: np.ndarray, voxel_size_m: float, ground_tol_m: float | None,
               max_ground_tol_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unique tile keys, band per tile, index of each pair's tile) of (voxel, cell) pairs at height
    ``h`` (m above the ground plane) in tiles ``tkey`` (:data:`TILE_KEY`): the height up to which a
    voxel centre is ground.

    Fixed ``ground_tol_m`` when set. Otherwise per tile: the ground layer of a map built from
    drifting poses is a few voxels thick and the plane (fitted on the lowest points) sits near its
    bottom. The layer's centre is the median height of the voxels within ``±max_ground_tol_m`` of
    the plane; nothing lies below the ground, so the spread under the centre (95th percentile)
    mirrored above it gives the band's top: centre + spread, at least :func:`band_floor` and at most
    ``max_ground_tol_m``. One percentile per tile (a loop over tiles, not voxels). The grid builds
    pass the pairs of whole tiles, so a tile's band does not depend on where the window cuts it.
    """
    uk, inv = np.unique(tkey, return_inverse=True)
    floor = band_floor(voxel_size_m)
    if ground_tol_m is not None:
        return uk, np.full(len(uk), float(ground_tol_m)), inv
    cap = max(floor, max_ground_tol_m)
    band = np.full(len(uk), floor)
    near = np.isfinite(h) & (np.abs(h) <= cap)
    if not near.any():
        return uk, band, inv
    ki = inv[near]
    order = np.argsort(ki, kind="stable")
    ks, hs = ki[order], h[near][order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    ends = np.r_[starts[1:], len(ks)]
    for a, b in zip(starts, ends, strict=True):
        if b - a < 20:
            continue
        band[ks[a]] = band_from_sorted(np.sort(hs[a:b]), floor, cap)
    return uk, band, inv



def band_of_sorted(hs: np.ndarray, voxel_size_m: float, max_ground_tol_m: float) -> float:
    """The band of one tile from its near-ground pair heights (ascending) — :func:`tile_bands`' formula."""
    floor = band_floor(voxel_size_m)
    cap = max(floor, max_ground_tol_m)
    hs = hs[: np.searchsorted(hs, cap, "right")]  # the multiset reaches local_ground_m higher: not the band's
    if len(hs) < 20:
        return floor
    return band_from_sorted(hs, floor, cap)



def band_from_sorted(hs: np.ndarray, floor: float, cap: float) -> float:
    """``clip(median + 95th percentile of (median − h) over h < median, floor, cap)`` of ascending
    heights ``hs`` (≥ 1), read off the sorted array: the same float64 arithmetic as ``np.median`` and
    ``np.percentile(…, 95)`` (linear method), without their partition and per-call overhead, paid
    for every tile a MapUpdate touches (docs/benchmarks.md §9)."""
    n = len(hs)
    m = n // 2
    centre = float(hs[m]) if n % 2 else (float(hs[m - 1]) + float(hs[m])) / 2.0
    j = int(np.searchsorted(hs, centre, "left"))  # hs[:j] < centre; centre − hs[j-1-k] ascends with k
    spread = 0.0
    if j:
        v = (j - 1) * 0.95
        i0 = math.floor(v)
        if v >= j - 1:
            spread = centre - float(hs[0])
        else:
            a, b = centre - float(hs[j - 1 - i0]), centre - float(hs[j - 2 - i0])
            g = v - i0
            d = b - a
            spread = a + d * g if g < 0.5 else b - d * (1 - g)
    return float(np.clip(centre + spread, floor, cap))



def multiset_update(near: tuple[np.ndarray, ...], h: np.ndarray, R: np.ndarray, C: np.ndarray, key: np.ndarray,
                     sign: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """A tile's near-ground pairs (h ascending, R, C, voxel key) with pairs added (sign +1) and
    removed (−1); None when a removal is ambiguous (ties in h, repeated removals): refetch then."""
    hs, Rs, Cs, Ks = near
    add, rm = sign > 0, sign < 0
    if add.any():
        # what np.insert(a, searchsorted(hs, new, "right"), new) gives, with the positions worked out
        # once for the four arrays instead of in each of four np.insert calls (~46 tiles per build)
        o = np.flatnonzero(add)[np.argsort(h[add], kind="stable")]
        dest, old = merge_positions(hs, h[o], side_first=False)
        hs, Rs, Cs, Ks = (merged(a, v[o], dest, old) for a, v in ((hs, h), (Rs, R), (Cs, C), (Ks, key)))
    if rm.any():
        rh = h[rm]
        pos = np.searchsorted(hs, rh, "left")
        if len(np.unique(pos)) != len(pos) or (pos >= len(hs)).any():
            return None
        if not (np.array_equal(hs[pos], rh) and np.array_equal(Ks[pos], key[rm]) and np.array_equal(Rs[pos], R[rm])
                and np.array_equal(Cs[pos], C[rm])):
            return None
        kept = np.ones(len(hs), bool)
        kept[pos] = False
        hs, Rs, Cs, Ks = hs[kept], Rs[kept], Cs[kept], Ks[kept]
    return hs, Rs, Cs, Ks
