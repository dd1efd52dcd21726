"""ros2_bridge over real Zenoh: a `tta run ros2_bridge` subprocess, ROS 2 messages serialised by
rosbags on the keys each style uses (zenoh-bridge-ros2dds, rmw_zenoh), tta frames on tta keys."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from conftest import status_of, wait_for, wait_service

from common import ros2_keys as K
from common import ros2_msgs as R
from common.codec import decode, encode
from common.frames import DensityCloud, Extrinsics, Grid, LidarScan, PathScores


class Inbox:
    """Everything that arrives on one key: (payload bytes, attachment bytes or None)."""

    def __init__(self, session, key):
        self.items: list[tuple[bytes, bytes | None]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._cb)

    def _cb(self, s):
        with self.lock:
            self.items.append((s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else None))

    def wait(self, n=1, timeout=15.0):
        assert wait_for(lambda: len(self.items) >= n, timeout), f"{len(self.items)} samples, expected {n}"
        return self.items[n - 1]


def scan_cloud(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-20, 20, (n, 3)).astype(np.float32)
    return LidarScan(robot="r1", seq=0, stamp_ns=1_700_000_000_000_000_000, frame_id="lidar", points=pts,
                     intensity=rng.uniform(0, 255, n).astype(np.float32),
                     point_time_s=np.sort(rng.uniform(0, 0.1, n)).astype(np.float32),
                     ring=rng.integers(0, 32, n).astype(np.uint16))


def density_grid(rows=40, cols=50, seq=0):
    d = np.tile(np.linspace(0, 3000, cols, dtype=np.float32), (rows, 1))
    known = np.ones((rows, cols), np.float32)
    known[:5, :5] = 0
    return Grid(robot="r1", seq=seq, stamp_ns=2_000_000_000, frame_id="world", origin_xy=np.array([-2.0, -1.0]),
                resolution_m=0.1, layers={"density_kg_m2": d, "known": known,
                                           "max_height": np.full((rows, cols), 0.3, np.float32)},
                robot_xy_yaw=np.array([0.5, 1.0, 0.0]))


def scores(seq=0):
    paths = np.zeros((3, 10, 3))
    for k in range(3):
        paths[k, :, 0] = np.linspace(0, 4, 10)
        paths[k, :, 1] = k - 1.0
    return PathScores(robot="r1", seq=seq, stamp_ns=3_000_000_000, frame_id="world", alpha=np.array([0.2, 0.9, 0.5]),
                      swept_mass_kg=np.array([50.0, 5.0, 20.0]), length_m=np.full(3, 4.0), chosen=1, paths=paths)


def density_cloud(n=100):
    rng = np.random.default_rng(3)
    prob = rng.dirichlet(np.ones(7), n).astype(np.float32)
    return DensityCloud(robot="r1", seq=0, stamp_ns=4_000_000_000, frame_id="world",
                        points=rng.uniform(-5, 5, (n, 3)).astype(np.float32),
                        density_kg_m2=rng.uniform(0, 2400, n).astype(np.float32), class_prob=prob,
                        class_names=["Grass", "Vegetation", "Track", "Building", "Pedestrian", "Obstacle", "Other"],
                        index=np.full(n, np.nan, np.float32), in_fov=np.zeros(n, bool), T_world_lidar=np.eye(4))


def _check_outputs(session, put, keys, attach: bool):
    """Grid, scores and fused cloud in -> OccupancyGrid, GridMap, Path, MarkerArray, PointCloud2 out."""
    occ, gm, path, markers, cloud = (Inbox(session, k) for k in keys)
    g = density_grid()
    put("tta/r1/grid", encode(g))
    put("tta/r1/paths/scores", encode(scores()))
    put("tta/r1/fusion/cloud", encode(density_cloud()))
    payload, att = occ.wait()
    m = R.deserialize(payload, R.OCCUPANCY_GRID)
    cost, origin, res = R.occupancy_arrays(m)
    assert m.header.frame_id == "odom" and m.header.stamp.sec == 2
    assert cost.shape == (40, 50) and np.allclose(origin, (-2.0, -1.0)) and res == pytest.approx(0.1)
    assert (cost[:5, :5] == -1).all() and (cost[5:, :] >= 0).all()
    row = cost[10].astype(int)
    assert (np.diff(row) >= 0).all() and row[0] == 0 and row[-1] == 100, "cost rises with density to lethal"
    payload, _ = gm.wait()
    layers, origin2, res2 = R.gridmap_layers(R.deserialize(payload, R.GRID_MAP))
    assert set(layers) == {"density_kg_m2", "known", "max_height", "cost"}
    assert np.allclose(origin2, (-2.0, -1.0)) and res2 == pytest.approx(0.1)
    d = layers["density_kg_m2"]
    assert np.isnan(d[:5, :5]).all() and np.allclose(d[5:], g.layers["density_kg_m2"][5:])
    p = R.deserialize(path.wait()[0], R.PATH)
    xy = np.array([[q.pose.position.x, q.pose.position.y] for q in p.poses])
    assert np.allclose(xy, scores().paths[1, :, :2]) and p.header.frame_id == "odom"
    ma = R.deserialize(markers.wait()[0], R.MARKER_ARRAY)
    strips = [mk for mk in ma.markers if mk.action == 0]
    assert len(strips) == 3
    assert strips[1].color.g > strips[1].color.r and strips[0].color.r > strips[0].color.g, "coloured by alpha"
    c = R.deserialize(cloud.wait()[0], R.POINTCLOUD2)
    f = R.pointcloud2_fields(c)
    dc = density_cloud()
    assert {"x", "y", "z", "density", "p_plants", "class"} <= set(f) and c.header.frame_id == "odom"
    assert np.allclose(f["density"], dc.density_kg_m2)
    assert np.allclose(f["p_plants"], dc.class_prob[:, :2].sum(axis=1), atol=1e-6)
    assert np.array_equal(f["class"], dc.class_prob.argmax(axis=1))
    for box in (occ, gm, path, markers, cloud):
        for _, a in box.items:
            assert (a is not None and len(a) == 33) if attach else a is None


def _malformed_clouds():
    good = R.scan_to_pointcloud2(scan_cloud(200), "lidar")
    out = {}
    m = R.scan_to_pointcloud2(scan_cloud(200), "lidar")
    m.fields = [f for f in m.fields if f.name != "ring"]
    out["missing_field"] = m
    m = R.scan_to_pointcloud2(scan_cloud(200), "lidar")
    m.point_step = 12  # fields reach byte 22
    out["point_step"] = m
    m = R.scan_to_pointcloud2(scan_cloud(200), "lidar")
    m.row_step = 100
    out["row_step"] = m
    m = R.scan_to_pointcloud2(scan_cloud(200), "lidar")
    m.data = m.data[:-50]
    out["truncated"] = m
    m = R.scan_to_pointcloud2(scan_cloud(200), "lidar")
    m.fields[0].datatype = 42
    out["bad_field"] = m
    return good, out


@pytest.mark.parametrize("style", ["bridge", "rmw_zenoh"])
def test_ros2_bridge_both_edges(spawn, session, style):
    domain = 7
    opts = ["--opt", f"style={style}"] + (["--opt", f"domain_id={domain}"] if style == "rmw_zenoh" else [])
    proc = spawn("run", "ros2_bridge", *opts)
    wait_service(session, "ros2_bridge")

    def key(topic, typename):
        return K.ros_key(style, topic, typename, "", domain)

    if style == "bridge":
        assert key("/points", R.POINTCLOUD2) == "points" and key("/tta/occupancy", R.OCCUPANCY_GRID) == "tta/occupancy"
    else:
        assert key("/points", R.POINTCLOUD2) == (
            "7/points/sensor_msgs::msg::dds_::PointCloud2_/"
            "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5")
        tokens = wait_for(lambda: [str(r.ok.key_expr) for r in session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=2)
                                   if r.ok is not None], 10)
        assert any("/NN/%/%/tta_ros2_bridge" in t for t in tokens), tokens
        assert any("/MS/%/%/tta_ros2_bridge/%points/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_" in t for t in tokens)
        assert any("/MP/%/%/tta_ros2_bridge/%tta%occupancy/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_" in t
                   for t in tokens)
    seq = iter(range(1, 1000))

    def put(k, payload):
        att = K.pack_attachment(next(seq), 1, bytes(16)) if style == "rmw_zenoh" and not k.startswith("tta/") else None
        session.put(k, payload, attachment=att)

    # in: PointCloud2 (Ouster layout, padding) -> LidarScan, points equal
    scans = Inbox(session, "tta/r1/lidar/scan")
    ext = Inbox(session, "tta/r1/calib/extrinsics")
    s0 = scan_cloud()
    put(key("/points", R.POINTCLOUD2), R.serialize(R.scan_to_pointcloud2(s0, "os_lidar"), R.POINTCLOUD2))
    payload, att = scans.wait()
    got = decode(payload, LidarScan, robot="r1")
    # the scan's origin (tta's e2e latency attachment) is when it entered tta, not rmw_zenoh's seq number
    assert att is not None and abs(int.from_bytes(att[:8], "little") - time.time_ns()) < 60e9
    assert np.array_equal(got.points, s0.points) and np.array_equal(got.ring, s0.ring)
    assert np.allclose(got.point_time_s, s0.point_time_s, atol=1e-6) and got.stamp_ns == s0.stamp_ns
    assert np.array_equal(got.intensity, s0.intensity) and got.sensor == "os_lidar"
    # /tf_static -> extrinsics relative to base_link
    tf = R.msg(R.TF_MESSAGE, transforms=[R.msg("geometry_msgs/msg/TransformStamped", header=R.header(0, "base_link"),
                                                child_frame_id="os_lidar", transform=R.msg(
        "geometry_msgs/msg/Transform", translation=R.msg("geometry_msgs/msg/Vector3", x=0.2, y=0.0, z=1.1),
        rotation=R.msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)))])
    put(key("/tf_static", R.TF_MESSAGE), R.serialize(tf, R.TF_MESSAGE))
    e = decode(ext.wait()[0], Extrinsics, robot="r1")
    assert e.child_frames == ["os_lidar"] and np.allclose(e.T_robot_child[0][:3, 3], (0.2, 0.0, 1.1))

    # out: grid, scores, cloud -> ROS 2 messages (with the rmw_zenoh attachment in that style)
    out_keys = [key("/tta/occupancy", R.OCCUPANCY_GRID), key("/tta/grid_map", R.GRID_MAP), key("/tta/path", R.PATH),
                key("/tta/path/candidates", R.MARKER_ARRAY), key("/tta/cloud", R.POINTCLOUD2)]
    _check_outputs(session, put, out_keys, attach=style == "rmw_zenoh")

    # fuzz: malformed ROS messages, all rejected and counted per reason, the process alive
    good, bad = _malformed_clouds()
    rng = np.random.default_rng(5)
    garbage = [bytes(rng.integers(0, 256, int(n), dtype=np.uint8)) for n in rng.integers(0, 300, 20)]
    for i, payload in enumerate([R.serialize(m, R.POINTCLOUD2) for m in bad.values()] + garbage):
        put(key("/points", R.POINTCLOUD2), payload)
        # paced on the outcome (the lidar input queue holds 4 scans, a driver's depth): a fixed sleep let a
        # stalled worker take a burst on a loaded machine, and a frame it dropped was never rejected
        assert wait_for(lambda i=i: (s := status_of(session, "ros2_bridge")) and s["rejected"] >= i + 1, 10), i
    img = R.msg(R.IMAGE, header=R.header(0, "cam"), height=2, width=2, encoding="yuv422", is_bigendian=0, step=4,
                data=np.zeros(8, np.uint8))
    put(key("/camera/color/image_raw", R.IMAGE), R.serialize(img, R.IMAGE))
    n_bad = len(bad) + len(garbage) + 1
    assert wait_for(lambda: (s := status_of(session, "ros2_bridge")) and s["rejected"] >= n_bad, 20)
    st = status_of(session, "ros2_bridge")
    assert st["rejected"] == n_bad and st["dropped"] == 0, st
    reasons = st["extra"]["rejected_by_reason"]
    for r in bad:
        assert reasons.get(f"lidar:{r}") == 1, (r, reasons)
    assert reasons.get("rgb_image:encoding") == 1
    assert sum(v for k, v in reasons.items() if k.startswith("lidar:")) == len(bad) + len(garbage)
    assert proc.alive()
    put(key("/points", R.POINTCLOUD2), R.serialize(good, R.POINTCLOUD2))
    scans.wait(2)
    assert proc.stop() < 5 and "stopped service=ros2_bridge" in proc.log()


def _tf(child, x):
    T = np.eye(4)
    T[0, 3] = x
    return R.serialize(R.tf_message([(T, "base_link", child, 0)]), R.TF_MESSAGE)


def test_latched_topics_reach_late_joiners_both_ways(spawn, router):
    """/tf_static published (and cached, as zenoh-bridge-ros2dds and rmw_zenoh do for TRANSIENT_LOCAL)
    before the bridge starts still reaches it; a map subscriber that comes late still gets the grid."""
    import zenoh

    from common.bus import open_session
    from common.config import ZenohSettings

    s = open_session(ZenohSettings(mode="peer", connect=[router]), {"timestamping/enabled": "true"})
    try:
        tf_pub = zenoh.ext.declare_advanced_publisher(s, "tf_static", cache=zenoh.ext.CacheConfig(max_samples=1),
                                                      publisher_detection=True)
        tf_pub.put(_tf("os_lidar", 0.7))
        ext = Inbox(s, "tta/r1/calib/extrinsics")
        spawn("run", "ros2_bridge")
        wait_service(s, "ros2_bridge")
        e = decode(ext.wait()[0], Extrinsics, robot="r1")
        assert e.child_frames == ["os_lidar"] and e.T_robot_child[0][0, 3] == pytest.approx(0.7)
        s.put("tta/r1/grid", encode(density_grid(seq=0)))
        assert wait_for(lambda: (st := status_of(s, "ros2_bridge")) and st["extra"]["ros_published"].get("occupancy"), 10)
        got = []
        late = zenoh.ext.declare_advanced_subscriber(s, "tta/occupancy", lambda smp: got.append(smp.payload.to_bytes()),
                                                     history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
        assert wait_for(lambda: got, 10), "the latched OccupancyGrid did not reach a late subscriber"
        cost, _, _ = R.occupancy_arrays(R.deserialize(got[0], R.OCCUPANCY_GRID))
        assert cost.shape == (40, 50)
        late.undeclare()
        tf_pub.undeclare()
    finally:
        s.close()


def test_ros2_bridge_is_an_optional_service_with_checked_options():
    import subprocess

    from conftest import TTA

    from deploy.graph import PIPELINE
    from deploy.launcher import missing_services

    assert "ros2_bridge" not in PIPELINE and missing_services(["ros2_bridge"]) == {}
    r = subprocess.run(TTA + ["run", "ros2_bridge", "--opt", "style=dds", "--connect", "tcp/127.0.0.1:9"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "style" in r.stderr
    r = subprocess.run(TTA + ["run", "ros2_bridge", "--opt", "lidar_topik=/x", "--connect", "tcp/127.0.0.1:9"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "lidar_topik" in r.stderr


def test_images_camera_info_odometry_imu_under_a_bridge_namespace(spawn, session):
    from common.frames import CameraRaw, ExternalOdometry, ImuSample, RgbImage

    spawn("run", "ros2_bridge", "--opt", "namespace=/bot1", "--opt", "odometry_topic=/odom", "--opt", "imu_topic=/imu/data",
          "--opt", "cmd_vel_topic=/cmd_vel")
    wait_service(session, "ros2_bridge")
    raw, rgbs, odo, imu, cmd = (Inbox(session, f"tta/r1/{k}") for k in ("camera/raw", "camera/rgb", "ext/odometry",
                                                                        "ext/imu", "cmd/vel"))
    mosaic = (np.arange(12 * 10, dtype=np.uint16).reshape(12, 10) * 500)
    session.put("bot1/cms/image_raw", R.serialize(R.msg(R.IMAGE, header=R.header(7, "cms"), height=12, width=10,
                                                        encoding="mono16", is_bigendian=0, step=20,
                                                        data=np.frombuffer(mosaic.astype("<u2").tobytes(), np.uint8)), R.IMAGE))
    f = decode(raw.wait()[0], CameraRaw, robot="r1")
    assert np.array_equal(f.mosaic, mosaic) and f.bit_depth == 16 and f.stamp_ns == 7
    # tf: base_link -> lidar and -> camera (optical) so the RGB image gets T_cam_lidar
    T_bl = np.eye(4)
    T_bl[:3, 3] = (0.2, 0, 1.0)
    T_bc = np.eye(4)
    T_bc[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    session.put("bot1/tf_static", R.serialize(R.tf_message([(T_bl, "base_link", "lidar", 0), (T_bc, "base_link", "cam", 0)]),
                                              R.TF_MESSAGE))
    K = np.array([[300.0, 0, 5], [0, 300, 4], [0, 0, 1]])
    session.put("bot1/camera/color/camera_info", R.serialize(R.camera_info_msg(K, np.zeros(5), 10, 8, "cam", 0), R.CAMERA_INFO))
    wait_for(lambda: (st := status_of(session, "ros2_bridge")) and st["extra"]["intrinsics"] and len(st["extra"]["tf_frames"]) == 2, 10)
    img = (np.arange(8 * 10 * 3) % 256).astype(np.uint8).reshape(8, 10, 3)
    session.put("bot1/camera/color/image_raw", R.serialize(R.msg(
        R.IMAGE, header=R.header(9, "cam"), height=8, width=10, encoding="bgr8", is_bigendian=0, step=30,
        data=img.reshape(-1)), R.IMAGE))
    f = decode(rgbs.wait()[0], RgbImage, robot="r1")
    assert np.array_equal(f.image, img[:, :, ::-1]) and np.allclose(f.K, K)
    assert np.allclose(f.T_cam_lidar, np.linalg.inv(T_bc) @ T_bl)
    odom = R.pose_to_odometry(T_bl, 11, "base_link")
    odom.twist.twist.linear.x = 0.8
    session.put("bot1/odom", R.serialize(odom, R.ODOMETRY))
    o = decode(odo.wait()[0], ExternalOdometry, robot="r1")
    assert np.allclose(o.T_parent_child, T_bl) and o.twist[0] == pytest.approx(0.8) and o.parent_frame == "odom"
    v = R.msg("geometry_msgs/msg/Vector3", x=0.0, y=0.1, z=9.81)
    m = R.msg(R.IMU, header=R.header(12, "imu_link"), orientation=R.msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0),
              orientation_covariance=np.zeros(9), angular_velocity=v, angular_velocity_covariance=np.zeros(9),
              linear_acceleration=v, linear_acceleration_covariance=np.zeros(9))
    session.put("bot1/imu/data", R.serialize(m, R.IMU))
    i = decode(imu.wait()[0], ImuSample, robot="r1")
    assert i.accel_m_s2[2] == pytest.approx(9.81) and i.imu_frame == "imu_link" and i.stamp_ns == 12
    from common.frames import Twist

    session.put("bot1/cmd_vel", R.serialize(R.msg(R.TWIST, linear=R.msg("geometry_msgs/msg/Vector3", x=1.2, y=0.0, z=0.0),
                                                  angular=R.msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.3)), R.TWIST))
    c = decode(cmd.wait()[0], Twist, robot="r1")
    assert c.linear_m_s[0] == pytest.approx(1.2) and c.angular_rad_s[2] == pytest.approx(0.3) and c.frame_id == "base_link"


def test_tta_up_starts_the_bridge_when_configured(tmp_path):
    """`[launch] services` naming ros2_bridge (with its options from `[services.ros2_bridge]`):
    `tta up` starts and supervises it like the core services."""
    import signal

    from conftest import Proc, free_port

    from common.bus import open_session
    from common.config import ZenohSettings

    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "tta.toml"
    cfg.write_text(f'[zenoh]\nconnect = ["{ep}"]\n[launch]\nservices = ["ros2_bridge"]\n'
                   '[services.ros2_bridge]\nstyle = "rmw_zenoh"\ndomain_id = 5\n')
    up = Proc(["up", "--config", str(cfg)])
    try:
        assert up.wait_log("ready", 60), up.log()
        s = open_session(ZenohSettings(mode="peer", connect=[ep]))
        try:
            st = wait_service(s, "ros2_bridge", timeout=30)
            assert st["extra"]["style"] == "rmw_zenoh" and st["extra"]["keys"]["lidar"].startswith("5/points/")
        finally:
            s.close()
    finally:
        up.stop(signal.SIGTERM, timeout=20)
