"""Free space from one scan: which map voxels its beams passed through (pure numpy, no Zenoh).

A beam that returns at range ``R`` has crossed everything in front of it. Rather than walking every
beam through the voxel grid (34 k beams × ~100 voxels each per scan), the scan is turned into a
*range image* — per (azimuth, elevation) bin of about the sensor's beam spacing, the nearest return
and the exact direction of its beam, LiDAR frame — and every map voxel near the sensor is looked
up in it: a voxel is *seen through* (a miss) when the beam of its bin passed within ``footprint``
voxel sizes of its centre and returned more than ``margin_m + margin_rel · r`` beyond it. One
lookup per voxel, O(voxels in range), compiled (numba).

A voxel between two rings (its bin's beam passed above or below it) learns nothing, instead of being
cleared by a beam that never touched it; the margin keeps a voxel whose surface the beam hit
(return just behind its centre); the nearest return per bin keeps a voxel behind anything the beam
met first; and the map never removes the bottom voxel of a column, the ground that low beams
graze without returning from it.

What a miss does is the map's business (:class:`services.map_keeper.voxels.VoxelMap`): an
occupancy log-odds per voxel rises by ``VoxelMap.occ_hit`` (1) for every cloud with a return in it
(up to ``VoxelMap.occ_max``, 3) and falls by ``l_miss`` for every scan that saw through it; the voxel
is removed when it drops below ``l_remove``. With ``l_miss`` < ``occ_hit`` that is hysteresis: porous vegetation, which beams
often cross but which keeps returning some of them, keeps its voxels (and its spectral evidence);
a person who walked away returns nothing any more and is cleared after a few scans.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

#: sin of the steepest elevation the range image holds (30°: the XT-32 spans −16°…+15°)
_SIN_MAX = 0.5
#: :meth:`RangeImage.beam_test` codes: the beam aimed at the voxel went through it / returned in it
THROUGH, STOPPED = 1, 2


@dataclass
class ClearingSettings:
    """Free-space clearing. ``enabled``; ``range_m``: voxels whose centre lies within this range of
    the sensor are tested (m); ``min_range_m``: and beyond this one (the blind zone); ``az_deg`` /
    ``el_deg``: range-image bins (degrees); ``margin_m`` + ``margin_rel`` · r: how much farther than
    the voxel the nearest return of its bin must be; ``footprint``: the bins looked at cover this
    many voxel sizes round the centre's direction (0.5: the beam went through the voxel); occupancy
    log-odds: −``l_miss`` per scan that saw through a voxel (a cloud with a return in it adds
    ``VoxelMap.occ_hit``); a voxel at or below ``l_remove`` is removed. ``stop_m``: a beam aimed at a
    voxel *stopped* in it when its return lies within this of the centre (m; half the diagonal of a
    0.1 m voxel plus twice the range noise), the other half of the voxel's permeability count."""

    enabled: bool = True
    range_m: float = 20.0
    min_range_m: float = 1.0
    az_deg: float = 0.4
    el_deg: float = 1.0
    margin_m: float = 0.2
    margin_rel: float = 0.02
    footprint: float = 0.5
    l_miss: float = 0.75
    l_remove: float = -1.0
    stop_m: float = 0.1


@njit(cache=True)
def _bin(x: float, y: float, z: float, r: float, d_az: float, d_el: float, n_az: int, n_el: int) -> int:
    """Flat bin of a direction, or −1 outside the image. No trigonometry (this runs for every voxel
    near the sensor): azimuth as the *diamond angle* (0..4 round the circle, monotonic in the true
    angle, whose bins are at most ``d_az``·2 rad wide... see :class:`RangeImage`), elevation as
    sin(el) = z / r in bins of ``d_el``."""
    ax, ay = abs(x), abs(y)
    if ax + ay == 0.0:
        return -1
    if y >= 0.0:
        a = y / (x + y) if x >= 0.0 else 1.0 + ax / (ax + y)
    else:
        a = 2.0 + ay / (ax + ay) if x < 0.0 else 3.0 + x / (x + ay)
    e = int((z / r + _SIN_MAX) / d_el)
    if e < 0 or e >= n_el:
        return -1
    return e * n_az + min(int(a / d_az), n_az - 1)


@njit(cache=True)
def _diamond(x: float, y: float) -> float:
    """The diamond angle of (x, y): 0..4 round the circle, monotonic in the true angle, no trigonometry."""
    ax, ay = abs(x), abs(y)
    if y >= 0.0:
        return y / (x + y) if x >= 0.0 else 1.0 + ax / (ax + y)
    return 2.0 + ay / (ax + ay) if x < 0.0 else 3.0 + x / (x + ay)


