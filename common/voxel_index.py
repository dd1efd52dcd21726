"""The voxel key layout and the sorted voxel index, shared by the map keeper's ``VoxelMap`` and the
grid publisher's ``VoxelStore`` (one copy of the bit layout, one index; each store keeps its own
per-voxel columns, :mod:`common.slot_columns`).

Key layout: voxel ``ijk = floor(p / voxel_size_m)`` (world metres) is packed into one int64 key,
21 bits per axis with an offset of 2^20 (i, j, k in [−2^20, 2^20): ±104 km at 0.1 m), i in the top
field, then j, then k. Keys therefore sort by i, then j, then k: the voxels of one (i, j) column are
one key range (:func:`column_bounds`), those of one i row too.

Index (:class:`SortedIndex`): a *main* run of sorted keys with the slot of each, plus a small sorted
*side* run of recent inserts (disjoint from the main one), merged into it when the owner decides
(a cloud or an update then costs O(update · log map), amortised, instead of an ``np.insert`` into
the whole index every time). Reads search both runs with ``searchsorted``
(:mod:`common.sorted_keys`); nothing here knows what a slot holds.
"""
from __future__ import annotations

import numpy as np

from common.sorted_keys import concat_ranges, find_sorted, merge_positions, merged, range_bounds

BITS = 21
#: offset added to each index before packing: indices lie in [−BIAS, BIAS)
BIAS = 1 << (BITS - 1)
MASK = (1 << BITS) - 1


