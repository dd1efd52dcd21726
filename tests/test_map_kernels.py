"""The map keeper's compiled kernels (services/map_keeper/kernels.py) against plain numpy versions of
the same passes (what voxels.py did before them), on random inputs: the results must be identical,
bit for bit, since the map and every MapUpdate are."""
from __future__ import annotations

import numpy as np
import pytest

from common.voxel_index import BIAS, key_j, key_k, pack_ijk
from services.map_keeper import kernels

CLAMP, OCC_HIT, OCC_MAX = 4.0, 1.0, 3.0


def _columns(rng: np.random.Generator, S: int, C: int) -> dict[str, np.ndarray]:
    """Random map columns of ``S`` slots, some of them fresh (all zero), some at the clamps."""
    c = {"hits": rng.integers(0, 50, S).astype(np.uint32), "dmean": rng.random(S).astype(np.float32) * 30,
         "dmax": rng.random(S).astype(np.float32) * 60, "logodds": rng.normal(0, 3, S).clip(-4, 4).astype(np.float32),
         "class_score": (rng.random((S, C)) * (rng.random((S, C)) < 0.4) * 9).astype(np.float32),
         "last_seen": rng.integers(0, 10**12, S), "occ": rng.choice(np.float32([-0.75, 0.25, 1, 2.25, 3]), S),
         "misses": rng.integers(0, 9, S).astype(np.uint32), "stops": rng.integers(0, 9, S).astype(np.uint32)}
    fresh = rng.random(S) < 0.2
    for a in c.values():
        a[fresh] = 0
    return c


@pytest.mark.parametrize("seed", range(5))
def test_fold_delta_is_the_numpy_column_update(seed):
    rng = np.random.default_rng(seed)
    S, C, M = 5000, 7, 2000
    c = _columns(rng, S, C)
    slot = rng.permutation(S)[:M].astype(np.int32)
    fresh = rng.random(M) < 0.3  # just handed out: garbage in their rows until zeroed
    for a in c.values():
        a[slot[fresh]] = 7 if a.dtype.kind in "iu" else np.nan
    count = rng.integers(1, 40, M).astype(np.uint32)
    dmax = (rng.random(M) * 80).astype(np.float32)
    dsum = (dmax * count * rng.random(M)).astype(np.float32)
    logit_obs = np.where(rng.random(M) < 0.5, rng.normal(0, 2.5, M), 0).astype(np.float32)
    class_sum = (rng.random((M, C + 1)) * 5).astype(np.float32)  # one column more than the map: ignored
    stamp = 123_456_789_012
    want = {k: v.copy() for k, v in c.items()}
    for a in want.values():
        a[slot[fresh]] = 0
    h_old = want["hits"][slot]
    h_new = h_old + count
    want["dmean"][slot] = (want["dmean"][slot] * h_old.astype(np.float32) + dsum) / h_new.astype(np.float32)
    want["dmax"][slot] = np.maximum(want["dmax"][slot], dmax)
    want["hits"][slot] = h_new
    want["logodds"][slot] = np.clip(want["logodds"][slot] + logit_obs, -CLAMP, CLAMP)
    want["class_score"][slot] += class_sum[:, :C]
    want["last_seen"][slot] = stamp
    want["occ"][slot] = np.minimum(want["occ"][slot] + np.float32(OCC_HIT), np.float32(OCC_MAX))
    kernels.fold_delta(slot, fresh, count, dmax, dsum, logit_obs, np.ascontiguousarray(class_sum[:, :C]),
                       np.int64(stamp), CLAMP, OCC_HIT, OCC_MAX, c["hits"], c["dmean"], c["dmax"], c["logodds"],
                       c["class_score"], c["last_seen"], c["occ"], c["misses"], c["stops"])
    for k in want:
        assert want[k].dtype == c[k].dtype and want[k].tobytes() == c[k].tobytes(), k


