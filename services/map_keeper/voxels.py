"""The sparse world-frame voxel map of mass density (docs/design.md §1.5), vectorised numpy, no Zenoh.

Voxel ``ijk = floor(p / voxel_size_m)`` (world metres) is packed into one int64 key
(:mod:`common.voxel_index`: 21 bits per axis, offset 2^20, ±104 km at 0.1 m). Per voxel the map holds:

- ``hits`` — points that fell in it, ever;
- ``density_max_kg_m2`` / ``density_mean_kg_m2`` — max and mean of the points' E[d_m] (kg/m², Eq. 4);
- ``logodds`` — the fused Plants probability: each cloud that sees the voxel with a spectrum is one
  observation ``p_obs`` (mean p(Plants|s) of its points there, clipped to [p_lo, p_hi]) and adds
  ``logit(p_obs)`` (:func:`logodds_update`, clamped), so one noisy view cannot flip a voxel;
- ``class_score`` — summed class probabilities; the most likely class is the argmax;
- ``last_seen_ns`` — stamp of the last cloud that hit it;
- ``occ`` — occupancy log-odds: +``occ_hit`` per cloud with a return in the voxel (at most
  ``occ_max``), −l_miss per scan whose beams passed through it (:meth:`VoxelMap.see_through`,
  :mod:`services.map_keeper.clearing`), which removes it at ``l_remove``; ``misses`` counts those scans,
  ``stops`` the scans whose beam aimed at it returned in it (:meth:`VoxelMap.stopped_in`): together
  its beam *permeability* ``misses / (misses + stops)``, high in porous vegetation, ~0 on a solid surface.

Storage: columns indexed by slot (grown by doubling, freed slots reused) and the sorted key index
of :class:`common.voxel_index.SortedIndex` (``keys`` int64 + ``slots`` int32) searched with
``searchsorted``. New voxels go into its small sorted side run, merged into the main one when it
outgrows 1/8 of it (at least ``BUFFER_MIN``; the grid publisher's store shares the index), so
a cloud costs O(cloud · log map), amortised, instead of an ``np.insert`` of the whole index per cloud
(at the 1.7 M voxels of a full 60 m map, that copy was paid ten times a second). One cloud becomes a
:class:`VoxelDelta` (:func:`aggregate`: sort + ``reduceat``), which is what the store logs and what
:meth:`VoxelMap.apply` folds in — replaying the same deltas gives the same map.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.slot_columns import SlotColumns
from common.sorted_keys import concat_ranges
from common.voxel_index import BIAS, SortedIndex, key_i, key_j, pack_ijk, row_bounds, unpack_keys
from services.map_keeper.kernels import (
    PAIRWISE_MAX,
    box_positions,
    count_stops,
    delete_positions,
    fold_delta,
    gather_view,
    lookup_slots,
    miss,
    row_sums,
)

UNKNOWN_CLASS = 255


def logit(p: np.ndarray) -> np.ndarray:
    return np.log(p / (1.0 - p))


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def logodds_update(L: np.ndarray, logit_obs: np.ndarray, clamp: float) -> np.ndarray:
    """Binary Bayes filter in log-odds (occupancy-grid form, prior 0.5):
    ``L ← clip(L + logit(p_obs), −clamp, clamp)``; ``p = sigmoid(L)``."""
    return np.clip(L + logit_obs, -clamp, clamp)


@dataclass
class VoxelDelta:
    """One cloud's contribution, per distinct voxel (sorted ``keys``): point count, max and sum of
    density (kg/m²), number of points with a spectrum, ``logit_obs`` of the Plants observation
    (0 where no spectrum: no information), summed class probabilities (M, C), the cloud stamp."""

    keys: np.ndarray
    count: np.ndarray
    dmax: np.ndarray
    dsum: np.ndarray
    n_sem: np.ndarray
    logit_obs: np.ndarray
    class_sum: np.ndarray
    stamp_ns: int

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def points(self) -> int:
        return int(self.count.sum())


def aggregate(points_world: np.ndarray, density_kg_m2: np.ndarray, p_plants: np.ndarray, class_prob: np.ndarray,
              has_spectrum: np.ndarray, stamp_ns: int, voxel_size_m: float, p_lo: float = 0.1,
              p_hi: float = 0.9, class_columns: list[int] | None = None) -> VoxelDelta:
    """Group one cloud's points (N, 3) world metres by voxel: one sort and ``reduceat`` per column.
    ``class_columns``: the delta's class columns are these columns of ``class_prob`` (−1: none, zeros),
    picked for the points with a spectrum only (the others never enter the class sums); None: all of
    ``class_prob``'s, in order."""
    ijk = np.floor(np.asarray(points_world, np.float64) / voxel_size_m).astype(np.int64)
    keys = pack_ijk(ijk)
    order = np.argsort(keys)  # any order within a voxel: the reductions are order-free
    ks = keys[order]
    C = class_prob.shape[1] if class_columns is None else len(class_columns)
    if len(ks) == 0:
        z = np.zeros(0)
        return VoxelDelta(ks, z.astype(np.uint32), z.astype(np.float32), z.astype(np.float32), z.astype(np.uint32),
                          z.astype(np.float32), np.zeros((0, C), np.float32), int(stamp_ns))
    starts = np.flatnonzero(np.concatenate([[True], ks[1:] != ks[:-1]]))
    count = np.diff(np.append(starts, len(ks))).astype(np.uint32)
    d = np.asarray(density_kg_m2, np.float32)[order]
    sem = np.asarray(has_spectrum, bool)[order]
    # the spectral sums over the points with a spectrum only (typically < 10 % of a scan): a point
    # without one adds exact zeros, so skipping it gives the same sums, in the same order
    M = len(starts)
    si = np.flatnonzero(sem)
    n_sem = np.zeros(M, np.uint32)
    psum = np.zeros(M)
    class_sum = np.zeros((M, C), np.float32)
    if len(si):
        grp = np.cumsum(np.r_[True, ks[1:] != ks[:-1]])[si] - 1  # voxel of each point with a spectrum
        first = np.flatnonzero(np.r_[True, grp[1:] != grp[:-1]])
        g = grp[first]
        n_sem[g] = np.diff(np.append(first, len(si)))
        psum[g] = np.add.reduceat(np.asarray(p_plants, np.float64)[order[si]], first)
        rows = np.asarray(class_prob, np.float32)[order[si]]
        if class_columns is not None:
            picked = np.zeros((len(rows), C), np.float32)
            for j, col in enumerate(class_columns):
                if col >= 0:
                    picked[:, j] = rows[:, col]
            rows = picked
        class_sum[g] = np.add.reduceat(rows, first, axis=0)
    p_obs = np.clip(psum / np.maximum(n_sem, 1), p_lo, p_hi)
    logit_obs = np.where(n_sem > 0, logit(p_obs), 0.0).astype(np.float32)
    return VoxelDelta(keys=ks[starts], count=count, dmax=np.maximum.reduceat(d, starts).astype(np.float32),
                      dsum=np.add.reduceat(d.astype(np.float64), starts).astype(np.float32), n_sem=n_sem,
                      logit_obs=logit_obs, class_sum=class_sum, stamp_ns=int(stamp_ns))