def pack_ijk(ijk: np.ndarray) -> np.ndarray:
    """(N, 3) int voxel indices → (N,) int64 keys, ordered by i, then j, then k."""
    b = np.asarray(ijk, np.int64) + BIAS
    return (b[:, 0] << (2 * BITS)) | (b[:, 1] << BITS) | b[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """(N,) int64 keys → (N, 3) int32 voxel indices."""
    k = np.asarray(keys, np.int64)
    out = np.empty((len(k), 3), np.int32)
    out[:, 0] = (k >> (2 * BITS)) - BIAS  # keys are non-negative: the top field needs no mask
    out[:, 1] = ((k >> BITS) & MASK) - BIAS
    out[:, 2] = (k & MASK) - BIAS
    return out


def key_i(keys: np.ndarray) -> np.ndarray:
    """The i index (int64) of each key."""
    return (np.asarray(keys, np.int64) >> (2 * BITS)) - BIAS


def key_j(keys: np.ndarray) -> np.ndarray:
    """The j index (int64) of each key."""
    return ((np.asarray(keys, np.int64) >> BITS) & MASK) - BIAS


def key_k(keys: np.ndarray) -> np.ndarray:
    """The k index (int64) of each key."""
    return (np.asarray(keys, np.int64) & MASK) - BIAS


def column_keys(ij: np.ndarray) -> np.ndarray:
    """(M,) int64 keys of the (i, j) voxel columns ``ij`` (M, ≥2 int): a voxel key without its k
    field (``key >> BITS``), so they sort as the columns' voxels do."""
    ij = np.asarray(ij)
    return ((ij[:, 0].astype(np.int64) + BIAS) << BITS) | (ij[:, 1].astype(np.int64) + BIAS)


def column_bounds(ck: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) inclusive voxel-key bounds of the columns of :func:`column_keys` ``ck``: every k.
    Sorted unique columns give sorted, disjoint ranges (what :meth:`SortedIndex.range_slots` takes)."""
    lo = np.asarray(ck, np.int64) << BITS
    return lo, lo | MASK


def row_bounds(i_lo: np.ndarray, i_hi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) inclusive key bounds of the voxels with i in [i_lo, i_hi] (i_hi defaults to i_lo)."""
    i_lo = np.atleast_1d(np.asarray(i_lo, np.int64))
    i_hi = i_lo if i_hi is None else np.atleast_1d(np.asarray(i_hi, np.int64))
    n = len(i_lo)
    lo = pack_ijk(np.column_stack([i_lo, np.full(n, -BIAS), np.full(n, -BIAS)]))
    hi = pack_ijk(np.column_stack([i_hi, np.full(n, BIAS - 1), np.full(n, BIAS - 1)]))
    return lo, hi


class SortedIndex:
    """Sorted int64 voxel keys → slots: a main run plus a side run of recent inserts (module docstring).

    ``main_keys`` / ``main_slots`` and ``side_keys`` / ``side_slots`` are the two runs, each sorted by
    key; a key is in at most one of them. The owner decides when to :meth:`merge` (e.g. once the
    side run outgrows a fraction of the main one) and what a slot means.
    """

    def __init__(self, slot_dtype: type | np.dtype = np.int64):
        self.slot_dtype = np.dtype(slot_dtype)
        self.clear()

    def clear(self) -> None:
        self.main_keys = np.zeros(0, np.int64)
        self.main_slots = np.zeros(0, self.slot_dtype)
        self.side_keys = np.zeros(0, np.int64)
        self.side_slots = np.zeros(0, self.slot_dtype)

    def __len__(self) -> int:
        """Entries in both runs."""
        return len(self.main_keys) + len(self.side_keys)

    @property
    def nbytes(self) -> int:
        return int(self.main_keys.nbytes + self.main_slots.nbytes + self.side_keys.nbytes + self.side_slots.nbytes)

    def runs(self) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """((main keys, main slots), (side keys, side slots))."""
        return (self.main_keys, self.main_slots), (self.side_keys, self.side_slots)

    def set_main(self, keys: np.ndarray, slots: np.ndarray) -> None:
        """Replace the index by one main run of sorted unique ``keys`` and their ``slots`` (no side run)."""
        self.main_keys = np.asarray(keys, np.int64)
        self.main_slots = np.asarray(slots, self.slot_dtype)
        self.side_keys = np.zeros(0, np.int64)
        self.side_slots = np.zeros(0, self.slot_dtype)

    def insert(self, keys: np.ndarray, slots: np.ndarray) -> None:
        """Add sorted unique ``keys`` (in neither run) with their ``slots`` to the side run."""
        if not len(keys):
            return
        pos = np.searchsorted(self.side_keys, keys)
        self.side_keys = np.insert(self.side_keys, pos, keys)
        self.side_slots = np.insert(self.side_slots, pos, np.asarray(slots, self.slot_dtype))

    def merge(self) -> None:
        """Merge the side run into the main one."""
        if not len(self.side_keys):
            return
        dest, main = merge_positions(self.main_keys, self.side_keys)
        self.main_keys = merged(self.main_keys, self.side_keys, dest, main)
        self.main_slots = merged(self.main_slots, self.side_slots, dest, main)
        self.side_keys = np.zeros(0, np.int64)
        self.side_slots = np.zeros(0, self.slot_dtype)

    def find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(in_main, main_pos, in_side, side_pos) of ``keys`` (:func:`common.sorted_keys.find_sorted`
        in each run: ``main_keys[main_pos[q]] == keys[q]`` where ``in_main[q]``)."""
        hm, pm = find_sorted(self.main_keys, keys)
        hs, ps = find_sorted(self.side_keys, keys)
        return hm, pm, hs, ps

    def lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(found, slot) of ``keys`` in either run; ``slot`` −1 where not found."""
        slot = np.full(len(keys), -1, self.slot_dtype)
        for k, s in self.runs():
            if not len(k):
                continue
            hit, pos = find_sorted(k, keys)
            slot[hit] = s[pos[hit]]
        return slot >= 0, slot

    def keys_at(self, main_pos: np.ndarray, side_pos: np.ndarray) -> np.ndarray:
        """Keys at positions of the two runs (main first, then side)."""
        return np.concatenate([self.main_keys[main_pos], self.side_keys[side_pos]])

    def slots_at(self, main_pos: np.ndarray, side_pos: np.ndarray) -> np.ndarray:
        """Slots at positions of the two runs (main first, then side)."""
        return np.concatenate([self.main_slots[main_pos], self.side_slots[side_pos]])

    def delete(self, main_pos: np.ndarray, side_pos: np.ndarray) -> None:
        """Remove the entries at the (sorted, unique) positions of the two runs."""
        if len(main_pos):
            self.main_keys, self.main_slots = np.delete(self.main_keys, main_pos), np.delete(self.main_slots, main_pos)
        if len(side_pos):
            self.side_keys, self.side_slots = np.delete(self.side_keys, side_pos), np.delete(self.side_slots, side_pos)

    def slots_in_key_order(self, main_keep: np.ndarray | None = None) -> np.ndarray:
        """Slots of every entry in key order (a merge of the two runs without storing it; O(index)).
        ``main_keep``: a mask over the main run of the entries to include (all by default)."""
        mk, ms = self.main_keys, self.main_slots
        if main_keep is not None:
            mk, ms = mk[main_keep], ms[main_keep]
        if not len(self.side_keys):
            return ms
        return merged(ms, self.side_slots, *merge_positions(mk, self.side_keys))

    def range_slots(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Slots of the entries with lo[q] ≤ key ≤ hi[q] for the sorted disjoint ranges q, in key order."""
        parts, keys = [], []
        for k, s in self.runs():
            idx = concat_ranges(*range_bounds(k, lo, hi))
            if len(idx):
                parts.append(s[idx])
                keys.append(k[idx])
        if not parts:
            return np.zeros(0, self.slot_dtype)
        if len(parts) == 1:
            return parts[0]
        return np.concatenate(parts)[np.argsort(np.concatenate(keys), kind="stable")]

    def box_positions(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (main run, side run) of the entries whose ijk lies in the index box [lo, hi]
        (3 ints each, inclusive, clipped into the layout's range): O(entries in the box's i range)."""
        lo = np.clip(np.asarray(lo, np.int64), -BIAS, BIAS - 1)
        hi = np.clip(np.asarray(hi, np.int64), -BIAS, BIAS - 1)
        k_lo, k_hi = row_bounds(lo[0], hi[0])
        out = []
        for k in (self.main_keys, self.side_keys):
            a = np.searchsorted(k, k_lo)[0]
            b = np.searchsorted(k, k_hi, side="right")[0]
            kk = k[a:b]
            j, z = key_j(kk), key_k(kk)
            out.append(a + np.flatnonzero((j >= lo[1]) & (j <= hi[1]) & (z >= lo[2]) & (z <= hi[2])))
        return out[0], out[1]
