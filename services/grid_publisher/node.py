"""``tta run grid_publisher``: map/update + odom/pose → grid (robot-centred layers), plus the grid
queryable.

Inputs: ``map_update`` (lossless FIFO, never shed over ``max_lag_ms``: each MapUpdate is applied to
the local voxel copy, and a missing one would mean reloading the whole map),
``odom_pose`` (latest; the grid is centred on it — without one, on the last MapUpdate's
``T_world_lidar``). Publishing is event-driven: once a MapUpdate is applied and no other one is
waiting in the input queue, the grid is built (incrementally, ``grid.py``) and published at once,
so every map update queued meanwhile is coalesced into that one build; at most ``max_hz`` grids a
second on average (default 12; a burst of two is allowed, for jitter). A map update the rate limit
held back, and a pose-only change (the robot moved, no map update for ``pose_wait_s``, default
0.1 s), are published by the timer (``tick_hz``, default 50); an unchanged grid is republished once
per ``idle_republish_s``.

The default rate limit sits above the 10 Hz LiDAR on purpose: at exactly the input's rate, one
burst (two updates after a stall) left the bucket empty for good, and from then on every update
that came a little early was held back for the timer (about half of all builds; figures:
docs/benchmarks.md §2). A grid's ``stamp_ns`` and latency origin are those of the newest map
update in it (its content), not of the newer pose it may be centred on (``robot_xy_yaw``).

Queryable ``tta/<robot>/grid?x0=…;y0=…;x1=…;y1=…;layers=a,b;compress=zstd`` answers any window in
world metres (default: the whole latest grid) and any layers (default: all) as a ``tta.Grid/1``
frame on the same cell lattice; cells outside the latest grid get the layer's fill value
(density = unknown, known = 0, class = −1, others NaN). With ``compress=zstd`` the reply payload
is the zstd-compressed msgpack frame (it starts with the zstd magic ``28 b5 2f fd``; msgpack frames
never do) — :func:`decode_grid_reply` handles both.

Options (``--opt`` or ``[services.grid_publisher]``): declared once, with defaults, units and
meanings, in services/grid_publisher/options.py (``tta run grid_publisher --help``). The local map
copy is pruned to ``keep_radius_m`` around the robot every ``prune_every_s`` of map time, so
evictions lost with dropped map updates cannot make it grow (status ``pruned``).
"""
from __future__ import annotations

import logging
import math
import time

import numpy as np
import zstandard

from common.codec import FrameError, decode, encode
from common.config import TtaConfig
from common.frames import Grid, MapUpdate, Pose
from common.geometry import yaw_of
from common.options import settings_from
from common.service import Input, Output, QueryError, Service
from services.grid_publisher.footprint import FootprintTrail
from services.grid_publisher.grid import GridBuilder, GridSettings
from services.grid_publisher.ground import GroundSettings
from services.grid_publisher.kernels import warm_up
from services.grid_publisher.layers import LAYERS, fill_value
from services.grid_publisher.options import Options

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def decode_grid_reply(payload: bytes) -> Grid:
    """A grid query reply (plain or zstd-compressed msgpack) -> Grid frame."""
    if payload[:4] == ZSTD_MAGIC:
        payload = zstandard.ZstdDecompressor().decompress(payload)
    return decode(payload, Grid)


