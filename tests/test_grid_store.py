"""The grid publisher's voxel store (attributes by slot; a sorted key index of a main run plus a
side buffer of new keys, evicted voxels as dead entries, the index rebuilt now and then and the
freed slots reused) holds exactly what a dictionary of voxels holds after every update — read
without merging (``key_order`` / ``col`` / ``range_slots``, what the grid builder uses) and through
the merged key-order arrays — and reports the same membership changes."""
from __future__ import annotations

import numpy as np

from common.frames import MapUpdate
from common.voxel_index import pack_ijk
from services.grid_publisher.voxel_store import VoxelStore


def _update(rng, ijk, seq, evicted, full=False) -> MapUpdate:
    ijk = np.asarray(ijk, np.int32).reshape(-1, 3)
    m = len(ijk)
    dens = rng.uniform(0, 2400, m).astype(np.float32)
    return MapUpdate(robot="r1", seq=seq, stamp_ns=seq, frame_id="world", voxel_size_m=0.1, ijk=ijk,
                     hits=rng.integers(1, 5, m).astype(np.uint32), density_kg_m2=dens, density_raised_kg_m2=dens, spectral_points=np.ones(m, np.float32),
                     density_max_kg_m2=dens, density_mean_kg_m2=dens,
                     p_plants=rng.random(m).astype(np.float32), class_id=rng.integers(0, 7, m).astype(np.uint8),
                     last_seen_ns=np.zeros(m, np.int64), evicted_ijk=np.asarray(evicted, np.int32).reshape(-1, 3),
                     full=full)


def apply_to_model(ref: dict, up: MapUpdate, ijk: np.ndarray, evicted: np.ndarray) -> dict:
    """The plain-dictionary model of a voxel store (the reference): evictions first, then the
    update's voxels, the last repeat of a voxel winning. Returns ``ref``, updated in place."""
    for e in map(tuple, evicted.tolist()):
        ref.pop(e, None)
    for r, key in enumerate(map(tuple, ijk.tolist())):
        ref[key] = (float(up.density_kg_m2[r]), float(up.p_plants[r]), int(up.class_id[r]), int(up.hits[r]))
    return ref


def _contents(st: VoxelStore, slots: np.ndarray) -> dict:
    c = {f: st.col(f)[slots] for f in ("ijk_", "density", "p_plants", "class_id", "hits")}
    return {tuple(v): (float(d), float(p), int(k), int(h)) for v, d, p, k, h in
            zip(c["ijk_"].tolist(), c["density"], c["p_plants"], c["class_id"], c["hits"], strict=True)}


