"""LiDAR odometry core around the real KISS-ICP (PRBonn ``kiss-icp`` 1.3): numpy in, poses out, no Zenoh.

One :class:`LidarOdometry` follows one sensor. ``register(points, point_time_s, stamp_ns, seq)``
returns an :class:`OdometryResult` (``T_world_lidar`` at the scan time ``stamp_ns`` — the sweep
start — and the deskewed points in the LiDAR frame at that same time) or a :class:`Skip` naming why
the scan was not used. The world frame is the LiDAR frame of the first accepted scan.

The steps are KISS-ICP's own (``KissICP.register_frame``: deskew → voxelize → adaptive threshold →
point-to-point ICP against the local voxel map → map update), driven from here so that

- the motion prior is a velocity (twist per second), so scans at any rate or after a short gap get
  the right initial guess and the right sweep motion for deskewing;
- KISS-ICP's deskewer normalises each scan's times with min/max (the point at the last time keeps
  its coordinates) and aborts the process when all times are equal: equal times mean "no deskew";
  its arithmetic runs here compiled (:func:`~services.lidar_odometry.kernels.deskew_to_end`, the same
  values within 1e-13 m), a fifth of its CPU time: its own call went through TBB and copies;
- the range filter happens here first (``min_range_m`` … ``max_range_m``) so that every output point
  keeps its intensity;
- a NaN pose, a jump beyond the plausible speed, or a gap longer than ``gap_reset_s`` resets the
  local map (logged reason in ``status``); the new map starts at the last good pose (extrapolated),
  so the published trajectory stays continuous and never holds NaN.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP

from services.lidar_odometry.degeneracy import DegeneracyReport, assess_degeneracy
from services.lidar_odometry.gyro import GyroBuffer, YawFusion, so3_exp, so3_log
from services.lidar_odometry.kernels import deskew_to_end, in_range, transform_f32

# --- SE(3) exponential and logarithm (twist = (v, w): v metres, w radians) ----------------------


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Twist ``xi = (v, w)`` (6,) → 4×4 rigid transform (Rodrigues with the left Jacobian V)."""
    v, w = np.asarray(xi[:3], float), np.asarray(xi[3:], float)
    th = float(np.linalg.norm(w))
    W = _hat(w)
    if th < 1e-9:
        R = np.eye(3) + W
        V = np.eye(3) + 0.5 * W
    else:
        a, b, c = np.sin(th) / th, (1 - np.cos(th)) / th**2, (th - np.sin(th)) / th**3
        R = np.eye(3) + a * W + b * W @ W
        V = np.eye(3) + b * W + c * W @ W
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, V @ v
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """4×4 rigid transform → twist ``(v, w)`` (6,), inverse of :func:`se3_exp`."""
    R, t = T[:3, :3], T[:3, 3]
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = float(np.arccos(c))
    if th < 1e-9:
        w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
        V_inv = np.eye(3) - 0.5 * _hat(w)
    else:
        if np.pi - th < 1e-6:  # half turn: axis from the symmetric part
            A = (R + np.eye(3)) / 2.0
            axis = A[:, int(np.argmax(np.diag(A)))]
            w = th * axis / np.linalg.norm(axis)
        else:
            w = th / (2.0 * np.sin(th)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        W = _hat(w)
        V_inv = np.eye(3) - 0.5 * W + (1.0 / th**2) * (1 - (th * np.sin(th)) / (2 * (1 - np.cos(th)))) * W @ W
    return np.concatenate([V_inv @ t, w])


def ground_plane_leveling(points: np.ndarray, r_min_m: float = 2.0, r_max_m: float = 20.0) -> np.ndarray:
    """T_world_lidar (rotation only) whose z is the up normal of the ground plane in ``points``
    (N, 3) LiDAR frame, metres: RANSAC (Open3D, 0.1 m) on the points 2–20 m away horizontally and
    below the sensor, refined by least squares on its inliers; no yaw. Identity when there is no
    plane (too few points, or a normal more than 30° from the LiDAR's z)."""
    import open3d as o3d

    r2 = points[:, 0] ** 2 + points[:, 1] ** 2
    sel = points[(r2 > r_min_m**2) & (r2 < r_max_m**2) & (points[:, 2] < 0)]
    if len(sel) < 100:
        return np.eye(4)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(sel, float)))
    _, inliers = pc.segment_plane(0.1, 3, 500)
    P = sel[np.asarray(inliers)]
    if len(P) < 50:
        return np.eye(4)
    n = np.linalg.svd(P - P.mean(0), full_matrices=False)[2][2]
    n = n if n[2] > 0 else -n
    if n[2] < np.cos(np.radians(30.0)):
        return np.eye(4)
    return level_rotation(n)