def window_of(grid: Grid, x0: float, y0: float, x1: float, y1: float, layers: list[str],
              unknown_kg_m2: float) -> Grid:
    """The cells of ``grid``'s lattice that overlap [x0, x1) × [y0, y1) (world metres), with the
    asked layers; cells beyond the grid get :func:`fill_value`."""
    res = grid.resolution_m
    ox, oy = grid.origin_xy
    c0, c1 = math.floor((x0 - ox) / res + 1e-9), math.ceil((x1 - ox) / res - 1e-9)
    r0, r1 = math.floor((y0 - oy) / res + 1e-9), math.ceil((y1 - oy) / res - 1e-9)
    rows, cols = grid.shape
    rr0, rr1, cc0, cc1 = max(r0, 0), min(r1, rows), max(c0, 0), min(c1, cols)
    out = {}
    for name in layers:
        a = np.full((r1 - r0, c1 - c0), fill_value(name, unknown_kg_m2), np.float32)
        if rr0 < rr1 and cc0 < cc1:
            a[rr0 - r0:rr1 - r0, cc0 - c0:cc1 - c0] = grid.layers[name][rr0:rr1, cc0:cc1]
        out[name] = a
    return Grid(robot=grid.robot, seq=grid.seq, stamp_ns=grid.stamp_ns, frame_id=grid.frame_id,
                origin_xy=np.array([ox + c0 * res, oy + r0 * res]), resolution_m=res, layers=out,
                robot_xy_yaw=grid.robot_xy_yaw)


