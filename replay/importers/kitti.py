"""KITTI velodyne folders: ``DIR/velodyne/*.bin`` (or ``DIR/*.bin``), float32 x, y, z, reflectance.

Optional beside the scans: ``poses.txt`` (or ``--poses``; 12 numbers per line, the top 3×4 of a
pose), ``times.txt`` (one time per scan, s) and ``calib.txt``. KITTI odometry ground truth is the
pose of camera 0 in the first camera-0 frame; when ``calib.txt`` holds ``Tr`` (T_cam0_velo) the
poses become LiDAR poses ``T_world_lidar = Tr⁻¹ · P · Tr``. Without ``times.txt`` scans are stamped
at a fixed rate. Scans go to ``lidar/scan``, poses to ``truth/pose``. KITTI's HDL-64E has no ring
or time field: both are derived (see :mod:`replay.importers.scan`).
"""
from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from common.frames import LidarScan, Pose
from replay.importers.output import ImportSink, progress_bar
from replay.importers.scan import SpinningSensor, build_scan

log = logging.getLogger("tta.import")

#: Velodyne HDL-64E (KITTI): 64 beams, +2° … −24.8°, 10 Hz
KITTI_SENSOR = SpinningSensor(channels=64, sweep_period_s=0.1, vfov_deg=(2.0, -24.8), name="hdl64e")


def find_scans(root: Path, pattern: str = "*.bin") -> list[Path]:
    """The scan files of a KITTI sequence folder, sorted by name."""
    if not root.is_dir():
        raise FileNotFoundError(f"KITTI folder {root} does not exist")
    folder = root / "velodyne" if (root / "velodyne").is_dir() else root
    files = sorted(folder.glob(pattern))
    if not files:
        raise FileNotFoundError(f"no {pattern} scans in {folder} (expected DIR/velodyne/*.bin or DIR/*.bin)")
    return files


def read_bin(path: Path) -> np.ndarray:
    """One KITTI scan: (N, 4) float32 x, y, z (m, LiDAR frame), reflectance 0..1."""
    size = path.stat().st_size
    if size % 16:
        raise ValueError(f"{path}: {size} bytes is not a whole number of float32 x,y,z,reflectance points (16 bytes)")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def read_kitti_poses(path: Path) -> np.ndarray:
    """Poses in KITTI format (12 numbers per line, row-major 3×4) -> (M, 4, 4) float64."""
    if not path.is_file():
        raise FileNotFoundError(f"poses file {path} does not exist")
    try:
        a = np.loadtxt(path, ndmin=2, dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{path}: not a KITTI poses file ({e})") from None
    if a.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 numbers per line (a 3×4 pose), got {a.shape[1]}")
    if not np.isfinite(a).all():
        raise ValueError(f"{path}: poses hold NaN/inf")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :] = a.reshape(-1, 3, 4)
    return T


def read_calib_tr(path: Path) -> np.ndarray | None:
    """``Tr`` (T_cam0_velo, 4×4) from a KITTI odometry calib.txt, or None."""
    if not path.is_file():
        return None
    for line in path.read_text().splitlines():
        name, _, rest = line.partition(":")
        if name.strip() == "Tr":
            v = np.array(rest.split(), dtype=np.float64)
            if v.size != 12:
                raise ValueError(f"{path}: Tr has {v.size} numbers, expected 12")
            T = np.eye(4)
            T[:3, :] = v.reshape(3, 4)
            return T
    return None


def pose_frames(T: np.ndarray, scans: list[tuple[int, int]], robot: str) -> Iterator[Pose]:
    """Pose frames (``T_world_lidar``, consecutive seq) for the imported scans, given as
    (index of the scan's pose in ``T``, scan stamp_ns)."""
    for seq, (i, stamp) in enumerate(scans):
        try:
            yield Pose(robot=robot, seq=seq, stamp_ns=stamp, frame_id="world", T_world_lidar=T[i])
        except ValueError as e:
            raise ValueError(f"pose {i}: {e}") from None



def write_scans(sink: ImportSink, files: list[Path], make_scan, T: np.ndarray | None, robot: str, bar) -> None:
    """One LidarScan per file, ``make_scan(i, file, seq, counts)``: a file whose scan raises ValueError is
    skipped and counted; then, with poses ``T`` (file index = pose index), the truth poses of the scans
    written. Raises when no scan could be written."""
    done: list[tuple[int, int]] = []  # (file index = pose index, stamp_ns) of the imported scans
    for i, f in enumerate(files):
        bar.update(1)
        try:
            scan = make_scan(i, f, sink.next_seq("lidar_scan"), sink.scan_counts)
        except ValueError as e:
            sink.skip(str(f), e)
            continue
        sink.write("lidar_scan", scan)
        done.append((i, scan.stamp_ns))
    sink.require_some()
    if T is not None:
        for frame in pose_frames(T, done, robot):
            sink.write("truth_pose", frame)

def import_kitti(root: str | Path, out: str | Path, robot: str, poses: str | Path | None = None,
                 rate_hz: float = 10.0, sensor: SpinningSensor = KITTI_SENSOR, limit: int | None = None,
                 progress: bool = True) -> ImportSink:
    """Write the KITTI folder ``root`` as a recording ``out``; returns the (closed) sink with counts."""
    root = Path(root)
    files = find_scans(root)[:limit]
    poses_path = Path(poses) if poses else (root / "poses.txt" if (root / "poses.txt").is_file() else None)
    T = read_kitti_poses(poses_path) if poses_path else None
    if T is not None and len(T) < len(files):
        raise ValueError(f"{poses_path}: {len(T)} poses for {len(files)} scans")
    if T is not None:
        Tr = read_calib_tr(root / "calib.txt")
        if Tr is not None:
            T = np.linalg.inv(Tr) @ T @ Tr
            log.info("poses converted from camera 0 to the LiDAR frame with %s", root / "calib.txt")
    times_path = root / "times.txt"
    if times_path.is_file():
        t = np.loadtxt(times_path, ndmin=1, dtype=np.float64)
        if len(t) < len(files) or not np.isfinite(t).all() or (t < 0).any():
            raise ValueError(f"{times_path}: expected {len(files)} finite non-negative times")
        stamps = [int(round(x * 1e9)) for x in t[: len(files)]]
    else:
        if not rate_hz > 0:
            raise ValueError(f"rate {rate_hz} Hz: must be positive")
        stamps = [int(round(i * 1e9 / rate_hz)) for i in range(len(files))]
    bar = progress_bar(progress, len(files), "kitti")
    def make_scan(i: int, f: Path, seq: int, counts) -> LidarScan:
        pts = read_bin(f)
        return build_scan(robot, seq, stamps[i], pts[:, :3], sensor, intensity=pts[:, 3], counts=counts)

    with ImportSink(out, robot, importer="kitti", source=str(root)) as sink:
        write_scans(sink, files, make_scan, T, robot, bar)
    bar.close()
    return sink

