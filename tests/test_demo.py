"""End to end: `tta demo` on a 1-second park scenario runs every service that exists as its own
process, and its outputs and metrics are real (checked against the scenario's truth)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import ROOT

from deploy.graph import PIPELINE
from deploy.launcher import missing_services

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    try:
        from replay.sim.scenarios import SimParams  # noqa: F401
    except ModuleNotFoundError as e:
        pytest.skip(f"the scenario simulator is not available: {e}")
    out = tmp_path_factory.mktemp("demo")
    r = subprocess.run([sys.executable, "-m", "deploy.cli", "demo", "--seconds", "1", "--out", str(out / "demo"),
                        "--cache", str(out / "recordings"), "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                       timeout=240)
    return r, out / "demo"


def test_demo_runs_the_pipeline_and_writes_metrics_with_the_required_keys(demo):
    r, out = demo
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    m = json.loads((out / "metrics.json").read_text())
    assert {"latency_ms", "dropped", "segmentation", "odometry", "paths", "grid"} <= set(m)
    assert {"p50", "p95", "p99"} <= set(m["latency_ms"])
    assert {"iou", "f1"} <= set(m["segmentation"]) and "drift_pct" in m["odometry"]
    assert {"alphas", "chosen"} <= set(m["paths"]) and "density_mae_kg_m2" in m["grid"]
    assert m["missing"] == missing_services(PIPELINE), "the demo must report exactly the services that do not exist"
    assert not m["crashed"] and sum(m["restarts"].values()) == 0, f"a service crashed: {m['crashed']}"
    assert "tta demo: scenario=park" in r.stdout and "segmentation Plants" in r.stdout
    for log in (out / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), f"{log.name} has a traceback"


def test_every_running_stage_produced_output_and_the_metrics_are_numbers(demo):
    r, out = demo
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    scans = m["frames_in"].get("tta/r1/lidar/scan", 0)
    assert scans == 10, m["frames_in"]
    running = set(m["services"])
    if "lidar_odometry" in running:
        assert m["frames_out"]["odom_pose"] >= scans - 1
        odo = m["odometry"]
        assert odo["end_error_pct"] is not None and odo["end_error_pct"] >= 0 and odo["poses"] >= scans - 1, odo
        assert odo["ate_rmse_m"] >= 0 and 0 <= odo["tilt_deg"] < 30, odo
        # KITTI-style drift needs a 5 m segment: a 1 s run has none
        assert (odo["drift_pct"] is None) == (odo["segments"] == 0), odo
    if {"lidar_odometry", "fusion"} <= running:
        assert m["frames_out"]["fusion_cloud"] >= 1
        seg = m["segmentation"]
        assert seg["iou"] is not None and 0.0 <= seg["iou"] <= 1.0 and seg["points"] > 1000, seg
        # reported (a cold 1 s run can have most scans before the camera's first cube: not bounded here)
        assert 0 <= seg["scans_without_spectra"] <= seg["scans"], seg
    if "grid_publisher" in running:
        assert m["frames_out"]["grid"] >= 1 and m["grid"]["density_mae_kg_m2"] is not None
        assert (out / "grid.png").stat().st_size > 1000
    if "path_scorer" in running:
        assert m["frames_out"].get("paths_scores", 0) >= 1, "no scores came out"
        assert m["paths"]["chosen"] is not None and len(m["paths"]["alphas"]) >= 2
        assert all(0.0 <= a <= 1.0 for a in m["paths"]["alphas"])
        assert m["latency_ms"]["stage"] == "lidar_scan->paths_scores" and m["latency_ms"]["p50"] > 0


# --- the metrics' pure cores (deploy/metrics.py), on frames built here -----------------------------

def _pose(seq: int, xy, yaw: float = 0.0, stamp_ns: int | None = None):

    from common.frames import Pose
    from common.geometry import make_T, rot_z

    return Pose(robot="r1", seq=seq, stamp_ns=seq * 100_000_000 if stamp_ns is None else stamp_ns, frame_id="world",
                T_world_lidar=make_T(rot_z(yaw), [xy[0], xy[1], 0.0]))


def test_the_offline_grid_rebuild_is_deterministic_and_scores_like_the_live_grid(demo):
    """deploy/grid_rebuild.py: the demo's recorded clouds and poses through the keeper and grid
    publisher in one process give the same grid twice, on the live last grid's lattice."""
    import numpy as np

    from deploy.bench_grid_truth import frames, score_grids
    from deploy.grid_rebuild import rebuild_last_grid

    r, out = demo
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    live = list(frames(out / "outputs.mcap", "tta/r1/grid"))[-1]
    a, b = rebuild_last_grid(out / "outputs.mcap"), rebuild_last_grid(out / "outputs.mcap")
    assert a is not None and a.stamp_ns == live.stamp_ns and a.resolution_m == live.resolution_m
    assert set(a.layers) == set(live.layers) and (a.layers["known"] > 0.5).sum() > 0.5 * (live.layers["known"] > 0.5).sum()
    for k in a.layers:
        np.testing.assert_array_equal(a.layers[k], b.layers[k], err_msg=k)
    rec = next((out.parent / "recordings").glob("park-*.mcap"))
    scores = score_grids(rec, out / "outputs.mcap", grids=[a])["last"]
    assert scores.get("cells", 0) > 0 and scores.get("ground_z_mae_m") is not None, scores


