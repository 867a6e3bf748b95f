"""The guards that property tests of degenerate input asked for (issue 19): a design's rank
checked before a fit, centred windows on series shorter than the window, distances over a
table whose time runs back."""
from __future__ import annotations

import numpy as np

from identification.designs import rank_why
from identification.road import distance_from_speed
from identification.smoothing import centred_mean, window_sums

NAMES = ("a", "b", "c")


def test_rank_why_names_the_measured_rank_and_the_constant_column():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.normal(size=50), np.ones(50), rng.normal(size=50)])
    assert rank_why(x, NAMES) is None  # full rank: fitted
    x[:, 2] = 2.0 * x[:, 0]  # collinear
    assert "rank 2 of 3" in rank_why(x, NAMES, what="the fit")
    x[:, 0] = x[:, 2] = 1.0
    why = rank_why(x, NAMES)
    assert "rank 1 of 3" in why and "constant: a, b, c" in why
    assert "2 rows < 3 coefficients" in rank_why(x[:2], NAMES)
    x[5, 1] = np.nan
    assert "1 rows with non-finite regressors" in rank_why(x, NAMES)
    # instruments of a two-stage fit are checked too
    z = np.column_stack([rng.normal(size=50), np.ones(50), np.zeros(50)])
    x = np.column_stack([rng.normal(size=50), np.ones(50), rng.normal(size=50)])
    assert "instruments have rank 2 of 3" in rank_why(x, NAMES, z)


def test_centred_windows_on_a_series_shorter_than_the_window():
    x = np.array([1.0, 2.0, np.nan, 4.0])
    s, c = window_sums(x, 9)
    assert s.shape == c.shape == (4,)  # np.convolve "same" gave 9
    np.testing.assert_allclose(s, 7.0)
    np.testing.assert_allclose(c, 3.0)
    np.testing.assert_allclose(centred_mean(x, 9), np.nan)  # 3 of 9 < half the window
    # NaN where fewer than half the window's samples are finite (the last: 1 of 3)
    np.testing.assert_allclose(centred_mean(x, 3), [1.5, 1.5, 3.0, np.nan])
    y = np.arange(20.0)
    np.testing.assert_allclose(centred_mean(y, 5)[2:-2], y[2:-2])  # unchanged where it fits


def test_distance_goes_on_where_time_runs_back():
    """A series' aligned table: a second drive starting again at t = 0 adds its distance."""
    t = np.r_[np.arange(0.0, 10.0, 1.0), np.arange(0.0, 10.0, 1.0)]
    d, filled = distance_from_speed(t, np.full(20, 2.0))
    assert filled == 0 and np.all(np.diff(d) >= 0)
    assert d[-1] == 2.0 * 18  # 9 s of each drive at 2 m/s; the jump back adds nothing
