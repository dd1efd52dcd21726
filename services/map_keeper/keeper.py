"""The map keeper's core without Zenoh: checks clouds, folds them into the :class:`VoxelMap`, makes
them durable through the :class:`MapStore`, evicts by radius and age, and collects the changes for
the next ``map/update``.

Order for every cloud: check → aggregate into a delta → append the delta to the log (fsync per
policy) → apply it to the map. A crash after the append replays the delta; a cloud is acknowledged
(``acknowledged``) only once its record is durable.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from common.config import PLANTS, ClassSpec
from common.frames import DensityCloud
from common.geometry import transform_points
from common.plants import plants_probability
from common.sorted_keys import find_sorted
from common.voxel_index import pack_ijk
from services.map_keeper.clearing import ClearingSettings, RangeImage
from services.map_keeper.store import T_DELTA, T_EVICT, MapStore
from services.map_keeper.voxels import VoxelDelta, VoxelMap, VoxelView, aggregate

MAX_COORD_M = 10_000.0


class CloudRejected(ValueError):
    """A cloud the map must not take: ``field`` and ``reason`` say why."""

    def __init__(self, field: str, reason: str):
        self.field, self.reason = field, reason
        super().__init__(f"{field}: {reason}")


@dataclass
class KeeperSettings:
    """``voxel_size_m`` (0.1 m); eviction: ``radius_m`` around the robot (horizontal, 0 = off) and
    ``horizon_s`` since last seen (0 = off), checked every ``evict_every_s`` of cloud time;
    ``compact_bytes``: log size that triggers a snapshot; per-observation Plants probability clipped
    to [``p_lo``, ``p_hi``], log-odds clamped to ±``logodds_clamp``."""

    voxel_size_m: float = 0.1
    radius_m: float = 60.0
    horizon_s: float = 0.0
    evict_every_s: float = 1.0
    compact_bytes: int = 128 << 20
    p_lo: float = 0.1
    p_hi: float = 0.9
    logodds_clamp: float = 4.0
    fsync: str = "always"
    fsync_interval_s: float = 0.5
    # free-space clearing (services/map_keeper/clearing.py): on/off, tested range (m), log-odds per miss
    # and the removal level (a voxel starts at +1 per cloud that hit it, at most +3)
    clearing: bool = True
    clear_range_m: float = 20.0
    clear_l_miss: float = 0.75
    clear_l_remove: float = -1.0
    clear_every: int = 2  # clear with every n-th cloud's beams (each pass costs ~O(voxels within clear_range_m))
    clear_after_s: float = 1.0  # a voxel hit this recently stays, whatever the misses (porous vegetation churned)
    beam_send_ratio: float = 1.25  # a tested, unhit voxel is sent when its beam count grew by this factor


@dataclass
class KeeperCounters:
    accepted: int = 0  # clouds applied to the map
    acknowledged: int = 0  # clouds whose record is durable
    points: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    evicted: int = 0
    cleared: int = 0  # voxels removed because beams kept passing through them
    recovered_clouds: int = 0  # clouds in the map at start (snapshot + log)


class MapKeeper:
    def __init__(self, settings: KeeperSettings, classes: list[ClassSpec], data_dir: str | None = None,
                 log: logging.Logger | None = None):
        self.s = settings
        self.log = log or logging.getLogger("tta.map_keeper")
        self.class_names = [c.name for c in classes]
        self.plants = {c.name for c in classes if c.macro == PLANTS} | {PLANTS}
        self._density_of = {c.name: c.density_kg_m2 for c in classes}
        self._surface = {c.name for c in classes if c.surface}
        self.counters = KeeperCounters()
        self.map = VoxelMap(settings.voxel_size_m, len(self.class_names), settings.logodds_clamp,
                            **self._class_table(self.class_names))
        self.store = MapStore(data_dir, settings.fsync, settings.fsync_interval_s, self.log) if data_dir else None
        self._changed: list[tuple[np.ndarray, np.ndarray, int]] = []  # (keys, slots, map.removals) per cloud
        self._beams: list[tuple[np.ndarray, np.ndarray]] = []  # (keys, slots) whose beam counts changed, per clearing
        self._evicted: list[np.ndarray] = []
        self._last_evict_ns: int | None = None
        self.latest_stamp_ns = 0
        self.unacked = 0  # clouds applied but not yet durable (interval policy)
        self.clearing = ClearingSettings(enabled=settings.clearing, range_m=settings.clear_range_m,
                                         l_miss=settings.clear_l_miss, l_remove=settings.clear_l_remove)
        if self.store:
            self._recover()

    def _class_table(self, names: list[str]) -> dict[str, np.ndarray]:
        """d_m (kg/m²) and ground-surface flag of the map's class columns ``names``; a name the class
        table does not know (an old snapshot's) counts as the densest class, not a surface."""
        worst = max(self._density_of.values(), default=0.0)
        return {"class_density_kg_m2": np.array([self._density_of.get(n, worst) for n in names], np.float32),
                "class_is_surface": np.array([n in self._surface for n in names], bool)}

    # recovery ---------------------------------------------------------------------------------
    def _recover(self) -> None:
        snap = self.store.load_snapshot()
        if snap is not None:
            if abs(float(snap["voxel_size_m"]) - self.s.voxel_size_m) > 1e-12:
                self.log.warning("voxel_size_from_snapshot snapshot=%s option=%s (snapshot wins)", snap["voxel_size_m"],
                                 self.s.voxel_size_m)
                self.s.voxel_size_m = float(snap["voxel_size_m"])
            self.class_names = list(snap["class_names"])
            self.map = VoxelMap.from_state(snap["arrays"], self.s.voxel_size_m, self.s.logodds_clamp,
                                           **self._class_table(self.class_names))
        snap_clouds = int(snap.get("meta", {}).get("clouds", 0)) if snap is not None else 0
        clouds = evicts = 0
        for rec in self.store.replay():
            if rec.kind == T_DELTA:
                d = rec.delta()
                self.map.apply(d)
                self.latest_stamp_ns = max(self.latest_stamp_ns, d.stamp_ns)
                clouds += 1
            elif rec.kind == T_EVICT:
                self.map.remove(rec.evicted())
                evicts += 1
        self.store.open_for_append()
        self.counters.recovered_clouds = snap_clouds + clouds
        self.log.info("map_recovered dir=%s snapshot=%s snapshot_clouds=%d voxels=%d log_clouds=%d log_evictions=%d "
                      "torn=%d", self.store.dir, snap is not None, snap_clouds, len(self.map), clouds, evicts,
                      self.store.counters.torn)

    # clouds -----------------------------------------------------------------------------------
    def check(self, cloud: DensityCloud) -> np.ndarray:
        """World points (N, 3) float64 of a cloud, or :class:`CloudRejected`."""
        if cloud.frame_id not in ("lidar", "world"):
            raise CloudRejected("frame_id", f"unknown frame {cloud.frame_id!r}")
        T = cloud.T_world_lidar
        if T is None:
            raise CloudRejected("T_world_lidar", "no pose")
        if not np.isfinite(T).all():
            raise CloudRejected("T_world_lidar", "non-finite pose")
        pts = np.asarray(cloud.points, np.float64)
        if not np.isfinite(pts).all():
            raise CloudRejected("points", "NaN/inf positions")
        d = np.asarray(cloud.density_kg_m2)
        if not np.isfinite(d).all() or (d < 0).any():
            raise CloudRejected("density_kg_m2", "NaN/inf or negative densities")
        if not np.isfinite(cloud.class_prob).all():
            raise CloudRejected("class_prob", "NaN/inf probabilities")
        world = transform_points(T, pts) if cloud.frame_id == "lidar" else pts
        if len(world) and np.abs(world).max() > MAX_COORD_M:
            raise CloudRejected("points", f"coordinates beyond {MAX_COORD_M:.0f} m ({np.abs(world).max():.3g} m)")
        return world

    def to_delta(self, cloud: DensityCloud, world: np.ndarray) -> VoxelDelta:
        names = list(cloud.class_names)
        cp = np.asarray(cloud.class_prob, np.float32)
        p_plants = plants_probability(cp, names, self.plants)
        # class columns in the map's class order (by name); columns the map does not know are ignored.
        # aggregate picks them for the points with a spectrum only, not an (N, C) copy of the cloud's
        columns = [names.index(n) if n in names else -1 for n in self.class_names]
        return aggregate(world, cloud.density_kg_m2, p_plants, cp, np.asarray(cloud.in_fov, bool), cloud.stamp_ns,
                         self.map.voxel_size_m, self.s.p_lo, self.s.p_hi, class_columns=columns)

    def ingest(self, cloud: DensityCloud) -> VoxelDelta:
        """Check, log (durable per policy) and apply one cloud; raises :class:`CloudRejected`."""
        try:
            world = self.check(cloud)
        except CloudRejected as e:
            self.counters.rejected[e.field] = self.counters.rejected.get(e.field, 0) + 1
            raise
        delta = self.to_delta(cloud, world)
        durable = True
        if self.store:
            durable = self.store.append_delta(delta)
        slots = self.map.apply(delta)
        self.counters.accepted += 1
        self.counters.points += delta.points
        self.unacked += 1
        if durable:
            self._ack()
        self.note_changed(delta, slots)
        self.latest_stamp_ns = max(self.latest_stamp_ns, cloud.stamp_ns)
        if self.clearing.enabled and self.counters.accepted % max(1, self.s.clear_every) == 0:
            self.clear_free(cloud, world)
        return delta

    def clear_free(self, cloud: DensityCloud, world: np.ndarray) -> np.ndarray:
        """Free-space clearing (:mod:`services.map_keeper.clearing`) with one cloud's beams: the voxels
        near the sensor that they passed through lose occupancy; those that fall to the removal level
        leave the map, logged and reported like evictions. Each voxel also counts the beams aimed at
        it that went through (``misses``) or stopped in it (``stops``): its permeability, which the
        grid reads where a column has no spectrum. Returns the removed keys."""
        T = np.asarray(cloud.T_world_lidar, np.float64)
        t = T[:3, 3]
        pts = cloud.points if cloud.frame_id == "lidar" else (world - t) @ T[:3, :3]
        s = self.clearing
        (main, side), box = self.map.box_runs(t - s.range_m, t + s.range_m)
        if main[1] == main[2] and side[1] == side[2]:
            return np.zeros(0, np.int64)
        # the voxels of map.near tested where they lie in the index (RangeImage.box_test: no gathered
        # keys, no per-voxel codes; most voxels near the sensor learn nothing from a scan)
        img = RangeImage(pts, s)
        main_through, main_stop = img.box_test(*main, box, self.map.voxel_size_m, T)
        side_through, side_stop = img.box_test(*side, box, self.map.voxel_size_m, T)
        # the tested voxels' keys and slots, taken while the positions are valid (see_through removes voxels)
        tested_main, tested_side = np.union1d(main_through, main_stop), np.union1d(side_through, side_stop)
        tested_keys = self.map.keys_at(tested_main, tested_side)
        tested_slots = self.map.index.slots_at(tested_main, tested_side)
        self.map.stopped_in(main_stop, side_stop)
        gone = self.map.see_through(main_through, side_through, s.l_miss, s.l_remove,
                                    hit_before_ns=int(cloud.stamp_ns - self.s.clear_after_s * 1e9))
        if len(gone):
            if self.store and self.store.append_evict(gone):
                self._ack()
            self._evicted.append(gone)
            self.counters.cleared += len(gone)
            keep = ~find_sorted(gone, tested_keys)[0]
            tested_keys, tested_slots = tested_keys[keep], tested_slots[keep]
        self._note_beams(tested_keys, tested_slots)
        return gone

    def _note_beams(self, keys: np.ndarray, slots: np.ndarray) -> None:
        """Voxels whose beam counts this clearing moved (``keys`` of main then side run, ``slots``): those
        whose count (through + stopped, +1 per clearing) crossed a step of the geometric ladder
        ``beam_send_ratio``^k join the next update, so the grid's permeability follows the keeper's
        (a hit voxel is sent with its cloud anyway). Stateless: the count before this clearing was n − 1."""
        if not len(keys):
            return
        n = self.map.beam_counts(slots)
        r = float(self.s.beam_send_ratio)
        if r > 1.0:
            step = np.log(r)
            send = np.floor(np.log(n) / step) != np.floor(np.log(np.maximum(n - 1, 0.5)) / step)
            keys, slots = keys[send], slots[send]
        if len(keys):
            order = np.argsort(keys, kind="stable")  # main and side runs interleave
            self._beams.append((keys[order], slots[order]))

    def note_changed(self, delta: VoxelDelta, slots: np.ndarray) -> None:
        """Remember the voxels of ``delta`` (held in ``slots``, as :meth:`VoxelMap.apply` returned)
        for the next :meth:`take_changes`."""
        self._changed.append((delta.keys, slots, self.map.removals))

    def reprice(self, density_kg_m2: np.ndarray) -> int:
        """Take ``density_kg_m2`` (C,) as the classes' d_m in Eq. 4 and queue for the next
        :meth:`take_changes` every voxel whose density that moves (spectral evidence on a changed
        class): a replica built from the updates (the grid publisher's) then prices the voxels it
        already holds anew, not only those seen again. Returns how many were queued."""
        new = np.asarray(density_kg_m2, np.float32)
        changed = new != self.map.class_density_kg_m2
        if not changed.any():
            return 0
        self.map.class_density_kg_m2 = new
        keys, slots = self.map.with_evidence_on(changed)
        if len(keys):
            self._changed.append((keys, slots, self.map.removals))
        return len(keys)

    def _ack(self) -> None:
        self.counters.acknowledged += self.unacked
        self.unacked = 0

    def sync(self) -> None:
        """Make everything written durable now (interval policy tick, shutdown)."""
        if self.store:
            self.store.sync()
        self._ack()

    def tick(self) -> None:
        """Periodic: fsync under the interval policy once due."""
        if self.store and self.store.pending and self.store.policy == "interval":
            self.store.sync()
            self._ack()

    # eviction and compaction ------------------------------------------------------------------
    def evict(self, center_xy: np.ndarray | None, now_ns: int | None = None, force: bool = False) -> np.ndarray:
        """Evict by radius around ``center_xy`` (world metres) and age (rate-limited unless ``force``)."""
        now_ns = self.latest_stamp_ns if now_ns is None else now_ns
        if not force and self._last_evict_ns is not None and now_ns - self._last_evict_ns < self.s.evict_every_s * 1e9:
            return np.zeros(0, np.int64)
        self._last_evict_ns = now_ns
        gone = self.map.evict(center_xy, self.s.radius_m or None, now_ns, self.s.horizon_s or None)
        if len(gone):
            if self.store:
                if self.store.append_evict(gone):
                    self._ack()
            self._evicted.append(gone)
            self.counters.evicted += len(gone)
        return gone

    def maybe_compact(self, force: bool = False) -> bool:
        if not self.store or (not force and self.store.counters.log_bytes < self.s.compact_bytes):
            return False
        self.store.write_snapshot(self.map.state(), self.map.voxel_size_m, self.class_names,
                                  {"clouds": self.counters.recovered_clouds + self.counters.accepted})
        self._ack()
        return True

    # changes ----------------------------------------------------------------------------------
    def take_changes(self) -> tuple[VoxelView, np.ndarray]:
        """Voxels changed since the last call (current state) and keys evicted since then (minus
        those seen again)."""
        batches, self._changed = self._changed, []
        beams, self._beams = self._beams, []
        ev, self._evicted = self._evicted, []
        # each eviction's keys are sorted and unique already (~40 k once a second at 1.4 M voxels)
        evicted = ev[0] if len(ev) == 1 else np.unique(np.concatenate(ev)) if ev else np.zeros(0, np.int64)
        gone = self.map.removed_since(batches[0][2]) if len(batches) == 1 and len(beams) <= 1 else None
        if gone is not None:
            # one cloud per update (the default): its delta keys are sorted and unique, and the slots
            # of those not evicted since (no cloud came after it to re-insert one) are still theirs,
            # so no second search of the index (a sizeable share of the CPU: docs/benchmarks.md §8);
            # likewise the voxels its clearing tested (present after that clearing's removals)
            keys, slots = batches[0][0], batches[0][1]
            if beams:
                keys, first = np.unique(np.concatenate([keys, beams[0][0]]), return_index=True)
                slots = np.concatenate([slots, beams[0][1]])[first]
            if len(gone):  # the clearing's removals and any eviction after it
                keep = ~find_sorted(gone, keys)[0]
                keys, slots = keys[keep], slots[keep]
            view = self.map.view_of(keys, slots)
        else:
            parts = [b[0] for b in batches] + [b[0] for b in beams]
            changed = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
            view = self.map.lookup(changed, assume_unique=True)
            keys = pack_ijk(view.ijk)  # the present ones among them, sorted
        if len(evicted):
            # minus those seen again: a key evicted and then re-inserted came in a later cloud, so
            # it is among the changed voxels present now (keys), no search of the whole map
            evicted = evicted[~find_sorted(keys, evicted)[0]]
        return view, evicted

    def close(self) -> None:
        if self.store:
            self.sync()
            self.store.close()


def warm_up(classes: list[ClassSpec]) -> None:
    """Compile (or load from numba's cache) every kernel of the keeper with the types a run calls
    them with: two small clouds, encoded and decoded as the service receives them (read-only arrays),
    through a throwaway in-memory keeper (ingest, free-space clearing, eviction, changes). numba's
    first call in a process costs ~1 s of CPU (its typing context), which would otherwise fall on
    the first clouds."""
    from common.codec import decode, encode

    names = [c.name for c in classes]
    rng = np.random.default_rng(0)
    keeper = MapKeeper(KeeperSettings(clear_every=2, evict_every_s=0.0), classes)
    for seq in (1, 2):
        n = 64
        pts = (rng.normal(size=(n, 3)) * [4.0, 4.0, 0.5]).astype(np.float32)
        cp = np.zeros((n, len(names)), np.float32)
        cp[:, 0] = 1.0
        cloud = DensityCloud(robot="warm_up", seq=seq, stamp_ns=seq * 100_000_000, frame_id="lidar", points=pts,
                             density_kg_m2=np.ones(n, np.float32), class_prob=cp, class_names=names,
                             index=np.zeros(n, np.float32), in_fov=np.arange(n) % 2 == 0, T_world_lidar=np.eye(4))
        keeper.ingest(decode(encode(cloud), DensityCloud))
        keeper.evict(np.zeros(2), seq * 100_000_000)
        keeper.take_changes()
    main, side = keeper.map.near(np.full(3, -1e3), np.full(3, 1e3))  # what a scan's beams may not have met
    keeper.map.stopped_in(main[:1], side[:1])
    keeper.map.see_through(main[:1], side[:1], keeper.s.clear_l_miss, keeper.s.clear_l_remove, hit_before_ns=0)
    keeper.map.remove(keeper.map.keys_at(main[:1], side[:1]))
