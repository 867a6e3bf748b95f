"""Least-squares designs a drive cannot identify: the check before a fit, with its reason.

A regression on a drive whose regressors do not vary independently (one gear, a constant
speed, a grade of zero, a signal held at one value) has a singular design: LAPACK then
raises (``LinAlgError: Singular matrix``, ``SVD did not converge`` on non-finite values) or
returns coefficients that mean nothing. A stage checks the design first and says, as its
``not_identified`` reason, which measured rank the drive gave.
"""
from __future__ import annotations

import numpy as np


def rank_why(x: np.ndarray, names, z: np.ndarray | None = None, what: str = "the fit") -> str | None:
    """Why the design ``x`` (rows × columns ``names``; instruments ``z`` of the same width
    for two-stage least squares) cannot be fitted, or None when it can: fewer finite rows
    than columns, non-finite values, or a numerical rank below the number of columns
    (``numpy.linalg.matrix_rank``'s default tolerance, the singular values' machine-precision
    bound)."""
    names = list(names)
    k = len(names)
    for label, m in (("regressors", x), ("instruments", z)):
        if m is None:
            continue
        m = np.asarray(m, float)
        if m.ndim != 2 or m.shape[0] < k:
            return f"{what}: {m.shape[0] if m.ndim else 0} rows < {k} coefficients ({', '.join(names)})"
        if not np.isfinite(m).all():
            return f"{what}: {int((~np.isfinite(m)).any(axis=1).sum())} rows with non-finite {label}"
        rank = int(np.linalg.matrix_rank(m))
        if rank < k:
            still = [n for n, c in zip(names, m.T) if np.ptp(c) == 0]
            return (f"{what}: the {label} have rank {rank} of {k} ({', '.join(names)}) on "
                    f"{m.shape[0]} rows" + (f"; constant: {', '.join(still)}" if still else "")
                    + ": the drive does not vary them independently")
    return None
