"""The figures of criterion 2 on hand-made images."""

import numpy as np

from directfusion.align.metrics import agreement, error_against_truth


def test_agreement_counts_equal_near_and_coverage():
    ref = np.zeros((4, 6), np.uint16)
    ref[1:3, 1:5] = 1000
    t = ref.copy()
    t[1, 1] = 1001      # within 1 mm
    t[1, 2] = 1010      # off, but the neighbour (1, 3) is 1000: within 1 px
    t[2, 4] = 0         # a hole; its neighbour (2, 3) is 1000
    a = agreement(t, ref)
    assert a["equal"] == (24 - 3) / 24
    assert a["equal_where_both"] == 5 / 7
    assert a["within_1mm_where_both"] == 6 / 7
    assert a["within_1px"] == 1.0
    assert a["coverage_ratio"] == 7 / 8


def test_error_against_truth_in_mm_and_edges():
    truth = np.full((20, 20), 2.0, np.float32)
    truth[:, 10:] = 1.0
    reg = np.round(truth / 0.001).astype(np.uint16)
    reg[5, 5] += 3
    reg[0, 0] = 0
    e = error_against_truth(reg, truth, 0.001)
    assert e["pixels"] == 399 and abs(e["mean_mm"] - 3 / 399) < 1e-6 and e["within_1mm"] == 398 / 399
    far = error_against_truth(reg, truth, 0.001, edge_px=2)
    assert far["pixels"] == 399 - 20 * 5  # columns 8-12: the jump at column 10, dilated by 2
