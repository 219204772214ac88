"""The pattern set's hash index: repeats found within and across calls, growth, and the rebuild after an eviction."""

from __future__ import annotations

import numpy as np

from learner.core.rowindex import RowIndex


def test_new_hashes_take_the_next_rows_in_order_of_arrival_and_repeats_find_their_row():
    index = RowIndex()
    rows, new = index.merge(np.array([7, 3, 7, 9], dtype=np.uint64), start=10)
    np.testing.assert_array_equal(rows, [10, 11, 10, 12])   # the second 7 repeats the first, new in this call
    np.testing.assert_array_equal(new, [True, True, False, True])
    rows, new = index.merge(np.array([9, 4, 3], dtype=np.uint64), start=13)
    np.testing.assert_array_equal(rows, [12, 13, 11])
    np.testing.assert_array_equal(new, [False, True, False])
    assert len(index) == 4


def test_the_index_grows_past_its_first_table_and_keeps_every_row():
    index = RowIndex(slots=16)
    hashes = np.random.default_rng(0).integers(0, 2**63, 50_000, dtype=np.uint64)
    for start in range(0, len(hashes), 5_000):
        rows, new = index.merge(hashes[start:start + 5_000], start)
        assert new.all()
        np.testing.assert_array_equal(rows, np.arange(start, start + 5_000))
    again, new = index.merge(hashes[::7], len(hashes))
    assert not new.any()
    np.testing.assert_array_equal(again, np.arange(0, len(hashes), 7))
    assert len(index.keys) >= 2 * len(hashes)  # never more than half full


def test_hashes_that_share_their_low_bits_are_told_apart():
    index = RowIndex(slots=1024)
    same_slot = np.array([5, 5 + 1024, 5 + 2048, 6], dtype=np.uint64)  # the first three probe the same slot
    rows, _ = index.merge(same_slot, 0)
    np.testing.assert_array_equal(rows, [0, 1, 2, 3])
    rows, new = index.merge(same_slot[::-1], 4)
    np.testing.assert_array_equal(rows, [3, 2, 1, 0])
    assert not new.any()


def test_a_rebuild_holds_exactly_the_kept_rows_and_the_first_row_of_a_hash_wins():
    index = RowIndex()
    index.merge(np.arange(1, 101, dtype=np.uint64), 0)
    index.rebuild(np.array([50, 20, 50, 99], dtype=np.uint64))   # rows 0..3 after a compaction
    assert len(index) == 3
    rows, new = index.merge(np.array([20, 50, 99, 1], dtype=np.uint64), 4)
    np.testing.assert_array_equal(rows, [1, 0, 3, 4])              # 1 was evicted: it comes back as new
    np.testing.assert_array_equal(new, [False, False, False, True])