def test_binary_scores_match_hand_counts():
    import numpy as np

    from common.metrics import binary_scores

    pred = np.array([1, 1, 0, 0, 1], bool)
    truth = np.array([1, 0, 0, 1, 1], bool)
    s = binary_scores(pred, truth)  # tp=2 fp=1 fn=1 tn=1
    assert (s["tp"], s["fp"], s["fn"], s["tn"]) == (2, 1, 1, 1)
    assert s["iou"] == 0.5 and s["f1"] == round(4 / 6, 4) and s["accuracy"] == 0.6


def test_odometry_drift_is_frame_independent_and_measures_the_end_error():
    from deploy.metrics import odometry_drift

    truth = [_pose(k, (10.0 + k, 5.0), yaw=0.0) for k in range(11)]  # 10 m along x in the world
    # the odometry's own world is rotated 90° from the truth's (it drives along its y) and overshoots by 5 %
    est = [_pose(k, (0.0, 1.05 * k), yaw=1.5707963267948966) for k in range(11)]
    d = odometry_drift(est, truth)
    assert d["poses"] == 11 and abs(d["distance_m"] - 10.0) < 1e-9
    assert abs(d["end_error_pct"] - 5.0) < 1e-6 and abs(d["final_error_m"] - 0.5) < 1e-9
    assert abs(d["drift_pct"] - 5.0) < 1e-3  # every 5 m and 10 m segment is 5 % too long
    assert d["tilt_deg"] < 1e-6  # rotated about z only
    assert odometry_drift([_pose(0, (0, 0), stamp_ns=123)], truth)["drift_pct"] is None


