"""The shared voxel index (common/voxel_index.py): over random inserts, merges and deletions it
holds what a dictionary key -> slot holds, read through both runs without merging (lookup, key
order, key ranges, boxes); and the key layout orders columns as the voxels' keys do."""
from __future__ import annotations

import numpy as np

from common.voxel_index import (
    BIAS,
    SortedIndex,
    column_bounds,
    column_keys,
    key_i,
    key_j,
    key_k,
    pack_ijk,
    unpack_keys,
)


def test_the_key_layout_round_trips_and_its_column_keys_sort_like_the_voxels():
    rng = np.random.default_rng(0)
    ijk = np.concatenate([rng.integers(-BIAS, BIAS, (500, 3)), [[-BIAS, -BIAS, -BIAS], [BIAS - 1] * 3]])
    k = pack_ijk(ijk)
    np.testing.assert_array_equal(unpack_keys(k), ijk)
    np.testing.assert_array_equal(np.column_stack([key_i(k), key_j(k), key_k(k)]), ijk)
    assert np.array_equal(np.argsort(k, kind="stable"), np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0])))
    lo, hi = column_bounds(column_keys(ijk))
    assert np.all((lo <= k) & (k <= hi)) and np.all(key_k(lo) == -BIAS) and np.all(key_k(hi) == BIAS - 1)


def test_the_index_equals_a_dictionary_over_random_inserts_merges_and_deletions():
    rng = np.random.default_rng(1)
    ix, ref, next_slot, side_reads = SortedIndex(np.int32), {}, 0, 0
    for step in range(200):
        new = np.setdiff1d(pack_ijk(rng.integers(-30, 30, (int(rng.integers(0, 80)), 3))),
                           np.array(list(ref), np.int64))
        slots = np.arange(next_slot, next_slot + len(new), dtype=np.int32)
        next_slot += len(new)
        ix.insert(new, slots)
        ref.update(zip(new.tolist(), slots.tolist(), strict=True))
        if step % 7 == 6:
            ix.merge()
            assert not len(ix.side_keys)
        if ref and step % 3 == 0:  # delete some of both runs
            gone = rng.choice(np.array(list(ref), np.int64), int(rng.integers(1, 20)))
            hm, pm, hs, ps = ix.find(gone)
            ix.delete(np.unique(pm[hm]), np.unique(ps[hs]))
            for g in gone.tolist():
                ref.pop(g, None)
        side_reads += len(ix.side_keys) > 0 and len(ix.main_keys) > 0
        keys = np.array(sorted(ref), np.int64)
        assert len(ix) == len(ref)
        for run_keys in (ix.main_keys, ix.side_keys):
            assert np.all(np.diff(run_keys) > 0)
        assert not len(np.intersect1d(ix.main_keys, ix.side_keys))
        probe = np.unique(np.concatenate([keys[:40], pack_ijk(rng.integers(-32, 32, (30, 3)))]))
        found, slot = ix.lookup(probe)
        assert found.tolist() == [int(p) in ref for p in probe]
        assert slot[found].tolist() == [ref[int(p)] for p in probe[found]]
        assert ix.slots_in_key_order().tolist() == [ref[k] for k in keys.tolist()]
        cols = np.unique(rng.integers(-30, 30, (15, 2)), axis=0)
        ck = np.unique(column_keys(cols))
        want = keys[np.isin(keys >> 21, ck)]
        assert ix.range_slots(*column_bounds(ck)).tolist() == [ref[k] for k in want.tolist()]
        lo, hi = np.sort(rng.integers(-30, 30, (2, 3)), axis=0)
        m, s = ix.box_positions(lo, hi)
        got = np.sort(ix.keys_at(m, s))
        ijk = unpack_keys(keys)
        inside = np.all((ijk >= lo) & (ijk <= hi), axis=1)
        assert got.tolist() == keys[inside].tolist()
        assert sorted(ix.slots_at(m, s).tolist()) == sorted(ref[k] for k in keys[inside].tolist())
    assert side_reads > 50  # the reads really went through both runs
