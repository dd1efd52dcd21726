"""Raw point arrays -> valid ``LidarScan`` frames: cleaning, ring and per-point time.

A LidarScan needs ``intensity``, ``point_time_s`` (seconds after ``stamp_ns``, the sweep start) and
``ring``. Each is taken from the data when the format has it; otherwise, for a spinning sensor:

- **ring** from the elevation angle ``atan2(z − origin_z, hypot(x, y) − beam_origin)``: the nearest
  beam of the sensor's elevation table (e.g. an Ouster metadata JSON), or, without a table,
  ``channels`` beams evenly spaced between the top and bottom of the vertical field of view (given,
  or the scan's own highest/lowest elevation). Ring 0 is the top beam (Hesai/Ouster numbering).
- **point time** from the azimuth: ``time = azimuth fraction × sweep period`` with the fraction
  ``0.5·(1 − atan2(y, x)/π)`` (mod 1): the sweep starts on the sensor's −x axis and turns
  clockwise seen from above, KISS-ICP's convention for KITTI; the Ouster OS1/OS2 turn the same way.
  Per-beam azimuth offsets (Ouster ``beam_azimuth_angles``) are added first so a point gets the
  time of the column that fired it.
- **intensity**: zeros when the format has none.

Points with a NaN/inf coordinate (or NaN intensity/time) and all-zero points (no return) are
removed and counted. Times in the data are nanoseconds for integer fields and seconds for float
fields; absolute times (after 1970 + 11 days) set the scan's ``stamp_ns`` to the earliest point.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.frames import LidarScan

#: a time value above this (seconds) is absolute (epoch), not relative to the sweep
ABSOLUTE_TIME_S = 1e6


@dataclass(frozen=True)
class SpinningSensor:
    """What ring/time derivation knows about a spinning LiDAR (angles in degrees, metres, seconds).

    ``beam_elevations_deg``: one elevation per beam, ring order (ring 0 first, top beam), or None
    for ``channels`` beams evenly spaced over ``vfov_deg`` = (top, bottom) (None: the scan's own).
    ``origin_z_m``: height of the beam centre above the points' origin (Ouster: 36.18 mm);
    ``beam_origin_m``: radial offset of the beam origin from the axis (Ouster: 15.8 mm).
    """

    channels: int = 32
    sweep_period_s: float = 0.1
    beam_elevations_deg: tuple[float, ...] | None = None
    beam_azimuth_offsets_deg: tuple[float, ...] | None = None
    vfov_deg: tuple[float, float] | None = None
    origin_z_m: float = 0.0
    beam_origin_m: float = 0.0
    name: str = "lidar"

    def __post_init__(self) -> None:
        if self.channels < 1 or self.channels > 65536:
            raise ValueError(f"channels {self.channels}: must be in 1..65536")
        if not self.sweep_period_s > 0:
            raise ValueError(f"sweep period {self.sweep_period_s} s: must be positive")
        if self.vfov_deg is not None and not self.vfov_deg[0] > self.vfov_deg[1]:
            raise ValueError(f"vertical field of view {self.vfov_deg}: expected (top, bottom) with top > bottom")
        if self.beam_elevations_deg is not None:
            object.__setattr__(self, "channels", len(self.beam_elevations_deg))

    @classmethod
    def from_ouster_json(cls, path: str | Path) -> SpinningSensor:
        """An Ouster sensor metadata JSON: ``beam_altitude_angles``, ``beam_azimuth_angles``,
        ``lidar_to_sensor_transform`` (its z in mm), ``lidar_origin_to_beam_origin_mm``, ``lidar_mode``
        (``1024x10``: 10 Hz)."""
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"sensor metadata {p} does not exist")
        try:
            d = json.loads(p.read_text())
            alt = tuple(float(a) for a in d["beam_altitude_angles"])
            az = tuple(float(a) for a in d.get("beam_azimuth_angles", ())) or None
            T = d.get("lidar_to_sensor_transform", [0] * 16)
            hz = float(str(d.get("lidar_mode", "1024x10")).split("x")[1])
        except (KeyError, ValueError, IndexError, TypeError, json.JSONDecodeError) as e:
            raise ValueError(f"{p}: not an Ouster sensor metadata JSON ({type(e).__name__}: {e})") from None
        if az is not None and len(az) != len(alt):
            raise ValueError(f"{p}: {len(az)} beam azimuths for {len(alt)} beam altitudes")
        return cls(channels=len(alt), sweep_period_s=1.0 / hz, beam_elevations_deg=alt, beam_azimuth_offsets_deg=az,
                   origin_z_m=float(T[11]) / 1000.0, beam_origin_m=float(d.get("lidar_origin_to_beam_origin_mm", 0)) / 1000.0,
                   name=str(d.get("prod_line", "ouster")))


@dataclass
class ScanCounts:
    """What building scans removed or derived (summed over an import)."""

    scans: int = 0
    points: int = 0
    removed_nonfinite: int = 0
    removed_zero: int = 0
    derived: dict[str, int] = field(default_factory=lambda: {"ring": 0, "point_time_s": 0, "intensity": 0})

    def line(self) -> str:
        d = " ".join(f"derived_{k}={v}" for k, v in self.derived.items())
        return (f"scans={self.scans} points={self.points} removed_nonfinite={self.removed_nonfinite} "
                f"removed_zero={self.removed_zero} {d}")


def elevation_deg(xyz: np.ndarray, sensor: SpinningSensor) -> np.ndarray:
    """Elevation of each point seen from the beam origin, degrees (float64)."""
    x, y, z = (xyz[:, i].astype(np.float64) for i in range(3))
    return np.degrees(np.arctan2(z - sensor.origin_z_m, np.hypot(x, y) - sensor.beam_origin_m))


def ring_from_elevation(xyz: np.ndarray, sensor: SpinningSensor) -> np.ndarray:
    """Ring (uint16, 0 = top beam) of each point: nearest tabled beam, else evenly spaced beams."""
    if len(xyz) == 0:
        return np.zeros(0, np.uint16)
    el = elevation_deg(xyz, sensor)
    if sensor.beam_elevations_deg is not None:
        table = np.asarray(sensor.beam_elevations_deg, np.float64)
        order = np.argsort(table)
        st = table[order]
        i = np.clip(np.searchsorted(st, el), 1, len(st) - 1) if len(st) > 1 else np.zeros(len(el), np.int64)
        if len(st) > 1:
            i = np.where(np.abs(el - st[i - 1]) <= np.abs(el - st[i]), i - 1, i)
        return order[i].astype(np.uint16)
    top, bottom = sensor.vfov_deg if sensor.vfov_deg is not None else (float(el.max()), float(el.min()))
    if sensor.channels == 1 or top <= bottom:
        return np.zeros(len(el), np.uint16)
    r = np.rint((top - el) / (top - bottom) * (sensor.channels - 1))
    return np.clip(r, 0, sensor.channels - 1).astype(np.uint16)


def time_from_azimuth(xyz: np.ndarray, sensor: SpinningSensor, ring: np.ndarray | None = None) -> np.ndarray:
    """Per-point time after sweep start, s (float32): azimuth fraction × sweep period (see module doc)."""
    az = np.arctan2(xyz[:, 1].astype(np.float64), xyz[:, 0].astype(np.float64))
    if sensor.beam_azimuth_offsets_deg is not None and ring is not None and len(ring):
        offs = np.asarray(sensor.beam_azimuth_offsets_deg, np.float64)
        az = az + np.radians(offs[np.minimum(ring, len(offs) - 1)])
    frac = np.mod(0.5 * (1.0 - az / np.pi), 1.0)
    return (frac * sensor.sweep_period_s).astype(np.float32)


def times_to_seconds(values: np.ndarray) -> np.ndarray:
    """Time values of a point field -> seconds (float64): integer fields are ns, float fields s."""
    if values.dtype.kind in "iu":
        return values.astype(np.float64) / 1e9
    return values.astype(np.float64)


def build_scan(robot: str, seq: int, stamp_ns: int, xyz: np.ndarray, sensor: SpinningSensor,
               intensity: np.ndarray | None = None, times: np.ndarray | None = None, ring: np.ndarray | None = None,
               counts: ScanCounts | None = None) -> LidarScan:
    """A valid LidarScan from raw arrays (any float/int dtypes, N×3 ``xyz`` in the sensor frame, m).

    ``times``: per-point times from the data (ns if integer, s if float; relative to ``stamp_ns``
    or absolute); ``stamp_ns`` becomes the earliest point's time so ``point_time_s`` ≥ 0.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ValueError(f"points: expected an (N, 3) array, got shape {xyz.shape}")
    xyz = xyz[:, :3]
    for name, a in (("intensity", intensity), ("times", times), ("ring", ring)):
        if a is not None and np.asarray(a).size != len(xyz):
            raise ValueError(f"{name}: {np.asarray(a).size} values for {len(xyz)} points")
    c = counts if counts is not None else ScanCounts()
    keep = np.isfinite(xyz).all(axis=1)
    if intensity is not None:
        intensity = np.asarray(intensity).reshape(-1)
        keep &= np.isfinite(intensity) if intensity.dtype.kind == "f" else True
    if times is not None:
        times = np.asarray(times).reshape(-1)
        keep &= np.isfinite(times) if times.dtype.kind == "f" else True
    nonfinite = int(np.count_nonzero(~keep))
    zero = keep & ~np.any(np.nan_to_num(xyz) != 0, axis=1)
    keep &= ~zero
    c.removed_nonfinite += nonfinite
    c.removed_zero += int(np.count_nonzero(zero))
    pts = np.ascontiguousarray(xyz[keep], dtype=np.float32)
    n = len(pts)
    if ring is not None:
        ring_k = np.asarray(ring).reshape(-1)[keep]
        if ring_k.size and (ring_k.min() < 0 or ring_k.max() > 65535):
            raise ValueError(f"ring values {int(ring_k.min())}..{int(ring_k.max())} do not fit uint16")
        ring_k = ring_k.astype(np.uint16)
    else:
        ring_k = ring_from_elevation(pts, sensor)
        c.derived["ring"] += 1
    if times is not None:
        t = times_to_seconds(times[keep])
        t0 = float(t.min()) if n else 0.0
        point_time = (t - t0).astype(np.float32)
        if t0 > ABSOLUTE_TIME_S:
            stamp_ns = int(round(t0 * 1e9))
        else:
            stamp_ns = max(0, int(stamp_ns) + int(round(t0 * 1e9)))
    else:
        point_time = time_from_azimuth(pts, sensor, ring_k if sensor.beam_azimuth_offsets_deg else None)
        c.derived["point_time_s"] += 1
    if intensity is not None:
        inten = np.ascontiguousarray(intensity[keep], dtype=np.float32)
    else:
        inten = np.zeros(n, np.float32)
        c.derived["intensity"] += 1
    c.scans += 1
    c.points += n
    return LidarScan(robot=robot, seq=seq, stamp_ns=int(stamp_ns), frame_id="lidar", points=pts, intensity=inten,
                     point_time_s=point_time, ring=ring_k, sensor=sensor.name)