def test_grid_error_compares_observed_cells_at_their_world_position():
    import numpy as np

    from common.frames import Grid
    from deploy.metrics import grid_error

    def grid(origin, dens, known=None):
        layers = {"density_kg_m2": dens.astype(np.float32)}
        if known is not None:
            layers["known"] = known.astype(np.float32)
        return Grid(robot="r1", seq=0, stamp_ns=0, frame_id="world", origin_xy=np.array(origin, float),
                    resolution_m=0.5, layers=layers, robot_xy_yaw=np.zeros(3))

    truth = np.zeros((20, 20))
    truth[10:12, 10:12] = 2400.0  # an obstacle at world x, y in [5, 6)
    est = np.full((4, 4), 250.0)  # a window with origin (4.5, 4.5): cells cover [4.5, 6.5)
    est[1:3, 1:3] = 2400.0
    known = np.zeros((4, 4))
    known[1:4, 1:4] = 1
    est[3, 3] = 20.0  # observed, truth 0 -> error 20
    g = grid_error(grid((4.5, 4.5), est, known), grid((0.0, 0.0), truth))
    assert g["cells"] == 9 and g["obstacle_recall"] == 1.0
    # 4 exact obstacle cells, 4 observed cells at 250 where the truth is 0, one at 20
    assert abs(g["density_mae_kg_m2"] - (4 * 250.0 + 20.0) / 9) < 1e-3

    # the same estimate in an odometry world frame shifted by (-3, +2) m and turned 90°: once aligned
    # with the transform from the first common pose, the same cells compare
    from deploy.metrics import frame_alignment

    T_te = frame_alignment([_pose(0, (0.0, 0.0), yaw=np.pi / 2)], [_pose(0, (0.0, 0.0), yaw=0.0)])
    assert np.allclose(T_te[:2, :2], [[0, 1], [-1, 0]])  # truth <- est: a -90° turn
    # est cell centre (x, y) maps to truth (y, -x): lay the grid out so that it lands on the obstacle
    est_rot = np.rot90(est, k=-1)  # rows = y, cols = x in the estimate's frame
    known_rot = np.rot90(known, k=-1)
    g2 = grid_error(grid((-6.5, 4.5), est_rot, known_rot), grid((0.0, 0.0), truth), T_te)
    assert g2["aligned"] and g2["cells"] == 9 and g2["obstacle_recall"] == 1.0
    assert abs(g2["density_mae_kg_m2"] - g["density_mae_kg_m2"]) < 1e-3
    assert grid_error(grid((-6.5, 4.5), est_rot, known_rot), grid((0.0, 0.0), truth))["cells"] == 0  # unaligned: off the field


def test_grid_truth_judges_a_walker_apart_and_forgives_its_recent_trail():
    import numpy as np

    from common.frames import Grid
    from deploy.metrics import grid_truth_scores, trail_scores

    def grid(dens, known, cls=None):
        layers = {"density_kg_m2": dens.astype(np.float32), "known": known.astype(np.float32)}
        if cls is not None:
            layers["class"] = cls.astype(np.float32)
        return Grid(robot="r1", seq=0, stamp_ns=0, frame_id="world", origin_xy=np.zeros(2),
                    resolution_m=0.1, layers=layers, robot_xy_yaw=np.zeros(3))

    truth = np.zeros((60, 60))
    truth[5:8, 5:8] = 2400.0  # a static post at x, y in [0.5, 0.8)
    cls = np.full((60, 60), -1.0)  # bare ground elsewhere
    est = np.full((60, 60), 250.0)
    est[5:8, 5:8] = 2400.0
    # a walker along +x at y 4.0 m, 1 m/s from x 1.0 at t 0: at t 3 s it stands at x 4.0
    walker = [{"start_xy": [1.0, 4.0], "velocity_m_s": [1.0, 0.0], "t0_s": 0.0, "t1_s": 10.0, "radius_m": 0.3}]
    est[37:42, 28:31] = 2400.0  # 1 m behind it (1 s ago): allowed to linger
    est[37:42, 13:16] = 2400.0  # 2.5 m behind (2.5 s ago): a trail
    g, t = grid(est, np.ones((60, 60))), grid(truth, np.ones((60, 60)), cls)
    T = np.eye(4)
    static = grid_truth_scores(g, t, T, np.zeros(2), radius_m=15.0, tol_m=0.1)
    moving = grid_truth_scores(g, t, T, np.zeros(2), radius_m=15.0, tol_m=0.1, movers=walker, stamp_s=3.0)
    assert "mover_cells" not in static and static["obstacle_precision"] == round(9 / (9 + 15 + 15), 4)
    # the post is right, the 1 s old trail is left out, the 2.5 s old one is wrong; the walker itself
    # is not an obstacle in this grid, which its own score says (and static recall does not hide)
    assert moving["obstacle_precision"] == round(9 / (9 + 15), 4) and moving["obstacle_recall"] == 1.0
    assert moving["bare_ground_called_obstacle"] == round(15 / moving["bare_ground_cells"], 4)
    assert moving["mover_cells"] > 0 and moving["mover_called_obstacle"] == 0.0
    est[37:42, 37:42] = 2400.0  # now the grid holds the walker where it stands
    held = grid_truth_scores(grid(est, np.ones((60, 60))), t, T, np.zeros(2), 15.0, 0.1, movers=walker, stamp_s=3.0)
    assert held["mover_called_obstacle"] == 1.0 and held["obstacle_precision"] == moving["obstacle_precision"]
    assert trail_scores(g, T, walker, 3.0)["trail_called_obstacle"] > 0
    # a walker nowhere near the grid changes nothing
    far = [{**walker[0], "start_xy": [100.0, 100.0]}]
    f = grid_truth_scores(g, t, T, np.zeros(2), 15.0, 0.1, movers=far, stamp_s=3.0)
    assert f["obstacle_precision"] == static["obstacle_precision"] and f["mover_cells"] == 0 and f["mover_called_obstacle"] is None


