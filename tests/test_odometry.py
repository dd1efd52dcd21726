"""LiDAR odometry: the KISS-ICP core on ray-cast scans of a small Open3D scene, and the real
`tta run lidar_odometry` process over a real router.

The scene: an 80×80 m bumpy ground mesh, walls of a yard, boxes and poles. A 32-ring pattern
(+15° … −16°, XT-32-like) with 500 columns per 0.1 s sweep is ray-cast from poses that move
during the sweep (each column at its own time), so the scans carry real motion distortion.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import zenoh
from conftest import status_of, wait_for, wait_service

from common.codec import decode, encode
from common.frames import DeskewedScan, LidarScan, Pose
from common.geometry import inv_T, make_T, rot_z, rotation_angle_deg
from services.lidar_odometry.degeneracy import assess_degeneracy
from services.lidar_odometry.odometry import (
    LidarOdometry,
    OdometryConfig,
    OdometryResult,
    Skip,
    se3_exp,
    se3_log,
)

PERIOD_S = 0.1


def make_scene(structures: bool = True) -> o3d.t.geometry.RaycastingScene:
    """Bumpy ground (±0.2 m), and with ``structures`` yard walls, 60 boxes and 40 poles."""
    scene = o3d.t.geometry.RaycastingScene()
    g = np.linspace(-40, 40, 81)
    X, Y = np.meshgrid(g, g, indexing="ij")
    Z = 0.15 * np.sin(X * 0.7) * np.cos(Y * 0.5) + 0.05 * np.random.default_rng(1).normal(size=X.shape)
    n = len(g)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    F = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    meshes = [o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.stack([X, Y, Z], -1).reshape(-1, 3)),
                                        o3d.utility.Vector3iVector(F))]
    if structures:
        rng = np.random.default_rng(3)
        for _ in range(60):
            w, d, h = rng.uniform(0.5, 3, 3)
            x, y = rng.uniform(-25, 25, 2)
            if abs(y) < 3:
                y += 6 * np.sign(y + 1e-9)
            m = o3d.geometry.TriangleMesh.create_box(w, d, h).translate((x, y, 0))
            m.rotate(rot_z(rng.uniform(0, np.pi)), center=(x, y, 0))
            meshes.append(m)
        for x, y, w, d in ((-30, 18, 60, 0.3), (-30, -18, 45, 0.3), (30, -18, 0.3, 36), (-30, -18, 0.3, 20)):
            meshes.append(o3d.geometry.TriangleMesh.create_box(w, d, 4).translate((x, y, 0)))
        for _ in range(40):
            x, y = rng.uniform(-28, 28), rng.uniform(-16, 16)
            if abs(y) > 2.5:
                meshes.append(o3d.geometry.TriangleMesh.create_cylinder(rng.uniform(0.1, 0.4), 5).translate((x, y, 2.5)))
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return scene


def cast_scan(scene, pose_of_t, t0: float, cols: int = 500, rings: int = 32):
    """One sweep starting at ``t0`` s: (points float32 (N, 3) in the LiDAR frame at each column's
    time, point_time_s float32 (N,), ring uint16 (N,)). ``pose_of_t(t)`` gives T_world_lidar."""
    el = np.radians(np.linspace(15, -16, rings))
    az = np.linspace(0, 2 * np.pi, cols, endpoint=False)
    tc = az / (2 * np.pi) * PERIOD_S
    A, E = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
    Ts = np.stack([pose_of_t(t0 + t) for t in tc])
    dw = np.einsum("cij,crj->cri", Ts[:, :3, :3], d)
    o = np.broadcast_to(Ts[:, None, :3, 3], dw.shape)
    rays = np.concatenate([o, dw], -1).reshape(-1, 6).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    ok = np.isfinite(t_hit) & (t_hit < 90)
    pts = d.reshape(-1, 3)[ok] * t_hit[ok, None]
    return pts.astype(np.float32), np.repeat(tc, rings)[ok].astype(np.float32), np.tile(np.arange(rings), cols)[ok].astype(np.uint16)


def distance(t, v=1.5, ramp_s=1.0):
    """Arc length (m) driven by ``t`` s: from rest, linear speed ramp to ``v`` m/s over ``ramp_s``."""
    return 0.5 * v / ramp_s * t**2 if t < ramp_s else 0.5 * v * ramp_s + v * (t - ramp_s)


def straight(t):
    return make_T(None, [distance(t), 0.0, 1.0])


def curved(t, radius=3.75):
    yaw = distance(t) / radius
    return make_T(rot_z(yaw), [radius * np.sin(yaw), radius * (1 - np.cos(yaw)), 1.0])


def spin(t, w=2.0, ramp_s=0.5):
    yaw = 0.5 * w / ramp_s * t**2 if t < ramp_s else 0.5 * w * ramp_s + w * (t - ramp_s)
    return make_T(rot_z(yaw), [0.3 * t, 0.0, 1.0])


@pytest.fixture(scope="module")
def scene():
    return make_scene(True)


def run_drive(scene, pose_of_t, n, config=None):
    odo = LidarOdometry(config or OdometryConfig(max_range_m=60))
    T0 = pose_of_t(0.0)
    out = []
    for k in range(n):
        p, ts, _ = cast_scan(scene, pose_of_t, k * PERIOD_S)
        r = odo.register(p, ts, int(k * PERIOD_S * 1e9), k)
        assert isinstance(r, OdometryResult), r
        out.append((r, inv_T(T0) @ pose_of_t(k * PERIOD_S)))
    return odo, out


def errors(r: OdometryResult, truth):
    return (float(np.linalg.norm(r.T_world_lidar[:3, 3] - truth[:3, 3])),
            rotation_angle_deg(r.T_world_lidar[:3, :3].T @ truth[:3, :3]))


def test_se3_exp_and_log_are_inverse():
    rng = np.random.default_rng(0)
    for _ in range(20):
        xi = rng.normal(size=6) * [1, 1, 1, 0.8, 0.8, 0.8]
        np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, atol=1e-9)
    np.testing.assert_allclose(se3_exp(np.zeros(6)), np.eye(4))


def test_straight_drive_recovers_the_travelled_distance(scene):
    _, out = run_drive(scene, straight, 30)
    r, truth = out[-1]
    dist = float(np.linalg.norm(truth[:3, 3]))
    e_t, e_r = errors(r, truth)
    assert dist > 3.0
    assert e_t < 0.1 * dist, f"translation error {e_t:.3f} m over {dist:.2f} m"
    assert e_r < 1.0, f"rotation error {e_r:.2f} deg"
    assert all(np.isfinite(x.T_world_lidar).all() and x.status == "ok" for x, _ in out)
    assert not r.degeneracy.degenerate and r.degeneracy.condition < 50


def test_a_gap_the_stage_made_by_shedding_is_bridged_and_a_sensor_gap_resets(scene):
    """Scans shed by the lag budget (the LiDAR ran on): the velocity prior carries the pose over a 2 s gap
    and registration goes on in the same map; the same gap from the sensor resets (held pose, new map)."""
    results = {}
    for shed in (True, False):
        odo, out = run_drive(scene, straight, 12)
        T0 = straight(0.0)
        k, t = 12, 11 * PERIOD_S + 2.0
        p, ts, _ = cast_scan(scene, straight, t)
        r = odo.register(p, ts, int(t * 1e9), k, shed_gap=shed)
        assert isinstance(r, OdometryResult), r
        results[shed] = (r, errors(r, inv_T(T0) @ straight(t))[0], dict(odo.counters.resets))
    (r, e, resets), (r0, e0, resets0) = results[True], results[False]
    assert r.status == "ok" and "gap" not in resets and e < 0.2, (r.status, e, resets)
    assert r0.status == "reset:gap" and resets0.get("gap") == 1
    assert e0 > 1.0  # held where the last scan was: the robot drove ~3 m meanwhile


def test_curved_drive_recovers_the_turn(scene):
    _, out = run_drive(scene, curved, 30)
    r, truth = out[-1]
    dist = distance(29 * PERIOD_S)
    yaw_true = np.degrees(np.arctan2(truth[1, 0], truth[0, 0]))
    yaw_est = np.degrees(np.arctan2(r.T_world_lidar[1, 0], r.T_world_lidar[0, 0]))
    e_t, e_r = errors(r, truth)
    assert yaw_true > 45
    assert e_r < 1.5 and abs(yaw_est - yaw_true) < 1.5, f"yaw {yaw_est:.1f} vs {yaw_true:.1f} deg"
    assert e_t < 0.1 * dist, f"translation error {e_t:.3f} m over {dist:.2f} m"


def test_deskewing_a_fast_turn_reduces_the_rotation_error(scene):
    _, on = run_drive(scene, spin, 16, OdometryConfig(max_range_m=60, deskew=True))
    _, off = run_drive(scene, spin, 16, OdometryConfig(max_range_m=60, deskew=False))
    err_on = max(errors(r, t)[1] for r, t in on[8:])
    err_off = max(errors(r, t)[1] for r, t in off[8:])
    assert err_on < 0.5 * err_off, f"deskew on {err_on:.2f} deg vs off {err_off:.2f} deg"
    # KISS-ICP's parallel reductions make err_on vary from run to run (1.25-1.45 deg alone, 1.53 once
    # under the full suite's load); without deskew it is ~9.1 deg every time
    assert err_on < 2.0
    # the deskewed points of the last scan line up with the scene seen from the true pose at stamp_ns
    r, truth = on[-1]
    p_true, _, _ = cast_scan(scene, lambda t: spin(15 * PERIOD_S), 15 * PERIOD_S)  # no motion: the truth cloud
    tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_true.astype(float))))
    near = [tree.search_knn_vector_3d(q.astype(float), 1)[2][0] for q in r.points[::40]]
    assert np.median(np.sqrt(near)) < 0.15


def test_bad_input_is_skipped_or_reset_and_never_gives_a_nan_pose(scene):
    odo = LidarOdometry(OdometryConfig(max_range_m=60, max_speed_m_s=6.0))
    results = []
    k = 0

    def reg(points, times, stamp_s, seq):
        r = odo.register(points, times, int(stamp_s * 1e9), seq)
        results.append(r)
        return r

    for k in range(5):
        p, ts, _ = cast_scan(scene, straight, k * PERIOD_S)
        assert isinstance(reg(p, ts, k * PERIOD_S, k), OdometryResult)
    assert reg(p, ts, 4 * PERIOD_S, 4).reason == "duplicate"
    assert reg(p, ts, 3 * PERIOD_S, 3).reason == "out_of_order"
    assert reg(p[:50], ts[:50], 5 * PERIOD_S, 5).reason == "too_few_points"
    bad = p.copy()
    bad[0, 0] = np.nan
    assert reg(bad, ts, 5 * PERIOD_S, 5).reason == "bad_input"
    # all point times equal would abort KISS-ICP's deskewer: treated as "no deskew"
    p5, _, _ = cast_scan(scene, straight, 5 * PERIOD_S)
    r = reg(p5, np.zeros(len(p5), np.float32), 5 * PERIOD_S, 5)
    assert isinstance(r, OdometryResult) and r.status == "ok"
    # a scan from 200 m away arriving 0.1 s later: a jump -> reset at the predicted pose, published
    far = lambda t: make_T(rot_z(2.0), [200.0 + 1.5 * t, 30.0, 1.0])  # noqa: E731
    pf, tf, _ = cast_scan(make_scene(False), lambda t: straight(t) @ make_T(rot_z(1.0)), 6 * PERIOD_S)
    pf[:, :2] += 3.0  # a shifted, rotated field: inconsistent with the map
    pj, tj, _ = cast_scan(scene, far, 6 * PERIOD_S)
    r = reg(pj if len(pj) > 500 else pf, tj if len(pj) > 500 else tf, 6 * PERIOD_S, 6)
    assert isinstance(r, OdometryResult)
    # a gap of 5 s: reset with reason gap
    p8, t8, _ = cast_scan(scene, straight, 11.0)
    r = reg(p8, t8, 11.0, 7)
    assert isinstance(r, OdometryResult) and r.status == "reset:gap"
    assert odo.counters.resets.get("gap") == 1
    for x in results:
        if isinstance(x, OdometryResult):
            assert np.isfinite(x.T_world_lidar).all() and np.isfinite(x.points).all()
    skipped = [x.reason for x in results if isinstance(x, Skip)]
    assert skipped == ["duplicate", "out_of_order", "too_few_points", "bad_input"]


def test_jump_beyond_plausible_speed_resets_at_the_predicted_pose(scene):
    odo = LidarOdometry(OdometryConfig(max_range_m=60, max_speed_m_s=3.0))
    for k in range(6):
        p, ts, _ = cast_scan(scene, straight, k * PERIOD_S)
        r = odo.register(p, ts, int(k * PERIOD_S * 1e9), k)
    before = r.T_world_lidar.copy()
    # the next scan is taken 1 m further on after 0.1 s (~10 m/s): registration follows, speed check resets
    p, ts, _ = cast_scan(scene, lambda t: straight(t) @ make_T(None, [1.0, 0, 0]), 6 * PERIOD_S)
    r = odo.register(p, ts, int(6 * PERIOD_S * 1e9), 6)
    assert isinstance(r, OdometryResult) and r.status == "reset:jump", r.status
    assert np.linalg.norm(r.T_world_lidar[:3, 3] - before[:3, 3]) < 0.5  # continued from the prediction
    assert odo.counters.resets == {"jump": 1}


def test_open_field_is_reported_degenerate_and_the_yard_is_not(scene):
    field_scene = make_scene(False)
    p_field, _, _ = cast_scan(field_scene, straight, 0.0)
    p_yard, _, _ = cast_scan(scene, straight, 0.0)
    deg_field = assess_degeneracy(p_field[::2])
    deg_yard = assess_degeneracy(p_yard[::2])
    assert deg_field.degenerate and deg_field.condition > 100
    assert not deg_yard.degenerate and deg_yard.condition < 30
    # the weak directions in the field are translation along the ground and yaw
    assert abs(deg_field.weakest[2]) < 0.3


def test_lidar_odometry_process_publishes_a_pose_and_a_deskewed_scan_per_scan(scene, spawn, session):
    proc = spawn("run", "lidar_odometry", "--opt", "max_range_m=60")
    wait_service(session, "lidar_odometry")
    poses, scans = [], []
    session.declare_subscriber("tta/r1/odom/pose", zenoh.handlers.Callback(lambda s: poses.append(s.payload.to_bytes()),
                                                                           indirect=False))
    session.declare_subscriber("tta/r1/odom/scan", zenoh.handlers.Callback(lambda s: scans.append(s.payload.to_bytes()),
                                                                           indirect=False))
    pub = session.declare_publisher("tta/r1/lidar/scan", congestion_control=zenoh.CongestionControl.BLOCK)
    n = 12
    for k in range(n):
        p, ts, ring = cast_scan(scene, straight, k * PERIOD_S)
        pub.put(encode(LidarScan(robot="r1", seq=k, stamp_ns=int(1e9 + k * PERIOD_S * 1e9), frame_id="lidar", points=p,
                                 intensity=np.arange(len(p), dtype=np.float32), point_time_s=ts, ring=ring)))
        if k == 5:
            pub.put(b"\x93 garbage")  # rejected by the runtime
            pub.put(encode(LidarScan(robot="r1", seq=k, stamp_ns=int(1e9 + k * PERIOD_S * 1e9), frame_id="lidar",
                                     points=p, intensity=np.ones(len(p), np.float32), point_time_s=ts, ring=ring)))
    assert wait_for(lambda: len(poses) == n and len(scans) == n, 30), f"{len(poses)} poses {len(scans)} scans\n{proc.log()}"
    ps = [decode(b, Pose) for b in poses]
    ss = [decode(b, DeskewedScan) for b in scans]
    assert [s.scan_seq for s in ss] == list(range(n))
    assert all(np.isfinite(x.T_world_lidar).all() for x in ps)
    np.testing.assert_allclose(ps[-1].T_world_lidar, ss[-1].T_world_lidar)
    # base_link (REP-105) from the default robot profile: the LiDAR 0.3 m ahead of the body centre, 1.2 m up
    np.testing.assert_allclose(ps[-1].T_world_base, ps[-1].T_world_lidar @ make_T(None, [-0.3, 0.0, -1.2]), atol=1e-9)
    assert ps[-1].stamp_ns == ss[-1].stamp_ns == int(1e9 + (n - 1) * PERIOD_S * 1e9)
    assert 0.5 * distance((n - 1) * PERIOD_S) < ps[-1].T_world_lidar[0, 3] < 1.5 * distance((n - 1) * PERIOD_S)
    assert ss[3].intensity.dtype == np.float32 and ss[3].points.shape[0] == ss[3].intensity.shape[0]
    st = wait_for(lambda: (s := status_of(session, "lidar_odometry")) and s["rejected"] == 1 and s, 5)
    assert st["extra"]["skipped"] == {"duplicate": 1} and st["extra"]["registered"] == n, st
    log = proc.log()
    assert "Traceback" not in log and "scan_skipped service=lidar_odometry seq=5 reason=duplicate" in log


def test_a_start_in_motion_loses_no_distance_in_grass():
    """A robot already at 1.5 m/s at its first scan, on bumpy ground with a few poles (a park, not a
    yard): KISS-ICP alone lags while its map holds few sweeps; the point-to-plane start does not."""
    rng = np.random.default_rng(5)
    field_scene = make_scene(False)
    for _ in range(40):
        x, y = rng.uniform(-25, 25), rng.choice([-1, 1]) * rng.uniform(3, 15)
        field_scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(
            o3d.geometry.TriangleMesh.create_cylinder(0.2, 4).translate((x, y, 2.0))))
    moving = lambda t: make_T(None, [1.5 * t, 0.0, 1.0])  # noqa: E731
    errs = {}
    for n in (0, 10):
        odo, out = run_drive(field_scene, moving, 15, OdometryConfig(max_range_m=60, bootstrap_scans=n))
        errs[n] = max(errors(r, t)[0] for r, t in out)
    assert errs[10] < 0.6 * errs[0], errs
    assert errs[10] < 0.3, errs


def test_the_world_is_levelled_on_the_first_scans_ground_plane():
    from common.geometry import rot_rpy
    from services.lidar_odometry.odometry import ground_plane_leveling

    tilted = make_T(rot_rpy(np.radians(2.0), np.radians(6.0), 0.3), [0.0, 0.0, 1.2])  # T_field_lidar, z up
    p, ts, _ = cast_scan(make_scene(False), lambda t: tilted, 0.0)
    T = ground_plane_leveling(p.astype(np.float64))
    # the world's z, seen in the field (gravity up), against the field's z; the LiDAR's own z is 6.3° off
    up_in_field = tilted[:3, :3] @ T[:3, :3].T @ np.array([0, 0, 1.0])
    assert np.degrees(np.arccos(up_in_field[2])) < 1.0
    assert np.degrees(np.arccos(tilted[2, 2])) > 6.0
    odo = LidarOdometry(OdometryConfig(max_range_m=60))
    r = odo.register(p, ts, 0, 0)
    # the first pose carries the levelling (RANSAC: not the very same plane as above)
    assert np.degrees(np.arccos((tilted[:3, :3] @ r.T_world_lidar[:3, :3].T)[2, 2])) < 1.0
    assert abs(r.T_world_lidar[1, 0] - r.T_world_lidar[0, 1]) < 1e-9  # the smallest rotation: no yaw
    assert LidarOdometry(OdometryConfig(max_range_m=60, gravity="none")).register(p, ts, 0, 0).T_world_lidar[0, 0] == 1.0