@dataclass
class VoxelView:
    """Voxels as the map answers them (what a MapUpdate carries)."""

    ijk: np.ndarray  # (M, 3) int32
    hits: np.ndarray  # uint32
    density_max_kg_m2: np.ndarray  # float32
    density_mean_kg_m2: np.ndarray  # float32
    p_plants: np.ndarray  # float32
    class_id: np.ndarray  # uint8, 255 = no spectrum yet
    last_seen_ns: np.ndarray  # int64
    density_kg_m2: np.ndarray  # float32 E[d_m] of its spectral evidence (evidence_density); NaN = unclassified
    density_raised_kg_m2: np.ndarray  # float32 the same without ground-surface classes (what it is if above the ground)
    spectral_points: np.ndarray  # float32 points with a spectrum in it (its summed class probabilities)
    beam_through: np.ndarray | None = None  # uint32 scans whose beam aimed at it went through it (misses)
    beam_stopped: np.ndarray | None = None  # uint32 scans whose beam aimed at it returned in it (stops)

    def __len__(self) -> int:
        return len(self.ijk)


def evidence_density(class_score: np.ndarray, density_kg_m2: np.ndarray,
                     counted: np.ndarray | None = None) -> np.ndarray:
    """Expected mass density (kg/m², Eq. 4) of voxels from their spectral evidence:
    ``E[d_m] = Σ_c d_m(c) p(c)`` with ``p(c)`` the voxel's summed class probabilities (M, C) over the
    points with a spectrum that fell in it, normalised over the ``counted`` classes (C,) bool (all by
    default). A voxel with no score on a counted class has no evidence: NaN (*unclassified*).
    Points without a spectrum never enter: they add geometry (hits, height), not density."""
    s = np.asarray(class_score, np.float64)
    if counted is not None:
        s = s * np.asarray(counted, bool)
    tot = row_sums(s)  # s.sum(axis=1), bit for bit
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (s @ np.asarray(density_kg_m2, np.float64)) / tot
    out[tot <= 0] = np.nan
    return out.astype(np.float32)