def test_pipeline_bench_retimes_frames_and_summarises_per_minute():
    import numpy as np
    from test_runtime import scan

    from common.codec import decode, encode, restamp
    from deploy.bench_pipeline import per_minute

    f = decode(restamp(encode(scan(3)), 100, 10_000_000_000))  # what the looped feed sends
    assert f.seq == 103 and f.stamp_ns == 3 * 100_000_000 + 10_000_000_000
    np.testing.assert_array_equal(f.points, scan(3).points)
    at = [0.5 * i for i in range(244)]  # a score every 0.5 s for 2 min + a 2 s drain; the second minute's are slower
    lat = [100.0 if t < 60 else 300.0 for t in at]
    res = {"a": [(10.0, 5.0, 100.0), (70.0, 7.0, 120.0), (121.0, 9.0, 130.0)], "b": [(20.0, 10.0, 50.0)]}
    rows = per_minute(at, lat, res, 120.0)
    # the drain (after 120 s) counts in the last minute, its scores and its resource samples alike
    assert [r["rss_mb_total"] for r in rows] == [150.0, 130.0] and [r["n"] for r in rows] == [120, 124]
    assert [r["latency_ms_p95"] for r in rows] == [100.0, 300.0]
    assert rows[0]["cpu_pct"] == {"a": 5.0, "b": 10.0} and rows[1]["cpu_pct"] == {"a": 8.0} and rows[0]["cpu_pct_total"] == 15.0


