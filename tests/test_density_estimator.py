"""The density estimator: its core (converges, rejects outliers, keeps its bounds), the segment cutter
and the footprint areas, and `tta run density_estimator` as a real process over a real router."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import zenoh
from conftest import status_of, wait_for, wait_service

from common.codec import decode, encode
from common.config import CLASS_NAMES, PAPER_CLASSES, PLANTS
from common.frames import DensityEstimate, DensitySegment, Grid, Pose, Twist
from services.density_estimator.core import DensityEstimator, EstimatorSettings, Segment
from services.density_estimator.segments import SegmentCutter, footprint_areas

TABLE = np.array([c.density_kg_m2 for c in PAPER_CLASSES])
ADAPT = np.array([c.macro == PLANTS for c in PAPER_CLASSES])
G, V = CLASS_NAMES.index("Grass"), CLASS_NAMES.index("Vegetation")
TRUE = {G: 42.0, V: 78.0}


def _segments(n, rng, noise=0.015, mass=250.0):
    """Synthetic segments: random footprint shares of Grass / Vegetation, alpha from the true densities."""
    out = []
    for _ in range(n):
        a = np.zeros(len(CLASS_NAMES))
        kind = rng.integers(3)
        if kind == 0:
            a[G] = rng.uniform(0.3, 0.96)
        elif kind == 1:
            a[V] = rng.uniform(0.3, 0.96)
        else:
            a[G], a[V] = rng.uniform(0.1, 0.4), rng.uniform(0.1, 0.5)
        alpha = math.exp(-(TRUE[G] * a[G] + TRUE[V] * a[V]) / mass) * (1 + rng.normal(0, noise))
        out.append(Segment(a, 0.0, 1.5, 1.5 * alpha, 0.0, 1.5))
    return out


def _est(**kw):
    return DensityEstimator(CLASS_NAMES, TABLE, ADAPT, EstimatorSettings(**kw))


def test_converges_on_synthetic_segments_from_the_table_prior():
    est = _est()
    rng = np.random.default_rng(1)
    for seg in _segments(120, rng):
        assert est.update(seg) == ""
    d = est.densities()
    assert abs(d[G] - TRUE[G]) / TRUE[G] < 0.1 and abs(d[V] - TRUE[V]) / TRUE[V] < 0.1, d
    assert est.confident()[[G, V]].all() and not est.confident()[~ADAPT].any()
    np.testing.assert_array_equal(d[~ADAPT], TABLE[~ADAPT])  # ¬Plants never adapt
    eff = est.effective()
    assert eff[G] == d[G] and (eff[~ADAPT] >= TABLE[~ADAPT]).all()
    # the sd shrinks with evidence and says how far off it may be
    assert (est.sd()[[G, V]] < 5.0).all() and (est.sd()[~ADAPT] == 0).all()


def test_rejects_stops_slips_bumps_and_inconsistent_segments_and_one_cannot_move_it_far():
    est = _est()
    rng = np.random.default_rng(2)
    for seg in _segments(60, rng):
        est.update(seg)
    before = est.densities().copy()
    a = np.zeros(len(CLASS_NAMES))
    a[G] = 0.9
    assert est.update(Segment(a, 0.0, 0.0, 0.0)) == "stop"
    assert est.update(Segment(a, 0.0, 1.5, 0.2)) == "alpha_low"        # wheel slip: 13 % of the speed
    assert est.update(Segment(a, 0.0, 1.5, 1.7)) == "alpha_high"       # a bump pushed it
    assert est.update(Segment(a, 0.0, 1.5, 1.5 * 0.55)) == "gated"     # plausible alpha, far off the belief
    assert est.update(Segment(a, 0.5, 1.5, 1.4)) == "other_cells"      # half the footprint over ¬Plants/unknown
    assert est.update(Segment(a, 0.0, 1.5, 1.4, cmd_change=0.5)) == "command_changed"
    assert est.update(Segment(np.zeros(len(CLASS_NAMES)), 0.0, 1.5, 1.5)) == "bare"
    np.testing.assert_array_equal(est.densities(), before)
    assert sum(est.rejected.values()) == 7 and est.used == 60


def test_bounds_hold_on_a_fresh_estimate_and_the_state_round_trips(tmp_path):
    est = _est(max_step_frac=0.25)
    a = np.zeros(len(CLASS_NAMES))
    a[G] = 0.96
    # a fresh estimate (no gate yet): one segment claiming 2.5x the speed loss moves Grass by <= 25 % + 1
    assert est.update(Segment(a, 0.0, 1.5, 1.5 * math.exp(-200.0 * 0.96 / 250.0))) == ""
    assert est.densities()[G] <= 20.0 * 1.25 + 1.0 + 1e-9
    # segments faster than free driving (alpha ~1.04) would make the density negative: it stops at min_kg_m2
    est2 = _est(gate_after=10**6, max_step_frac=10.0)
    for _ in range(50):
        est2.update(Segment(a, 0.0, 1.5, 1.5 * 1.04))
    assert est2.densities()[G] == pytest.approx(1.0)
    # the state persists and loads only for the same table
    p = tmp_path / "s.json"
    p.write_text(json.dumps(est.state()))
    est3 = _est()
    assert est3.load(json.loads(p.read_text())) and est3.densities()[G] == est.densities()[G]
    other = DensityEstimator(CLASS_NAMES, TABLE * 2, ADAPT)
    assert not other.load(json.loads(p.read_text())) and other.densities()[G] == 40.0
    est.frozen = True
    assert est.update(Segment(a, 0.0, 1.5, 1.2)) == "frozen"


def test_footprint_areas_and_segment_cutter():
    cls = np.full((40, 40), CLASS_NAMES.index("Track"), np.float32)
    dens = np.zeros((40, 40), np.float32)
    cls[:, 20:], dens[:, 20:] = G, 10.0                 # grass on x >= 0 (origin -2, 0.1 m cells)
    cls[30:, :], dens[30:, :] = CLASS_NAMES.index("Obstacle"), 2400.0  # y >= 1: an obstacle strip
    known = np.ones((40, 40), np.float32)
    known[:, :5] = 0                                     # x < -1.5 unknown
    o = np.array([-2.0, -2.0])
    # a footprint 1.2 x 0.8 centred at x = 0: half on grass
    a, other, unknown = footprint_areas(cls, dens, known, o, 0.1, np.array([[0.0, 0.0, 0.0]]), ADAPT, 1.2, 0.8)
    assert a[G] == pytest.approx(0.48) and other == 0 and a[V] == 0
    # rotated 90°: 0.8 along x, all of it ... half on grass again
    a, _, _ = footprint_areas(cls, dens, known, o, 0.1, np.array([[0.0, 0.0, np.pi / 2]]), ADAPT, 1.2, 0.8)
    assert a[G] == pytest.approx(0.48)
    a, other, unknown = footprint_areas(cls, dens, known, o, 0.1, np.array([[-1.2, 0.0, 0.0]]), ADAPT, 1.2, 0.8)
    assert a[G] == 0 and other == pytest.approx(0.24) == unknown  # the unknown strip
    a, other, unknown = footprint_areas(cls, dens, known, o, 0.1, np.array([[1.0, 1.0, 0.0]]), ADAPT, 1.2, 0.8)
    assert a[G] == pytest.approx(0.48) and other == pytest.approx(0.48)  # the obstacle strip does not adapt

    cut = SegmentCutter(1.0)
    cut.command(0, 1.5)
    segs = [s for k in range(25) if (s := cut.pose(k * 100_000_000, np.array([1.2 * k * 0.1, 0.0, 0.0])))]
    assert len(segs) == 2 and segs[0].v_meas_m_s == pytest.approx(1.2) and segs[0].v_cmd_m_s == 1.5
    cut.command(2_500_000_000, 0.0)  # a commanded stop
    segs = [s for k in range(25, 36) if (s := cut.pose(k * 100_000_000, np.array([3.0, 0.0, 0.0])))]
    assert len(segs) == 1 and segs[0].cmd_change > 0.1
    assert cut.pose(3_600_000_000 + 2_000_000_000, np.zeros(3)) is None and cut.dropped == 1  # a 2 s gap



def test_measured_speed_is_not_inflated_by_pose_jitter_and_follows_turns():
    """Over 1 s segments of 10 Hz poses with 2 cm of jitter, the sum of every step reads ~+1.8 % fast (a
    density ~15 % low at alpha 0.88); the 0.5 s chords stay within 0.5 %, straight or on a 3 m turn."""
    from services.density_estimator.segments import path_length

    rng = np.random.default_rng(4)
    t = np.arange(11) * 100_000_000
    for radius in (np.inf, 3.0):
        chords, steps = [], []
        for _ in range(400):
            s = 1.5 * t * 1e-9
            xy = (np.column_stack([s, np.zeros_like(s)]) if np.isinf(radius)
                  else radius * np.column_stack([np.sin(s / radius), 1 - np.cos(s / radius)]))
            noisy = xy + rng.normal(0, 0.02, xy.shape)
            chords.append(path_length(t, noisy, 0.5) / 1.5)
            steps.append(np.linalg.norm(np.diff(noisy, axis=0), axis=1).sum() / 1.5)
        assert abs(np.mean(chords) - 1) < 0.005, radius
        assert np.mean(steps) - 1 > 0.012  # what the sum of every step would have measured
    cut = SegmentCutter(1.0)
    cut.command(0, 1.5)
    seg = next(s for k in range(12) if (s := cut.pose(k * 100_000_000, np.array([0.15 * k + 0.02 * (k % 2), 0.0, 0.0]))))
    assert seg.length_m == pytest.approx(1.5) and seg.v_meas_m_s == pytest.approx(1.5)  # the zig-zag is not driven

def test_footprint_areas_borrow_neighbouring_evidence():
    """An unclassified raised column takes the class mix of the columns with evidence within the radius."""
    n = 40
    cls = np.full((n, n), -1.0, np.float32)
    dens = np.zeros((n, n), np.float32)
    known = np.ones((n, n), np.float32)
    classified = np.ones((n, n), np.float32)
    o = np.array([-2.0, -2.0])
    cls[:, 20:22], dens[:, 20:22] = V, 20.0            # x in [0, 0.2): a crop row's front, seen by the camera
    dens[:, 22:26], classified[:, 22:26] = 250.0, 0.0   # x in [0.2, 0.6): its hidden rest, no spectra
    pose = np.array([[0.3, 0.0, 0.0]])                  # footprint x in [-0.3, 0.9): 0.2 + 0.4 m of the row
    a, other, unknown = footprint_areas(cls, dens, known, o, 0.1, pose, ADAPT, 1.2, 0.8, classified)
    assert a[V] == pytest.approx(0.16) and other == pytest.approx(0.32) and unknown == 0
    got: list = []
    a, other, _ = footprint_areas(cls, dens, known, o, 0.1, pose, ADAPT, 1.2, 0.8, classified, fill_radius_m=0.2,
                                  borrowed=got)
    assert a[V] == pytest.approx(0.16 + 0.16) and other == pytest.approx(0.16)  # x in [0.4, 0.6): too far
    assert got == [pytest.approx(0.16)]
    a, other, _ = footprint_areas(cls, dens, known, o, 0.1, pose, ADAPT, 1.2, 0.8, classified, fill_radius_m=0.5)
    assert a[V] == pytest.approx(0.48) and other == 0
    # a solid column (the grid's geometric cue) borrows nothing
    d2 = dens.copy()
    d2[:, 22:26] = 2400.0
    a, other, _ = footprint_areas(cls, d2, known, o, 0.1, pose, ADAPT, 1.2, 0.8, classified, fill_radius_m=0.5,
                                  fill_max_kg_m2=1000.0)
    assert a[V] == pytest.approx(0.16) and other == pytest.approx(0.32)
    # neighbours half ¬Plants: half the borrowed area stays other
    cls[:20, 20:22], dens[:20, 20:22] = CLASS_NAMES.index("Obstacle"), 2400.0
    a, other, _ = footprint_areas(cls, dens, known, o, 0.1, np.array([[0.3, 0.0, np.pi / 2]]), ADAPT, 1.2, 0.8,
                                  classified, fill_radius_m=0.3)
    assert 0 < a[V] < 0.48 and other > 0
    # a cell the map knows only from the robot's trail (classified 0, density 0) is unknown, not bare
    classified[:, :20], dens[:, :20] = 0.0, 0.0
    a, other, unknown = footprint_areas(cls, dens, known, o, 0.1, np.array([[-1.0, 0.0, 0.0]]), ADAPT, 1.2, 0.8,
                                        classified, fill_radius_m=0.5)
    assert a.sum() == 0 and other == pytest.approx(0.96) == unknown

def _grid(seq: int) -> Grid:
    cls = np.full((200, 200), G, np.float32)
    dens = np.full((200, 200), 10.0, np.float32)
    # stamped after the drive: its map data covers every segment (they wait for a grid of their time)
    return Grid(robot="r1", seq=seq, stamp_ns=10**12 + seq, frame_id="world", origin_xy=np.array([-10.0, -10.0]),
                resolution_m=0.1, layers={"class": cls, "density_kg_m2": dens, "known": np.ones_like(cls)},
                robot_xy_yaw=np.zeros(3))


def test_service_learns_over_zenoh_publishes_persists_and_rejects_bad_input(spawn, session, tmp_path):
    """Poses through grass at 1.5 m/s commanded, measured exp(-35*0.96/250) of it: Grass goes to ~35 kg/m²,
    the estimate persists in data_dir and a restart loads it; a bad frame is counted, the service goes on."""
    data = tmp_path / "est"
    proc = spawn("run", "density_estimator", "--opt", f"data_dir={data}", "--opt", "segment_s=0.5",
                 "--opt", "save_every_s=0.1")
    wait_service(session, "density_estimator", timeout=60)
    est: list[DensityEstimate] = []
    segs: list[DensitySegment] = []
    session.declare_subscriber("tta/r1/density/estimate", zenoh.handlers.Callback(
        lambda s: est.append(decode(s.payload.to_bytes(), DensityEstimate)), indirect=False))
    session.declare_subscriber("tta/r1/density/segments", zenoh.handlers.Callback(
        lambda s: segs.append(decode(s.payload.to_bytes(), DensitySegment)), indirect=False))
    pubs = {k: session.declare_publisher(f"tta/r1/{k}", congestion_control=zenoh.CongestionControl.BLOCK)
            for k in ("grid", "cmd/vel", "odom/pose")}
    pubs["grid"].put(encode(_grid(0)))
    alpha = math.exp(-35.0 * 0.96 / 250.0)
    pubs["odom/pose"].put(b"\x00junk")
    wait_for(lambda: (status_of(session, "density_estimator") or {}).get("rejected", 0) >= 1, 10)
    for k in range(160):
        t = k * 100_000_000
        if k % 10 == 0:
            pubs["cmd/vel"].put(encode(Twist(robot="r1", seq=k, stamp_ns=t, frame_id="base_link",
                                             linear_m_s=np.array([1.5, 0, 0]), angular_rad_s=np.zeros(3))))
        T = np.eye(4)
        T[0, 3] = -8.0 + 1.5 * alpha * k * 0.1 + 0.3  # the LiDAR is 0.3 m ahead of base_link
        pubs["odom/pose"].put(encode(Pose(robot="r1", seq=k, stamp_ns=t, frame_id="world", T_world_lidar=T)))
    assert wait_for(lambda: len(segs) >= 30 and est and est[-1].segments_used >= 25, 20), (
        len(segs), status_of(session, "density_estimator"), proc.log())
    last = est[-1]
    g = last.class_names.index("Grass")
    assert abs(last.density_kg_m2[g] - 35.0) < 3.5, last.density_kg_m2
    assert last.density_kg_m2[last.class_names.index("Obstacle")] == 2400.0
    assert segs[3].alpha == pytest.approx(alpha, rel=1e-3) and segs[3].area_m2[g] == pytest.approx(0.96)
    st = status_of(session, "density_estimator")
    assert st["rejected"] >= 1 and st["extra"]["learn_ms_max"] < 50
    assert wait_for(lambda: (data / "density_estimate.json").is_file(), 5)
    proc.stop()
    saved = json.loads((data / "density_estimate.json").read_text())
    assert abs(saved["mean"][0] - last.density_kg_m2[g]) < 1.0
    proc2 = spawn("run", "density_estimator", "--opt", f"data_dir={data}", "--opt", "freeze=true")
    assert proc2.wait_log("estimate_loaded", 60), proc2.log()
    n = len(est)
    assert wait_for(lambda: len(est) > n + 1, 10)
    assert est[-1].frozen and abs(est[-1].density_kg_m2[g] - last.density_kg_m2[g]) < 1.0


def test_map_keeper_hook_takes_only_confident_vegetation_densities():
    """With learned_densities the keeper's Eq. 4 takes confident Plants estimates; ¬Plants never move."""
    from common.config import TtaConfig
    from services.map_keeper.node import MapKeeperService

    svc = MapKeeperService(TtaConfig(), {"learned_densities": True})
    assert "density" in svc.inputs
    svc.setup()
    n = len(CLASS_NAMES)
    d = TABLE.copy()
    d[G], d[V] = 37.0, 81.0
    d[CLASS_NAMES.index("Obstacle")] = 5.0  # a (bad) estimate for a class that must not adapt
    conf = np.zeros(n, np.uint8)
    conf[G] = conf[CLASS_NAMES.index("Obstacle")] = 1  # Vegetation not confident yet
    svc.on_frame("density", DensityEstimate(robot="r1", seq=0, stamp_ns=1, frame_id="world", class_names=list(CLASS_NAMES),
                                            density_kg_m2=d, sd_kg_m2=np.zeros(n), table_kg_m2=TABLE, area_m2=np.zeros(n),
                                            confident=conf))
    got = svc.keeper.map.class_density_kg_m2
    assert got[G] == 37.0 and got[V] == 20.0 and got[CLASS_NAMES.index("Obstacle")] == 2400.0
    assert svc.learned_updates == 1
    # a voxel already sent with grass evidence goes out again (at the next tick) with the new price
    from common.frames import DensityCloud
    p = np.zeros((1, n), np.float32)
    p[0, G] = 1.0
    svc.keeper.ingest(DensityCloud(robot="r1", seq=0, stamp_ns=2, frame_id="world", points=np.array([[1.05, 1.05, 0.55]], np.float32),
                                   density_kg_m2=np.array([37.0], np.float32), class_prob=p, class_names=list(CLASS_NAMES),
                                   index=np.zeros(1, np.float32), in_fov=np.ones(1, bool), T_world_lidar=np.eye(4)))
    svc.keeper.take_changes()
    svc._since_update = 0
    d[G] = 44.0
    svc.on_frame("density", DensityEstimate(robot="r1", seq=1, stamp_ns=3, frame_id="world", class_names=list(CLASS_NAMES),
                                            density_kg_m2=d, sd_kg_m2=np.zeros(n), table_kg_m2=TABLE, area_m2=np.zeros(n),
                                            confident=conf))
    view, _ = svc.keeper.take_changes()
    assert svc._since_update == 1 and len(view) == 1 and view.density_kg_m2[0] == 44.0


