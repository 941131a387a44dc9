"""Splitting one frame's element-wise work over a few threads."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from directfusion.align.parallel import default_threads, one_torch_thread, run_parts, run_ranges


@pytest.mark.parametrize("n,threads", [(10_000, 2), (10_000, 3), (100_000, 4), (10_001, 2), (64 * 100, 7)])
def test_run_ranges_covers_the_range_once_in_aligned_parts(n, threads):
    parts = run_ranges(n, threads, lambda lo, hi: (lo, hi), align=64, min_n=1)
    assert parts[0][0] == 0 and parts[-1][1] == n
    assert all(a[1] == b[0] for a, b in zip(parts, parts[1:]))  # contiguous, in order
    assert all(lo % 64 == 0 for lo, _ in parts)
    assert len(parts) <= min(threads, 4)  # at most the pool's size


def test_run_ranges_small_or_single_runs_inline():
    me = threading.get_ident()
    assert run_ranges(100, 4, lambda lo, hi: (lo, hi, threading.get_ident())) == [(0, 100, me)]
    assert run_ranges(10_000, 1, lambda lo, hi: (lo, hi, threading.get_ident())) == [(0, 10_000, me)]


def test_run_ranges_results_equal_the_inline_computation():
    x = np.random.default_rng(0).standard_normal(50_000)
    out = np.empty_like(x)

    def part(lo, hi):
        np.multiply(x[lo:hi], 2.0, out=out[lo:hi])
        return float(x[lo:hi].sum())

    sums = run_ranges(x.size, 2, part)
    np.testing.assert_array_equal(out, 2.0 * x)
    assert sum(sums) == pytest.approx(float(x.sum()))


def test_run_parts_returns_in_order_and_runs_the_first_here():
    me = threading.get_ident()
    got = run_parts([lambda: ("a", threading.get_ident()), lambda: ("b", threading.get_ident())])
    assert [g[0] for g in got] == ["a", "b"] and got[0][1] == me
    assert run_parts([lambda: 7]) == [7]


def test_run_parts_passes_on_an_exception():
    def boom():
        raise RuntimeError("part failed")

    with pytest.raises(RuntimeError, match="part failed"):
        run_parts([lambda: 1, boom])


def test_one_torch_thread_restores_the_setting():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with one_torch_thread():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(KeyError):
            with one_torch_thread():
                raise KeyError("x")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_default_is_one_thread_per_frame():
    assert default_threads() == 1
