"""Poses and gravity from outside the LiDAR: an IMU levels the world and holds its roll/pitch (core),
and `tta run lidar_odometry --opt source=external` takes its poses from ext/odometry and its
T_base_lidar from calib/extrinsics (/tf_static through the ROS 2 bridge) (real process, real router)."""
from __future__ import annotations

import numpy as np
import zenoh
from conftest import status_of, wait_for, wait_service
from test_odometry import PERIOD_S, cast_scan, make_scene, straight

from common.codec import decode, encode
from common.frames import DeskewedScan, ExternalOdometry, Extrinsics, LidarScan, Pose
from common.geometry import inv_T, make_T, rot_rpy
from services.lidar_odometry.external import PoseBuffer, imu_up
from services.lidar_odometry.odometry import LidarOdometry, OdometryConfig, tilt_deg


def test_an_imu_levels_the_world_where_the_ground_plane_is_a_slope():
    """A field inclined 4° under gravity: the ground plane levels the world on the slope, the IMU on gravity,
    and with a noisy IMU (0.3° per sample) the roll/pitch stay on gravity while the robot drives."""
    scene = make_scene(True)
    R_g_field = rot_rpy(0.0, np.radians(4.0), 0.0)  # gravity frame <- field frame
    rng = np.random.default_rng(2)
    tilts = {}
    for mode in ("ground_plane", "imu"):
        odo = LidarOdometry(OdometryConfig(max_range_m=60, gravity=mode))
        for k in range(12):
            t = k * PERIOD_S
            p, ts, _ = cast_scan(scene, straight, t)
            R_g_lidar = R_g_field @ straight(t)[:3, :3]
            up = R_g_lidar.T @ [0, 0, 1.0] + rng.normal(0, np.radians(0.3), 3)
            r = odo.register(p, ts, int(t * 1e9), k, up_lidar=up / np.linalg.norm(up) if mode == "imu" else None)
            tilts.setdefault(mode, []).append(tilt_deg(r.T_world_lidar[:3, :3], R_g_lidar.T @ [0, 0, 1.0]))
        if mode == "imu":  # the correction rotates the world about the LiDAR: the distance driven is kept
            assert abs(r.T_world_lidar[:3, 3] @ [1, 0, 0] - straight(t)[0, 3]) < 0.15, r.T_world_lidar[:3, 3]
    assert min(tilts["ground_plane"]) > 3.0, tilts
    assert max(tilts["imu"]) < 0.5, tilts


def test_imu_up_from_an_orientation_or_the_accelerometer_and_pose_interpolation():
    R = rot_rpy(0.1, -0.05, 1.0)
    q = _quat(R)
    np.testing.assert_allclose(imu_up(q, np.zeros(3)), R.T @ [0, 0, 1.0], atol=1e-9)
    np.testing.assert_allclose(imu_up(np.zeros(4), [0, 0.5, 9.8]), np.array([0, 0.5, 9.8]) / np.hypot(0.5, 9.8))
    assert imu_up(np.zeros(4), [0, 0, 0.1]) is None
    buf = PoseBuffer()
    buf.add(1_000_000_000, make_T(None, [1.0, 0, 0]), np.r_[2.0, 0, 0, 0, 0, 0])
    buf.add(1_500_000_000, make_T(None, [2.0, 0, 0]), np.r_[2.0, 0, 0, 0, 0, 0])
    assert abs(buf.at(1_250_000_000)[0, 3] - 1.5) < 1e-9 and abs(buf.at(1_600_000_000)[0, 3] - 2.2) < 1e-9
    assert buf.at(2_000_000_000, max_age_s=0.3) is None


def _quat(R: np.ndarray) -> np.ndarray:
    w = np.sqrt(1 + np.trace(R)) / 2
    return np.array([(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w])


def test_source_external_poses_come_from_ext_odometry_with_the_tf_static_lidar(spawn, session):
    proc = spawn("run", "lidar_odometry", "--opt", "source=external", "--opt", "max_range_m=60")
    wait_service(session, "lidar_odometry")
    poses = []
    session.declare_subscriber("tta/r1/odom/pose", zenoh.handlers.Callback(
        lambda s: poses.append(decode(s.payload.to_bytes(), Pose)), indirect=False))
    scans = []
    session.declare_subscriber("tta/r1/odom/scan", zenoh.handlers.Callback(
        lambda s: scans.append(decode(s.payload.to_bytes(), DeskewedScan)), indirect=False))
    block = zenoh.CongestionControl.BLOCK
    pubs = {k: session.declare_publisher(f"tta/r1/{k}", congestion_control=block)
            for k in ("lidar/scan", "ext/odometry", "calib/extrinsics")}
    assert wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 20)
    # /tf_static: the LiDAR 0.5 m ahead, 1.0 m up, turned 90° (not the robot profile's 0.3 / 1.2 m, level)
    T_base_lidar = make_T(rot_rpy(0, 0, np.pi / 2), [0.5, 0.0, 1.0])
    pubs["calib/extrinsics"].put(encode(Extrinsics(robot="r1", seq=0, stamp_ns=1, frame_id="robot",
                                                   child_frames=["imu_link", "lidar_top"],
                                                   T_robot_child=np.stack([np.eye(4), T_base_lidar]))))
    assert wait_for(lambda: (st := status_of(session, "lidar_odometry")) and "lidar_top" in st["extra"]["extrinsics"], 10)
    scene = make_scene(False)
    truth = lambda t: straight(t) @ inv_T(T_base_lidar)  # noqa: E731  T_world_base
    for k in range(40):  # 50 Hz odometry over 0.8 s
        t = k * 0.02
        pubs["ext/odometry"].put(encode(ExternalOdometry(
            robot="r1", seq=k, stamp_ns=int(1e9 + t * 1e9), frame_id="world", T_parent_child=truth(t),
            twist=np.zeros(6), pose_covariance=np.zeros((6, 6)), twist_covariance=np.zeros((6, 6)))))
    stamps = [int(1e9 + k * PERIOD_S * 1e9) for k in range(5)] + [int(3e9)]  # the last: no odometry near it
    for k, ns in enumerate(stamps):
        p, ts, ring = cast_scan(scene, straight, (ns - 1e9) * 1e-9)
        pubs["lidar/scan"].put(encode(LidarScan(robot="r1", seq=k, stamp_ns=ns, frame_id="lidar", points=p,
                                                intensity=np.ones(len(p), np.float32), point_time_s=ts, ring=ring)))
    st = wait_for(lambda: (s := status_of(session, "lidar_odometry")) and s["extra"]["external_skipped"] == 1 and s, 20)
    # the status reply (express, real-time priority) can overtake the last scan's outputs still in flight
    assert st and wait_for(lambda: len(poses) == 5 and len(scans) == 5, 10), (st, len(poses), proc.log())
    for k, pose in enumerate(poses):
        t = k * PERIOD_S
        np.testing.assert_allclose(pose.T_world_lidar, straight(t), atol=1e-6)
        np.testing.assert_allclose(pose.T_world_base, truth(t), atol=1e-6)
    # deskewed with the external motion: a scan's points, placed with its pose, lie on the ray-cast
    # surface seen from the sweep start (checked on one far wall-less ground point set: z of the ground)
    g = scans[-1].points
    pw = g @ poses[-1].T_world_lidar[:3, :3].T + poses[-1].T_world_lidar[:3, 3]
    assert np.median(np.abs(pw[:, 2])) < 0.25  # the bumpy ground (±0.2 m) at z≈0 under the LiDAR at 1 m
    assert proc.wait_log("reason=no_external_pose", 5)