@pytest.mark.parametrize("seed", range(5))
def test_gather_view_is_the_numpy_gather(seed):
    rng = np.random.default_rng(seed)
    S, C, M = 5000, 7, 3000
    c = _columns(rng, S, C)
    c["class_score"][rng.random(S) < 0.1, 2:4] = 5.0  # ties: the first maximum wins
    s = rng.integers(0, S, M).astype(np.int32)
    h, dx, dm, lo, ls, mi, st, sc, tot, cls = kernels.gather_view(s, c["hits"], c["dmax"], c["dmean"], c["logodds"],
                                                                  c["class_score"], c["last_seen"], c["misses"],
                                                                  c["stops"], 255)
    score = c["class_score"][s]
    want_cls = np.where(score.sum(axis=1) > 0, np.argmax(score, axis=1), 255).astype(np.uint8)
    for got, want in [(h, c["hits"][s]), (dx, c["dmax"][s]), (dm, c["dmean"][s]), (lo, c["logodds"][s]),
                      (ls, c["last_seen"][s]), (mi, c["misses"][s]), (st, c["stops"][s]), (sc, score),
                      (tot, score.sum(axis=1, dtype=np.float32)), (cls, want_cls)]:
        assert got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()
    assert (cls == 255).any() and (cls != 255).any()


