"""The reference-count-free views of kernel_views: the same data as numpy's views."""

import numpy as np
from numba import njit

from imitate_eval.kernel_views import as_rows, borrowed


@njit(cache=False)
def _rows_of_borrowed(flat, start, n_rows, n_cols):
    view = borrowed(flat)
    return as_rows(view[start:start + n_rows * n_cols], n_rows, n_cols).copy()


@njit(cache=False)
def _write_through(flat, start, n_rows, n_cols, row, col, value):
    as_rows(borrowed(flat)[start:start + n_rows * n_cols], n_rows, n_cols)[row, col] = value


@njit(cache=False)
def _rows_kept(flat, n_rows, n_cols):
    # An owned (not borrowed) view that outlives its source variable: it must keep the data.
    return as_rows(flat.copy(), n_rows, n_cols)


def test_as_rows_of_a_borrowed_slice_is_numpy_reshape():
    flat = np.random.default_rng(1).normal(size=40)
    for start, rows, cols in ((0, 5, 3), (7, 3, 9), (12, 1, 1), (3, 0, 4)):
        expected = flat[start:start + rows * cols].reshape(rows, cols)
        got = _rows_of_borrowed(flat, start, rows, cols)
        assert got.shape == expected.shape
        assert np.array_equal(got, expected)


def test_a_write_into_the_view_lands_in_the_buffer():
    flat = np.zeros(20)
    _write_through(flat, 4, 3, 4, 2, 1, 5.0)
    expected = np.zeros(20)
    expected[4 + 2 * 4 + 1] = 5.0
    assert np.array_equal(flat, expected)


def test_an_owned_view_keeps_its_data_alive():
    flat = np.arange(12.0)
    kept = _rows_kept(flat, 4, 3)
    assert np.array_equal(kept, np.arange(12.0).reshape(4, 3))
    assert kept.flags.c_contiguous
