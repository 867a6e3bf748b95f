"""How much of the acceleration a VDS pitch reads, identified from the drive alone.

A pitch sensor built on an accelerometer measures the specific force along the bus,
g sin θ + a, so its inclination reads sin(pitch) = sin θ + k·a/g: k = 1 for a bare
inclinometer, less when partly gyro-compensated, 0 for a GNSS/gyro pitch (J1939-71 SPN 583
says "pitch", not how it is measured). Taken as the grade, k·a/g is a force of k·m·a that
the force balance books as grade: on an accelerating city bus it is as large as the grade.

The grade is a function of the place on the road; the acceleration is not. Within a short
stretch of distance (``bin_m``) the grade barely changes, while a bus pulling out of a stop
or braking into one changes its acceleration within metres. So k is the slope of the
within-stretch deviations of sin(pitch) on those of a/g (the fixed-effects, or "within",
estimator of a partially linear model with the grade as a step function of distance;
Robinson 1988, Econometrica 56(4), 931-954, for the partially linear model; Wooldridge,
*Econometric Analysis of Cross Section and Panel Data*, 2nd ed., §10.5, for the within
estimator and its robust standard error). The pitch's white noise is not correlated with
a, so it widens the interval without biasing k; the grade's change inside a stretch
(≤ bin_m × its curvature) is the only bias and is of second order.

Units: speed m/s, acceleration m/s², pitch degrees, distance m, k dimensionless.
"""
from __future__ import annotations

import numpy as np

G_M_PER_S2 = 9.80665


def pitch_acceleration_share(distance_m: np.ndarray, speed_m_per_s: np.ndarray,
                             acceleration_m_per_s2: np.ndarray, pitch_deg: np.ndarray,
                             cfg: dict) -> dict:
    """k of sin(pitch) = sin θ(distance) + k·a/g, with its 95 % interval (cluster-robust over
    the distance stretches), from moving samples (``min_speed_m_per_s``) grouped into
    stretches of ``bin_m``. Returns {k, ci, samples, stretches, applied, why}: ``applied``
    when at least ``min_samples`` samples say k lies beyond ``min_share`` with its interval
    clear of 0; otherwise ``why`` names what was missing (k is then taken as 0)."""
    d, v, a = (np.asarray(x, float) for x in (distance_m, speed_m_per_s, acceleration_m_per_s2))
    s = np.sin(np.radians(np.asarray(pitch_deg, float)))
    ok = np.isfinite(d) & np.isfinite(v) & np.isfinite(a) & np.isfinite(s) \
        & (v >= cfg["min_speed_m_per_s"])
    out = {"k": None, "ci": None, "samples": int(ok.sum()), "stretches": 0, "applied": False,
           "method": f"within-stretch least squares of sin(pitch) on a/g, stretches of "
                     f"{cfg['bin_m']:g} m of distance (module identification.pitch_acceleration)"}
    if ok.sum() < cfg["min_samples"]:
        return {**out, "why": f"{int(ok.sum())} moving samples with a pitch, "
                              f"{cfg['min_samples']} needed"}
    stretch = np.floor(d[ok] / cfg["bin_m"]).astype(np.int64)
    _, group = np.unique(stretch, return_inverse=True)
    x, y = _within(a[ok] / G_M_PER_S2, group), _within(s[ok], group)
    sxx = float(x @ x)
    if sxx <= 0:
        return {**out, "why": "the acceleration does not change within a stretch of road"}
    k = float(x @ y) / sxx
    score = np.bincount(group, weights=x * (y - k * x))  # per-stretch scores: clustered SE
    se = float(np.sqrt(score @ score)) / sxx
    ci = [k - 1.96 * se, k + 1.96 * se]
    out.update(k=round(k, 4), ci=[round(c, 4) for c in ci], stretches=int(group.max() + 1),
               standard_error=round(se, 5))
    if abs(k) < cfg["min_share"] or ci[0] <= 0 <= ci[1]:
        return {**out, "why": f"k = {k:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]: not beyond "
                              f"{cfg['min_share']:g} or not clear of 0 (a GNSS/gyro pitch)"}
    return {**out, "applied": True}


def _within(x: np.ndarray, group: np.ndarray) -> np.ndarray:
    """x less its group mean."""
    n = np.bincount(group)
    return x - (np.bincount(group, weights=x) / n)[group]


def corrected_pitch_deg(pitch_deg: np.ndarray, acceleration_m_per_s2: np.ndarray,
                        k: float) -> np.ndarray:
    """The grade angle the pitch tells, degrees: asin(sin(pitch) − k·a/g) (where a is not
    known, the pitch as sent)."""
    a = np.nan_to_num(np.asarray(acceleration_m_per_s2, float))
    s = np.sin(np.radians(np.asarray(pitch_deg, float))) - k * a / G_M_PER_S2
    return np.degrees(np.arcsin(np.clip(s, -1.0, 1.0)))
