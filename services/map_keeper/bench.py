"""Map keeper benchmark: insert throughput, box-query latency, RSS, and memory over an hour of driving.

Clouds are XT-32-like (32 rings +15°…−16°, ``--columns`` per sweep, 64 k points by default) cast
analytically from a robot driving at 1.5 m/s and 10 Hz: rings below the horizon hit a bumpy ground,
the others hit obstacles 3–40 m away (trees, walls, bushes), so successive clouds overlap the way
real scans do. Measured: aggregate + apply per cloud (the in-memory map), the same with the durable
log (``fsync=always`` into a temp dir), the 40×40×4 m box query around the robot, RSS.
The simulated hour: ``--hour-clouds`` smaller clouds over 3600 s of driving (5.4 km) with radius
eviction, RSS sampled along the way: memory must stay flat.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from common.bench_report import write_json
from common.config import PAPER_CLASSES
from services.map_keeper.keeper import KeeperSettings, MapKeeper
from services.map_keeper.voxels import aggregate

#: the common flags this verb takes (common.cli.add_common_arguments)
COMMON_FLAGS: tuple[str, ...] = ()


C = len(PAPER_CLASSES)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scans", type=int, default=100, help="64 k-point clouds inserted (default 100)")
    p.add_argument("--columns", type=int, default=2048, help="columns per sweep (32 × 2048 = 65 536 points)")
    p.add_argument("--radius", type=float, default=60.0, help="eviction radius, metres")
    p.add_argument("--hour-clouds", type=int, default=3600, help="clouds in the simulated hour (0 = skip)")
    p.add_argument("--hour-columns", type=int, default=256, help="columns per cloud in the simulated hour")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--outputs", default=None,
                   help="instead: the keeper's CPU per cloud on a run's recorded fusion clouds and poses (a tta demo "
                        "outputs.mcap), fed as deploy/grid_rebuild.py feeds them, no Zenoh")
    p.add_argument("--passes", type=int, default=3, help="with --outputs: fresh keepers fed the whole run (default 3)")


class Drive:
    """Analytic XT-32-like clouds from a robot driving a gentle S-curve (world metres)."""

    def __init__(self, columns: int, seed: int = 0, speed_m_s: float = 1.5, rate_hz: float = 10.0):
        self.rng = np.random.default_rng(seed)
        el = np.radians(np.linspace(15, -16, 32))
        az = np.linspace(0, 2 * np.pi, columns, endpoint=False)
        self.A, self.E = (a.ravel() for a in np.meshgrid(az, el, indexing="ij"))
        self.dt, self.v = 1.0 / rate_hz, speed_m_s
        # obstacle range per azimuth bin, slowly varying along the drive
        self.n = len(self.A)

    def pose_xy(self, k: int) -> np.ndarray:
        s = self.v * self.dt * k
        return np.array([s, 8.0 * np.sin(s / 40.0)])

    def cloud(self, k: int):
        """(points world (N, 3), density kg/m² (N,), p_plants (N,), class_prob (N, C), in_fov (N,))."""
        xy = self.pose_xy(k)
        h = 1.0
        down = self.E < -np.radians(1.0)
        r = np.where(down, h / np.tan(-np.where(down, self.E, -1.0)), 0.0)
        # obstacles: deterministic in world space so revisits hit the same voxels
        az_bin = np.floor((self.A + 0.002 * k) * 64 / (2 * np.pi))
        obst = 3.0 + 37.0 * (0.5 + 0.5 * np.sin(az_bin * 12.9898 + np.floor(xy[0] / 10.0) * 78.233)) ** 2
        r = np.where(down & (r < obst), r, obst) + self.rng.normal(0, 0.02, self.n)
        x = xy[0] + r * np.cos(self.E) * np.cos(self.A)
        y = xy[1] + r * np.cos(self.E) * np.sin(self.A)
        z = h + r * np.sin(self.E)
        z = np.where(down & (r < obst), 0.05 * np.sin(x) * np.cos(y), z)
        pts = np.column_stack([x, y, z])
        plants = (np.sin(x * 0.3) + np.cos(y * 0.2)) > 0
        p = np.where(plants, 0.85, 0.1).astype(np.float32)
        cp = np.zeros((self.n, C), np.float32)
        cp[:, 0], cp[:, 2] = p, 1 - p
        dens = np.where(plants, 20.0, 2400.0).astype(np.float32)
        return pts, dens, p, cp, np.ones(self.n, bool)


def _insert_rate(drive: Drive, scans: int, keeper: MapKeeper) -> tuple[float, float]:
    """(points/s, mean ms per cloud) for aggregate + log + apply."""
    t_total, pts_total = 0.0, 0
    for k in range(scans):
        pts, dens, p, cp, fov = drive.cloud(k)
        t0 = time.perf_counter()
        d = aggregate(pts, dens, p, cp, fov, k * 100_000_000, keeper.map.voxel_size_m)
        if keeper.store:
            keeper.store.append_delta(d)
        keeper.note_changed(d, keeper.map.apply(d))
        keeper.evict(drive.pose_xy(k), k * 100_000_000)
        t_total += time.perf_counter() - t0
        pts_total += len(pts)
        keeper.take_changes()  # what the node does before publishing map/update (not timed here)
    return pts_total / t_total, t_total / scans * 1e3


def _recorded(outputs: str, passes: int) -> dict:
    """The map keeper service (decode, ingest, clearing, eviction, MapUpdate) on a run's recorded
    ``fusion/cloud`` and ``odom/pose`` frames, in recorded order, an update after every cloud, as the
    offline rebuild does: CPU (``time.process_time``) per cloud, the poses that came before it
    included. Every pass is a fresh keeper: the minimum per cloud over the passes is what the work
    costs with the host's other load taken out (this machine is shared); the kernels' warm-up
    (numba's cache load, once per process) is reported apart."""
    from common.config import TtaConfig
    from common.keys import Keys
    from common.recording import read_recording
    from common.service import Runner
    from services.map_keeper.keeper import warm_up
    from services.map_keeper.node import MapKeeperService

    cfg = TtaConfig()
    keys = Keys(cfg.robot)
    pose_key, cloud_key = keys.topic("odom_pose"), keys.topic("fusion_cloud")
    msgs = [("pose" if m.key == pose_key else "cloud", m.data) for m in read_recording(Path(outputs), [pose_key, cloud_key])]
    t0 = time.process_time()
    warm_up(cfg.classes)
    warm_s = time.process_time() - t0
    runs = []
    for _ in range(max(1, passes)):
        keeper = MapKeeperService(cfg, {"max_lag_ms": 0})
        r = Runner.offline(keeper)
        per, pending = [], 0.0
        for name, data in msgs:
            r.inbox.push(name, data, 0)
            t0 = time.process_time()
            r.drain()
            dt = time.process_time() - t0
            if name == "cloud":
                per.append(pending + dt)
                pending = 0.0
            else:
                pending += dt
        keeper.close()
        runs.append(per)
    a = np.array(runs) * 1e3
    out = {"outputs": str(outputs), "clouds": int(a.shape[1]), "passes": int(a.shape[0]),
           "ms_per_cloud_min": float(a.min(axis=0).mean()), "ms_per_cloud_pass_means": a.mean(axis=1).round(2).tolist(),
           "cpu_s_per_pass_min": float(a.min(axis=0).sum() / 1e3), "warm_up_s": warm_s}
    print(f"recorded run: {out['clouds']} clouds x {out['passes']} passes: {out['ms_per_cloud_min']:.2f} ms CPU per cloud "
          f"(per-cloud minimum; pass means {out['ms_per_cloud_pass_means']} ms), warm-up {warm_s:.2f} s once")
    return out


def main(args: argparse.Namespace) -> int:
    if args.outputs:
        write_json(args.json, {"recorded": _recorded(args.outputs, args.passes)})
        return 0
    proc = psutil.Process()
    rss0 = proc.memory_info().rss / 2**20
    drive = Drive(args.columns, args.seed)
    settings = KeeperSettings(radius_m=args.radius)
    mem = MapKeeper(settings, list(PAPER_CLASSES))
    rate, ms = _insert_rate(drive, args.scans, mem)
    print(f"insert (memory):  {rate / 1e6:.2f} M points/s  {ms:.1f} ms per {drive.n}-point cloud  voxels={len(mem.map)}")
    rss = proc.memory_info().rss / 2**20
    c = drive.pose_xy(args.scans - 1)
    q = []
    for _ in range(20):
        t0 = time.perf_counter()
        v = mem.map.in_box(np.array([c[0] - 20, c[1] - 20, -1.0]), np.array([c[0] + 20, c[1] + 20, 3.0]))
        q.append((time.perf_counter() - t0) * 1e3)
    q_ms = float(np.median(q))
    print(f"query 40x40x4 m:  {q_ms:.1f} ms median, {len(v)} voxels")
    with tempfile.TemporaryDirectory(prefix="tta-map-bench-") as d:
        dur = MapKeeper(KeeperSettings(radius_m=args.radius, fsync="always"), list(PAPER_CLASSES), d)
        rate_d, ms_d = _insert_rate(Drive(args.columns, args.seed), min(args.scans, 50), dur)
        log_mb = dur.store.counters.log_bytes / 2**20
        t0 = time.perf_counter()
        dur.maybe_compact(force=True)
        snap_ms = (time.perf_counter() - t0) * 1e3
        dur.close()
    print(f"insert (fsync=always log): {rate_d / 1e6:.2f} M points/s  {ms_d:.1f} ms per cloud  "
          f"log {log_mb / min(args.scans, 50):.2f} MB/cloud  snapshot {snap_ms:.0f} ms")
    result = {"frames": args.scans, "points_per_cloud": drive.n, "insert_points_per_s": rate, "insert_ms_per_cloud": ms,
              "insert_points_per_s_durable": rate_d, "insert_ms_per_cloud_durable": ms_d,
              "log_mb_per_cloud": log_mb / min(args.scans, 50), "snapshot_ms": snap_ms,
              "query_ms": q_ms, "query_voxels": len(v), "voxels": len(mem.map),
              "bytes_per_voxel": mem.map.bytes_per_voxel, "map_mb": mem.map.nbytes / 2**20,
              "rss_mb": rss, "rss_mb_start": rss0, "target_insert_points_per_s": 1.3e6,
              "load_avg_1min": os.getloadavg()[0]}
    del mem
    if args.hour_clouds:
        hour = Drive(args.hour_columns, args.seed + 1, rate_hz=args.hour_clouds / 3600.0)
        k = MapKeeper(KeeperSettings(radius_m=args.radius), list(PAPER_CLASSES))
        samples = []
        t0 = time.perf_counter()
        for i in range(args.hour_clouds):
            pts, dens, p, cp, fov = hour.cloud(i)
            k.map.apply(aggregate(pts, dens, p, cp, fov, int(i * hour.dt * 1e9), 0.1))
            k.evict(hour.pose_xy(i), int(i * hour.dt * 1e9))
            k.take_changes()  # the node drains changes into map/update after every cloud
            if i % max(1, args.hour_clouds // 60) == 0:
                samples.append((i * hour.dt, len(k.map), k.map.nbytes / 2**20, proc.memory_info().rss / 2**20))
        s = np.array(samples)
        half = len(s) // 2
        growth = float(s[-1, 3] - s[half, 3])
        print(f"simulated hour: {args.hour_clouds} clouds, {hour.pose_xy(args.hour_clouds - 1)[0] / 1000:.1f} km, "
              f"voxels {int(s[half, 1])} -> {int(s[-1, 1])}, map {s[half, 2]:.1f} -> {s[-1, 2]:.1f} MB, "
              f"RSS {s[half, 3]:.0f} -> {s[-1, 3]:.0f} MB over the second half ({time.perf_counter() - t0:.0f} s)")
        result["hour"] = {"clouds": args.hour_clouds, "km": float(hour.pose_xy(args.hour_clouds - 1)[0] / 1000),
                          "voxels_end": int(s[-1, 1]), "voxels_max": int(s[:, 1].max()), "map_mb_end": float(s[-1, 2]),
                          "rss_mb_mid": float(s[half, 3]), "rss_mb_end": float(s[-1, 3]),
                          "rss_growth_mb_second_half": growth,
                          "samples_t_s_voxels_mapmb_rssmb": s.round(2).tolist()}
    write_json(args.json, result)
    return 0
