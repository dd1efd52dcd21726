"""Small numpy helpers for sorted int64 key arrays: the voxel index of :mod:`common.voxel_index`
(a sorted main run plus a small sorted side run of recent inserts, key ranges read with
``searchsorted``) and the grid's per-tile sorted multisets."""
from __future__ import annotations

import numpy as np


def concat_ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The integers of the half-open ranges [lo[q], hi[q]) (hi >= lo), concatenated in order."""
    n = np.asarray(hi) - np.asarray(lo)
    tot = int(n.sum())
    if not tot:
        return np.zeros(0, np.int64)
    return np.repeat(lo - np.r_[0, np.cumsum(n)[:-1]], n) + np.arange(tot)


def merge_positions(main: np.ndarray, side: np.ndarray, side_first: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Where the sorted keys ``main`` and ``side`` land in their sorted merge: (positions of the
    ``side`` keys, mask of the positions that take the ``main`` keys, in order). Equal keys: the
    ``side`` ones first (``side_first``), else after those of ``main``; ``side``'s own order is kept."""
    dest = np.searchsorted(main, side, "left" if side_first else "right") + np.arange(len(side))
    from_main = np.ones(len(main) + len(side), bool)
    from_main[dest] = False
    return dest, from_main


def merged(main: np.ndarray, side: np.ndarray, dest: np.ndarray, from_main: np.ndarray) -> np.ndarray:
    """The merge of :func:`merge_positions` for one array: ``side``'s values at ``dest``, ``main``'s
    at the positions ``from_main`` marks (in ``main``'s dtype). Several arrays that follow the same
    keys share one call of :func:`merge_positions`."""
    out = np.empty(len(from_main), main.dtype)
    out[dest] = side
    out[from_main] = main
    return out


def find_sorted(keys: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hit, pos) of ``queries`` in the sorted ``keys``: ``keys[pos[q]] == queries[q]`` where
    ``hit[q]``; ``pos`` is clipped into range (0 for an empty ``keys``, where nothing hits)."""
    queries = np.asarray(queries)
    if not len(keys):
        return np.zeros(len(queries), bool), np.zeros(len(queries), np.int64)
    pos = np.minimum(np.searchsorted(keys, queries), len(keys) - 1)
    return keys[pos] == queries, pos


def range_bounds(keys: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(start, stop) positions in the sorted int ``keys`` of the inclusive key ranges [lo[q], hi[q]],
    sorted and disjoint (lo[q] <= hi[q] < lo[q + 1]): ``keys[start[q]:stop[q]]`` are the keys in
    range q. One ``searchsorted`` over the interleaved bounds (lo[0], hi[0] + 1, lo[1], ...), which
    are sorted, instead of one per side: numpy's binary search starts each query where the previous
    one ended when the queries increase."""
    q = np.empty(2 * len(lo), np.int64)
    q[0::2], q[1::2] = lo, np.asarray(hi, np.int64) + 1
    pos = np.searchsorted(keys, q, "left")
    return pos[0::2], pos[1::2]
