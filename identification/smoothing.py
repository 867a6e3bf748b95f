"""Moving averages over an evenly sampled series (the aligned 0.1 s grid)."""
from __future__ import annotations

import numpy as np


def centred_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` samples (odd), NaN-aware (NaN where none)."""
    x = np.asarray(x, float)
    if window <= 1:
        return x
    s, c = window_sums(x, window)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c >= window / 2, s / c, np.nan)


def window_sums(x: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(sum of the finite values, their count) over the centred ``window`` of every sample,
    as long as ``x``: the centred part of the full convolution (mode "same" returns
    max(len(x), window) samples, more than x has on a series shorter than the window)."""
    x = np.asarray(x, float)
    ok = np.isfinite(x)
    k = np.ones(window)
    lo = (window - 1) // 2
    return (np.convolve(np.where(ok, x, 0.0), k)[lo:lo + len(x)],
            np.convolve(ok.astype(float), k)[lo:lo + len(x)])