def test_bench_selfcal_kind_table():
    """Segments go to the true kind under most of their footprint; the grid's and the estimator's areas add up per kind."""
    from common.frames import DensitySegment, Grid
    from deploy.bench_selfcal import kind_table

    n = 100
    cls = np.full((20, n), -1.0, np.float32)
    cls[:, 20:40] = G                                     # x in [2, 4): tall grass
    cls[:, 60:80] = V                                     # x in [6, 8): crop
    truth = Grid(robot="r1", seq=0, stamp_ns=0, frame_id="world", origin_xy=np.array([0.0, -1.0]), resolution_m=0.1,
                 layers={"class": cls}, robot_xy_yaw=np.zeros(3))
    path = np.column_stack([np.arange(0.0, 10.01, 0.5), np.zeros(21)])
    regions = [{"kind": "tall_grass", "s_m": [2.0, 4.0]}, {"kind": "crop", "s_m": [6.0, 8.0]}]

    def pose(x):
        T = np.eye(4)
        T[0, 3] = x
        return T

    poses = [(k * 100_000_000, pose(0.1 * k)) for k in range(101)]
    area = np.zeros(len(CLASS_NAMES))
    area[V] = 0.9
    raised = area.copy()

    def seg(t0, t1, used, reason=""):
        return DensitySegment(robot="r1", seq=0, stamp_ns=t1, frame_id="world", t0_ns=t0, class_names=CLASS_NAMES,
                              area_m2=area, other_area_m2=0.05, raised_m2=raised, alpha=0.9, v_cmd_m_s=1.0,
                              v_meas_m_s=0.9, length_m=1.0, used=used, reason=reason)

    segs = [seg(2_600_000_000, 3_400_000_000, True), seg(6_600_000_000, 7_400_000_000, False, "gated"),
            seg(9_000_000_000, 9_900_000_000, False, "bare")]
    out = kind_table(truth, poses, path, regions, segs, 1.2, 0.8)
    assert set(out) == {"tall_grass", "crop", "none"}
    assert out["tall_grass"]["truth_m2"] == {"Grass": pytest.approx(0.96)} and out["tall_grass"]["used"] == 1
    assert out["tall_grass"]["grid_raised_m2"] == {"Vegetation": 0.9}  # the grid called the grass Vegetation
    assert out["crop"]["truth_m2"] == {"Vegetation": pytest.approx(0.96)} and out["crop"]["reasons"] == {"gated": 1}
    assert out["none"]["truth_m2"] == {} and out["none"]["other_m2"] == 0.05