class GridPublisher(Service):
    name = "grid_publisher"
    options_model = Options

    def __init__(self, cfg: TtaConfig, options: dict | None = None):
        super().__init__(cfg, options)
        o = self.options
        self.max_hz = o.max_hz
        # a pose-only change waits this long for a map update (which would carry the new pose)
        self.pose_wait_s = o.pose_wait_s
        self.tick_hz = o.tick_hz
        self.unknown = o.unknown_kg_m2
        self.max_window_cells = o.max_window_cells
        self.idle_republish_s = o.idle_republish_s
        settings = settings_from(o, GridSettings, ground=GroundSettings(tile_m=o.tile_m, min_hits=o.ground_min_hits))
        self.builder = GridBuilder(settings)
        rp = cfg.robot_profile
        self.footprint = FootprintTrail(settings.resolution_m, rp.length_m, rp.width_m) if o.footprint_clearing else None
        self.T_lidar_base = np.linalg.inv(rp.T_base_lidar())
        self.footprint_cells = 0
        # the local map copy is pruned to this radius around the robot every prune_every_s (map
        # time), so evictions lost with dropped MapUpdates cannot make it grow (GridBuilder.prune);
        # default: the map keeper's eviction radius (60 m) + 5 m, so that normally nothing is left to
        # prune, and never less than the window and its ground tiles need
        self.keep_radius_m = max(o.keep_radius_m, 0.75 * settings.size_m + 2 * settings.ground.tile_m)
        self.prune_every_s = o.prune_every_s
        self._last_prune_ns: int | None = None
        self.pruned = 0
        # map updates are never shed over the lag budget: each is a delta of the replica, a shed one is
        # a seq gap and a gap costs a whole-map resync (422 k voxels in the 10 Hz bench: 7 of them in
        # 30 s under load made the stage fall further behind); applying them is cheap, and the
        # expensive build already folds every update that waited into one (``_map_updates_waiting``)
        self.inputs = {"map_update": Input("map_update", MapUpdate, mode="fifo", depth=o.depth, max_lag_ms=0),
                       "odom_pose": Input("odom_pose", Pose, mode="latest")}
        self.outputs = {"grid": Output("grid")}
        self.queryables = {"grid": "grid"}
        self.pose_xy_yaw: np.ndarray | None = None
        self.stamp_ns = 0             # newest map update folded in: the grid's stamp (its content's time)
        self.pose_stamp_ns = 0        # newest pose (the stamp while no map update came yet)
        self._map_origin_ns = 0       # latency origin of the newest map update
        self.changed = False          # map or pose changed since the last build
        self.map_pending = False      # a map update applied but not yet in a published grid
        self.last_map_s = -1e18       # monotonic time of the last map update applied
        self._tat = -1e18             # rate limit (GCRA): theoretical time of the next grid
        self._map_seen = 0            # map updates that reached on_frame
        self._map_refused = 0         # ... of which on_frame rejected (FrameError)
        self.coalesced = 0            # map updates folded into a build with a newer one
        self._folded = 0
        self.deferred = 0             # builds the rate limit held back (then done by the timer)
        self.latest: Grid | None = None
        self.latest_bytes: bytes | None = None
        self.last_pub = 0.0
        self.seq = 0
        # replica of the keeper's map: the seq of the last map/update it holds (None: nothing yet),
        # whether updates at or below it may still arrive (just after loading the keeper's map)
        self._map_seq: int | None = None
        self._after_sync = False
        self.resyncs = 0
        self.resync_failed = 0
        self.updates_already_held = 0
        self.builds = 0
        self.build_ms_last = 0.0
        self.queries = 0

    def _map_updates_waiting(self) -> int:
        """Map updates in the input queue behind the one being handled, from the runtime's counters:
        received − queue-dropped − taken out (handled here + refused by the decoder). Outside the
        runtime (no counters) 0. A frame being enqueued right now may count early: the grid then
        waits for it, or for the timer."""
        ic = self.counters.per_input.get("map_update")
        if ic is None:
            return 0
        refused_by_decoder = ic.rejected - self._map_refused
        return max(0, ic.received - ic.queue_dropped - self._map_seen - refused_by_decoder)

    def _maybe_prune(self, stamp_ns: int) -> None:
        if self._last_prune_ns is not None and stamp_ns - self._last_prune_ns < self.prune_every_s * 1e9:
            return
        xy = self._centre()
        if xy is None:
            return
        self._last_prune_ns = stamp_ns
        n = self.builder.prune(np.asarray(xy[:2]), self.keep_radius_m)
        if self.footprint is not None:
            self.footprint.prune(np.asarray(xy[:2]), self.keep_radius_m)
        self.pruned += n
        if n:  # a few at the rim are normal (the keeper evicts once a second); many mean lost evictions
            self.log.log(logging.INFO if n >= 10_000 else logging.DEBUG, "pruned service=%s voxels=%d radius_m=%.0f",
                         self.name, n, self.keep_radius_m)

    def _may_publish(self, now: float) -> bool:
        """Rate limit (GCRA): at most max_hz grids a second on average, with a burst of two allowed,
        so that map updates arriving at about max_hz with jitter are each built at once. (Allowing
        only half a period early held back every update that came < 50 ms after the previous grid at
        10 Hz: a 50 ms wait, then a build behind the next one; the 10 Hz pipeline's scan->scores
        latency fell markedly when that wait went away, docs/benchmarks.md §2.)"""
        return now >= self._tat - 1.0 / self.max_hz

    def setup(self) -> None:
        self.warm_in_background(warm_up)  # the compiled per-tile loops
        # a (re)started publisher loads the keeper's whole map first: it would otherwise only ever
        # know the voxels that change from now on
        self._resync("start")

    def _resync(self, reason: str) -> bool:
        """Replace the local map by the keeper's (its ``map`` query); False when it did not answer."""
        payload = self.query("map", timeout_s=self.options.resync_timeout_s)
        up = None
        if payload is not None:
            try:
                up = decode(payload, MapUpdate, robot=self.cfg.robot)
            except FrameError as e:
                self.log.warning("map_resync_bad_reply service=%s field=%s reason=%s", self.name, e.field, e.reason)
        if up is None:
            if reason != "start":
                self.resync_failed += 1
            self.log.warning("map_resync_failed service=%s reason=%s (the keeper did not answer)", self.name, reason)
            return False
        self.builder.apply(up)  # full=True: replaces the local copy
        self._map_seq, self._after_sync = up.as_of_seq, True
        self.resyncs += 1
        self.stamp_ns = max(self.stamp_ns, up.stamp_ns)
        self.changed = self.map_pending = bool(len(up.ijk))
        if up.T_world_lidar is not None and self.pose_xy_yaw is None:  # the keeper's newest pose: a centre
            T = up.T_world_lidar
            self._fallback_pose = np.array([T[0, 3], T[1, 3], yaw_of(T)])
        self.log.info("map_resynced service=%s reason=%s voxels=%d as_of_seq=%d", self.name, reason, len(up.ijk),
                      up.as_of_seq)
        return True

    def _in_sequence(self, up: MapUpdate) -> bool:
        """Whether ``up`` is to be applied: resyncs from the keeper when updates were missed (a seq gap,
        or a first update that is not the keeper's first) or the keeper restarted (seq going back);
        False for an update the loaded map already holds."""
        last = self._map_seq
        if last is not None and up.seq <= last and self._after_sync:
            self.updates_already_held += 1
            return False
        if (last is None and up.seq != 0) or (last is not None and up.seq != last + 1):
            why = "first_update" if last is None else "restart" if up.seq <= last else "gap"
            if self._resync(why) and up.seq <= self._map_seq:
                self.updates_already_held += 1
                return False
        self._map_seq, self._after_sync = up.seq, False
        return True

    def on_frame(self, input_name: str, frame) -> None:
        if input_name == "map_update":
            self._map_seen += 1  # taken out of the queue, applied or not (one the map already holds is
            # skipped: counted too, or _map_updates_waiting saw it waiting for good after a resync)
            if not self._in_sequence(frame):
                return
            try:
                self.builder.apply(frame)
            except FrameError:
                self._map_refused += 1
                raise
            self._maybe_prune(frame.stamp_ns)
            self.changed = True
            if self.map_pending:
                self._folded += 1
            self.map_pending = True
            self.last_map_s = time.monotonic()
            self.stamp_ns = max(self.stamp_ns, frame.stamp_ns)
            self._map_origin_ns = max(self._map_origin_ns, self._origin_ns)
            if frame.T_world_lidar is not None and self.pose_xy_yaw is None:
                T = frame.T_world_lidar
                self._fallback_pose = np.array([T[0, 3], T[1, 3], yaw_of(T)])
            if self._map_updates_waiting() == 0:  # the queue is drained: build what we have now
                if self._may_publish(time.monotonic()):
                    self._build_and_publish()
                else:
                    self.deferred += 1
        else:
            T = frame.T_world_lidar
            new = np.array([T[0, 3], T[1, 3], yaw_of(T)])
            if self.pose_xy_yaw is None or not np.allclose(new, self.pose_xy_yaw, atol=1e-6):
                self.changed = True
            self.pose_xy_yaw = new
            if self.footprint is not None and self.footprint.add(
                    frame.T_world_base if frame.T_world_base is not None else T @ self.T_lidar_base):
                self.changed = True
            self.pose_stamp_ns = max(self.pose_stamp_ns, frame.stamp_ns)
            if (self.latest is None and self.map_pending and self._map_updates_waiting() == 0
                    and self._may_publish(time.monotonic())):
                self._build_and_publish()  # the first pose for a map that had nothing to centre on

    def _latency_origin_ns(self) -> int | None:
        """The latency origin a grid carries: that of the newest map update in it; None before any
        map update (publish() then uses the origin of the input being handled)."""
        return self._map_origin_ns if self._map_seen else None

    def _centre(self) -> np.ndarray | None:
        if self.pose_xy_yaw is not None:
            return self.pose_xy_yaw
        return getattr(self, "_fallback_pose", None)

    def _build_and_publish(self) -> bool:
        """Build the grid from everything applied so far, publish it; False without a pose yet."""
        pose = self._centre()
        if pose is None:
            return False
        t0 = time.perf_counter()
        origin, layers = self.builder.build(pose[:2])
        if self.footprint is not None:
            self.footprint_cells = self.footprint.apply(origin, layers)
        self.build_ms_last = (time.perf_counter() - t0) * 1e3
        self.builds += 1
        # stamped with its content's time: the newest map update in it, not a newer pose it is merely
        # centred on (a grid built from map k around pose k+1 stamped k+1 made the pipeline's scan ->
        # scores latency look shorter than it is); the same for the latency origin it carries
        stamp = self.stamp_ns if self._map_seen else self.pose_stamp_ns
        self.latest = Grid(robot=self.cfg.robot, seq=self.seq, stamp_ns=stamp, frame_id="world",
                           origin_xy=origin, resolution_m=self.builder.s.resolution_m, layers=layers,
                           robot_xy_yaw=np.asarray(pose, np.float64))
        self.seq += 1
        self.latest_bytes = encode(self.latest)
        self.changed = self.map_pending = False
        self.coalesced += self._folded
        self._folded = 0
        now = time.monotonic()
        self.publish("grid", self.latest_bytes, origin_ns=self._latency_origin_ns())
        self.last_pub = now
        self._tat = max(self._tat, now) + 1.0 / self.max_hz
        return True

    def on_tick(self) -> None:
        if self._centre() is None:
            return
        now = time.monotonic()
        if self.latest is None or self.map_pending or self.changed:
            # held back by the rate limit, or a pose-only change with no map update coming
            pose_only = not self.map_pending and self.latest is not None
            if pose_only and now - self.last_map_s < self.pose_wait_s:
                return  # a map update is probably on its way: it will carry the new pose
            if self._may_publish(now):
                self._build_and_publish()
            return
        if now - self.last_pub >= self.idle_republish_s:
            self.publish("grid", self.latest_bytes, origin_ns=self._latency_origin_ns())
            self.last_pub = now

    def on_query(self, name: str, params: dict[str, str], payload: bytes | None) -> bytes | Grid:
        self.queries += 1
        g = self.latest
        if g is None:
            raise QueryError("no grid yet: the grid publisher has received no pose or map update")
        rows, cols = g.shape
        full = (g.origin_xy[0], g.origin_xy[1], g.origin_xy[0] + cols * g.resolution_m, g.origin_xy[1] + rows * g.resolution_m)
        vals = []
        for i, k in enumerate(("x0", "y0", "x1", "y1")):
            v = params.get(k)
            try:
                f = float(v) if v not in (None, "") else float(full[i])
            except ValueError:
                raise QueryError(f"{k}={v!r}: expected a number (world metres)") from None
            if not math.isfinite(f):
                raise QueryError(f"{k}={v!r}: must be finite")
            vals.append(f)
        x0, y0, x1, y1 = vals
        if x1 <= x0 or y1 <= y0:
            raise QueryError(f"empty window x0={x0} y0={y0} x1={x1} y1={y1}: need x1 > x0 and y1 > y0")
        n_cells = math.ceil((x1 - x0) / g.resolution_m + 1) * math.ceil((y1 - y0) / g.resolution_m + 1)
        if n_cells > self.max_window_cells:
            raise QueryError(f"window of ~{n_cells} cells exceeds max_window_cells={self.max_window_cells}; ask a smaller one")
        names = [s.strip() for s in params.get("layers", "").split(",") if s.strip()] or list(g.layers)
        bad = [s for s in names if s not in g.layers]
        if bad:
            raise QueryError(f"unknown layers {','.join(bad)}; available: {','.join(g.layers)}")
        comp = params.get("compress", "none") or "none"
        if comp not in ("none", "zstd"):
            raise QueryError(f"compress={comp!r}: expected zstd or none")
        w = window_of(g, x0, y0, x1, y1, names, self.unknown)
        data = encode(w)
        return zstandard.ZstdCompressor(level=3).compress(data) if comp == "zstd" else data

    def status_extra(self) -> dict:
        return {"footprint_cells": self.footprint_cells, "voxels": len(self.builder.store), "pruned": self.pruned, "builds": self.builds, "build_ms_last": round(self.build_ms_last, 2),
                "cells_recomputed_last": self.builder.cells_recomputed, "map_updates_coalesced": self.coalesced,
                "builds_deferred": self.deferred, "max_hz": self.max_hz, "pose_wait_s": self.pose_wait_s,
                "grid_seq": self.seq - 1, "queries": self.queries, "ground_fits": self.builder.ground.fits,
                "map_resyncs": self.resyncs, "map_resync_failed": self.resync_failed,
                "map_updates_already_held": self.updates_already_held, "map_seq": self._map_seq,
                "layers": list(LAYERS)}


def make_service(cfg: TtaConfig, options: dict | None = None) -> GridPublisher:
    return GridPublisher(cfg, options)
