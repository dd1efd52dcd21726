"""Map keeper: voxel fusion math, eviction, the durable store (log + snapshot, torn records), and the
real `tta run map_keeper` process killed with SIGKILL mid-stream and restarted on the same data dir."""
from __future__ import annotations

import signal
import time

import numpy as np
import pytest
import zenoh
from conftest import status_of, wait_service

from common.codec import decode, encode
from common.config import CLASS_NAMES, PAPER_CLASSES
from common.frames import DensityCloud, MapUpdate
from common.geometry import make_T
from common.voxel_index import pack_ijk, unpack_keys
from services.map_keeper.keeper import CloudRejected, KeeperSettings, MapKeeper
from services.map_keeper.store import HEADER, MapStore
from services.map_keeper.voxels import (
    UNKNOWN_CLASS,
    VoxelMap,
    aggregate,
    logit,
    sigmoid,
)

C = len(CLASS_NAMES)
GRASS, TRACK = CLASS_NAMES.index("Grass"), CLASS_NAMES.index("Track")


def cloud(points, density, plants_p=None, seq=0, stamp_ns=None, frame_id="world", T=None, in_fov=None) -> DensityCloud:
    """A DensityCloud whose class probabilities split ``plants_p`` onto Grass and the rest onto Track."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    n = len(pts)
    p = np.full(n, 0.5, np.float32) if plants_p is None else np.broadcast_to(np.float32(plants_p), (n,)).astype(np.float32)
    cp = np.zeros((n, C), np.float32)
    cp[:, GRASS], cp[:, TRACK] = p, 1 - p
    return DensityCloud(robot="r1", seq=seq, stamp_ns=seq * 100_000_000 if stamp_ns is None else stamp_ns, frame_id=frame_id,
                        points=pts, density_kg_m2=np.broadcast_to(np.float32(density), (n,)).astype(np.float32),
                        class_prob=cp, class_names=list(CLASS_NAMES), index=np.zeros(n, np.float32),
                        in_fov=np.ones(n, bool) if in_fov is None else np.asarray(in_fov, bool),
                        T_world_lidar=np.eye(4) if T is None else T)


def keeper(tmp_path=None, **kw) -> MapKeeper:
    """A keeper; free-space clearing off unless asked for (these clouds are random points around a
    sensor at the origin, whose beams would clear each other: tests/test_map_clearing.py tests it)."""
    kw.setdefault("clearing", False)
    return MapKeeper(KeeperSettings(**kw), list(PAPER_CLASSES), str(tmp_path) if tmp_path else None)


def one_voxel(k: MapKeeper, xyz=(0.05, 0.05, 0.05)):
    v = k.map.lookup(pack_ijk(np.floor(np.array([xyz]) / k.map.voxel_size_m).astype(np.int64)))
    assert len(v) == 1
    return v


# --- voxel math ---------------------------------------------------------------------------------


def test_keys_round_trip_negative_and_far_indices():
    ijk = np.array([[0, 0, 0], [-1, -2, -3], [99_999, -99_999, 500], [-(1 << 20), (1 << 20) - 1, 7]])
    np.testing.assert_array_equal(unpack_keys(pack_ijk(ijk)), ijk)
    assert np.all(np.diff(pack_ijk(np.array([[-1, 5, 5], [0, -5, -5], [1, 0, 0]]))) > 0)  # ordered by i first


def test_hits_max_and_mean_density_accumulate_over_clouds():
    k = keeper()
    k.ingest(cloud([[0.01, 0.02, 0.03], [0.05, 0.05, 0.05]], [20.0, 2400.0][0], seq=0))
    k.ingest(cloud([[0.09, 0.09, 0.09]], 2400.0, seq=1))
    k.ingest(cloud([[0.02, 0.08, 0.01], [0.04, 0.04, 0.04]], 100.0, seq=2))
    v = one_voxel(k)
    assert v.hits[0] == 5
    assert v.density_max_kg_m2[0] == pytest.approx(2400.0)
    assert v.density_mean_kg_m2[0] == pytest.approx((20 + 20 + 2400 + 100 + 100) / 5, rel=1e-6)
    assert v.last_seen_ns[0] == 200_000_000
    assert len(k.map) == 1


def test_plants_probability_is_fused_in_log_odds_and_one_noisy_view_does_not_flip_it():
    k = keeper()
    # one cloud = one observation, whatever the number of points in the voxel
    k.ingest(cloud([[0.05, 0.05, 0.05]] * 10, 20.0, plants_p=0.8, seq=0))
    assert one_voxel(k).p_plants[0] == pytest.approx(0.8, abs=1e-6)
    k.ingest(cloud([[0.05, 0.05, 0.05]], 20.0, plants_p=0.8, seq=1))
    assert one_voxel(k).p_plants[0] == pytest.approx(sigmoid(2 * logit(0.8)), abs=1e-6)
    for s in range(2, 6):
        k.ingest(cloud([[0.05, 0.05, 0.05]], 20.0, plants_p=0.8, seq=s))
    assert one_voxel(k).p_plants[0] == pytest.approx(sigmoid(4.0), abs=1e-6)  # clamped at +4
    k.ingest(cloud([[0.05, 0.05, 0.05]], 2400.0, plants_p=0.0, seq=6))  # a confident "not plants" view
    v = one_voxel(k)
    assert v.p_plants[0] == pytest.approx(sigmoid(4.0 + logit(0.1)), abs=1e-6)  # observation clipped to 0.1
    assert v.p_plants[0] > 0.8 and v.class_id[0] == GRASS
    # points without a spectrum add hits and density but no Plants evidence
    k.ingest(cloud([[0.05, 0.05, 0.05]], 2400.0, plants_p=0.0, seq=7, in_fov=[False]))
    assert one_voxel(k).p_plants[0] == pytest.approx(v.p_plants[0]) and one_voxel(k).hits[0] == v.hits[0] + 1


def test_voxel_never_seen_with_a_spectrum_has_unknown_class_and_even_odds():
    k = keeper()
    k.ingest(cloud([[1.0, 1.0, 0.0]], 2400.0, plants_p=1.0, in_fov=[False]))
    v = one_voxel(k, (1.0, 1.0, 0.0))
    assert v.class_id[0] == UNKNOWN_CLASS and v.p_plants[0] == pytest.approx(0.5)


def test_lidar_frame_clouds_are_placed_with_their_pose():
    k = keeper()
    T = make_T(None, [10.0, -5.0, 1.0])
    k.ingest(cloud([[0.05, 0.05, 0.05]], 20.0, frame_id="lidar", T=T))
    assert one_voxel(k, (10.05, -4.95, 1.05)).hits[0] == 1


def test_bad_clouds_are_rejected_and_leave_the_map_untouched():
    k = keeper()
    k.ingest(cloud([[0.05, 0.05, 0.05], [1, 1, 1]], 20.0))
    before = {n: a.copy() for n, a in k.map.state().items()}
    good = cloud([[2.0, 2.0, 0.0]], 20.0, seq=1)
    nan_pts = good.model_copy(update={"points": np.array([[np.nan, 0, 0]], np.float32)})
    nan_d = good.model_copy(update={"density_kg_m2": np.array([np.nan], np.float32)})
    far = cloud([[20_000.0, 0.0, 0.0]], 20.0, seq=1)
    far_pose = cloud([[1.0, 0, 0]], 20.0, seq=1, frame_id="lidar", T=make_T(None, [0, 15_000.0, 0]))
    no_pose = good.model_copy(update={"T_world_lidar": None})
    bad_frame = good.model_copy(update={"frame_id": "camera"})
    fields = []
    for bad in (nan_pts, nan_d, far, far_pose, no_pose, bad_frame):
        with pytest.raises(CloudRejected) as e:
            k.ingest(bad)
        fields.append(e.value.field)
    assert fields == ["points", "density_kg_m2", "points", "points", "T_world_lidar", "frame_id"]
    after = k.map.state()
    for n in before:
        np.testing.assert_array_equal(after[n], before[n])
    assert k.counters.accepted == 1 and sum(k.counters.rejected.values()) == 6


def test_a_map_within_its_reserve_never_copies_its_columns_and_counts_only_the_slots_it_used():
    """Growing by doubling copied every column in one cloud's handler (docs/benchmarks.md §8):
    below VoxelMap.RESERVE the columns must stay the same arrays, and map_bytes (nbytes) must count
    the slots used, not the reserved address space."""
    rng = np.random.default_rng(2)
    m = VoxelMap(0.1, C)
    cols = {k: id(a) for k, a in m._cols.items()}
    assert m.nbytes < 1 << 20  # an empty map: no 200 MB for its reserve
    for step in range(20):
        pts = rng.uniform(-30, 30, (20_000, 3))
        m.apply(aggregate(pts, np.ones(len(pts), np.float32), np.full(len(pts), 0.5, np.float32),
                          np.full((len(pts), C), 1.0 / C, np.float32), np.ones(len(pts), bool), step, 0.1))
    assert len(m) > 300_000 and m.capacity == VoxelMap.RESERVE
    assert {k: id(a) for k, a in m._cols.items()} == cols
    assert m.slots_used == len(m) and m.nbytes < (m.bytes_per_voxel + 8) * len(m)


@pytest.mark.parametrize("buffer_min", [32, 600, 10**9])
def test_the_key_index_with_its_side_buffer_matches_a_dictionary_of_voxels(buffer_min):
    """New voxels go to a side index merged into the main one now and then; inserts, lookups,
    removals, evictions and box queries must see one map whatever was merged when."""
    rng = np.random.default_rng(4)
    m = VoxelMap(0.1, C, capacity=256)  # far below the reserve: the columns grow (and copy) as well
    m.BUFFER_MIN = buffer_min  # 32: merged at almost every cloud; 10**9: only when a read needs it
    model: dict[int, list] = {}  # key -> [hits, dmax]
    buffered_lookups = 0
    for step in range(60):
        pts = rng.integers(-40, 40, (rng.integers(1, 200), 3)) * 0.1 + 0.05
        dens = rng.random(len(pts)).astype(np.float32) * 100
        d = aggregate(pts, dens, np.full(len(pts), 0.5, np.float32), np.full((len(pts), C), 1.0 / C, np.float32),
                      np.ones(len(pts), bool), step, 0.1)
        m.apply(d)
        for k, n, mx in zip(d.keys.tolist(), d.count.tolist(), d.dmax.tolist(), strict=True):
            h, old = model.get(k, [0, 0.0])
            model[k] = [h + n, max(old, mx)]
        if step % 7 == 3:  # remove a few present and absent keys
            gone = m.remove(np.array(rng.choice(list(model), 5).tolist() + [pack_ijk(np.array([[99, 99, 99]]))[0]]))
            for k in gone.tolist():
                model.pop(k)
        if step % 11 == 5:
            gone = m.evict(np.array([1.0, -1.0]), 3.0, None, None)
            for k in gone.tolist():
                model.pop(k)
        assert len(m) == len(model)
        probe = np.unique(np.concatenate([np.array(list(model), np.int64)[: 50], pack_ijk(rng.integers(-40, 40, (20, 3)))]))
        buffered_lookups += len(m.index.side_keys) > 0
        v = m.lookup(probe, assume_unique=True)
        got = {int(k): (int(h), float(x)) for k, h, x in zip(pack_ijk(v.ijk), v.hits, v.density_max_kg_m2, strict=True)}
        assert got == {k: (model[k][0], np.float32(model[k][1]).item()) for k in probe.tolist() if k in model}
    assert buffered_lookups > 0  # lookups did see keys still in the side index
    assert m.keys.tolist() == sorted(model) and len(m.index.side_keys) == 0
    box = m.in_box(np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))
    ijk = unpack_keys(np.array(sorted(model), np.int64))
    inside = ((ijk >= -10) & (ijk <= 10)).all(axis=1)
    assert pack_ijk(box.ijk).tolist() == np.array(sorted(model), np.int64)[inside].tolist()


def test_eviction_by_radius_keeps_memory_bounded_over_a_long_drive():
    k = keeper(radius_m=10.0, evict_every_s=0.5)
    rng = np.random.default_rng(0)
    sizes, caps = [], []
    for s in range(300):  # 300 clouds, 1 m apart: 300 m of road
        x = float(s)
        pts = np.column_stack([x + rng.uniform(-8, 8, 2000), rng.uniform(-8, 8, 2000), rng.uniform(0, 0.3, 2000)])
        k.ingest(cloud(pts, 20.0, seq=s))
        k.evict(np.array([x, 0.0]), s * 100_000_000)
        sizes.append(len(k.map))
        caps.append(k.map.slots_used)
    assert max(sizes[150:]) < 1.3 * max(sizes[50:100])  # flat, not growing with distance
    # evicted voxels' slots are reused: the storage in use stays at the live map's size
    assert caps[-1] < 1.3 * max(sizes[50:100]), "storage grew although voxels were evicted"
    ijk = unpack_keys(k.map.keys)
    centres = (ijk[:, :2] + 0.5) * 0.1
    assert np.hypot(centres[:, 0] - 299, centres[:, 1]).max() < 10.0 + 5.5  # last eviction ≤ 5 clouds ago
    assert k.map.bytes_per_voxel <= 64 + 12


def test_eviction_by_key_ranges_gives_exactly_the_voxels_beyond_the_radius():
    """evict() finds the circle with one key range per row of each index (main and side, unmerged)
    and tests only a rim exactly: it must evict exactly the voxels whose centre the direct test
    puts beyond the radius."""
    rng = np.random.default_rng(8)
    both = 0
    for trial in range(150):
        vs = float(rng.choice([0.05, 0.1, 0.2]))
        m = VoxelMap(vs, C)
        m.BUFFER_MIN = 10**9  # merged only where this test says
        n = int(rng.integers(0, 2000))
        ijk = np.unique(np.column_stack([rng.integers(-300, 300, n), rng.integers(-300, 300, n),
                                         rng.integers(-5, 5, n)]), axis=0)
        ijk = ijk[rng.permutation(len(ijk))]
        half = len(ijk) // 2
        for step, part in enumerate((ijk[:half], ijk[half:])):  # the first half in the main index (mostly),
            m.apply(aggregate((part + 0.5) * vs, np.ones(len(part), np.float32),  # the second in the side one
                              np.full(len(part), 0.5, np.float32), np.full((len(part), C), 1.0 / C, np.float32),
                              np.ones(len(part), bool), 1, vs))
            if step == 0 and trial % 3:
                m.index.merge()
        cx, cy = rng.uniform(-30, 30, 2)
        r = float(rng.choice([rng.uniform(0.01, 40.0), 10.0, 5.05]))
        keys = np.union1d(m.index.main_keys, m.index.side_keys)
        both += len(m.index.main_keys) > 0 and len(m.index.side_keys) > 0
        c = unpack_keys(keys).astype(np.int64)
        x, y = (c[:, 0] + 0.5) * vs - cx, (c[:, 1] + 0.5) * vs - cy
        want = keys[x * x + y * y > r * r]
        gone = m.evict(np.array([cx, cy]), r, None, None)
        assert gone.tolist() == want.tolist(), trial
        assert m.keys.tolist() == np.setdiff1d(keys, want).tolist()
    assert both > 40


def test_eviction_by_age_horizon():
    k = keeper(radius_m=0.0, horizon_s=1.0, evict_every_s=0.0)
    k.ingest(cloud([[0.0, 0.0, 0.0]], 20.0, seq=0, stamp_ns=0))
    k.ingest(cloud([[5.0, 0.0, 0.0]], 20.0, seq=1, stamp_ns=1_500_000_000))
    gone = k.evict(None, 1_500_000_000)
    assert len(gone) == 1 and len(k.map) == 1
    view, evicted = k.take_changes()
    assert len(evicted) == 1 and len(view) == 1


def test_take_changes_gives_the_current_state_of_every_changed_voxel_through_evictions_and_slot_reuse():
    """The changed voxels of one cloud come from the slots the map update returned (minus the
    voxels evicted since), those of several clouds from a search of the index: either way exactly
    the present voxels among those the clouds since the last call touched, with their current
    values, whatever evictions happened before, between or after the clouds (freed slots are
    handed to the next new voxels)."""
    rng = np.random.default_rng(21)
    k = keeper(radius_m=3.0, evict_every_s=0.0)
    fields = ("ijk", "hits", "density_max_kg_m2", "density_mean_kg_m2", "p_plants", "class_id", "last_seen_ns")
    seq, seen, evicted_back = 0, 0, 0
    paths = {"slots": 0, "slots minus evicted": 0, "search": 0}
    for step in range(60):
        touched, evicted = [], []
        for _ in range(int(rng.integers(1, 3))):  # one or two clouds per update
            centre = rng.uniform(-4, 4, 2)
            if rng.random() < 0.5:  # an eviction before this cloud
                evicted.append(k.evict(centre, seq * 100_000_000, force=True))
            pts = np.column_stack([rng.uniform(-3, 3, (300, 2)) + centre, rng.uniform(0, 1, 300)])
            k.ingest(cloud(pts, float(rng.uniform(0, 50)), plants_p=float(rng.uniform()), seq=seq))
            touched.append(np.unique(pack_ijk(np.floor(pts / 0.1).astype(np.int64))))
            seq += 1
        if rng.random() < 0.4:  # an eviction after the clouds
            evicted.append(k.evict(rng.uniform(-4, 4, 2), seq * 100_000_000, force=True))
        paths["search" if len(touched) > 1 else "slots" if k._changed[0][2] == k.map.removals else "slots minus evicted"] += 1
        view, gone = k.take_changes()
        want = k.map.lookup(np.unique(np.concatenate(touched)))
        ev = np.unique(np.concatenate(evicted)) if evicted else np.zeros(0, np.int64)
        assert gone.tolist() == ev[~np.isin(ev, k.map.keys)].tolist()  # evicted since, minus those back
        evicted_back += int(np.isin(ev, k.map.keys).sum())
        assert len(view) == len(want)
        seen += len(view)
        for f in fields:
            np.testing.assert_array_equal(getattr(view, f), getattr(want, f), err_msg=f"{f} at step {step}")
    assert min(paths.values()) > 5 and seen > 5000 and evicted_back > 5, paths  # every way was taken


def test_box_query_returns_exactly_the_voxels_inside():
    m = VoxelMap(0.1, C)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-5, 5, (5000, 3))
    m.apply(aggregate(pts, np.full(len(pts), 20.0), np.zeros(len(pts)), np.zeros((len(pts), C)), np.zeros(len(pts), bool), 0, 0.1))
    v = m.in_box(np.array([-1.0, -2.0, 0.0]), np.array([2.0, 1.0, 3.0]))
    centres = (v.ijk + 0.5) * 0.1
    assert len(v) > 100 and np.all(centres >= [-1.0, -2.0, 0.0]) and np.all(centres <= [2.1, 1.1, 3.1])
    all_c = (m.everything().ijk + 0.5) * 0.1
    inside = np.all((np.floor(all_c / 0.1) >= np.floor(np.array([-1.0, -2.0, 0.0]) / 0.1)) &
                    (np.floor(all_c / 0.1) <= np.floor(np.array([2.0, 1.0, 3.0]) / 0.1)), axis=1)
    assert inside.sum() == len(v)


# --- the store ------------------------------------------------------------------------------------


def drive(k: MapKeeper, n: int, start: int = 0):
    rng = np.random.default_rng(start)
    for s in range(start, start + n):
        pts = np.column_stack([s * 0.5 + rng.uniform(0, 3, 500), rng.uniform(0, 3, 500), rng.uniform(0, 1, 500)])
        k.ingest(cloud(pts, rng.uniform(0, 2400), plants_p=rng.uniform(), seq=s))


def assert_same_map(a: MapKeeper, b: MapKeeper):
    sa, sb = a.map.state(), b.map.state()
    for n in sa:
        np.testing.assert_array_equal(sa[n], sb[n], err_msg=n)


def test_log_and_snapshot_recover_the_same_map(tmp_path):
    a = keeper(tmp_path, radius_m=5.0, evict_every_s=0.0)
    drive(a, 10)
    a.evict(np.array([4.0, 1.0]))
    assert a.maybe_compact(force=True)
    drive(a, 10, start=10)
    a.evict(np.array([8.0, 1.0]))
    assert a.counters.acknowledged == 20
    b = keeper(tmp_path, radius_m=5.0)  # the first keeper was never closed: like a kill -9
    assert b.counters.recovered_clouds == 20 and b.store.counters.torn == 0
    assert_same_map(a, b)


def test_torn_last_record_is_skipped_with_a_log_line_and_appends_continue(tmp_path, caplog):
    a = keeper(tmp_path)
    drive(a, 5)
    log_file = a.store.log_path(a.store.gen)
    size = log_file.stat().st_size
    with open(log_file, "ab") as f:  # a record cut short by a crash: header says 4000 bytes, 100 follow
        f.write(HEADER.pack(4000, 0, 1) + b"x" * 100)
    with caplog.at_level("WARNING"):
        b = keeper(tmp_path)
    assert "torn_record skipped" in caplog.text and "reason=short_payload" in caplog.text
    assert b.counters.recovered_clouds == 5 and b.store.counters.torn == 1
    assert log_file.stat().st_size == size  # cut back to the last good record
    assert_same_map(a, b)
    drive(b, 2, start=5)
    b.close()
    c = keeper(tmp_path)
    assert c.counters.recovered_clouds == 7 and c.store.counters.torn == 0


def test_corrupt_record_crc_is_detected(tmp_path, caplog):
    a = keeper(tmp_path)
    drive(a, 3)
    p = a.store.log_path(a.store.gen)
    data = bytearray(p.read_bytes())
    data[-5] ^= 0xFF  # flip a byte inside the last record
    p.write_bytes(bytes(data))
    with caplog.at_level("WARNING"):
        b = keeper(tmp_path)
    assert b.counters.recovered_clouds == 2 and "reason=crc_mismatch" in caplog.text


def test_fsync_policies_acknowledge_only_durable_records(tmp_path):
    k = MapKeeper(KeeperSettings(fsync="interval", fsync_interval_s=3600), list(PAPER_CLASSES), str(tmp_path / "i"))
    drive(k, 3)
    assert k.counters.accepted == 3 and k.counters.acknowledged < 3
    k.tick()
    assert k.counters.acknowledged == 3 and k.store.counters.fsyncs >= 1
    with pytest.raises(ValueError):
        MapStore(tmp_path / "x", fsync="sometimes")


# --- the real process -----------------------------------------------------------------------------


def cloud_block(seq: int, n: int = 400) -> DensityCloud:
    """Cloud ``seq`` fills its own 1×1×0.4 m block at x = 2·seq (so each cloud's voxels are its own)."""
    rng = np.random.default_rng(seq)
    ijk = np.column_stack([rng.integers(0, 10, n), rng.integers(0, 10, n), rng.integers(0, 4, n)])
    ijk = np.unique(ijk, axis=0)
    pts = (ijk + 0.5) * 0.1 + [2.0 * seq, 0.0, 0.0]
    return cloud(pts, 20.0 + seq, plants_p=0.7, seq=seq, stamp_ns=1_000_000_000 + seq * 100_000_000)


def query_map(session, params: str = "", timeout: float = 5.0):
    for r in session.get(f"tta/r1/map{params}", timeout=timeout):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), MapUpdate)
        return r.err.payload.to_bytes().decode()
    return None


