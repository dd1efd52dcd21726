"""The sorted-key helpers of the voxel stores against plain Python on random inputs."""
from __future__ import annotations

import numpy as np

from common.sorted_keys import concat_ranges, find_sorted, merge_positions, merged, range_bounds


def test_find_sorted_concat_ranges_and_merge_positions_match_plain_python():
    rng = np.random.default_rng(2)
    for trial in range(300):
        keys = np.unique(rng.integers(-50, 50, int(rng.integers(0, 40)))).astype(np.int64)
        q = rng.integers(-60, 60, int(rng.integers(0, 30))).astype(np.int64)
        hit, pos = find_sorted(keys, q)
        assert hit.tolist() == [int(x) in set(keys.tolist()) for x in q], trial
        assert all(keys[p] == x for p, x, h in zip(pos, q, hit, strict=True) if h)
        assert len(keys) == 0 or ((pos >= 0) & (pos < len(keys))).all()
        lo = rng.integers(-5, 20, int(rng.integers(0, 6)))
        hi = lo + rng.integers(0, 5, len(lo))
        assert concat_ranges(lo, hi).tolist() == [i for a, b in zip(lo, hi, strict=True) for i in range(a, b)]
        side = np.setdiff1d(np.unique(q), keys)
        dest, from_main = merge_positions(keys, side)
        assert merged(keys, side, dest, from_main).tolist() == sorted(keys.tolist() + side.tolist())


def test_merge_positions_with_ties_is_np_insert_at_the_chosen_side():
    """Equal values: ``side_first=False`` is np.insert at searchsorted(…, "right"), True at "left";
    tagged values show which element lands where, not only that the merge is sorted."""
    rng = np.random.default_rng(4)
    for trial in range(300):
        main = np.sort(rng.integers(0, 8, int(rng.integers(0, 20)))).astype(float)
        side = np.sort(rng.integers(0, 8, int(rng.integers(0, 10)))).astype(float)
        tag_main, tag_side = np.arange(len(main)), 100 + np.arange(len(side))
        for first, how in ((True, "left"), (False, "right")):
            tags = merged(tag_main, tag_side, *merge_positions(main, side, side_first=first))
            assert tags.tolist() == np.insert(tag_main, np.searchsorted(main, side, how), tag_side).tolist(), trial


def test_range_bounds_give_the_keys_of_each_inclusive_range():
    rng = np.random.default_rng(3)
    for trial in range(300):
        keys = np.unique(rng.integers(-50, 50, int(rng.integers(0, 40)))).astype(np.int64)
        # sorted disjoint inclusive ranges, some a single key, some empty of keys
        edges = np.unique(rng.integers(-60, 60, 2 * int(rng.integers(0, 8))))
        lo, hi = edges[0::2], edges[1::2] if len(edges) % 2 == 0 else np.r_[edges[1::2], edges[-1]]
        start, stop = range_bounds(keys, lo, hi)
        assert [keys[a:b].tolist() for a, b in zip(start, stop, strict=True)] == \
            [[k for k in keys.tolist() if a <= k <= b] for a, b in zip(lo.tolist(), hi.tolist(), strict=True)], trial
