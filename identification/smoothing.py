"""Moving averages over an evenly sampled series (the aligned 0.1 s grid)."""
from __future__ import annotations

import numpy as np


def centred_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` samples (odd), NaN-aware (NaN where none)."""
    if window <= 1:
        return np.asarray(x, float)
    ok = np.isfinite(x)
    k = np.ones(window)
    s = np.convolve(np.where(ok, x, 0.0), k, "same")
    c = np.convolve(ok.astype(float), k, "same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c >= window / 2, s / c, np.nan)
