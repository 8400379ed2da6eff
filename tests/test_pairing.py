"""Timestamp pairing against hand-made expectations."""

import numpy as np
import pytest

from caml_seg.data import pair_by_stamp

PERIOD = 1 / 30


def test_jitter_offset_and_dropped_frames():
    a = [k * PERIOD for k in range(10)]
    jitter = [0.004, -0.003, 0.002, -0.005, 0.001, 0.0, -0.002, 0.003, -0.004, 0.005]
    b_all = {k: a[k] + 0.010 + jitter[k] for k in range(10)}  # 10 ms constant offset + jitter
    for k in (3, 7):  # B dropped frames 3 and 7
        del b_all[k]
    b_keys = sorted(b_all)
    b = [b_all[k] for k in b_keys]
    p = pair_by_stamp(a, b, max_dt=PERIOD / 2)
    assert [(i, b_keys[j]) for i, j in p.pairs] == [(k, k) for k in range(10) if k not in (3, 7)]
    assert p.unmatched_a == [3, 7]
    assert p.unmatched_b == []


def test_known_large_offset_is_removed_before_pairing():
    a = [k * PERIOD for k in range(6)]
    b = [t + 0.5 for t in a]  # clocks 0.5 s apart: without the offset nothing is within 1/30 s
    assert pair_by_stamp(a, b, max_dt=PERIOD).pairs == []
    assert pair_by_stamp(a, b, max_dt=PERIOD, offset=0.5).pairs == [(k, k) for k in range(6)]


def test_one_to_one_closest_wins_and_unsorted_inputs():
    a = [0.30, 0.112, 0.10]
    b = [0.2995, 0.105]
    # 0.112 and 0.10 both want 0.105: 0.10 is 5 ms off, 0.112 is 7 ms off -> 0.10 (index 2) keeps it
    p = pair_by_stamp(a, b, max_dt=0.01)
    assert p.pairs == [(0, 0), (2, 1)]
    assert p.unmatched_a == [1]


def test_tolerance_is_inclusive_and_streams_may_be_empty():
    assert pair_by_stamp([0.0], [0.25], max_dt=0.25).pairs == [(0, 0)]
    assert pair_by_stamp([0.0], [0.2501], max_dt=0.25).pairs == []
    p = pair_by_stamp([], [1.0, 2.0], max_dt=1)
    assert p.pairs == [] and p.unmatched_b == [0, 1]
    with pytest.raises(ValueError):
        pair_by_stamp([0.0], [0.0], max_dt=-1)


def test_thirty_hz_against_twenty_nine_hz_stream():
    # colour at 30 Hz, depth slightly slower: every depth frame pairs with the colour frame nearest it
    a = np.arange(60) * PERIOD
    b = np.arange(58) * (1 / 29)
    p = pair_by_stamp(a, b, max_dt=PERIOD / 2)
    for i, j in p.pairs:
        assert abs(a[i] - b[j]) <= PERIOD / 2
        assert abs(a[i] - b[j]) == np.min(np.abs(a - b[j]))  # mutual nearest
    assert len({j for _, j in p.pairs}) == len(p.pairs) == 58