def test_pipeline_bench_capacity_turns_cpu_percent_into_ms_per_scan_and_the_chain():
    from deploy.bench_pipeline import CHAIN, capacity, odometry_cores

    cpu = {"router": 0.2, "camera_calibration": 18.0, "lidar_odometry": 44.0, "fusion": 12.0, "map_keeper": 18.0,
           "grid_publisher": 36.0, "path_scorer": 5.0, "replay": None}
    assert odometry_cores({}, 2) == 2 and odometry_cores({"lidar_odometry": {"max_num_threads": 1}}, 2) == 1
    assert odometry_cores({"lidar_odometry": {"max_num_threads": 8}}, 2) == 2
    cap = capacity(cpu, rate_hz=10.0, cpus=2, cores={"lidar_odometry": 2})
    assert cap["cpu_ms_per_scan"]["lidar_odometry"] == 44.0 and cap["cpu_ms_per_scan"]["grid_publisher"] == 36.0
    assert "replay" not in cap["cpu_ms_per_scan"]  # a process without samples
    assert cap["cpu_pct_total"] == 133.2 and cap["cpu_pct_available"] == 200
    # the odometry's KISS-ICP threads share its scan over both cores; the other stages are one core each
    assert cap["chain"] == list(CHAIN) and cap["chain_cpu_ms_per_scan"] == 44.0 / 2 + 12 + 18 + 36 + 5
    one_thread = capacity(cpu, rate_hz=10.0, cpus=2)  # every stage on one core: the odometry's CPU counts whole
    assert one_thread["chain_cpu_ms_per_scan"] == 44.0 + 12 + 18 + 36 + 5
    at20 = capacity(cpu, rate_hz=20.0, cpus=2, cores={"lidar_odometry": 2})  # twice the rate: half the work per scan
    assert at20["cpu_ms_per_scan"]["fusion"] == 6.0 and at20["chain_cpu_ms_per_scan"] == cap["chain_cpu_ms_per_scan"] / 2
    part = capacity({"fusion": 10.0, "map_keeper": 20.0}, rate_hz=10.0, cpus=4)  # --services subset
    assert part["chain"] == ["fusion", "map_keeper"] and part["chain_cpu_ms_per_scan"] == 30.0


def test_pipeline_bench_counts_scans_that_never_reached_the_odometry():
    from deploy.bench_pipeline import scans_lost_before_odometry

    # gaps inside the received seqs are already the odometry's own dropped count: not counted twice
    assert scans_lost_before_odometry(1201, {"received": 998, "dropped": 203}) == 0
    # the last 19 never arrived: no seq gap shows them
    assert scans_lost_before_odometry(1201, {"received": 1182, "dropped": 0}) == 19
    assert scans_lost_before_odometry(1201, None) == 0  # a run without the odometry


def test_trajectory_metrics_see_a_tilted_world_and_a_lagging_start():
    import numpy as np

    from common.geometry import make_T, rot_rpy
    from common.metrics import trajectory_metrics

    truth = np.stack([make_T(None, [0.5 * k, 0.0, 0.0]) for k in range(41)])  # 20 m along x
    tilt = make_T(rot_rpy(0.0, np.radians(6.0), 0.0))  # the estimate's world pitched 6°
    lag = np.stack([make_T(None, [max(0.5 * k - 0.6, 0.0) if k < 5 else 0.5 * k - 0.6, 0, 0]) for k in range(41)])
    est = np.einsum("ij,njk->nik", tilt, lag)
    m = trajectory_metrics(est, truth)
    assert abs(m["tilt_deg"] - 6.0) < 1e-6
    assert 0.55 < m["ate_rmse_m"] < 0.6 and abs(m["end_error_m"] - 0.6) < 1e-9
    assert abs(m["end_error_pct"] - 3.0) < 1e-6
    assert m["drift_pct"] < 1.0 and m["segments"] > 0  # the lag is at the start: segments after it see none
    assert trajectory_metrics(truth, truth)["tilt_deg"] == 0.0


def test_pipeline_bench_loops_each_key_on_from_its_own_count(tmp_path):
    """The looped feed shifts each key's seq by that key's own count per pass: one offset for all
    (the IMU's, ten times the scans' count) left a seq gap per pass in the scans, counted as dropped."""
    from test_runtime import scan

    from common.keys import Keys
    from common.recording import RecordingWriter
    from deploy.bench_pipeline import LoopFeeder

    keys, rec = Keys("r1"), tmp_path / "rec.mcap"
    with RecordingWriter(rec) as w:
        for i in range(10):
            w.write(keys.topic("ext_imu"), scan(i, n=10))  # any frame: the feed reads headers only
            if i % 5 == 0:
                w.write(keys.topic("lidar_scan"), scan(i // 5, n=10))
    assert LoopFeeder(rec, 1.0).dseq == {keys.topic("ext_imu"): 10, keys.topic("lidar_scan"): 2}