def test_the_buffered_store_equals_a_dictionary_over_random_updates_evictions_and_reinsertions():
    rng = np.random.default_rng(3)
    st, ref, min_hits = VoxelStore(), {}, 2
    seen = np.zeros((0, 3), np.int64)
    merged_states = reused = 0
    for seq in range(120):
        full = seq == 70
        if seq in (0, 70):
            ijk = rng.integers(-40, 40, (6000, 3))  # a big main run
        else:
            n = int(rng.integers(0, 300))
            old = seen[rng.integers(0, len(seen), n // 2)] if len(seen) else np.zeros((0, 3), np.int64)
            ijk = np.concatenate([old, rng.integers(-45, 45, (n - len(old), 3))])  # re-observed + new (+ repeats)
            ijk = ijk[rng.permutation(len(ijk))]
        evk = [rng.integers(-45, 45, (int(rng.integers(0, 100)), 3))]
        if len(seen):  # evict stored voxels (main run and buffer), sometimes re-inserted in the same update
            evk.append(seen[rng.integers(0, len(seen), int(rng.integers(0, 200)))])
            if seq % 3 == 0:
                evk.append(ijk[: len(ijk) // 4])
        ev = np.concatenate(evk)
        up = _update(rng, ijk, seq, ev, full=full)
        before = {} if full else dict(ref)
        free_before = len(st._slots.free)
        st.apply(up, min_hits=min_hits)
        reused += 0 < len(st._slots.free) < free_before  # new voxels took the slots of evicted ones
        ref = apply_to_model({} if full else ref, up, ijk, ev)
        seen = np.concatenate([seen, ijk])[-5000:]
        merged_states += not len(st.index.side_keys) and not st._dead_entries()
        # read without merging: the live slots in key order
        slots = st.key_order()
        keys = st.col("keys")[slots]
        assert np.all(np.diff(keys) > 0) and len(st) == len(ref) == len(slots)
        assert np.array_equal(keys, pack_ijk(st.col("ijk_")[slots]))
        assert _contents(st, slots) == ref
        # column ranges (the grid builder's lookups) give the live voxels of those columns in key order
        cols = np.unique(rng.integers(-45, 45, (30, 2)), axis=0)
        ck = ((cols[:, 0].astype(np.int64) + (1 << 20)) << 21) | (cols[:, 1] + (1 << 20))
        got = st.range_slots(ck << 21, (ck << 21) | ((1 << 21) - 1))
        want = keys[np.isin(keys >> 21, ck)]
        assert np.array_equal(st.col("keys")[got], want)
        # membership changes: voxels entering / leaving the set with hits >= min_hits
        kept0 = {k for k, v in before.items() if v[3] >= min_hits}
        kept1 = {k for k, v in ref.items() if v[3] >= min_hits}
        mem = st.last_membership_ijk.tolist()
        sg = st.last_membership_sign.tolist()
        enter = [tuple(v) for v, s in zip(mem, sg, strict=True) if s > 0]
        leave = [tuple(v) for v, s in zip(mem, sg, strict=True) if s < 0]
        net = {}
        for k in enter:
            net[k] = net.get(k, 0) + 1
        for k in leave:
            net[k] = net.get(k, 0) - 1
        assert {k for k, v in net.items() if v > 0} == kept1 - kept0
        assert {k for k, v in net.items() if v < 0} == kept0 - kept1
        assert all(v in (-1, 0, 1) for v in net.values())
        if seq % 10 == 9:  # the merged key-order arrays hold the same
            assert np.all(np.diff(st.keys) > 0)
            got = {tuple(v): (float(d), float(p), int(c), int(h)) for v, d, p, c, h in
                   zip(st.ijk().tolist(), st.density, st.p_plants, st.class_id, st.hits, strict=True)}
            assert got == ref
    assert merged_states < 100  # the buffer was really in use most of the time
    assert reused > 5 and st._merges > st.RELAYOUT_EVERY  # index-only merges and re-layouts both happened


def test_the_voxels_of_a_few_ground_tiles_are_found_by_key_ranges_exactly():
    """GroundRefit.tile_slots (key-range lookup, for refitting a few tiles) holds every voxel whose
    centre lies in the tiles, in key order, as a filter over the whole map does."""
    from services.grid_publisher.grid import GridBuilder, GridSettings
    from services.grid_publisher.ground import GroundSettings, lowest_of_sorted

    rng = np.random.default_rng(5)
    b = GridBuilder(GridSettings(ground=GroundSettings(tile_m=1.3)))  # tile edges off the voxel lattice
    ijk = rng.integers(-60, 60, (20000, 3))
    b.apply(_update(rng, ijk, 1, np.zeros((0, 3))))
    b.apply(_update(rng, rng.integers(-70, 70, (500, 3)), 2, ijk[:300]))  # a side buffer and dead slots
    every = b.store.col("ijk_")[b.store.key_order()]
    tx, ty = b.ground.tile_of((every[:, 0] + 0.5) * 0.1, (every[:, 1] + 0.5) * 0.1)
    for tiles in ({(0, 0)}, {(-5, 3), (-5, 4), (2, -1)}, {(x, y) for x in range(-6, 6) for y in (-1, 0)}):
        got = b.store.col("ijk_")[b.refit.tile_slots(tiles)]
        gx, gy = b.ground.tile_of((got[:, 0] + 0.5) * 0.1, (got[:, 1] + 0.5) * 0.1)
        mine = np.array([(x, y) in tiles for x, y in zip(gx.tolist(), gy.tolist(), strict=True)], bool)
        want = np.array([(x, y) in tiles for x, y in zip(tx.tolist(), ty.tolist(), strict=True)], bool)
        np.testing.assert_array_equal(got[mine], every[want])  # same voxels, same (key) order
        assert len(lowest_of_sorted(got[mine])) == len(lowest_of_sorted(every[want]))


def test_a_columns_ground_is_its_lowest_voxel_with_enough_returns_else_its_lowest():
    """lowest_reliable_of_sorted: a lone return under the surface (1 hit) is skipped where the column
    has a voxel with min_hits; a column of single returns keeps its lowest."""
    from services.grid_publisher.ground import lowest_reliable_of_sorted

    ijk = np.array([[0, 0, -3], [0, 0, -2], [0, 0, 5], [0, 1, 4], [0, 1, 6], [1, 0, 0]])  # key order
    hits = np.array([1, 7, 9, 1, 1, 3])
    assert lowest_reliable_of_sorted(ijk, hits, 2).tolist() == [1, 3, 5]
    assert lowest_reliable_of_sorted(ijk, hits, 1).tolist() == [0, 3, 5]
    assert lowest_reliable_of_sorted(ijk, hits, 8).tolist() == [2, 3, 5]
    assert lowest_reliable_of_sorted(ijk[:0], hits[:0], 2).tolist() == []


def test_prune_forgets_far_voxels_as_an_eviction_and_the_grid_stays_exact():
    """GridBuilder.prune drops the voxels beyond a radius (bounding the copy when evictions were lost
    with dropped MapUpdates); what stays builds the same grid as a builder that never saw them."""
    from services.grid_publisher.grid import GridBuilder, GridSettings

    rng = np.random.default_rng(8)
    near = np.column_stack([rng.integers(-80, 80, (4000, 2)), rng.integers(0, 10, 4000)])
    far = np.column_stack([rng.integers(700, 760, (3000, 1)), rng.integers(-30, 30, (3000, 1)), rng.integers(0, 10, 3000)])
    a, b = GridBuilder(GridSettings(size_m=12.0)), GridBuilder(GridSettings(size_m=12.0))
    up = _update(rng, np.concatenate([near, far]), 1, np.zeros((0, 3)))
    a.apply(up)
    keep = np.zeros(len(up.ijk), bool)
    keep[:len(near)] = True
    b.apply(up.model_copy(update={k: getattr(up, k)[keep] for k in
                                  ("ijk", "hits", "density_kg_m2", "density_max_kg_m2", "density_mean_kg_m2", "p_plants", "class_id",
                                   "last_seen_ns")}))
    a.build(np.zeros(2))  # the far voxels were part of a built state before the prune
    assert a.prune(np.zeros(2), 30.0) == len(np.unique(far, axis=0))
    assert len(a.store) == len(b.store) == len(np.unique(near, axis=0))
    assert a.prune(np.zeros(2), 30.0) == 0
    (oa, la), (ob, lb) = a.build(np.zeros(2)), b.build(np.zeros(2))
    np.testing.assert_array_equal(oa, ob)
    for k in la:
        np.testing.assert_array_equal(la[k], lb[k], err_msg=k)


def test_below_its_reserve_the_store_keeps_its_arrays_through_inserts_and_re_layouts():
    """Growth by doubling and re-layouts into new arrays both put the whole store onto fresh pages
    in one update's handler (up to 0.4 s here): below VoxelStore.RESERVE the attribute arrays must
    stay the same ones, a re-layout gathering in place, and hold what the dictionary holds."""
    rng = np.random.default_rng(5)
    st, ref = VoxelStore(), {}
    ids, relayouts = None, 0
    for seq in range(12):
        ijk = rng.integers(-60, 60, (20_000, 3))
        ev = ijk[:500] if seq % 2 else np.zeros((0, 3), np.int64)
        up = _update(rng, ijk, seq, ev)
        merges = st._merges
        st.apply(up)  # the buffer outgrows 1/8 of the main run at every update: a merge each time
        apply_to_model(ref, up, ijk, ev)
        if ids is None:
            ids = {f: id(a) for f, a in st._a.items()}
        if st._merges != merges and st._merges % st.RELAYOUT_EVERY == 0:
            relayouts += 1
            assert np.all(np.diff(st.col("keys")[: len(st)]) > 0)  # slots in key order again
        assert {f: id(a) for f, a in st._a.items()} == ids
        assert _contents(st, st.key_order()) == ref
    assert relayouts >= 2