@njit(cache=True)
def _nearest_per_bin(p: np.ndarray, d_az: float, d_el: float, n_az: int, n_el: int):
    """Per bin: the nearest return's range (m, inf where none) and its direction (diamond angle, sin el)."""
    rng = np.full(n_az * n_el, np.inf, np.float32)
    dia = np.zeros(n_az * n_el, np.float32)
    sel = np.zeros(n_az * n_el, np.float32)
    for i in range(p.shape[0]):
        x, y, z = float(p[i, 0]), float(p[i, 1]), float(p[i, 2])
        r = math.sqrt(x * x + y * y + z * z)
        if r > 1e-6:
            b = _bin(x, y, z, r, d_az, d_el, n_az, n_el)
            if b >= 0 and r < rng[b]:
                rng[b], dia[b], sel[b] = r, _diamond(x, y), z / r
    return rng, dia, sel


@njit(cache=True)
def _seen_through(keys: np.ndarray, voxel_size_m: float, R: np.ndarray, t: np.ndarray, rng: np.ndarray,
                  dia: np.ndarray, sel: np.ndarray, d_az: float, d_el: float, n_az: int, n_el: int, rmin: float,
                  rmax: float, margin: float, rel: float, footprint: float, stop: float) -> np.ndarray:
    """Per packed voxel key (common.voxel_index.pack_ijk layout), what the beam of its bin did, the voxel's centre
    put in the LiDAR frame of ``R``, ``t`` (T_world_lidar's rotation and translation): 1 = seen
    through (the nearest return of its direction's bin came from a beam that passed within
    ``footprint`` voxel sizes of its centre and went on beyond it, by more than the margin), 2 =
    stopped there (that beam returned within ``stop`` of the centre), 0 = nothing learnt (a bin with
    no return, a beam that passed beside the voxel, returned from something in front of it or just
    behind it)."""
    out = np.zeros(keys.shape[0], np.int8)
    bias, mask = 1 << 20, (1 << 21) - 1
    half = footprint * voxel_size_m
    for n in range(keys.shape[0]):
        k = keys[n]
        dx = ((k >> 42) - bias + 0.5) * voxel_size_m - t[0]
        dy = (((k >> 21) & mask) - bias + 0.5) * voxel_size_m - t[1]
        dz = ((k & mask) - bias + 0.5) * voxel_size_m - t[2]
        x = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        r = math.sqrt(x * x + y * y + z * z)
        if r < rmin or r > rmax:
            continue
        b = _bin(x, y, z, r, d_az, d_el, n_az, n_el)
        if b < 0:
            continue
        near = rng[b]
        if not math.isfinite(near):  # a bin without a return says nothing
            continue
        tol = margin + rel * r
        if near < r - stop or (near > r + stop and near <= r + tol):  # hidden, or neither
            continue
        # the beam's angular distance from the voxel's centre, in metres at the voxel's range: sin el
        # differs by ~Δel (rad) near the horizon; the diamond angle by 0.5–1 per radian
        de = abs(z / r - sel[b]) * r
        da = abs(_diamond(x, y) - dia[b])
        da = min(da, 4.0 - da) * r
        if de <= half and da <= half:
            out[n] = 1 if near > r + tol else 2
    return out


@njit(cache=True)
def _box_beam_test(keys: np.ndarray, a: int, b: int, j_lo: int, j_hi: int, k_lo: int, k_hi: int,
                   voxel_size_m: float, R: np.ndarray, t: np.ndarray, rng: np.ndarray, dia: np.ndarray,
                   sel: np.ndarray, d_az: float, d_el: float, n_az: int, n_el: int, rmin: float, rmax: float,
                   margin: float, rel: float, footprint: float, stop: float):
    """:func:`_seen_through` of the sorted ``keys[a:b]`` whose j and k fields lie in [j_lo, j_hi] ×
    [k_lo, k_hi], read in place instead of gathered: the positions (ascending) of those seen through,
    and of those a beam stopped in (most voxels near the sensor get neither). The same arithmetic as
    :func:`_seen_through`, line for line (a shared per-voxel function, even inlined, ran 1.4× slower;
    tests/test_map_clearing.py compares the two)."""
    bias, mask = 1 << 20, (1 << 21) - 1
    half = footprint * voxel_size_m
    through = np.empty(max(b - a, 0), np.int64)
    stopped = np.empty(max(b - a, 0), np.int64)
    nt = ns = 0
    for p in range(a, b):
        k = keys[p]
        j = ((k >> 21) & mask) - bias
        kz = (k & mask) - bias
        if j < j_lo or j > j_hi or kz < k_lo or kz > k_hi:
            continue
        dx = ((k >> 42) - bias + 0.5) * voxel_size_m - t[0]
        dy = (((k >> 21) & mask) - bias + 0.5) * voxel_size_m - t[1]
        dz = ((k & mask) - bias + 0.5) * voxel_size_m - t[2]
        x = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        r = math.sqrt(x * x + y * y + z * z)
        if r < rmin or r > rmax:
            continue
        bn = _bin(x, y, z, r, d_az, d_el, n_az, n_el)
        if bn < 0:
            continue
        near = rng[bn]
        if not math.isfinite(near):
            continue
        tol = margin + rel * r
        if near < r - stop or (near > r + stop and near <= r + tol):
            continue
        de = abs(z / r - sel[bn]) * r
        da = abs(_diamond(x, y) - dia[bn])
        da = min(da, 4.0 - da) * r
        if de <= half and da <= half:
            if near > r + tol:
                through[nt] = p
                nt += 1
            else:
                stopped[ns] = p
                ns += 1
    return through[:nt].copy(), stopped[:ns].copy()


