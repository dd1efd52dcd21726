"""``tta run lidar_odometry``: ``lidar/scan`` (FIFO, lossless within the lag budget ``max_lag_ms``) → ``odom/pose`` (Pose)
and ``odom/scan`` (DeskewedScan, ``scan_seq`` = the scan's seq), KISS-ICP underneath.

Options (``--opt key=value``): services/lidar_odometry/options.py (``tta run lidar_odometry --help``);
all but ``depth`` (FIFO) and the restart options are fields of :class:`OdometryConfig`.

Restarts keep the frame: with ``state_dir`` the last pose, its stamp and velocity are kept after
every scan; at its first scan the odometry takes that pose (or, without one, the map keeper's latest pose from
its ``map`` query), asks the keeper for its map within ``relocalise_radius_m`` of it and registers
its first scan there (:mod:`services.lidar_odometry.relocalise`), so a restarted odometry continues
in the world of the kept map instead of a new one at identity (logged ``odometry_resumed``).
Skipped scans (duplicate, out of order, too few points) are counted in the status ``extra`` and
logged once each; resets (gap, jump, NaN pose) are logged with their reason and published with
``Pose.status = "reset:<reason>"``.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import zenoh

from common.codec import FrameError, decode
from common.config import TtaConfig
from common.frames import (
    DeskewedScan,
    ExternalOdometry,
    Extrinsics,
    Frame,
    ImuSample,
    LidarScan,
    MapUpdate,
    Pose,
)
from common.geometry import inv_T
from common.options import settings_from
from common.service import Input, Output, Service
from services.lidar_odometry.external import PoseBuffer, UpBuffer, deskew_first_order, imu_up
from services.lidar_odometry.gyro import GyroBuffer
from services.lidar_odometry.kernels import warm_up
from services.lidar_odometry.odometry import LidarOdometry, OdometryConfig, Skip, se3_log
from services.lidar_odometry.options import Options
from services.lidar_odometry.relocalise import (
    OdometryState,
    load_state,
    relocalise,
    save_state,
    voxel_centres,
)


class LidarOdometryService(Service):
    name = "lidar_odometry"
    options_model = Options

    def __init__(self, cfg: TtaConfig, options: dict | None = None):
        super().__init__(cfg, options)
        o = self.options
        self.inputs = {"extrinsics": Input("extrinsics", Extrinsics, mode="latest")}
        self.imu = UpBuffer() if o.imu else None  # ext/imu: its own subscriber (setup), every sample kept
        self.gyro = GyroBuffer() if o.imu and o.gyro != "off" else None  # its rates, in the LiDAR frame
        self._gyro_logged = False
        #: inputs taken in the transport's thread (setup): frames handled / refused per input
        self.side_received: dict[str, int] = {"imu": 0, "external": 0}
        self.side_rejected: dict[str, int] = {"imu": 0, "external": 0}
        self.inputs["scan"] = Input("lidar_scan", LidarScan, mode="fifo", depth=o.depth)
        if o.source == "external":  # its own subscriber (setup), every sample kept: poses are interpolated
            self.external = PoseBuffer()
            self._external_schema = ExternalOdometry if o.external_input == "ext_odometry" else Pose
        self._subs: list = []  # the transport-thread subscribers of _side_input
        # the IMU frame's rotation in base_link (from calib/extrinsics when it names it)
        self.imu_frame, self.R_base_imu = "", np.eye(3)
        self.extrinsics_from = "robot_profile"
        self._extr: Extrinsics | None = None
        self.external_skipped = 0
        self._shed_seen = 0  # the scan input's shed counter at the last registered scan
        self.outputs = {"pose": Output("odom_pose", block=True), "scan": Output("odom_scan", block=True)}
        self.odo_config = settings_from(self.options, OdometryConfig)
        self.odometry = LidarOdometry(self.odo_config)
        self.seq = 0
        self.T_base_lidar = cfg.robot_profile.T_base_lidar()  # REP-105 base_link from the profile (or /tf_static)
        self.T_lidar_base = inv_T(self.T_base_lidar)

        self._resume: tuple[OdometryState, object] | None = None  # (last pose, map points or None) until scan 1
        self.resumed: dict[str, Any] = {}
        self._resume_checked = False
        self.state_errors = 0

    # restarts keep the frame ------------------------------------------------------------------------
    def _prepare_resume(self) -> None:
        """At the first scan (not in setup: the liveliness token must not wait for the keeper's reply)."""
        self._resume_checked = True
        o = self.options
        prior = load_state(o.state_dir) if o.state_dir else None
        source = "state" if prior is not None else None
        if o.source == "external":  # the external source's world survives a restart by itself
            return
        if not (o.relocalise and o.relocalise_wait_s > 0):
            self._resume = (prior, None) if prior is not None else None
            return
        if prior is None:  # the keeper's latest pose: a tiny box answers with it and (almost) no voxels
            up = self._map_query("bbox=0,0,0,0,0,0")
            if up is not None and up.T_world_lidar is not None:
                prior, source = OdometryState(np.asarray(up.T_world_lidar), up.stamp_ns, np.zeros(6)), "keeper"
        if prior is None:
            return
        c, r = prior.T_world_lidar[:3, 3], o.relocalise_radius_m
        lo, hi = c - [r, r, 10.0], c + [r, r, 10.0]
        up = self._map_query("bbox=" + ",".join(f"{v:.3f}" for v in (*lo, *hi)))
        pts = voxel_centres(up.ijk, up.voxel_size_m) if up is not None and len(up.ijk) else None
        self._resume = (prior, pts)
        self.log.info("odometry_resume_pending service=%s source=%s map_voxels=%d", self.name, source,
                      0 if pts is None else len(pts))

    def _map_query(self, params: str) -> MapUpdate | None:
        raw = self.query("map", params, timeout_s=self.options.relocalise_wait_s)
        if raw is None:
            return None
        try:
            return decode(raw, MapUpdate, robot=self.cfg.robot)
        except FrameError as e:
            self.log.warning("map_reply_rejected service=%s field=%s reason=%s", self.name, e.field, e.reason)
            return None

    def _resume_at(self, frame: LidarScan) -> None:
        """Put the world of the last run under the first scan: its pose from the kept map."""
        prior, pts = self._resume
        self._resume = None
        guess = prior.predict(frame.stamp_ns)
        T, how, fit = guess, "predicted", float("nan")
        if pts is not None:
            c = self.odo_config
            p = np.asarray(frame.points, np.float64)
            r2 = np.einsum("ij,ij->i", p, p)
            rel = relocalise(p[(r2 > c.min_range_m**2) & (r2 < c.max_range_m**2)], pts, guess)
            fit = rel.fitness
            if rel.ok:
                T, how = rel.T_world_lidar, "relocalised"
            else:
                self.log.warning("relocalise_failed service=%s fitness=%.2f rmse_m=%.2f (continuing at the last pose)",
                                 self.name, rel.fitness, rel.rmse_m)
        self.odometry.start_at(T)
        moved = float(np.linalg.norm(T[:3, 3] - prior.T_world_lidar[:3, 3]))
        self.resumed = {"how": how, "fitness": round(fit, 3), "moved_m": round(moved, 3)}
        self.log.info("odometry_resumed service=%s how=%s fitness=%.2f xyz=%.2f,%.2f,%.2f moved_m=%.2f", self.name, how,
                      fit, *T[:3, 3], moved)

    # other inputs ---------------------------------------------------------------------------------
    def _extrinsics(self, frame: Extrinsics) -> None:
        """/tf_static through the ROS 2 bridge: T_base_lidar of ``lidar_frame``, the IMU's rotation."""
        names = frame.child_frames
        want = self.options.lidar_frame
        hits = [k for k, n in enumerate(names) if (n == want if want else "lidar" in n.lower())]
        if len(hits) == 1:
            T = np.asarray(frame.T_robot_child[hits[0]], float)
            if not np.allclose(T, self.T_base_lidar, atol=1e-9):
                self.T_base_lidar, self.T_lidar_base = T, inv_T(T)
                self.extrinsics_from = f"calib/extrinsics:{names[hits[0]]}"
                self.log.info("extrinsics_applied service=%s lidar_frame=%s xyz=%.3f,%.3f,%.3f", self.name,
                              names[hits[0]], *T[:3, 3])
        elif self.extrinsics_from == "robot_profile":
            self.log.warning("extrinsics_no_lidar service=%s lidar_frame=%r children=%s (keeping the robot profile's)",
                             self.name, want, ",".join(names))
            self.extrinsics_from = "robot_profile (no lidar frame in calib/extrinsics)"
        if self.imu_frame in names:
            self.R_base_imu = np.asarray(frame.T_robot_child[names.index(self.imu_frame)], float)[:3, :3]
        self._extr = frame

    def setup(self) -> None:
        self.warm_in_background(warm_up)  # the compiled per-point passes
        # in the transport's thread: a scan needs the samples of its own time, and through the worker's
        # round-robin queue the 100 Hz IMU fell behind the 10 Hz scans, and a scan queued beside the poses
        # published before it was handled first and skipped for no pose
        if self.imu is not None:
            self._side_input("imu", "ext_imu", ImuSample, self._imu)
        if self.options.source == "external":
            self._side_input("external", self.options.external_input, self._external_schema, self._external_pose)

    def _side_input(self, name: str, topic: str, schema, handle) -> None:
        """Subscribe ``topic`` with a callback that decodes each sample as ``schema`` and hands it to
        ``handle`` at once; a refused one is counted (``side_rejected[name]``) and logged, never raised."""
        def cb(sample) -> None:
            try:
                handle(decode(sample.payload.to_bytes(), schema, robot=self.cfg.robot))
                self.side_received[name] += 1
            except FrameError as e:
                n = self.side_rejected[name] = self.side_rejected[name] + 1
                if n == 1 or n % 1000 == 0:
                    self.log.warning("rejected service=%s input=%s schema=%s field=%s reason=%s total=%d", self.name,
                                     name, e.schema, e.field, e.reason, n)

        self._subs.append(self.session.declare_subscriber(self.keys.topic(topic),
                                                          zenoh.handlers.Callback(cb, indirect=False)))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []

    def _imu(self, frame: ImuSample) -> None:
        up = imu_up(frame.orientation_xyzw, frame.accel_m_s2)
        if up is None:
            raise FrameError(frame.schema_id, "orientation_xyzw", "neither an orientation nor ~1 g of acceleration")
        if frame.imu_frame != self.imu_frame:
            self.imu_frame = frame.imu_frame
            ex = self._extr
            if ex is not None and frame.imu_frame in ex.child_frames:
                self.R_base_imu = np.asarray(ex.T_robot_child[ex.child_frames.index(frame.imu_frame)], float)[:3, :3]
        self.imu.add(frame.stamp_ns, up)
        # rates into the LiDAR frame (a rotation of frames turns the rate vector); all three exactly 0 is
        # sensor_msgs/Imu's "no angular velocity" (its covariance −1: the bridge zeroes such a field)
        if self.gyro is not None and np.any(np.asarray(frame.gyro_rad_s) != 0.0):
            self.gyro.add(frame.stamp_ns, self.T_lidar_base[:3, :3] @ (self.R_base_imu @ np.asarray(frame.gyro_rad_s)))

    def _up_lidar(self, stamp_ns: int) -> np.ndarray | None:
        """The IMU's up at ``stamp_ns`` in the LiDAR frame (None: no IMU, or none near that time)."""
        up = self.imu.at(stamp_ns) if self.imu is not None else None
        if up is None:
            return None
        return self.T_lidar_base[:3, :3] @ (self.R_base_imu @ up)

    def _external_pose(self, frame) -> None:
        if isinstance(frame, ExternalOdometry):
            self.external.add(frame.stamp_ns, frame.T_parent_child, frame.twist)
        else:  # a tta Pose: its base_link when it gives one, else its T_world_lidar as this LiDAR's
            T = frame.T_world_base if frame.T_world_base is not None else frame.T_world_lidar @ self.T_lidar_base
            self.external.add(frame.stamp_ns, T)

    def _external_scan(self, frame: LidarScan) -> None:
        """source=external: the pose at the scan's stamp from the external samples, the scan deskewed
        with their motion over the sweep."""
        o, c = self.options, self.odo_config
        T0 = self.external.at(frame.stamp_ns, o.external_max_age_s)
        if T0 is None:
            self.external_skipped += 1
            self.log.warning("scan_skipped service=%s seq=%d reason=no_external_pose samples=%d total=%d", self.name,
                             frame.seq, len(self.external), self.external_skipped)
            return
        p = np.asarray(frame.points, np.float64)
        r2 = np.einsum("ij,ij->i", p, p)
        keep = np.flatnonzero((r2 > c.min_range_m**2) & (r2 < c.max_range_m**2))
        t = np.asarray(frame.point_time_s, np.float64)[keep]
        sweep = float(t.max()) if len(t) else 0.0
        T_wl = T0 @ self.T_base_lidar
        pts = p[keep]
        if c.deskew and sweep > 1e-6:
            T1 = self.external.at(frame.stamp_ns + int(sweep * 1e9), o.external_max_age_s)
            if T1 is not None:
                xi = se3_log(inv_T(T_wl) @ T1 @ self.T_base_lidar) / sweep
                pts = deskew_first_order(pts, t, xi)
        self._emit(frame, T_wl, pts.astype(np.float32), keep, False, 0.0, "external")

    def _emit(self, frame: LidarScan, T_wl: np.ndarray, points: np.ndarray, keep: np.ndarray, degenerate: bool,
              condition: float, status: str) -> None:
        pose = Pose(robot=self.cfg.robot, seq=self.seq, stamp_ns=frame.stamp_ns, frame_id="world", T_world_lidar=T_wl,
                    degenerate=degenerate, condition=condition, status=status, T_world_base=T_wl @ self.T_lidar_base)
        scan = DeskewedScan(robot=self.cfg.robot, seq=self.seq, stamp_ns=frame.stamp_ns, frame_id="lidar", points=points,
                            intensity=frame.intensity[keep], T_world_lidar=T_wl, degenerate=degenerate,
                            scan_seq=frame.seq)
        self.seq += 1
        self.publish("pose", pose)
        self.publish("scan", scan)

    def on_frame(self, input_name: str, frame: Frame) -> None:
        if input_name == "extrinsics":
            return self._extrinsics(frame)  # type: ignore[arg-type]
        assert isinstance(frame, LidarScan)
        if self.options.source == "external":
            return self._external_scan(frame)
        if not self._resume_checked:
            self._prepare_resume()
        if self._resume is not None:
            self._resume_at(frame)
        ic = self.counters.per_input.get("scan")  # scans this stage shed since the last one: not a sensor gap
        shed = ic.shed if ic is not None else 0
        r = self.odometry.register(frame.points, frame.point_time_s, frame.stamp_ns, frame.seq,
                                   up_lidar=self._up_lidar(frame.stamp_ns), gyro=self.gyro, checked=True,
                                   shed_gap=shed > self._shed_seen)
        self._shed_seen = shed
        if isinstance(r, Skip):
            self.log.warning("scan_skipped service=%s seq=%d reason=%s detail=%s total=%d", self.name, frame.seq,
                             r.reason, r.detail.replace(" ", "_"), self.odometry.counters.skipped[r.reason])
            return
        if self.odometry.gyro_used == 1 and not self._gyro_logged:  # once: the gyro's rates reach the fusion
            self._gyro_logged = True
            self.log.info("gyro_fusion service=%s axes=%s samples=%d", self.name, self.odo_config.gyro_axes,
                          len(self.gyro) if self.gyro is not None else 0)
        if r.reset_reason:
            self.log.warning("odometry_reset service=%s seq=%d reason=%s", self.name, frame.seq, r.reset_reason)
        deg = r.degeneracy
        self._emit(frame, r.T_world_lidar, r.points, r.keep, deg.degenerate, deg.condition, r.status)
        if self.options.state_dir:
            try:
                save_state(self.options.state_dir, OdometryState(r.T_world_lidar, r.stamp_ns, self.odometry.twist))
            except OSError as e:
                self.state_errors += 1
                if self.state_errors == 1:  # once: a full or read-only disk would say it every scan
                        self.log.warning("state_not_saved service=%s dir=%s error=%r", self.name, self.options.state_dir, e)

    def status_extra(self) -> dict[str, Any]:
        c = self.odometry.counters
        return {"registered": c.registered, "skipped": dict(c.skipped), "resets": dict(c.resets),
                "degenerate": c.degenerate, "voxel_size_m": self.odo_config.voxel_m,
                "max_range_m": self.odo_config.max_range_m, "resumed": self.resumed,
                "state_errors": self.state_errors, "source": self.options.source, "extrinsics": self.extrinsics_from,
                "imu_samples": len(self.imu) if self.imu is not None else None,
                "gyro_scans": self.odometry.gyro_used, "gyro_bias_deg_s": round(float(np.degrees(self.odometry.yaw.bias_rad_s)), 5),
                "imu_rejected": self.side_rejected["imu"], "external_skipped": self.external_skipped,
                "external_received": self.side_received["external"],
                "external_rejected": self.side_rejected["external"]}


def make_service(cfg: TtaConfig, options: dict | None = None) -> LidarOdometryService:
    return LidarOdometryService(cfg, options)
