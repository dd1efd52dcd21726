"""Folders of point-cloud files, one scan per file: ``.pcd``, ``.ply`` (read with Open3D's tensor
I/O, every point attribute kept) and ``.npy`` ((N, 3) x,y,z; (N, ≥4) x,y,z,intensity; or a
structured array with named fields). Files are taken in natural name order (frame2 before frame10).

Attributes are found by name: intensity (``intensity``, ``scalar_intensity``, ``reflectivity``, …),
per-point time (``t``, ``time``, ``timestamp``, ``offset_time``, …; integer = ns, float = s) and ring
(``ring``, ``channel``, ``laser_id``, …); what is missing is derived (:mod:`replay.importers.scan`).
Scans are stamped at a fixed rate unless their points carry absolute times. Optional KITTI-format
``--poses`` (one pose per scan) go to ``truth/pose``; an Ouster metadata JSON (``--sensor-json``)
gives the exact beam table for rings and times.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from common.frames import LidarScan
from replay.importers.kitti import read_kitti_poses, write_scans
from replay.importers.output import ImportSink, progress_bar
from replay.importers.scan import SpinningSensor, build_scan

SUFFIXES = (".pcd", ".ply", ".npy")
INTENSITY_NAMES = ("intensity", "scalar_intensity", "intensities", "reflectivity", "reflectance", "remission", "i")
TIME_NAMES = ("t", "time", "timestamp", "time_stamp", "offset_time", "timestamps", "scalar_time")
RING_NAMES = ("ring", "channel", "laser_id", "scalar_ring", "line", "rings")


def _natural(p: Path) -> list:
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


def find_files(root: Path, pattern: str = "*") -> list[Path]:
    if not root.is_dir():
        raise FileNotFoundError(f"scan folder {root} does not exist")
    files = sorted((f for f in root.glob(pattern) if f.suffix.lower() in SUFFIXES and f.is_file()), key=_natural)
    if not files:
        raise FileNotFoundError(f"no {'/'.join(SUFFIXES)} files matching {pattern!r} in {root}")
    return files


def pick_field(fields: dict[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray | None:
    """The first attribute named like one of ``names`` (case-insensitive), first column, or None."""
    low = {k.lower(): k for k in fields}
    for n in names:
        if n in low:
            return fields[low[n]].reshape(len(fields[low[n]]), -1)[:, 0]
    return None


def read_fields(path: Path) -> dict[str, np.ndarray]:
    """One file -> ``{"xyz": (N, 3), <attribute name>: (N,)...}``; ValueError when unreadable."""
    if path.suffix.lower() == ".npy":
        try:
            a = np.load(path, allow_pickle=False)
        except Exception as e:
            raise ValueError(f"{path}: not a numpy .npy array ({type(e).__name__}: {e})") from None
        if a.dtype.names:
            if not {"x", "y", "z"} <= set(a.dtype.names):
                raise ValueError(f"{path}: structured array without x, y, z fields ({', '.join(a.dtype.names)})")
            out = {n: a[n].reshape(len(a)) for n in a.dtype.names if n not in ("x", "y", "z")}
            out["xyz"] = np.stack([a["x"], a["y"], a["z"]], axis=1)
            return out
        if a.ndim != 2 or a.shape[1] < 3 or a.dtype.kind not in "fiu":
            raise ValueError(f"{path}: expected an (N, 3) or (N, 4) numeric array, got {a.dtype} {a.shape}")
        out = {"xyz": a[:, :3]}
        if a.shape[1] >= 4:
            out["intensity"] = a[:, 3]
        return out
    import open3d as o3d

    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point or len(pc.point.positions) == 0:
        raise ValueError(f"{path}: no points could be read (not a valid {path.suffix} point cloud?)")
    out = {"xyz": pc.point.positions.numpy()}
    for name in pc.point:
        if name != "positions":
            out[name] = pc.point[name].numpy()
    return out


def import_pcd(root: str | Path, out: str | Path, robot: str, poses: str | Path | None = None,
               pattern: str = "*", rate_hz: float = 10.0, sensor: SpinningSensor | None = None,
               limit: int | None = None, progress: bool = True) -> ImportSink:
    """Write the scans of folder ``root`` (files matching ``pattern``) as a recording ``out``."""
    root = Path(root)
    files = find_files(root, pattern)[:limit]
    sensor = sensor or SpinningSensor(sweep_period_s=1.0 / rate_hz if rate_hz > 0 else 0.1)
    if not rate_hz > 0:
        raise ValueError(f"rate {rate_hz} Hz: must be positive")
    T = read_kitti_poses(Path(poses)) if poses else None
    if T is not None and len(T) < len(files):
        raise ValueError(f"{poses}: {len(T)} poses for {len(files)} scans")
    def make_scan(i: int, f: Path, seq: int, counts) -> LidarScan:
        fields = read_fields(f)
        return build_scan(robot, seq, int(round(i * 1e9 / rate_hz)), fields["xyz"], sensor,
                          intensity=pick_field(fields, INTENSITY_NAMES), times=pick_field(fields, TIME_NAMES),
                          ring=pick_field(fields, RING_NAMES), counts=counts)

    bar = progress_bar(progress, len(files), "pcd")
    with ImportSink(out, robot, importer="pcd", source=str(root)) as sink:
        write_scans(sink, files, make_scan, T, robot, bar)
    bar.close()
    return sink