def test_map_keeper_crash_recovery_after_sigkill_holds_every_acknowledged_cloud(spawn, session, tmp_path):
    data_dir = tmp_path / "map"
    # small compact_bytes: snapshots every ~10 clouds, so recovery is snapshot + log tail
    args = ("run", "map_keeper", "--opt", f"data_dir={data_dir}", "--opt", "fsync=always", "--opt", "radius_m=0",
            "--opt", "clearing=false",  # every acknowledged voxel must come back: nothing may clear it meanwhile
            "--opt", "compact_bytes=200000",
            # a burst feed that must all land in order (acknowledged = the first n clouds): no shedding,
            # a queue deep enough for the burst (inputs never back-pressure Zenoh)
            "--opt", "max_lag_ms=0", "--opt", "depth=256")
    proc = spawn(*args)
    wait_service(session, "map_keeper")
    updates = []
    session.declare_subscriber("tta/r1/map/update", zenoh.handlers.Callback(
        lambda s: updates.append(s.payload.to_bytes()), indirect=False))
    pub = session.declare_publisher("tta/r1/fusion/cloud", congestion_control=zenoh.CongestionControl.BLOCK)
    clouds = [cloud_block(s) for s in range(200)]
    acked = 0
    for s, c in enumerate(clouds):
        pub.put(encode(c))
        if s == 3:
            pub.put(encode(cloud([[np.float32(3e4), 0, 0]], 20.0, seq=999)))  # > 10 km: rejected
        if s >= 20 and s % 5 == 0:
            # paced by the keeper's acknowledgements (its input never back-pressures the feed): at most
            # ~20 clouds ahead, so clouds are still arriving when it is killed
            deadline = time.monotonic() + 10
            while True:
                st = status_of(session, "map_keeper", timeout=1.0)
                acked = max(acked, st["extra"]["acknowledged"] if st else 0)
                if acked >= s - 20 or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
            if acked >= 30:
                break
    proc.stop(signal.SIGKILL)  # mid-stream: clouds were still arriving
    assert acked >= 30, proc.log()
    assert updates and decode(updates[0], MapUpdate).hits.sum() > 0
    log1 = proc.log()
    assert "rejected service=map_keeper" in log1 and "field=points" in log1

    proc2 = spawn(*args)
    wait_service(session, "map_keeper")
    assert proc2.wait_log("map_recovered", 10), proc2.log()
    assert "snapshot=True" in proc2.log() and "snapshot_written" in log1
    m = query_map(session)
    assert isinstance(m, MapUpdate) and m.full
    got = {tuple(x) for x in m.ijk}
    recovered = 0
    for c in clouds:
        want = {tuple(x) for x in np.floor(c.points.astype(np.float64) / 0.1).astype(int)}
        have = len(want & got)
        assert have in (0, len(want)), f"cloud {c.seq} recovered partially: {have}/{len(want)}"
        recovered += have == len(want)
        if c.seq < acked:
            assert have == len(want), f"acknowledged cloud {c.seq} lost (acked={acked})"
    assert recovered >= acked
    assert (m.hits == 1).all() and m.p_plants.min() > 0.69
    st = status_of(session, "map_keeper")
    assert st["extra"]["recovered_clouds"] == recovered and st["extra"]["voxels"] == len(m.ijk)

    # a box query answers only the voxels of cloud 5 (x in [10, 11)); a malformed bbox is an error
    box = query_map(session, "?bbox=10.0,0,0,10.99,0.99,0.39")
    assert isinstance(box, MapUpdate) and not box.full
    want5 = {tuple(x) for x in np.floor(clouds[5].points.astype(np.float64) / 0.1).astype(int)}
    assert {tuple(x) for x in box.ijk} == want5
    assert "expected six" in query_map(session, "?bbox=1,2,3")
    assert "expected six" in query_map(session, "?bbox=a,b,c,d,e,f")

    # stop cleanly, tear the log by hand, restart: the torn record is skipped with a log line
    proc2.stop(signal.SIGTERM)
    logs = sorted(data_dir.glob("log.*"))
    with open(logs[-1], "ab") as f:
        f.write(HEADER.pack(1 << 20, 0, 1) + b"torn")
    proc3 = spawn(*args)
    wait_service(session, "map_keeper")
    assert proc3.wait_log("torn_record skipped", 10), proc3.log()
    m3 = query_map(session)
    assert {tuple(x) for x in m3.ijk} == got
    for p in (proc, proc2, proc3):
        assert "Traceback" not in p.log()