def level_rotation(up: np.ndarray) -> np.ndarray:
    """4×4 rotation-only T whose application takes ``up`` (unit, any frame) to z: the smallest one."""
    n = np.asarray(up, float) / np.linalg.norm(up)
    axis = np.cross(n, [0.0, 0.0, 1.0])
    s, c = float(np.linalg.norm(axis)), float(n[2])
    T = np.eye(4)
    if s > 1e-12:
        T[:3, :3] = se3_exp(np.r_[0.0, 0.0, 0.0, axis / s * np.arctan2(s, c)])[:3, :3]
    return T


def tilt_correction(R_world_x: np.ndarray, up_x: np.ndarray, gain: float) -> np.ndarray:
    """3×3 world rotation that turns the world's view of ``up_x`` (a frame x's up, from an IMU)
    ``gain`` (0–1) of the way to z: applied on the left of a pose it removes that share of its
    roll/pitch error, and never changes its yaw."""
    u = R_world_x @ (np.asarray(up_x, float) / np.linalg.norm(up_x))
    axis = np.cross(u, [0.0, 0.0, 1.0])
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3)
    return se3_exp(np.r_[0.0, 0.0, 0.0, axis / s * gain * np.arctan2(s, float(u[2]))])[:3, :3]


def tilt_deg(R_world_x: np.ndarray, up_x: np.ndarray) -> float:
    """Angle (deg) between the world's z and ``up_x`` seen from the world."""
    u = R_world_x @ (np.asarray(up_x, float) / np.linalg.norm(up_x))
    return float(np.degrees(np.arccos(np.clip(u[2], -1.0, 1.0))))


# --- configuration and results ---------------------------------------------------------------


