"""common.slot_columns: free slots first, fresh ones after, growth that keeps every row handed out."""
import numpy as np
import pytest

from common.slot_columns import SlotColumns

SPECS = {"a": (np.float32, ()), "b": (np.int32, (3,))}


def test_fresh_slots_then_released_ones_first_oldest_first():
    s = SlotColumns(SPECS, 16, slot_dtype=np.int32)
    assert s.capacity == 16 and s.used == 0 and s.take(0).size == 0
    got = s.take(5)
    assert got.dtype == np.int32 and got.tolist() == [0, 1, 2, 3, 4] and s.used == 5
    s.release(np.array([3, 1]))
    s.release(np.array([4]))
    assert s.take(2).tolist() == [3, 1]          # given back first, handed out first
    assert s.take(3).tolist() == [4, 5, 6]       # the rest of the free list, then fresh slots
    assert s.used == 7 and len(s.free) == 0


def test_growth_keeps_the_rows_handed_out_and_the_dict():
    s = SlotColumns(SPECS, 4)
    cols = s.cols
    first = s.take(4)
    s.cols["a"][first] = [1, 2, 3, 4]
    s.cols["b"][first] = np.arange(12).reshape(4, 3)
    a_before = s.cols["a"]
    s.take(3)  # past the capacity: doubled
    assert s.cols is cols and s.cols["a"] is not a_before and s.capacity == 8
    assert s.cols["a"][:4].tolist() == [1, 2, 3, 4] and s.cols["b"][:4].ravel().tolist() == list(range(12))
    assert not s.cols["a"][4:].any() and not s.cols["b"][4:].any()
    s.take(10)  # more than doubling needs: exactly what is needed
    assert s.capacity == 17 and s.used == 17


def test_below_the_capacity_the_arrays_stay_the_same_objects():
    s = SlotColumns(SPECS, 1000)
    ids = {k: id(a) for k, a in s.cols.items()}
    for _ in range(50):
        got = s.take(17)
        s.release(got[::2])
    assert s.used < 1000 and {k: id(a) for k, a in s.cols.items()} == ids


def test_zero_clears_reused_rows_only_when_asked():
    s = SlotColumns(SPECS, 8)
    got = s.take(3)
    s.cols["a"][got] = 7.0
    s.release(got[:2])
    again = s.take(2)
    assert s.cols["a"][again].tolist() == [7.0, 7.0]  # an owner that overwrites every field
    s.release(again)
    assert s.cols["a"][s.take(2, zero=True)].tolist() == [0.0, 0.0]  # one that accumulates into them


def test_reset_after_a_relayout_and_the_bytes_in_use():
    s = SlotColumns(SPECS, 100)
    s.take(10)
    assert s.nbytes_used == 10 * (4 + 12)
    s.reset(6, free=np.array([2, 4]))
    assert s.used == 6 and s.take(3).tolist() == [2, 4, 6]
    with pytest.raises(ValueError):
        s.reset(101)
    with pytest.raises(ValueError):
        SlotColumns({}, 4)
