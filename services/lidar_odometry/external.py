"""Poses and gravity from outside the LiDAR (pure numpy): an external pose source, and an IMU's up.

- :class:`PoseBuffer`: timed ``T_world_base`` samples (``nav_msgs/Odometry`` through the ROS 2 bridge,
  or a ``tta.Pose`` of another localiser), interpolated on SE(3) at a scan's stamp, extrapolated
  with the latest velocity (base frame, per second) at most ``max_age_s`` past the newest sample.
- :func:`imu_up`: the up direction (unit, the IMU's frame) from its orientation quaternion (the
  orientation of the IMU frame in a z-up frame, ``sensor_msgs/Imu``), else from the accelerometer
  (gravity included: at rest it reads +9.81 m/s² up).
  (:func:`~services.lidar_odometry.odometry.level_rotation` and ``tilt_correction`` use it.)
- :func:`deskew_first_order`: points to the sweep start with a constant twist.
"""
from __future__ import annotations

import bisect
import threading

import numpy as np

from services.lidar_odometry.odometry import se3_exp, se3_log


def quat_xyzw_to_R(q: np.ndarray) -> np.ndarray | None:
    """Rotation matrix of a quaternion (x, y, z, w); None when it is not one (ROS: all zero = unknown)."""
    q = np.asarray(q, float)
    n = float(np.linalg.norm(q))
    if not np.isfinite(q).all() or n < 0.5:
        return None
    x, y, z, w = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def imu_up(orientation_xyzw: np.ndarray, accel_m_s2: np.ndarray) -> np.ndarray | None:
    """Unit up vector in the IMU frame: R_world_imuᵀ·z from the orientation, else the normalised
    accelerometer reading (when it is near 1 g); None when neither says."""
    R = quat_xyzw_to_R(orientation_xyzw)
    if R is not None:
        return R[2, :].copy()  # = Rᵀ·(0, 0, 1)
    a = np.asarray(accel_m_s2, float)
    g = float(np.linalg.norm(a))
    if np.isfinite(g) and 7.0 < g < 12.5:
        return a / g
    return None


def deskew_first_order(points: np.ndarray, times_s: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Points (N, 3) seen at ``times_s`` (s after the sweep start) by a sensor moving with ``twist``
    (v m/s, w rad/s, its own frame) → the same points in its frame at the sweep start (first order
    in w·t: under 1 mm at 1 rad/s over a 0.1 s sweep at 10 m)."""
    p = np.asarray(points, np.float64)
    t = np.asarray(times_s, np.float64)[:, None]
    v, w = np.asarray(twist[:3], float), np.asarray(twist[3:], float)
    return p + t * (np.cross(w, p) + v)


class PoseBuffer:
    """Timed ``T_world_base`` samples (stamp order; out-of-order ones are inserted in place),
    thread-safe (filled from the transport's callback, read by the worker)."""

    def __init__(self, keep_s: float = 5.0):
        self.keep_ns = int(keep_s * 1e9)
        self.lock = threading.Lock()
        self.stamps: list[int] = []
        self.poses: list[np.ndarray] = []
        self.twists: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, stamp_ns: int, T_world_base: np.ndarray, twist: np.ndarray | None = None) -> None:
        """One sample; ``twist`` (v, w in the base frame, per second) None: from the sample before."""
        T = np.asarray(T_world_base, float)
        with self.lock:
            self._add(int(stamp_ns), T, twist)

    def _add(self, stamp_ns: int, T: np.ndarray, twist: np.ndarray | None) -> None:
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            return  # a duplicate
        if twist is None:
            twist = np.zeros(6)
            if i > 0:
                dt = (stamp_ns - self.stamps[i - 1]) * 1e-9
                twist = se3_log(np.linalg.inv(self.poses[i - 1]) @ T) / dt
        self.stamps.insert(i, int(stamp_ns))
        self.poses.insert(i, T)
        self.twists.insert(i, np.asarray(twist, float))
        cut = bisect.bisect_left(self.stamps, self.stamps[-1] - self.keep_ns)
        if cut > 0:
            del self.stamps[:cut], self.poses[:cut], self.twists[:cut]

    def at(self, stamp_ns: int, max_age_s: float = 0.3) -> np.ndarray | None:
        """``T_world_base`` at ``stamp_ns``: interpolated between the samples around it, or the
        nearest sample moved on with its velocity when ``stamp_ns`` lies at most ``max_age_s``
        outside them; None otherwise."""
        with self.lock:
            return self._at(int(stamp_ns), max_age_s)

    def _at(self, stamp_ns: int, max_age_s: float) -> np.ndarray | None:
        if not self.stamps:
            return None
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            return self.poses[i].copy()
        if 0 < i < len(self.stamps):
            t0, t1 = self.stamps[i - 1], self.stamps[i]
            a = (stamp_ns - t0) / (t1 - t0)
            T0 = self.poses[i - 1]
            return T0 @ se3_exp(a * se3_log(np.linalg.inv(T0) @ self.poses[i]))
        j = 0 if i == 0 else len(self.stamps) - 1
        dt = (stamp_ns - self.stamps[j]) * 1e-9
        if abs(dt) > max_age_s:
            return None
        return self.poses[j] @ se3_exp(self.twists[j] * dt)


class UpBuffer:
    """Timed IMU up vectors (unit, the IMU frame), thread-safe (filled from the transport's callback,
    read by the worker): a scan takes the sample nearest its own stamp, not the newest one, since a
    busy odometry handles scans seconds after they were taken while the IMU keeps talking."""

    def __init__(self, keep_s: float = 60.0):
        self.keep_ns = int(keep_s * 1e9)
        self.lock = threading.Lock()
        self.stamps: list[int] = []
        self.ups: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, stamp_ns: int, up: np.ndarray) -> None:
        with self.lock:
            i = bisect.bisect_left(self.stamps, stamp_ns)
            self.stamps.insert(i, int(stamp_ns))
            self.ups.insert(i, np.asarray(up, float))
            if self.stamps[-1] - self.stamps[0] > self.keep_ns + 10**9:  # trim in chunks, not every sample
                cut = bisect.bisect_left(self.stamps, self.stamps[-1] - self.keep_ns)
                del self.stamps[:cut], self.ups[:cut]

    def at(self, stamp_ns: int, max_dt_s: float = 0.1) -> np.ndarray | None:
        """The up of the sample nearest ``stamp_ns``, if one lies within ``max_dt_s``."""
        with self.lock:
            i = bisect.bisect_left(self.stamps, stamp_ns)
            best = [j for j in (i - 1, i) if 0 <= j < len(self.stamps)]
            if not best:
                return None
            j = min(best, key=lambda j: abs(self.stamps[j] - stamp_ns))
            return self.ups[j] if abs(self.stamps[j] - stamp_ns) <= max_dt_s * 1e9 else None
