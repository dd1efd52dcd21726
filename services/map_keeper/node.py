"""``tta run map_keeper``: ``fusion/cloud`` (FIFO: lossless while the keeper is within
its lag budget ``max_lag_ms``; further behind, the oldest clouds are shed and counted as ``shed``: the
scans overlap, so a map kept current from fewer clouds beats a complete map seconds late) + ``odom/pose`` (latest, eviction centre)
→ ``map/update`` (MapUpdate: voxels changed since the last update, evicted voxels listed);
queryable ``tta/<robot>/map?bbox=x0,y0,z0,x1,y1,z1`` (world metres) answers a MapUpdate of the
voxels inside, ``tta/<robot>/map`` (or ``?full=1``) the whole map with ``full=True``.

Options (``--opt key=value``): services/map_keeper/options.py (``tta run map_keeper --help``):
``data_dir`` (persistence; none = memory only), ``fsync``, eviction radius and horizon, ...

A cloud is counted ``processed`` by the runtime only after its delta is durable under ``fsync=always``
(``extra.acknowledged`` counts durable clouds under every policy). Rejected clouds (unknown frame, no
pose, NaN, > 10 km) are logged once each and counted; the map is untouched by them.

``take_changes`` takes a delta's keys as they are (already sorted and unique) instead of two
hash-based ``np.unique`` passes. :func:`~services.map_keeper.voxels.aggregate` reduces the spectral
columns (Plants probability, the (N, C) class probabilities) over the points with a spectrum only,
the only ones that contribute (the counts and Plants sums are bit-identical to reducing every point,
the float32 class sums equal to the ulp: numpy's 2-D reduceat sums in a blocked order). The map's
per-voxel passes (the insert's fold, the view's gather, free-space clearing, index searches and
removals) are numba kernels (services/map_keeper/kernels.py, clearing.py), warmed in the background
at setup so that numba's first call does not fall on a cloud. Figures: docs/benchmarks.md §8, §8.1.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from common.codec import FrameError
from common.config import TtaConfig
from common.frames import DensityCloud, DensityEstimate, Frame, MapUpdate, Pose
from common.options import settings_from
from common.service import Input, Output, QueryError, Service
from common.voxel_index import unpack_keys
from services.map_keeper.keeper import CloudRejected, KeeperSettings, MapKeeper, warm_up
from services.map_keeper.options import Options
from services.map_keeper.voxels import VoxelView


class MapKeeperService(Service):
    name = "map_keeper"
    options_model = Options
    tick_hz = 5.0

    def __init__(self, cfg: TtaConfig, options: dict | None = None):
        super().__init__(cfg, options)
        o = self.options
        self.inputs = {"cloud": Input("fusion_cloud", DensityCloud, mode="fifo", depth=o.depth),
                       "pose": Input("odom_pose", Pose, mode="latest")}
        if o.learned_densities:  # the self-calibration hook (docs/selfcal.md)
            self.inputs["density"] = Input("density_estimate", DensityEstimate, mode="latest")
        self.learned_updates = 0
        self.outputs = {"update": Output("map_update", block=True)}
        self.queryables = {"map": "map"}
        self.settings = settings_from(o, KeeperSettings)
        self.data_dir = o.data_dir
        self.update_every = o.update_every
        self.keeper: MapKeeper | None = None
        self.pose: Pose | None = None
        self.seq = 0
        self.query_seq = 0
        self._since_update = 0

    def setup(self) -> None:
        self.warm_in_background(warm_up, self.cfg.classes)  # services/map_keeper/kernels.py
        self.keeper = MapKeeper(self.settings, self.cfg.classes, self.data_dir, self.log)
        if not self.data_dir:
            self.log.info("map_memory_only service=%s (no --opt data_dir: nothing persists)", self.name)

    # frames -----------------------------------------------------------------------------------
    def on_frame(self, input_name: str, frame: Frame) -> None:
        if input_name == "pose":
            self.pose = frame  # type: ignore[assignment]
            return
        if input_name == "density":
            self._learned(frame)  # type: ignore[arg-type]
            return
        assert isinstance(frame, DensityCloud)
        try:
            self.keeper.ingest(frame)
        except CloudRejected as e:
            raise FrameError(frame.schema_id, e.field, e.reason) from None
        centre = (self.pose.T_world_lidar if self.pose is not None else frame.T_world_lidar)[:2, 3]
        self.keeper.evict(centre, frame.stamp_ns)
        self.keeper.maybe_compact()
        self._since_update += 1
        if self._since_update >= self.update_every:
            self._publish_changes()

    def _learned(self, est: DensityEstimate) -> None:
        """Confident estimates of Plants classes replace their d_m in the voxels' Eq. 4; every voxel
        with evidence on a changed class goes out again with the next update (:meth:`MapKeeper.reprice`).
        Every other class keeps its configured density, never lower."""
        k = self.keeper
        table = {c.name: c.density_kg_m2 for c in self.cfg.classes}
        plants = {c.name for c in self.cfg.classes if c.macro == "Plants"}
        got = {n: float(d) for n, d, ok in zip(est.class_names, est.density_kg_m2, est.confident, strict=True)
               if ok and n in plants and np.isfinite(d) and d >= 0}
        cur = k.map.class_density_kg_m2
        new = np.array([got.get(n, table.get(n, float(cur[i]))) for i, n in enumerate(k.class_names)], np.float32)
        if not np.array_equal(new, cur):
            repriced = k.reprice(new)  # re-sent with the next update (the next tick at the latest)
            self._since_update += bool(repriced)
            self.learned_updates += 1
            self.log.info("densities_learned service=%s %s voxels_repriced=%d", self.name,
                          " ".join(f"{n}={v:.2f}" for n, v in zip(k.class_names, new, strict=True) if n in got), repriced)

    def on_tick(self) -> None:
        self.keeper.tick()
        if self._since_update:
            self._publish_changes()

    def _update(self, view: VoxelView, evicted_keys: np.ndarray | None, full: bool, seq: int | None = None) -> MapUpdate:
        """A MapUpdate of ``view``; ``seq`` None = the next ``map/update`` seq (query replies get their own)."""
        evicted = unpack_keys(evicted_keys) if evicted_keys is not None and len(evicted_keys) else np.zeros((0, 3), np.int32)
        msg = MapUpdate(robot=self.cfg.robot, seq=self.seq if seq is None else seq, stamp_ns=int(self.keeper.latest_stamp_ns), frame_id="world",
                        voxel_size_m=self.keeper.map.voxel_size_m, ijk=view.ijk, hits=view.hits,
                        density_kg_m2=view.density_kg_m2, density_raised_kg_m2=view.density_raised_kg_m2,
                        spectral_points=view.spectral_points,
                        density_max_kg_m2=view.density_max_kg_m2, density_mean_kg_m2=view.density_mean_kg_m2,
                        p_plants=view.p_plants, class_id=view.class_id, last_seen_ns=view.last_seen_ns,
                        beam_through=view.beam_through, beam_stopped=view.beam_stopped,
                        evicted_ijk=evicted, class_names=list(self.keeper.class_names),
                        T_world_lidar=self.pose.T_world_lidar if self.pose is not None else None, full=full)
        if seq is None:
            self.seq += 1
        return msg

    def _publish_changes(self) -> None:
        self._since_update = 0
        view, evicted = self.keeper.take_changes()
        if len(view) or len(evicted):
            self.publish("update", self._update(view, evicted, full=False))

    # queries ----------------------------------------------------------------------------------
    def on_query(self, name: str, params: dict[str, str], payload: bytes | None) -> MapUpdate:
        bbox = params.get("bbox")
        if bbox is None or params.get("full") in ("1", "true"):
            self.query_seq += 1
            # under the service lock: every update up to seq - 1 was published from this state or an older one
            return self._update(self.keeper.map.everything(), None, full=True, seq=self.query_seq).model_copy(
                update={"as_of_seq": self.seq - 1})
        try:
            v = np.array([float(x) for x in bbox.split(",")])
        except ValueError:
            raise QueryError(f"bbox={bbox!r}: expected six numbers x0,y0,z0,x1,y1,z1 (metres)") from None
        if v.shape != (6,) or not np.isfinite(v).all() or (v[3:] < v[:3]).any():
            raise QueryError(f"bbox={bbox!r}: expected six finite numbers x0,y0,z0,x1,y1,z1 with x0<=x1, y0<=y1, z0<=z1")
        self.query_seq += 1
        return self._update(self.keeper.map.in_box(v[:3], v[3:]), None, full=False, seq=self.query_seq)

    def status_extra(self) -> dict[str, Any]:
        k = self.keeper
        if k is None:
            return {}
        st = k.store.counters if k.store else None
        return {"learned_updates": self.learned_updates, "accepted": k.counters.accepted, "acknowledged": k.counters.acknowledged, "points": k.counters.points,
                "rejected_by_field": dict(k.counters.rejected), "voxels": len(k.map), "evicted": k.counters.evicted,
                "cleared": k.counters.cleared,
                "bytes_per_voxel": k.map.bytes_per_voxel, "map_bytes": k.map.nbytes,
                "recovered_clouds": k.counters.recovered_clouds, "fsync": k.s.fsync if k.store else "none",
                "torn_records": st.torn if st else 0, "log_bytes": st.log_bytes if st else 0,
                "compactions": st.compactions if st else 0, "data_dir": str(k.store.dir) if k.store else None}

    def close(self) -> None:
        if self.keeper is not None:
            self.keeper.close()


def make_service(cfg: TtaConfig, options: dict | None = None) -> MapKeeperService:
    return MapKeeperService(cfg, options)