class RangeImage:
    """One scan as seen from its sensor: per (azimuth, elevation) bin the nearest return's range (m)
    and direction, LiDAR frame, elevations within ±asin(:data:`_SIN_MAX`) (30°). Bins are about the
    sensor's beam spacing (``az_deg`` × ``el_deg``); azimuth bins are uniform in the diamond angle,
    between 1× and 2× ``d_az`` rad wide; elevation bins uniform in sin(el), ``el_deg`` wide at the
    horizon. A voxel is then judged by the one beam of its bin, against where that beam really went."""

    def __init__(self, points_lidar: np.ndarray, s: ClearingSettings):
        self.s = s
        self.d_az = math.radians(s.az_deg) / 2.0
        self.d_el = math.sin(math.radians(s.el_deg))
        self.n_az = int(math.ceil(4.0 / self.d_az))
        self.n_el = int(math.ceil(2 * _SIN_MAX / self.d_el))
        self.nearest, self._dia, self._sel = _nearest_per_bin(np.ascontiguousarray(points_lidar, np.float32), self.d_az,
                                                              self.d_el, self.n_az, self.n_el)

    def box_test(self, keys: np.ndarray, a: int, b: int, jk_box: tuple[int, int, int, int], voxel_size_m: float,
                 T_world_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`beam_test` of the sorted packed ``keys[a:b]`` whose (j, k) lie in ``jk_box`` (j_lo,
        j_hi, k_lo, k_hi; inclusive), read in place: (positions seen through, positions a beam
        stopped in), each ascending; the others learnt nothing."""
        s = self.s
        T = np.asarray(T_world_lidar, np.float64)
        return _box_beam_test(keys, int(a), int(b), *(int(v) for v in jk_box), float(voxel_size_m),
                              np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), self.nearest, self._dia,
                              self._sel, self.d_az, self.d_el, self.n_az, self.n_el, s.min_range_m, s.range_m,
                              s.margin_m, s.margin_rel, s.footprint, s.stop_m)

    def seen_through(self, keys: np.ndarray, voxel_size_m: float, T_world_lidar: np.ndarray) -> np.ndarray:
        """(M,) bool: a beam passed through the central part of each voxel of ``keys`` (packed, world
        frame) and returned beyond it, seen from the sensor at ``T_world_lidar``."""
        return self.beam_test(keys, voxel_size_m, T_world_lidar) == THROUGH

    def beam_test(self, keys: np.ndarray, voxel_size_m: float, T_world_lidar: np.ndarray) -> np.ndarray:
        """(M,) int8 per voxel of ``keys``: :data:`THROUGH` (a beam passed through its central part
        and returned beyond it), :data:`STOPPED` (such a beam returned in it, within the margin) or 0
        (this scan says nothing about it), seen from the sensor at ``T_world_lidar``. The two counts
        per voxel are its beam *permeability* (through / (through + stopped)): porous vegetation lets
        a good part of the beams aimed at it through, a solid surface stops them."""
        s = self.s
        T = np.asarray(T_world_lidar, np.float64)
        return _seen_through(np.ascontiguousarray(keys, np.int64), float(voxel_size_m), np.ascontiguousarray(T[:3, :3]),
                             np.ascontiguousarray(T[:3, 3]), self.nearest, self._dia, self._sel, self.d_az, self.d_el,
                             self.n_az, self.n_el, s.min_range_m, s.range_m, s.margin_m, s.margin_rel, s.footprint,
                             s.stop_m)