@pytest.mark.parametrize("seed", range(5))
def test_box_positions_is_the_numpy_mask(seed):
    rng = np.random.default_rng(seed)
    keys = np.unique(pack_ijk(rng.integers(-60, 60, (20000, 3))))
    lo, hi = rng.integers(-50, 0, 3), rng.integers(0, 50, 3)
    a, b = int(np.searchsorted(keys, keys[len(keys) // 5])), int(np.searchsorted(keys, keys[4 * len(keys) // 5]))
    got = kernels.box_positions(keys, a, b, int(lo[1]), int(hi[1]), int(lo[2]), int(hi[2]))
    kk = keys[a:b]
    j, z = key_j(kk), key_k(kk)
    want = a + np.flatnonzero((j >= lo[1]) & (j <= hi[1]) & (z >= lo[2]) & (z <= hi[2]))
    assert got.dtype == np.int64 and np.array_equal(got, want) and len(want)
    assert not len(kernels.box_positions(keys, 5, 5, -BIAS, BIAS - 1, -BIAS, BIAS - 1))


@pytest.mark.parametrize("seed", range(5))
def test_count_stops_and_miss_are_the_numpy_updates(seed):
    rng = np.random.default_rng(seed)
    S = 5000
    c = _columns(rng, S, 7)
    slots = rng.permutation(S)[:1500].astype(np.int32)
    # l_remove not representable in float32, and voxels that land on float32(l_remove) exactly: the
    # comparison is numpy's, in float32 (float32(-0.7) > -0.7)
    l_miss, l_remove, before = 0.5, -0.7, int(np.median(c["last_seen"]))
    c["occ"][slots[::7]] = np.float32(l_remove) + np.float32(l_miss)
    want = {k: v.copy() for k, v in c.items()}
    want["stops"][slots] += 1
    kernels.count_stops(slots, c["stops"])
    occ = want["occ"][slots] - np.float32(l_miss)
    want["occ"][slots] = occ
    want["misses"][slots] += 1
    gone_any = occ <= l_remove
    gone_old = gone_any & (want["last_seen"][slots] < before)
    for check_age, want_gone in ((False, gone_any), (True, gone_old)):
        cc = {k: v.copy() for k, v in c.items()}
        gone = kernels.miss(slots, cc["occ"], cc["misses"], cc["last_seen"], l_miss, l_remove, np.int64(before),
                            check_age)
        assert np.array_equal(gone, want_gone) and want_gone.any() and not want_gone.all()
        assert want_gone[::7].any()
        for k in want:
            assert want[k].tobytes() == cc[k].tobytes(), k


@pytest.mark.parametrize("C", [1, 3, 7, 8, 9, 16, 23, 128])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_row_sums_and_the_view_sums_are_numpys_sum_bit_for_bit(C, dtype):
    """numpy sums a row pairwise (8 running sums from 8 values on): the kernels must add in its order."""
    rng = np.random.default_rng(C)
    M = 4000
    s = (rng.random((M, C)) * 10.0 ** rng.uniform(-4, 4, (M, C)) * (rng.random((M, C)) < 0.7)).astype(dtype)
    got = kernels.row_sums(s)
    assert got.dtype == dtype and got.tobytes() == s.sum(axis=1).tobytes()
    if dtype == np.float32:
        S = 6000
        c = _columns(rng, S, C)
        c["class_score"] = (rng.random((S, C)) * 10.0 ** rng.uniform(-4, 4, (S, C))).astype(np.float32)
        slots = rng.integers(0, S, M).astype(np.int32)
        tot = kernels.gather_view(slots, c["hits"], c["dmax"], c["dmean"], c["logodds"], c["class_score"],
                                  c["last_seen"], c["misses"], c["stops"], 255)[8]
        assert tot.tobytes() == c["class_score"][slots].sum(axis=1, dtype=np.float32).tobytes()


@pytest.mark.parametrize("seed", range(3))
def test_box_test_reads_in_place_what_beam_test_says_of_the_gathered_keys(seed):
    """RangeImage.box_test (the keeper's clearing pass over a box of its index) against beam_test of
    the same voxels gathered: the same voxels seen through and stopped in."""
    from services.map_keeper.clearing import STOPPED, THROUGH, ClearingSettings, RangeImage

    rng = np.random.default_rng(seed)
    # a scan: returns on a ground 1.5 m below and on posts 2-15 m out, from a tilted sensor
    az = rng.uniform(-np.pi, np.pi, 20000)
    el = np.radians(rng.uniform(-16, 15, 20000))
    d = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    r = np.where(d[:, 2] < -0.05, -1.5 / np.minimum(d[:, 2], -1e-3), rng.uniform(2, 15, len(d)))
    pts = (d * np.minimum(r, 25.0)[:, None]).astype(np.float32)
    T = np.eye(4)
    c, s_ = np.cos(0.3), np.sin(0.3)
    T[:3, :3] = [[c, -s_, 0], [s_, c, 0], [0, 0, 1]]
    T[:3, 3] = [3.2, -1.7, 1.5]
    keys = np.unique(pack_ijk(rng.integers([-120, -150, -5], [180, 130, 40], (200000, 3))))
    img = RangeImage(pts, ClearingSettings())
    a, b = int(np.searchsorted(keys, keys[len(keys) // 10])), int(np.searchsorted(keys, keys[-len(keys) // 10]))
    box = (-100, 90, -3, 30)
    kk = keys[a:b]
    inside = a + np.flatnonzero((key_j(kk) >= box[0]) & (key_j(kk) <= box[1]) & (key_k(kk) >= box[2]) &
                                (key_k(kk) <= box[3]))
    code = img.beam_test(keys[inside], 0.1, T)
    through, stopped = img.box_test(keys, a, b, box, 0.1, T)
    assert np.array_equal(through, inside[code == THROUGH]) and np.array_equal(stopped, inside[code == STOPPED])
    assert len(through) > 100 and len(stopped) > 10


def test_aggregate_picks_the_class_columns_as_a_mapped_copy_would():
    from services.map_keeper.voxels import aggregate

    rng = np.random.default_rng(3)
    N, C = 30000, 6
    pts = rng.normal(0, 3, (N, 3))
    cp = rng.dirichlet(np.ones(C), N).astype(np.float32)
    cols = [4, -1, 0, 2, 5, -1, 1]  # the map's 7 classes in the cloud's columns (two it lacks)
    mapped = np.zeros((N, len(cols)), np.float32)
    for j, col in enumerate(cols):
        if col >= 0:
            mapped[:, j] = cp[:, col]
    args = (pts, rng.random(N).astype(np.float32) * 9, rng.random(N), None, rng.random(N) < 0.1, 7, 0.1)
    want = aggregate(*args[:3], mapped, *args[4:])
    got = aggregate(*args[:3], cp, *args[4:], class_columns=cols)
    for f in ("keys", "count", "dmax", "dsum", "n_sem", "logit_obs", "class_sum"):
        assert getattr(got, f).tobytes() == getattr(want, f).tobytes(), f
    assert want.class_sum[:, 1].max() == 0 and want.class_sum.max() > 0


@pytest.mark.parametrize("seed", range(6))
def test_lookup_slots_is_the_index_lookup(seed):
    """Galloping through the runs gives SortedIndex.lookup's slots, for sorted queries (a cloud's
    keys: clustered, some beyond both ends) and for queries in any order."""
    from common.voxel_index import SortedIndex

    rng = np.random.default_rng(seed)
    keys = np.unique(rng.integers(0, 10**7, 200000))
    side = rng.random(len(keys)) < 0.1
    ix = SortedIndex(np.int32)
    ix.set_main(keys[~side], rng.permutation(int((~side).sum())).astype(np.int32))
    ix.insert(keys[side], rng.integers(0, 10**6, int(side.sum())).astype(np.int32))
    near = rng.choice(keys, 3000) + rng.integers(-2, 3, 3000)
    q = np.unique(np.r_[near, rng.integers(-100, 0, 5), rng.integers(10**7, 10**7 + 100, 5), keys[:3], keys[-3:]])
    found = ix.lookup(q)[0]
    assert 0 < found.sum() < len(found) and not found[0] and not found[-1]  # some hit, some between, some beyond
    for queries in (q, rng.permutation(q), q[:1], q[:0]):
        got = kernels.lookup_slots(ix.runs(), queries, np.int32)
        assert got.dtype == np.int32 and np.array_equal(got, ix.lookup(queries)[1])


@pytest.mark.parametrize("seed", range(4))
def test_delete_positions_is_np_delete(seed):
    rng = np.random.default_rng(seed)
    keys = np.unique(rng.integers(0, 10**9, 50000))
    slots = rng.permutation(len(keys)).astype(np.int32)
    n = len(keys)
    for pos in (np.unique(rng.integers(0, n, 3000)), np.array([0, 1, n - 1]), np.arange(n), np.zeros(0, np.int64),
                np.array([5, 3, 3]), np.array([n + 2])):
        if len(pos) and pos.max() >= n:
            with pytest.raises(IndexError):
                kernels.delete_positions(keys, slots, pos)
            continue
        k, s = kernels.delete_positions(keys, slots, pos)
        assert k.dtype == keys.dtype and s.dtype == slots.dtype
        assert np.array_equal(k, np.delete(keys, pos)) and np.array_equal(s, np.delete(slots, pos))


def test_warm_up_compiles_every_kernel_a_run_calls_with_the_types_it_calls_them_with():
    """After keeper.warm_up, a run (decoded clouds, clearing, eviction, removals, updates) compiles
    nothing more: numba's first call costs ~1 s, which must not fall on a cloud."""
    from common.codec import decode, encode
    from common.config import PAPER_CLASSES
    from common.frames import DensityCloud
    from services.map_keeper import clearing
    from services.map_keeper.keeper import KeeperSettings, MapKeeper, warm_up

    def signatures() -> dict[str, int]:
        return {f"{m.__name__}.{n}": len(getattr(m, n).signatures) for m in (kernels, clearing) for n in dir(m)
                if hasattr(getattr(m, n), "signatures") and n not in ("_bin", "_diamond", "_pairwise", "_seen_through")}

    warm_up(PAPER_CLASSES)
    before = signatures()
    assert all(before.values()), before
    rng = np.random.default_rng(0)
    k = MapKeeper(KeeperSettings(clear_every=1, clear_after_s=0.0, radius_m=3.0, evict_every_s=0.0), PAPER_CLASSES)
    names = [c.name for c in PAPER_CLASSES]
    for seq in range(1, 6):
        n = 5000
        pts = (rng.normal(size=(n, 3)) * [3.0, 3.0, 0.4]).astype(np.float32)
        cp = rng.dirichlet(np.ones(len(names)), n).astype(np.float32)
        T = np.eye(4)
        T[0, 3] = 0.3 * seq
        cloud = DensityCloud(robot="r1", seq=seq, stamp_ns=seq * 100_000_000, frame_id="lidar", points=pts,
                             density_kg_m2=rng.random(n).astype(np.float32), class_prob=cp, class_names=names,
                             index=np.zeros(n, np.float32), in_fov=rng.random(n) < 0.2, T_world_lidar=T)
        k.ingest(decode(encode(cloud), DensityCloud))
        k.evict(T[:2, 3], cloud.stamp_ns)
        k.take_changes()
    assert k.counters.evicted and k.counters.accepted == 5
    assert signatures() == before


def test_a_delta_whose_rows_disagree_is_refused_before_the_map_changes():
    """fold_delta reads every row of every column of a delta: one shorter than its keys (a damaged
    log record) must raise, as numpy's broadcasting did, not read past its end."""
    from dataclasses import replace

    from services.map_keeper.voxels import VoxelMap, aggregate

    rng = np.random.default_rng(0)
    m = VoxelMap(0.1, 7)
    d = aggregate(rng.normal(0, 2, (500, 3)), np.ones(500, np.float32), np.full(500, 0.5), np.ones((500, 7), np.float32),
                  np.ones(500, bool), 1, 0.1)
    m.apply(d)
    before = {k: v.copy() for k, v in m.state().items()}
    for bad in (replace(d, dsum=d.dsum[:-1]), replace(d, class_sum=d.class_sum[:, :5]), replace(d, count=d.count[:3])):
        with pytest.raises(ValueError):
            m.apply(bad)
        after = m.state()
        assert all(np.array_equal(before[k], after[k]) for k in before)