class VoxelMap:
    """Sparse voxel map (module docstring). ``n_classes`` columns of class scores."""

    COLUMNS = {"hits": np.uint32, "dmax": np.float32, "dmean": np.float32, "logodds": np.float32,
               "last_seen": np.int64, "occ": np.float32, "misses": np.uint32, "stops": np.uint32}
    #: occupancy log-odds a cloud with a return in the voxel adds, and its ceiling
    occ_hit, occ_max = 1.0, 3.0
    #: see_through keeps a voxel with no other voxel this many voxels (or fewer) below it (the ground),
    #: and the GROUND_KEEP voxels right above such a bottom voxel
    BOTTOM_DEPTH = 30
    GROUND_KEEP = 1

    #: slots reserved up front (:mod:`common.slot_columns`: address space until written, no growth
    #: copies below it; a growth copy inside one cloud's handler is a latency spike, docs/benchmarks.md §8).
    #: 4 M slots hold the 60 m-radius maps of the soaks with room to spare.
    RESERVE = 1 << 22

    def __init__(self, voxel_size_m: float = 0.1, n_classes: int = 7, logodds_clamp: float = 4.0,
                 capacity: int | None = None, class_density_kg_m2: np.ndarray | None = None,
                 class_is_surface: np.ndarray | None = None):
        capacity = self.RESERVE if capacity is None else int(capacity)
        #: d_m per class column (kg/m²) and whether it is a ground-surface class: a view's evidence densities
        self.class_density_kg_m2 = (np.full(n_classes, np.nan, np.float32) if class_density_kg_m2 is None
                                    else np.asarray(class_density_kg_m2, np.float32))
        self.class_is_surface = (np.zeros(n_classes, bool) if class_is_surface is None
                                 else np.asarray(class_is_surface, bool))
        self.voxel_size_m = float(voxel_size_m)
        self.n_classes = int(n_classes)
        self.clamp = float(logodds_clamp)
        #: the key index (common.voxel_index): a sorted main run of keys and slots, and a side run of recent inserts
        self.index = SortedIndex(np.int32)
        specs = {k: (t, ()) for k, t in self.COLUMNS.items()} | {"class_score": (np.float32, (self.n_classes,))}
        self._slots = SlotColumns(specs, capacity, slot_dtype=np.int32)
        self._cols = self._slots.cols  # the same dict for the map's life (growth replaces its arrays)
        # apply's kernel zeroes a fresh slot's row in exactly these columns
        assert set(self._cols) == {"hits", "dmax", "dmean", "logodds", "last_seen", "occ", "misses", "stops",
                                   "class_score"}, "kernels.fold_delta must zero every column"
        self.removals = 0  # removals/evictions that freed slots (_drop)
        self._drops: list[tuple[int, np.ndarray]] = []  # the last few drops: (removals after it, keys removed)

    #: the side index is merged once it holds more than max(BUFFER_MIN, main / 8) keys
    BUFFER_MIN = 1 << 16
    #: drops remembered for :meth:`removed_since`
    DROPS_KEPT = 8

    # the key index ----------------------------------------------------------------------------
    @property
    def keys(self) -> np.ndarray:
        """Sorted keys of every voxel (merges the side index first)."""
        self.index.merge()
        return self.index.main_keys

    @property
    def slots(self) -> np.ndarray:
        """Slots of :attr:`keys`, in the same order."""
        self.index.merge()
        return self.index.main_slots

    def with_evidence_on(self, classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(keys, slots), sorted by key, of the voxels with a class score on any of ``classes`` (C,)
        bool: those whose Eq. 4 density a change of those classes' d_m moves."""
        keys, slots = self.keys, self.slots
        on = (self._cols["class_score"][slots][:, np.asarray(classes, bool)] > 0).any(axis=1)
        return keys[on], slots[on]

    # sizes ------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.index)

    @property
    def capacity(self) -> int:
        return self._slots.capacity

    @property
    def slots_used(self) -> int:
        """Highest slot count ever handed out (freed slots are reused first): the columns' touched part."""
        return self._slots.used

    @property
    def bytes_per_voxel(self) -> int:
        """Bytes of one live voxel: its columns plus its index entry (key + slot)."""
        cols = sum(np.dtype(t).itemsize for t in self.COLUMNS.values()) + 4 * self.n_classes
        return cols + 8 + 4

    @property
    def nbytes(self) -> int:
        """Bytes of the map's arrays in use: the columns up to the highest slot ever handed out (the
        reserve beyond it is address space only, see :attr:`RESERVE`) plus the index arrays."""
        return int(self._slots.nbytes_used + self.index.nbytes)

    # updates ----------------------------------------------------------------------------------
    def apply(self, delta: VoxelDelta) -> np.ndarray:
        """Fold one cloud's :class:`VoxelDelta` in (insert new voxels, update the others); returns
        the slot of each of ``delta.keys`` (valid for :meth:`view_of` until :attr:`removals` changes)."""
        if len(delta) == 0:
            return np.zeros(0, np.int32)
        u = delta.keys
        class_sum = np.ascontiguousarray(delta.class_sum[:, : self.n_classes])
        # the kernel reads every row of these: a delta whose rows do not match is refused before any change
        if class_sum.shape != (len(u), self.n_classes) or any(
                len(a) != len(u) for a in (delta.count, delta.dmax, delta.dsum, delta.logit_obs)):
            raise ValueError(f"delta of {len(u)} voxels with rows of other lengths (class sums {delta.class_sum.shape}, "
                             f"{self.n_classes} classes)")
        slot = lookup_slots(self.index.runs(), u, self.index.slot_dtype)  # index.lookup's answer, galloping
        new = slot < 0
        if new.any():
            new_slots = self._slots.take(int(new.sum()))  # rows accumulate: fold_delta zeroes them first
            slot[new] = new_slots
            ix = self.index
            ix.insert(u[new], new_slots)
            if len(ix.side_keys) > max(self.BUFFER_MIN, len(ix.main_keys) // 8):
                ix.merge()
        c = self._cols
        # one compiled pass over the rows (kernels.fold_delta: the arithmetic of logodds_update and
        # of a gather and scatter per column, in float32): densities are >= 0, new slots start at 0
        fold_delta(slot, new, delta.count, delta.dmax, delta.dsum, delta.logit_obs, class_sum, np.int64(delta.stamp_ns), self.clamp,
                   self.occ_hit, self.occ_max, c["hits"], c["dmean"], c["dmax"], c["logodds"], c["class_score"],
                   c["last_seen"], c["occ"], c["misses"], c["stops"])
        return slot

    def near(self, lo_m: np.ndarray, hi_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (main index, side index) of the voxels whose index lies in the world box
        [lo_m, hi_m] (metres), without merging the side index: O(voxels in the box's i range)."""
        (main, side), box = self.box_runs(lo_m, hi_m)
        # SortedIndex.box_positions in one compiled pass per run (no decoded j, k arrays, no mask)
        return box_positions(*main, *box), box_positions(*side, *box)

    def box_runs(self, lo_m: np.ndarray, hi_m: np.ndarray) -> tuple[tuple[tuple[np.ndarray, int, int], ...],
                                                                    tuple[int, int, int, int]]:
        """The world box [lo_m, hi_m] (metres) in the index: ((main keys, a, b), (side keys, a, b)) where
        each run's keys[a:b] are those in the box's i range, and (j_lo, j_hi, k_lo, k_hi) the box's
        other two ranges (inclusive): the voxels of :meth:`near` are those of the i ranges inside it."""
        lo = np.floor(np.asarray(lo_m, np.float64) / self.voxel_size_m).astype(np.int64)
        hi = np.floor(np.asarray(hi_m, np.float64) / self.voxel_size_m).astype(np.int64)
        lo = np.clip(lo, -BIAS, BIAS - 1)
        hi = np.clip(hi, -BIAS, BIAS - 1)
        k_lo, k_hi = row_bounds(lo[0], hi[0])
        runs = tuple((k, int(np.searchsorted(k, k_lo)[0]), int(np.searchsorted(k, k_hi, side="right")[0]))
                     for k in (self.index.main_keys, self.index.side_keys))
        return runs, (int(lo[1]), int(hi[1]), int(lo[2]), int(hi[2]))

    def keys_at(self, main_pos: np.ndarray, side_pos: np.ndarray) -> np.ndarray:
        """Keys at positions of :meth:`near` (main first, then side)."""
        return self.index.keys_at(main_pos, side_pos)

    def see_through(self, main_pos: np.ndarray, side_pos: np.ndarray, l_miss: float, l_remove: float,
                    hit_before_ns: int | None = None) -> np.ndarray:
        """One scan's beams passed through the voxels at these positions (:meth:`near`, sorted):
        occupancy −``l_miss``, ``misses`` + 1; those at or below ``l_remove`` and last hit before
        ``hit_before_ns`` (None: whenever) are removed. Returns the removed keys (sorted)."""
        c = self._cols
        slots = self.index.slots_at(main_pos, side_pos)
        if not len(slots):
            return np.zeros(0, np.int64)
        gone = miss(slots, c["occ"], c["misses"], c["last_seen"], float(l_miss), float(l_remove),
                    np.int64(0 if hit_before_ns is None else hit_before_ns), hit_before_ns is not None)
        if gone.any():
            # the bottom voxel of a column (nothing below it within BOTTOM_DEPTH voxels) and the
            # GROUND_KEEP voxels right above it are kept: the ground (a layer a voxel or two thick
            # under range noise), which beams grazing it at a low angle cross without returning from
            # it; clearing it only churned the grid's ground bands
            keys = self.keys_at(main_pos, side_pos)[gone]
            above = np.full(len(keys), -1, np.int64)  # voxels above the column's lowest one (−1: it is the lowest)
            for index in (self.index.main_keys, self.index.side_keys):  # the lowest key in [key − depth, key − 1]: same column
                pos = np.searchsorted(index, keys - self.BOTTOM_DEPTH)
                low = index[np.minimum(pos, len(index) - 1)] if len(index) else keys
                has = (pos < len(index)) & (low < keys)
                above = np.where(has, np.maximum(above, keys - np.where(has, low, keys)), above)
            idx = np.flatnonzero(gone)
            gone[idx[above <= self.GROUND_KEEP]] = False
        if not gone.any():
            return np.zeros(0, np.int64)
        n = len(main_pos)
        return self._drop(main_pos[gone[:n]], side_pos[gone[n:]])

    def stopped_in(self, main_pos: np.ndarray, side_pos: np.ndarray) -> None:
        """One scan's beam aimed at each voxel at these positions (:meth:`near`) returned in it
        (:meth:`services.map_keeper.clearing.RangeImage.beam_test`): ``stops`` + 1."""
        slots = self.index.slots_at(main_pos, side_pos)
        if len(slots):
            count_stops(slots, self._cols["stops"])

    def beam_counts(self, slots: np.ndarray) -> np.ndarray:
        """Beams aimed at the voxels in ``slots`` so far, through + stopped (float64)."""
        return self._cols["misses"][slots].astype(np.float64) + self._cols["stops"][slots]

    def remove(self, keys: np.ndarray) -> np.ndarray:
        """Remove ``keys`` (those present); returns the keys removed."""
        keys = np.asarray(keys, np.int64)
        if len(keys) == 0 or len(self) == 0:
            return np.zeros(0, np.int64)
        hm, pm, hs, ps = self.index.find(keys)
        return self._drop(np.unique(pm[hm]), np.unique(ps[hs]))

    def evict(self, center_xy: np.ndarray | None, radius_m: float | None, now_ns: int | None,
              horizon_s: float | None) -> np.ndarray:
        """Remove the voxels farther than ``radius_m`` (horizontal, voxel centre, metres) from
        ``center_xy`` or last seen more than ``horizon_s`` before ``now_ns``; returns their keys
        (sorted). The radius alone reads only the keys near the circle (O(rows · log map + rim) per
        index, no merge); an age limit reads every voxel's stamp."""
        if len(self) == 0:
            return np.zeros(0, np.int64)
        radius = center_xy is not None and bool(radius_m)
        if now_ns is not None and horizon_s:
            self.index.merge()
            bad = self._cols["last_seen"][self.index.main_slots] < now_ns - int(horizon_s * 1e9)
            if radius:
                bad[self._outside_radius(self.index.main_keys, float(center_xy[0]), float(center_xy[1]),
                                         float(radius_m))] = True
            return self._drop(np.flatnonzero(bad), np.zeros(0, np.int64))
        if not radius:
            return np.zeros(0, np.int64)
        c = (float(center_xy[0]), float(center_xy[1]), float(radius_m))
        return self._drop(self._outside_radius(self.index.main_keys, *c), self._outside_radius(self.index.side_keys, *c))

    def _drop(self, main_pos: np.ndarray, side_pos: np.ndarray) -> np.ndarray:
        """Remove the voxels at the (sorted, unique) positions ``main_pos`` of the main index and
        ``side_pos`` of the side index, freeing their slots; returns their keys, sorted."""
        if not len(main_pos) and not len(side_pos):
            return np.zeros(0, np.int64)
        removed = self.index.keys_at(main_pos, side_pos)
        if len(main_pos) and len(side_pos):
            removed.sort()
        self.removals += 1
        self._drops = self._drops[-(self.DROPS_KEPT - 1):] + [(self.removals, removed)]
        self._slots.release(self.index.slots_at(main_pos, side_pos))
        ix = self.index  # SortedIndex.delete, each run in one compiled pass
        if len(main_pos):
            ix.main_keys, ix.main_slots = delete_positions(ix.main_keys, ix.main_slots, main_pos)
        if len(side_pos):
            ix.side_keys, ix.side_slots = delete_positions(ix.side_keys, ix.side_slots, side_pos)
        return removed

    def _far(self, k: np.ndarray, cx: float, cy: float, r: float) -> np.ndarray:
        """The exact test: voxel centre (horizontal) farther than ``r`` from (cx, cy)."""
        x = (key_i(k) + 0.5) * self.voxel_size_m - cx
        y = (key_j(k) + 0.5) * self.voxel_size_m - cy
        return x * x + y * y > r * r

    def _outside_radius(self, k: np.ndarray, cx: float, cy: float, r: float) -> np.ndarray:
        """Positions (sorted) in the sorted keys ``k`` of the voxels :meth:`_far` from (cx, cy).
        Keys sort by i, then j, so the voxels of row i inside the circle are one key range: per row,
        the range well inside is kept and everything between two rows' ranges is out, and only a
        rim of two voxels each side gets the exact test. That is O(rows · log map + rim + out)
        instead of decoding every key (docs/benchmarks.md §8), and the same answer."""
        if not len(k):
            return np.zeros(0, np.int64)
        vs = self.voxel_size_m
        i = np.arange(int(np.floor((cx - r) / vs)) - 1, int(np.ceil((cx + r) / vs)) + 2, dtype=np.int64)
        i = i[(i >= -BIAS) & (i < BIAS)]
        dx = (i + 0.5) * vs - cx
        hw = np.sqrt(np.maximum(r * r - dx * dx, 0.0))
        ja = np.ceil((cy - hw) / vs - 0.5).astype(np.int64)   # first j inside, up to rounding
        jb = np.floor((cy + hw) / vs - 0.5).astype(np.int64)  # last j inside, up to rounding

        def at(j: np.ndarray, z: int, side: str) -> np.ndarray:
            ijk = np.stack([i, np.clip(j, -BIAS, BIAS - 1), np.full(len(i), z)], axis=1)
            return np.searchsorted(k, pack_ijk(ijk), side)

        lo_out, hi_out = at(ja - 2, -BIAS, "left"), at(jb + 2, BIAS - 1, "right")
        lo_in = np.clip(at(ja + 2, -BIAS, "left"), lo_out, hi_out)
        hi_in = np.clip(at(jb - 2, BIAS - 1, "right"), lo_in, hi_out)
        # outside the inner ranges: the gaps between them (rows in order, ranges disjoint), rim included
        gaps = concat_ranges(np.r_[0, hi_in], np.r_[lo_in, len(k)])
        if not len(gaps):
            return gaps
        return gaps[self._far(k[gaps], cx, cy, r)]

    # reads ------------------------------------------------------------------------------------
    def lookup(self, keys: np.ndarray, assume_unique: bool = False) -> VoxelView:
        """The voxels among ``keys`` that are present, in key order (``assume_unique``: ``keys`` are
        sorted and unique already, as a delta's — no second sort)."""
        keys = np.asarray(keys, np.int64)
        if not assume_unique:
            keys = np.unique(keys)
        found, slot = self.index.lookup(keys)
        return self._view(keys[found], slot[found])

    def in_box(self, lo_m: np.ndarray, hi_m: np.ndarray) -> VoxelView:
        """Voxels whose index lies in the world box [lo_m, hi_m] (metres, inclusive of touched voxels)."""
        self.index.merge()
        idx, _ = self.near(lo_m, hi_m)
        return self._view(self.index.main_keys[idx], self.index.main_slots[idx])

    def everything(self) -> VoxelView:
        return self._view(self.keys, self.slots)

    def removed_since(self, removals: int) -> np.ndarray | None:
        """Keys (sorted, unique) removed since :attr:`removals` was ``removals``; None when that is
        further back than the drops remembered."""
        if removals == self.removals:
            return np.zeros(0, np.int64)
        if removals < self.removals - len(self._drops):
            return None
        since = [k for n, k in self._drops if n > removals]
        return since[0] if len(since) == 1 else np.unique(np.concatenate(since))

    def view_of(self, keys: np.ndarray, slots: np.ndarray) -> VoxelView:
        """The voxels of sorted ``keys`` whose ``slots`` :meth:`apply` returned, no search. A voxel
        keeps its slot while it is in the map, so these are valid for every key not removed since
        that apply (:meth:`removed_since`) and not inserted again by a later one: the caller leaves
        those out."""
        return self._view(np.asarray(keys, np.int64), np.asarray(slots, np.int32))

    def _view(self, keys: np.ndarray, s: np.ndarray) -> VoxelView:
        """The voxels of ``keys`` (sorted) held in slots ``s``."""
        c = self._cols
        # one compiled gather of every column (kernels.gather_view), the class argmax and score sums with it
        hits, dmax, dmean, lo, seen, misses, stops, score, tot, cls = gather_view(
            np.ascontiguousarray(s), c["hits"], c["dmax"], c["dmean"], c["logodds"], c["class_score"], c["last_seen"],
            c["misses"], c["stops"], UNKNOWN_CLASS)
        if self.n_classes > PAIRWISE_MAX:  # rows longer than gather_view sums as numpy does (never in practice)
            tot = score.sum(axis=1, dtype=np.float32)
        d = self.class_density_kg_m2
        return VoxelView(ijk=unpack_keys(keys), hits=hits, density_max_kg_m2=dmax, density_mean_kg_m2=dmean,
                         p_plants=sigmoid(lo).astype(np.float32), class_id=cls, last_seen_ns=seen,
                         density_kg_m2=evidence_density(score, d),
                         density_raised_kg_m2=evidence_density(score, d, ~self.class_is_surface),
                         spectral_points=tot, beam_through=misses, beam_stopped=stops)

    # snapshot ---------------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """Live voxels as compact arrays in key order (for the snapshot)."""
        s = self.slots
        out = {"keys": self.keys.copy()}
        for k, a in self._cols.items():
            out[k] = a[s]
        return out

    @classmethod
    def from_state(cls, state: dict[str, np.ndarray], voxel_size_m: float, logodds_clamp: float = 4.0,
                   class_density_kg_m2: np.ndarray | None = None, class_is_surface: np.ndarray | None = None) -> VoxelMap:
        n_classes = state["class_score"].shape[1]
        n = len(state["keys"])
        m = cls(voxel_size_m, n_classes, logodds_clamp, capacity=max(n, cls.RESERVE),
                class_density_kg_m2=class_density_kg_m2, class_is_surface=class_is_surface)
        m.index.set_main(np.array(state["keys"], np.int64), np.arange(n, dtype=np.int32))
        for k in m._cols:
            if k in state:
                m._cols[k][:n] = state[k]
            elif k == "occ":  # a snapshot from before free-space clearing: every voxel was hit
                m._cols[k][:n] = cls.occ_hit
            else:  # a column the snapshot predates (misses, stops): nothing counted yet
                m._cols[k][:n] = 0
        m._slots.reset(n)
        return m