@dataclass
class OdometryConfig:
    """Odometry settings for an XT-32 on a UGV, starting from KISS-ICP's defaults.

    Chosen with ``tta bench odometry`` on three data sets: the park scenario (``tta sim --scenario
    park --seconds 20 --seed 7``, drift target ≤ 1 %), ``--enclosed 60`` (full 64 k-point sweeps,
    rate target ≥ 20 Hz) and ``--ouster`` (real OS1-128 frames against their poses, target ≤ 5 cm).
    The figures behind each choice are in docs/benchmarks.md §5:

    - ``voxel_size_m`` 0.5: agricultural scenes are near-field, so 0.5 m lowers the park drift of
      KISS-ICP's max-range/100 rule (1 m). A coarser voxel or registration source is not a speed-up
      worth having: the drift grows on the park and the enclosed sweeps.
    - ``convergence_criterion`` 1e-3 (KISS-ICP: 1e-4): with 1e-4 the ICP ran into the iteration cap on
      nearly every 64 k sweep; with 1e-3 (a step below 1 mm / 1 mrad) it stops after a few iterations
      at the same accuracy. 2e-3 is faster still but drifts more on the park.
    - ``max_num_iterations`` 10 (KISS-ICP 500): 5, 10 and 100 gave the same park drift; with the
      criterion above the cap is rarely reached.
    - ``max_points_per_voxel`` 5 (KISS-ICP: 20): the drift falls with fewer map points per voxel on
      the dense sweeps and the Ouster pairs, while the park drift has its minimum near 5; fewer
      candidates per neighbour search, too.
    - ``max_num_threads`` 0 (= all cores for KISS-ICP's TBB loops): a higher scan rate than 1 thread
      at the same CPU time per scan; a busy machine narrows that (under load 1, 2 and all threads
      gave the same CPU and wall time per alignment: no TBB spinning to be seen).

    ``voxel_size_m=None`` = max range / 100.
    ``max_speed_m_s`` / ``max_rate_rad_s`` bound a plausible motion (a jump beyond them resets);
    ``gap_reset_s``: a time gap longer than this resets (the velocity prior means nothing then);
    ``shed_gap_max_s``: a gap the caller made itself (``register(..., shed_gap=True)``: scans shed by a
    lag budget while the sensor kept running) is bridged by the velocity prior up to this long instead:
    resetting there held the pose while the robot drove on, and the new start's bootstrap scans, slower
    than the others, made the next backlog;
    ``degenerate_condition``: the Hessian condition number above which a registration is degenerate.
    ``bootstrap_scans``: the first N scans after a start or reset are registered point-to-plane
    (Open3D, robust Huber kernel) against a map of the scans before them, voxelised at
    ``bootstrap_voxel_m``; KISS-ICP takes over once its map holds them (0: KISS-ICP from the start).
    ``gravity``: ``"imu"`` puts the world's z along the up an IMU measured at the first scan
    (``register(up_lidar=...)``); ``"ground_plane"`` along the normal of the first scan's ground
    plane (RANSAC, 2–20 m around the sensor, below it); ``"auto"`` the IMU's when there is one, else
    the ground plane's; ``"none"``: the world is the first scan's LiDAR frame.
    ``imu_gain``: with an IMU, the share of the pose's roll/pitch error against the IMU's removed
    at each scan (the world rotated about the LiDAR; 0: the IMU only levels the first scan).
    ``gyro``: with an IMU's rates between scans (``register(gyro_R_lidar=...)``), ``"fuse"`` takes
    the rotation of the initial guess from the gyro and the yaw increment (about the world's up)
    from :class:`~services.lidar_odometry.gyro.YawFusion`: the gyro's, its bias removed, plus
    ``gyro_gain`` of the difference to the registered one, the bias learnt online from those
    differences (prior ``gyro_bias_sigma_deg_s``, random walk ``gyro_bias_walk_deg_s_sqrt_s``, the
    registration's yaw error per scan ``gyro_icp_sigma_deg``); ``gyro_axes`` ``"all"`` (default)
    replaces the whole rotation increment with the gyro's, ``"yaw"`` only its yaw (chosen on park
    seeds 7 and 11: the same mean drift, a lower rotation drift; docs/benchmarks.md §5.2); ``"guess"`` only the initial guess; ``"off"``
    ignores it. Without gyro rates the odometry is KISS-ICP's alone.
    """

    max_range_m: float = 100.0
    min_range_m: float = 0.5
    voxel_size_m: float | None = 0.5
    deskew: bool = True
    min_points: int = 200
    max_points_per_voxel: int = 5
    max_speed_m_s: float = 10.0
    max_rate_rad_s: float = 4.0
    gap_reset_s: float = 1.0
    shed_gap_max_s: float = 5.0
    degenerate_condition: float = 100.0
    max_num_threads: int = 0
    max_num_iterations: int = 10
    convergence_criterion: float = 1e-3
    initial_threshold_m: float = 2.0
    min_motion_th_m: float = 0.1
    fixed_threshold_m: float | None = None
    bootstrap_scans: int = 10
    bootstrap_voxel_m: float = 0.25
    gravity: str = "auto"
    imu_gain: float = 0.1
    gyro: str = "fuse"
    gyro_gain: float = 0.0
    gyro_axes: str = "all"
    gyro_bias_sigma_deg_s: float = 0.05
    gyro_bias_walk_deg_s_sqrt_s: float = 0.002
    gyro_icp_sigma_deg: float = 0.3

    def yaw_fusion(self) -> YawFusion:
        return YawFusion(gain=float(self.gyro_gain), bias_sigma_rad_s=np.radians(self.gyro_bias_sigma_deg_s),
                         bias_walk_rad_s_sqrt_s=np.radians(self.gyro_bias_walk_deg_s_sqrt_s),
                         icp_sigma_rad=np.radians(self.gyro_icp_sigma_deg))

    @property
    def voxel_m(self) -> float:
        return float(self.voxel_size_m) if self.voxel_size_m else self.max_range_m / 100.0

    def kiss_config(self) -> KISSConfig:
        cfg = KISSConfig()
        cfg.data.max_range = float(self.max_range_m)
        cfg.data.min_range = float(self.min_range_m)
        cfg.data.deskew = bool(self.deskew)
        cfg.mapping.voxel_size = self.voxel_m
        cfg.mapping.max_points_per_voxel = int(self.max_points_per_voxel)
        cfg.registration.max_num_threads = int(self.max_num_threads)
        cfg.registration.max_num_iterations = int(self.max_num_iterations)
        cfg.registration.convergence_criterion = float(self.convergence_criterion)
        cfg.adaptive_threshold.initial_threshold = float(self.initial_threshold_m)
        cfg.adaptive_threshold.min_motion_th = float(self.min_motion_th_m)
        cfg.adaptive_threshold.fixed_threshold = self.fixed_threshold_m
        return cfg


