"""The grid publisher's copy of the voxel map (docs/design.md §1.6), kept from MapUpdate deltas:
per-voxel columns by slot (:mod:`common.slot_columns`) over the sorted voxel index shared with the
map keeper (:mod:`common.voxel_index`). Changed voxels replace old ones, evicted voxels go, ``full``
replaces everything; vectorised, no Python loop per voxel.
"""
from __future__ import annotations

import numpy as np

from common.codec import FrameError
from common.frames import MapUpdate
from common.slot_columns import SlotColumns
from common.voxel_index import BIAS, SortedIndex, pack_ijk

# the voxel fields a cell's layers are made of (with ijk and the min_hits membership): a re-observed
# voxel whose fields here did not change (only its hits / last_seen / mean density did) changes no cell
_CELL_FIELDS = ("density", "density_up", "weight", "p_plants", "class_id")
#: ... and the beam counts, which a cell reads from voxels without raised evidence (density_up
#: unclassified: the geometric cue of a column without spectral evidence) and, with the cue over
#: evidence on (``beams_of_evidence``), from every voxel
_BEAM_FIELDS = ("through", "stopped")
#: the store's ``density`` / ``density_up`` of a voxel without such evidence (NaN in the MapUpdate)
UNCLASSIFIED = -1.0


class VoxelStore:
    """The grid publisher's copy of the map: packed keys plus per-voxel attributes.

    Storage (so that applying an update costs O(update · log map), amortised, not O(map)): the
    attribute arrays are indexed by *slot*, and a voxel keeps its slot while it lives (but for a
    re-layout, below). The sorted key index shared with the map keeper
    (:class:`common.voxel_index.SortedIndex`, :attr:`index`) finds the slots: a *main* run plus a
    small sorted side buffer of new keys. Evicted voxels of the main run stay in it as dead entries
    (``_alive`` False), and re-inserting such a key revives its slot; evicted buffer keys leave the
    buffer. When the buffer exceeds 1/8 of the main run, or
    the dead entries 1/8 of all, the index is rebuilt from the live voxels (one sorted run) and the
    dead slots go to a free list that new voxels take first; only every ``RELAYOUT_EVERY``-th merge
    also rebuilds the attribute arrays in key order (:meth:`compact`). Doing that at every merge
    made those updates the pipeline's latency tail (docs/benchmarks.md §9).

    Public arrays ``keys``, ``ijk_``, ``density``, ``p_plants``, ``class_id``, ``hits`` are the
    voxels in key order (gathered, after a merge). :meth:`col` gives the physical arrays (by slot,
    dead and free slots included) that :meth:`key_order` / :meth:`range_slots` index — what the
    grid builder uses.
    """

    FIELDS = ("ijk_", "density", "density_up", "weight", "p_plants", "class_id", "hits", "through", "stopped")
    #: ``density`` / ``density_up``: the voxel's evidence densities (kg/m², MapUpdate.density_kg_m2 /
    #: density_raised_kg_m2), :data:`UNCLASSIFIED` without evidence; ``weight``: its spectral points;
    #: ``through`` / ``stopped``: the beams aimed at it that went through / stopped in it
    #: (MapUpdate.beam_through / beam_stopped; 0 when the update carries none)
    _DTYPES = {"keys": (np.int64, ()), "ijk_": (np.int32, (3,)), "density": (np.float32, ()),
               "density_up": (np.float32, ()), "weight": (np.float32, ()),
               "p_plants": (np.float32, ()), "class_id": (np.uint8, ()), "hits": (np.uint32, ()),
               "through": (np.uint32, ()), "stopped": (np.uint32, ())}

    def __init__(self, beams_matter: bool = True, beams_of_evidence: bool = False) -> None:
        self.voxel_size_m: float | None = None
        self.class_names: list[str] = []
        #: a change of a voxel's beam counts recomputes its cells (False: the geometric cue is off,
        #: nothing reads them; they are still kept) — of voxels without raised evidence only, unless
        #: ``beams_of_evidence`` (the cue also over spectral evidence reads every voxel's)
        self.beams_matter = beams_matter
        self.beams_of_evidence = beams_of_evidence
        self.last_membership_ijk = np.zeros((0, 3), np.int64)
        self.last_presence_ijk = np.zeros((0, 3), np.int64)
        self.last_membership_sign = np.zeros(0, np.int8)
        self.clear()

    def clear(self) -> None:
        # the attributes by slot, and whether a slot holds a live voxel (common.slot_columns)
        self._slots = SlotColumns(self._DTYPES | {"alive": (bool, ())}, self.RESERVE)
        self._a = self._slots.cols         # the same dict until the next clear (growth replaces its arrays)
        self._live = 0                     # live voxels
        #: key -> slot: the main run (dead entries included) and the side buffer of new keys (all live)
        self.index = SortedIndex(np.int64)
        self._merges = 0
        self._scratch = np.zeros(0, np.uint8)  # the re-layout's gather buffer, kept for the next one

    def __len__(self) -> int:
        return self._live

    @property
    def _n(self) -> int:
        """Slots handed out so far (live, dead or free)."""
        return self._slots.used

    @property
    def _alive(self) -> np.ndarray:
        return self._a["alive"]

    def _dead_entries(self) -> int:
        return len(self.index) - self._live

    def col(self, name: str) -> np.ndarray:
        """Physical array ``name`` (slots [0, _n), dead and free ones included; no merge)."""
        return self._a[name][:self._n]

    def live_ijk(self) -> np.ndarray:
        """(M, 3) ijk of the live voxels in slot order (no merge, no sort)."""
        return self._a["ijk_"][:self._n][self._alive[:self._n]]

    def key_order(self) -> np.ndarray:
        """Slots of the live voxels in key order (a merge of the main run and the buffer; O(map))."""
        ix = self.index
        return ix.slots_in_key_order(self._alive[ix.main_slots] if self._dead_entries() else None)

    def range_slots(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Slots of the live voxels with lo[q] ≤ key ≤ hi[q] for the disjoint sorted ranges q, in key order."""
        idx = self.index.range_slots(lo, hi)
        return idx[self._alive[idx]] if self._dead_entries() else idx

    #: every this many merges also lays the attributes out in key order again (see :meth:`compact`)
    RELAYOUT_EVERY = 4
    #: slots reserved up front (:mod:`common.slot_columns`: address space until written, so a map
    #: below it never grows by copying), as the map keeper's ``VoxelMap.RESERVE``
    RESERVE = 1 << 22

    def compact(self, relayout: bool | None = None) -> None:
        """Merge the buffer into the main run and drop the dead entries. Usually only the index is
        rebuilt and the dead slots become free; every ``RELAYOUT_EVERY``-th merge (or ``relayout``)
        also gathers the attributes into key order, because the builder's column reads are faster on
        key-ordered slots: without it, free-slot reuse scattered them and the builds took more CPU.
        The gather goes in place through one kept scratch buffer (into new arrays it costs about
        twice as much, most of it first touches of their fresh pages; docs/benchmarks.md §9)."""
        if not len(self.index.side_keys) and not self._dead_entries():
            return
        order = self.key_order()
        self._merges += 1
        if relayout or (relayout is None and self._merges % self.RELAYOUT_EVERY == 0):
            # in place, one column at a time through one scratch buffer: new arrays would be fresh
            # memory every time, whose first touch costs more than the gather (page faults)
            n = len(order)
            row_bytes = {f: self._a[f][:1].nbytes for f in self._DTYPES}
            widest = max(row_bytes.values())
            if self._scratch.nbytes < widest * n:  # sized for the whole capacity: once
                self._scratch = np.empty(widest * self._slots.capacity, np.uint8)
            for f in self._DTYPES:
                a = self._a[f]
                tmp = self._scratch[: row_bytes[f] * n].view(a.dtype).reshape((n,) + a.shape[1:])
                np.take(a, order, axis=0, out=tmp, mode="clip")  # "raise" would buffer out: one more copy
                a[:n] = tmp
            self._alive[:n] = True
            self._alive[n:self._n] = False  # beyond _n nothing was ever written (the reserve stays untouched)
            self._slots.reset(n)
            self._live = n
            self.index.set_main(self._a["keys"][:n].copy(), np.arange(n))
        else:
            self.index.set_main(self._a["keys"][order], order)
            self._slots.reset(self._n, free=np.flatnonzero(~self._alive[:self._n]))  # the dead slots

    def _sorted(self, name: str) -> np.ndarray:
        self.compact()
        return self._a[name][self.index.main_slots]

    keys = property(lambda self: self._sorted("keys"))
    ijk_ = property(lambda self: self._sorted("ijk_"))
    density = property(lambda self: self._sorted("density"))
    density_up = property(lambda self: self._sorted("density_up"))
    weight = property(lambda self: self._sorted("weight"))
    p_plants = property(lambda self: self._sorted("p_plants"))
    class_id = property(lambda self: self._sorted("class_id"))
    hits = property(lambda self: self._sorted("hits"))

    def ijk(self) -> np.ndarray:
        """(M, 3) int32 voxel indices, in key order."""
        return self.ijk_

    def apply(self, up: MapUpdate, min_hits: int = 1, ground_hits: int = 1) -> np.ndarray | None:
        """Apply one update; returns the (M, 3) ijk of the voxels that can change a cell (None =
        everything changed): new and evicted ones, and re-observed ones whose ``_CELL_FIELDS`` or
        ``min_hits`` membership changed, or whose beam counts (``_BEAM_FIELDS``) changed while they
        hold no raised evidence (the only voxels whose beams a cell reads). A map update lists every voxel a cloud hit, and most of
        them (docs/benchmarks.md §9) changed only their hits count, last-seen time and mean density,
        which no layer reads. ``last_presence_ijk`` is the (M, 3) ijk of the voxels inserted or evicted,
        and of those whose hits crossed ``ground_hits`` (what the ground planes are fitted from); ``last_membership_ijk`` the (M, 3) ijk of the voxels
        that entered (sign +1 in ``last_membership_sign``) or left (−1) the set of voxels with at
        least ``min_hits`` hits (inserted, evicted, hits crossing it).
        Raises FrameError for indices beyond ±2^20 voxels."""
        for name in ("ijk", "evicted_ijk"):
            a = getattr(up, name)
            if len(a) and np.abs(a.astype(np.int64)).max() >= BIAS:
                raise FrameError(up.schema_id, name, f"voxel index beyond ±{BIAS} (map too far from the origin)")
        everything = False
        if self.voxel_size_m is not None and abs(self.voxel_size_m - up.voxel_size_m) > 1e-9 and len(self):
            self.clear()  # a new map geometry: the old voxels mean nothing any more
            everything = True
        self.voxel_size_m = float(up.voxel_size_m)
        if up.class_names:
            self.class_names = list(up.class_names)
        new_keys = pack_ijk(up.ijk)
        if len(new_keys) < 2 or bool((new_keys[1:] > new_keys[:-1]).all()):
            sel: slice | np.ndarray = slice(None)  # in key order and unique, as the keeper sends them: no sort
        else:  # a hand-built update: sorted here, the last occurrence of a voxel winning
            order = np.argsort(new_keys, kind="stable")
            sk = new_keys[order]
            sel = order[np.r_[sk[1:] != sk[:-1], True]]
            new_keys = new_keys[sel]
        if up.full:
            self.clear()
            everything = True
        A, alive, ix = self._a, self._alive, self.index
        ev = pack_ijk(up.evicted_ijk) if len(up.evicted_ijk) else np.zeros(0, np.int64)
        member, sign = [np.zeros((0, 3), np.int64)], [np.zeros(0, np.int8)]
        if len(ev) and self._live:  # evictions: dead entries (main run) / out of the buffer
            in_m, pm, in_b, pb = ix.find(ev)
            hm = ix.main_slots[np.unique(pm[in_m])]
            hm = hm[alive[hm]]
            hb = np.unique(pb[in_b])
            hit = np.concatenate([hm, ix.side_slots[hb]])
            if len(hit):
                if len(hm) and len(hb):
                    hit = hit[np.argsort(A["keys"][hit], kind="stable")]
                member.append(A["ijk_"][hit][A["hits"][hit] >= min_hits].astype(np.int64))
                sign.append(np.full(len(member[-1]), -1, np.int8))
                alive[hit] = False
                self._live -= len(hit)
                ix.delete(np.zeros(0, np.int64), hb)
        unc = np.float32(UNCLASSIFIED)
        vals = {"ijk_": up.ijk[sel].astype(np.int32), "density": np.nan_to_num(up.density_kg_m2[sel], nan=unc),
                "density_up": np.nan_to_num(up.density_raised_kg_m2[sel], nan=unc),
                "weight": up.spectral_points[sel], "p_plants": up.p_plants[sel],
                "class_id": up.class_id[sel], "hits": up.hits[sel],
                "through": _beams(up.beam_through, sel, len(new_keys)),
                "stopped": _beams(up.beam_stopped, sel, len(new_keys))}
        inm, at, inb, bt = ix.find(new_keys)
        ms_at = ix.main_slots[at] if len(ix.main_slots) else np.zeros(len(new_keys), np.int64)
        am = inm.copy()
        am[inm] = alive[ms_at[inm]]
        found = am | inb
        slot = np.where(am, ms_at, ix.side_slots[bt] if len(ix.side_keys) else 0)
        differs = np.zeros(len(new_keys), bool)  # re-observed voxels whose grid-relevant state changed
        crossed = np.zeros((0, 3), np.int32)
        if found.any():  # re-observed voxels: overwritten in place
            s = slot[found]
            vf = {f: v[found] for f, v in vals.items()}  # once per field, for the comparison and the write
            flip = (A["hits"][s] >= min_hits) != (vf["hits"] >= min_hits)
            if ground_hits > 1:  # a column's ground voxel may change (GroundSettings.min_hits)
                crossed = vf["ijk_"][(A["hits"][s] >= ground_hits) != (vf["hits"] >= ground_hits)]
            member.append(vf["ijk_"][flip].astype(np.int64))
            sign.append(np.where(vf["hits"][flip] >= min_hits, 1, -1).astype(np.int8))
            d = flip.copy()
            for f in _CELL_FIELDS:
                d |= A[f][s] != vf[f]
            if self.beams_matter:
                beams = np.zeros(len(s), bool)
                for f in _BEAM_FIELDS:
                    beams |= A[f][s] != vf[f]
                d |= beams if self.beams_of_evidence else beams & (vf["density_up"] < 0)
            differs[found] = d
            for f, v in vf.items():
                A[f][s] = v
        fresh = ~found
        if fresh.any():  # new voxels: revive a dead main entry, else a new slot indexed by the buffer
            member.append(vals["ijk_"][fresh][vals["hits"][fresh] >= min_hits].astype(np.int64))
            sign.append(np.ones(len(member[-1]), np.int8))
            rev = inm & ~am
            if rev.any():
                s = ms_at[rev]
                for f, v in vals.items():
                    A[f][s] = v[rev]
                alive[s] = True
            app = fresh & ~rev
            k = int(app.sum())
            if k:
                s = self._slots.take(k)  # every field is written below: no zeroing
                A, alive = self._a, self._alive  # growth replaces the arrays
                A["keys"][s] = new_keys[app]
                for f, v in vals.items():
                    A[f][s] = v[app]
                alive[s] = True
                ix.insert(new_keys[app], s)
            self._live += int(fresh.sum())
        if len(ix.side_keys) > len(ix.main_keys) // 8 or self._dead_entries() > len(ix) // 8:
            self.compact()
        self.last_membership_ijk = np.concatenate(member)
        self.last_membership_sign = np.concatenate(sign)
        self.last_presence_ijk = np.concatenate([vals["ijk_"][fresh].astype(np.int64), up.evicted_ijk.astype(np.int64),
                                                 crossed.astype(np.int64)])
        if everything:
            return None
        return np.concatenate([vals["ijk_"][fresh | differs].astype(np.int64), up.evicted_ijk.astype(np.int64)])


def _beams(a: np.ndarray | None, sel: slice | np.ndarray, n: int) -> np.ndarray:
    """A MapUpdate's optional per-voxel beam counts at ``sel`` (``n`` of them; zeros when it carries none)."""
    return np.zeros(n, np.uint32) if a is None else np.asarray(a, np.uint32)[sel]
