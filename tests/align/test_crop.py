"""The crop of the depth pixels that can reach the colour image, its flat layouts and plan cache."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.align.crop import Crop, Domain, PlanCache, crop_of, depth_bucket


def test_crop_take_view_and_global_index_agree():
    a = np.arange(6 * 8).reshape(6, 8)
    c = Crop(6, 8, 1, 4, 2, 7)
    assert c.shape == (3, 5) and c.n == 15 and not c.full
    np.testing.assert_array_equal(c.take(a), a[1:4, 2:7].ravel())
    np.testing.assert_array_equal(c.take(a.ravel()), a[1:4, 2:7].ravel())
    v = c.view(a)
    assert v.base is not None and np.shares_memory(v, a)  # a view, no copy
    local = np.arange(c.n)
    np.testing.assert_array_equal(a.ravel()[c.global_index(local)], c.take(a))
    assert Crop(6, 8, 0, 6, 0, 8).full


def test_crop_of_is_the_bounding_rectangle_or_full_or_none():
    rel = np.zeros((10, 10), bool)
    assert crop_of(rel) is None
    rel[2:5, 3:9] = True
    rel[4, 1] = True
    assert crop_of(rel) == Crop(10, 10, 2, 5, 1, 9)
    # saving less than min_saving of the pixels: the whole image
    big = np.ones((10, 10), bool)
    big[0, 0] = False
    assert crop_of(big).full
    rel2 = np.zeros((10, 10), bool)
    rel2[0:10, 0:9] = True  # saves 10 %
    assert crop_of(rel2, min_saving=0.1) == Crop(10, 10, 0, 10, 0, 9)
    assert crop_of(rel2, min_saving=0.2).full


def test_domain_pads_every_row_with_junk_pixels():
    a = np.arange(5 * 6).reshape(5, 6).astype(np.int16)
    d = Domain(Crop(5, 6, 1, 3, 2, 5), extra=1)
    assert (d.rows, d.cols, d.stride, d.n) == (2, 3, 4, 8)
    out = np.empty(20, np.int16)
    keys = d.fill_keys(out, a, np.int16(-1))
    np.testing.assert_array_equal(keys.reshape(2, 4), [[8, 9, 10, -1], [14, 15, 16, -1]])
    # junk pixels repeat the row's last value in take() and map to that pixel in global_index()
    np.testing.assert_array_equal(d.take(a).reshape(2, 4), [[8, 9, 10, 10], [14, 15, 16, 16]])
    np.testing.assert_array_equal(a.ravel()[d.global_index(np.arange(d.n))], d.take(a))


def test_domain_grid_serves_both_neighbouring_samples_contiguously():
    H, W = 4, 5
    grid = np.arange((H + 1) * (W + 1)).reshape(H + 1, W + 1)
    d = Domain(Crop(H, W, 1, 3, 1, 4), extra=1)
    g = d.take_grid(grid)
    assert g.size == (d.rows + 1) * (d.cols + 1) + 1
    # pixel (r, c) of the domain: its sample is at r * stride + c, the one to its right one further,
    # the one below stride further
    for r in range(d.rows):
        for c in range(d.cols):
            i = r * d.stride + c
            assert g[i] == grid[1 + r, 1 + c]
            assert g[i + 1] == grid[1 + r, 2 + c]
            assert g[i + d.stride] == grid[2 + r, 1 + c]


@pytest.mark.parametrize("z", [1, 2, 3, 7, 8, 100, 999, 1000, 1024, 65535])
def test_depth_bucket_is_the_largest_quarter_octave_below(z):
    b, lo = depth_bucket(z)
    assert lo == 2.0 ** (b / 4) and lo <= z < 2.0 ** ((b + 1) / 4)


def test_plan_cache_keeps_the_most_recently_used():
    built = []
    cache = PlanCache(size=2)

    def build(k):
        return lambda: built.append(k) or f"plan{k}"

    assert cache.get(1, build(1)) == "plan1"
    assert cache.get(2, build(2)) == "plan2"
    assert cache.get(1, build(1)) == "plan1"  # hit: not built again, now the most recent
    assert cache.get(3, build(3)) == "plan3"  # evicts 2, the least recently used
    assert len(cache) == 2
    assert cache.get(1, build(1)) == "plan1"
    assert cache.get(2, build(2)) == "plan2"
    assert built == [1, 2, 3, 2]