@dataclass
class OdometryResult:
    """One registered scan. ``T_world_lidar`` and ``points`` (float32 (M, 3), LiDAR frame) are at
    ``stamp_ns``; ``keep`` indexes the input points that survived the range filter (for intensity)."""

    T_world_lidar: np.ndarray
    points: np.ndarray
    keep: np.ndarray
    stamp_ns: int
    seq: int
    degeneracy: DegeneracyReport
    status: str = "ok"
    reset_reason: str | None = None


@dataclass
class Skip:
    """A scan not used: ``reason`` is one of ``duplicate``, ``out_of_order``, ``too_few_points``,
    ``bad_input``."""

    reason: str
    detail: str = ""


@dataclass
class OdometryCounters:
    registered: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    resets: dict[str, int] = field(default_factory=dict)
    degenerate: int = 0


# --- the odometry ----------------------------------------------------------------------------


class LidarOdometry:
    """KISS-ICP odometry for one sensor (see module docstring)."""

    def __init__(self, config: OdometryConfig | None = None):
        self.config = config or OdometryConfig()
        self.counters = OdometryCounters()
        self._last_seq = -1
        self._last_stamp_ns = -1
        self._reset_state(np.eye(4))
        self._world_set = False  # the world's z: set from the first scan (resets keep the world)
        self.yaw = self.config.yaw_fusion()  # the gyro's bias survives resets (it is the gyro's)
        self.gyro_used = 0
        self._gyro: GyroBuffer | None = None
        self._end_ns_next = 0

    # state ------------------------------------------------------------------------------------
    def _reset_state(self, T_world_origin: np.ndarray) -> None:
        c = self.config
        self.kiss = KissICP(c.kiss_config())
        self.T_world_origin = np.array(T_world_origin, float)  # world <- this KISS instance's origin
        self._T_end: np.ndarray | None = None  # KISS pose (origin frame) at the end time of the last scan
        self._t_end_s: float | None = None  # stamp (sweep start) of that scan, seconds
        self.twist = np.zeros(6)  # velocity (v m/s, w rad/s) in the LiDAR frame
        self._boot_left = int(c.bootstrap_scans)
        self._boot_map = None  # Open3D point cloud (origin frame) of the bootstrap scans
        self._first = None  # the first scan since the (re)start, until the second gives a velocity
        self._end_ns: int | None = None  # the last pose's time (its sweep end), ns
        self._yaw_prev: dict | None = None  # the fusion's record of the last scan (YawFusion)

    def start_at(self, T_world_lidar: np.ndarray) -> None:
        """Continue an existing world (a restart): the next scan's pose is ``T_world_lidar`` and
        the world is not levelled again (it already is)."""
        self._world_set = True
        self._reset_state(np.asarray(T_world_lidar, float))

    @property
    def pose(self) -> np.ndarray:
        """The last T_world_lidar at the last scan's end time (identity before any scan)."""
        return self.T_world_origin @ (self._T_end if self._T_end is not None else np.eye(4))

    def _count_skip(self, reason: str, detail: str = "") -> Skip:
        self.counters.skipped[reason] = self.counters.skipped.get(reason, 0) + 1
        return Skip(reason, detail)

    def _reset(self, reason: str, T_world_at_end: np.ndarray) -> None:
        self.counters.resets[reason] = self.counters.resets.get(reason, 0) + 1
        self._reset_state(T_world_at_end)

    # one scan ---------------------------------------------------------------------------------
    def register(self, points: np.ndarray, point_time_s: np.ndarray, stamp_ns: int, seq: int,
                 up_lidar: np.ndarray | None = None, gyro: GyroBuffer | None = None, *,
                 checked: bool = False, shed_gap: bool = False) -> OdometryResult | Skip:
        """Register one sweep: ``points`` (N, 3) metres in the LiDAR frame, ``point_time_s`` (N,)
        seconds after ``stamp_ns`` (sweep start), ``seq`` the scan's sequence number; ``up_lidar``
        (unit (3,), LiDAR frame) the up direction an IMU measured then, or None; ``gyro`` a
        :class:`~services.lidar_odometry.gyro.GyroBuffer` of the gyro's rates in the LiDAR frame
        (those up to this scan's stamp at least), or None.

        ``checked``: the arrays come from a decoded :class:`common.frames.LidarScan`, whose shapes and
        finiteness were validated at decode, so they are not checked again (the node passes True; raw
        arrays from elsewhere are checked and skipped as ``bad_input``). ``shed_gap``: scans before this
        one were shed on purpose (the sensor did not stop): a gap up to ``shed_gap_max_s`` does not reset."""
        c = self.config
        pts = np.asarray(points, np.float64)
        times = np.asarray(point_time_s, np.float64).ravel()
        if not checked:
            if pts.ndim != 2 or pts.shape[1] != 3 or times.shape[0] != pts.shape[0]:
                return self._count_skip("bad_input", f"points {pts.shape} times {times.shape}")
            if not (np.isfinite(pts).all() and np.isfinite(times).all()):
                return self._count_skip("bad_input", "non-finite points or times")
        if self._last_seq >= 0 and (seq == self._last_seq or stamp_ns == self._last_stamp_ns):
            return self._count_skip("duplicate", f"seq={seq} stamp_ns={stamp_ns}")
        if self._last_seq >= 0 and (seq < self._last_seq or stamp_ns < self._last_stamp_ns):
            return self._count_skip("out_of_order", f"seq={seq} after {self._last_seq}")
        keep = in_range(pts, c.min_range_m, c.max_range_m)  # one compiled pass, no (N,) temporaries
        if keep.size < c.min_points:
            return self._count_skip("too_few_points", f"{keep.size} in range < {c.min_points}")
        if keep.size < len(pts):  # a full in-range scan (the usual case) is not copied again
            pts, times = pts[keep], times[keep]
        self._last_seq, self._last_stamp_ns = seq, stamp_ns

        t0_s = stamp_ns * 1e-9
        t_min, t_max = float(times.min()), float(times.max())
        sweep_s = t_max - t_min
        # scan-to-scan time from the stamps (sweep starts): robust to sweeps of different spans
        t_end_s = t0_s

        reset_reason = None
        gap_s = t_end_s - self._t_end_s if self._t_end_s is not None else 0.0
        if gap_s > c.gap_reset_s and not (shed_gap and gap_s <= c.shed_gap_max_s):
            reset_reason = "gap"
            self._reset("gap", self.pose)  # no extrapolation over a long gap: velocity unknown

        first_of_world = not self._world_set
        if not self._world_set:
            self._world_set = True
            if up_lidar is not None and c.gravity in ("auto", "imu"):
                self.T_world_origin = level_rotation(up_lidar)
            elif c.gravity in ("auto", "ground_plane"):
                self.T_world_origin = ground_plane_leveling(pts)
        self._t_first_pending = self._T_end is None and c.deskew and sweep_s > 1e-6
        self._gyro = gyro if gyro is not None and c.gyro != "off" and len(gyro) else None
        self._end_ns_next = int(stamp_ns) + int(round(t_max * 1e9))
        result = self._register_kiss(pts, times, sweep_s, t_end_s, t_max)
        if result is None:  # NaN or jump: restart at the predicted pose with this scan
            reason = self._failure
            T_pred = self.T_world_origin @ self._prediction(t_end_s)
            self._reset(reason, T_pred)
            reset_reason = reason
            result = self._register_kiss(pts, times, sweep_s, t_end_s, t_max)
            if result is None:  # cannot happen for a first scan (no map: pose = guess), but never NaN
                return self._count_skip("bad_input", "registration failed after reset")
        if self._first is not None:  # the second scan: the velocity is known now, redo the start with it
            result = self._redo_start(pts, times, sweep_s, t_end_s, result)
        elif self._t_first_pending:
            self._first = (pts, times, sweep_s, t_max)
        T_end_origin, deskewed_end, sparse = result

        # re-express at the sweep start (stamp_ns): T_start = T_end · exp(−ξ·t_max); p_start = exp(ξ·t_max)·p_end
        T_back = se3_exp(self.twist * t_max) if t_max > 0 else np.eye(4)
        T_world_start = self.T_world_origin @ T_end_origin @ np.linalg.inv(T_back)
        if up_lidar is not None and c.imu_gain > 0 and not first_of_world:
            # the IMU's roll/pitch pull the world back under gravity: a small rotation of the world
            # about the LiDAR's position (the trajectory stays continuous, yaw is untouched)
            C = np.eye(4)
            C[:3, :3] = tilt_correction(T_world_start[:3, :3], up_lidar, c.imu_gain)
            C[:3, 3] = T_world_start[:3, 3] - C[:3, :3] @ T_world_start[:3, 3]
            self.T_world_origin = C @ self.T_world_origin
            T_world_start = C @ T_world_start
        # compiled, not ``@`` (a (N, 3)·(3, 3) matmul goes to multi-threaded OpenBLAS, whose worker then
        # spins for ~0.1 s after the call) nor einsum (~10× the time), float32 written directly
        pts_start = transform_f32(deskewed_end, T_back)
        deg = assess_degeneracy(sparse, c.degenerate_condition)
        self.counters.registered += 1
        self.counters.degenerate += int(deg.degenerate)
        status = "ok" if reset_reason is None else f"reset:{reset_reason}"
        return OdometryResult(T_world_lidar=T_world_start, points=pts_start, keep=keep,
                              stamp_ns=int(stamp_ns), seq=int(seq), degeneracy=deg, status=status,
                              reset_reason=reset_reason)

    # start in motion ----------------------------------------------------------------------------
    # KISS-ICP's point-to-point ICP against a map of one or a few sweeps is biased toward zero motion
    # (the rings a LiDAR draws on the ground look alike from each pose), so a robot that starts
    # moving loses ~0.1 m per scan until the map holds several sweeps. Point-to-plane ICP does not
    # slide along the ground: the first scans are registered that way, and go into KISS-ICP's map.
    def _bootstrap_add(self, points: np.ndarray, T_origin_lidar: np.ndarray) -> None:
        import open3d as o3d

        pw = np.einsum("ij,nj->ni", T_origin_lidar[:3, :3], np.asarray(points, float)) + T_origin_lidar[:3, 3]
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pw))
        if self._boot_map is not None:
            pc += self._boot_map
        v = self.config.bootstrap_voxel_m
        pc = pc.voxel_down_sample(v)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * v, max_nn=30))
        self._boot_map = pc

    def _bootstrap_register(self, points: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """T_origin_lidar of ``points`` (LiDAR frame, deskewed) against the bootstrap map."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        v = self.config.bootstrap_voxel_m
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float))).voxel_down_sample(v)
        res = reg.registration_icp(src, self._boot_map, 4 * v, guess,
                                   reg.TransformationEstimationPointToPlane(reg.HuberLoss(0.4 * v)),
                                   reg.ICPConvergenceCriteria(max_iteration=50))
        return np.asarray(res.transformation, float)

    def _redo_start(self, pts1: np.ndarray, times1: np.ndarray, sweep1_s: float, t_end1_s: float, result):
        """The first scan of a start (or reset) had no velocity to deskew it with, and its points at
        their own firing times anchor the map. With the velocity from the second scan, deskew the
        first to its sweep end, rebuild the maps from it and register the second again (twice, the
        velocity refined in between). The world stays the first scan's sweep start (its published
        pose): the new map origin is its sweep end, ``exp(ξ·t_max)`` from there."""
        pts0, times0, sweep0_s, t_max0 = self._first
        self._first = None
        self._yaw_prev = None  # the second scan's pose is redone: the yaw fusion starts after it
        c = self.config
        dt = max(t_end1_s - self._t_prev_end_s, 1e-3)
        xi = self.twist.copy()
        boot = self._boot_map is not None or self._boot_left > 0
        for _ in range(2):
            kiss = KissICP(c.kiss_config())
            frame0 = deskew_to_end(pts0, times0, xi * sweep0_s)
            _, down0 = kiss.voxelize(frame0)
            kiss.local_map.update(down0, np.eye(4))
            frame1 = deskew_to_end(pts1, times1, xi * sweep1_s)
            source1, down1 = kiss.voxelize(frame1)
            guess = se3_exp(xi * dt)
            if boot:
                self._boot_map = None
                self._bootstrap_add(down0, np.eye(4))
                pose1 = self._bootstrap_register(down1, guess)
            else:
                sigma = self.kiss.adaptive_threshold.get_threshold()
                pose1 = np.asarray(kiss.registration.align_points_to_map(
                    points=source1, voxel_map=kiss.local_map, initial_guess=guess,
                    max_correspondance_distance=3 * sigma, kernel=sigma), float)
            xi_new = se3_log(pose1) / dt
            if not (np.isfinite(pose1).all() and np.isfinite(xi_new).all()):
                return result  # keep the first registration
            xi = xi_new
        kiss.local_map.update(down1, pose1)
        if boot:
            self._bootstrap_add(down1, pose1)
        kiss.adaptive_threshold = self.kiss.adaptive_threshold
        kiss.last_pose = pose1
        self.kiss, self._T_end, self.twist = kiss, pose1, xi
        self.T_world_origin = self.T_world_origin @ se3_exp(xi * t_max0)
        return pose1, frame1, down1

    def _prediction(self, t_end_s: float) -> np.ndarray:
        """Constant-velocity prediction of the KISS pose at ``t_end_s``."""
        if self._T_end is None:
            return np.eye(4)
        return self._T_end @ se3_exp(self.twist * (t_end_s - self._t_end_s))

    # the gyro ------------------------------------------------------------------------------------
    # KISS-ICP's poses are at the sweep ends (the deskewed frame). When scan k arrives the gyro's
    # samples reach its stamp (its sweep's own come with or after it): the guess's rotation over the
    # sweep holds the last rate, and the yaw is fused one scan late (YawFusion), over the ends of
    # scans k−2 … k−1, which the samples cover.
    def _up_last(self) -> np.ndarray:
        """The world's up in the LiDAR frame of the last pose (sweep end)."""
        a = self.T_world_origin[:3, :3].T @ [0.0, 0.0, 1.0]  # the world's up in the origin frame
        return self._T_end[:3, :3].T @ a

    def _gyro_guess(self, guess: np.ndarray, end_ns: int, dt: float) -> np.ndarray:
        """The constant-velocity guess with its rotation from the gyro (bias removed), if it has one."""
        R = self._gyro.rotation(self._end_ns, end_ns, max_extrap_s=0.25)
        if R is None:
            return guess
        out = guess.copy()
        out[:3, :3] = self._T_end[:3, :3] @ so3_exp(-self._up_last() * self.yaw.bias_rad_s * dt) @ R
        return out

    def _gyro_fuse(self, new_pose: np.ndarray, end_ns: int, dt: float) -> np.ndarray:
        """``new_pose`` (scan k) turned, at its position, by the fusion's correction from scan k−1
        (about the world's up; ``gyro_axes = "all"``: the whole rotation increment); the
        book-keeping for scan k+1."""
        u = self._up_last()
        R_last = self._T_end[:3, :3]
        dR_icp = R_last.T @ new_pose[:3, :3]
        dyaw_icp = float(so3_log(dR_icp) @ u)
        prev, corr = self._yaw_prev, None
        if prev is not None:
            R = self._gyro.rotation(prev["from_ns"], self._end_ns)
            if R is not None:
                d = self.yaw.correction(float(so3_log(R) @ prev["u"]), prev["icp"], prev["dt"])
                self.gyro_used += 1
                if self.config.gyro_axes == "all":  # R_k = R_{k-1}·ΔR_{k-1}ᵀ·G·ΔR_k: the gyro's increment at k−1
                    G = so3_exp(-prev["u"] * self.yaw.bias_rad_s * prev["dt"]) @ R
                    corr = so3_exp((1.0 - self.yaw.gain) * (R_last @ so3_log(prev["dR"].T @ G)))
                elif d != 0.0:
                    corr = so3_exp(R_last @ u * d)
        self._yaw_prev = {"from_ns": self._end_ns, "icp": dyaw_icp, "dt": dt, "u": u, "dR": dR_icp}
        if corr is None:
            return new_pose
        out = new_pose.copy()
        out[:3, :3] = corr @ new_pose[:3, :3]
        return out

    def _register_kiss(self, pts: np.ndarray, times: np.ndarray, sweep_s: float, t_end_s: float, t_max: float = 0.0):
        """KISS-ICP's register_frame with a velocity prior; None (and ``self._failure``) on NaN/jump."""
        c, k = self.config, self.kiss
        if c.deskew and sweep_s > 1e-6:  # KISS-ICP's deskewer, compiled (kernels.deskew_to_end)
            frame = deskew_to_end(pts, times, self.twist * sweep_s)
        else:  # KISS-ICP aborts on equal times; no spread means nothing to deskew
            frame = pts
        source, frame_downsample = k.voxelize(frame)
        sigma = k.adaptive_threshold.get_threshold()
        guess = self._prediction(t_end_s)
        gyro = self._gyro is not None and self._T_end is not None and self._end_ns is not None
        if gyro:
            guess = self._gyro_guess(guess, self._end_ns_next, t_end_s - self._t_end_s)
        if self._boot_left > 0 and self._boot_map is not None:
            new_pose = self._bootstrap_register(frame_downsample, guess)
        else:
            new_pose = k.registration.align_points_to_map(points=source, voxel_map=k.local_map, initial_guess=guess,
                                                          max_correspondance_distance=3 * sigma, kernel=sigma)
        new_pose = np.asarray(new_pose, float)
        if not np.isfinite(new_pose).all():
            self._failure = "nan_pose"
            return None
        if self._T_end is not None:
            dt = max(t_end_s - self._t_end_s, 1e-3)
            delta = np.linalg.inv(self._T_end) @ new_pose
            xi = se3_log(delta) / dt
            if not np.isfinite(xi).all():
                self._failure = "nan_pose"
                return None
            if np.linalg.norm(xi[:3]) > c.max_speed_m_s or np.linalg.norm(xi[3:]) > c.max_rate_rad_s:
                self._failure = "jump"
                return None
            if gyro and c.gyro == "fuse":
                new_pose = self._gyro_fuse(new_pose, self._end_ns_next, t_end_s - self._t_end_s)
                xi = se3_log(np.linalg.inv(self._T_end) @ new_pose) / dt
            self.twist = xi
        k.adaptive_threshold.update_model_deviation(np.linalg.inv(guess) @ new_pose)
        k.local_map.update(frame_downsample, new_pose)
        if self._boot_left > 0:
            self._boot_left -= 1
            self._bootstrap_add(frame_downsample, new_pose)
        k.last_delta = np.linalg.inv(k.last_pose) @ new_pose
        k.last_pose = new_pose
        self._t_prev_end_s = self._t_end_s
        self._T_end, self._t_end_s = new_pose, t_end_s
        self._end_ns = self._end_ns_next
        return new_pose, np.asarray(frame), frame_downsample
