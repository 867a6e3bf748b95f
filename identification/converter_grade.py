"""Road grade for the converter's locked-phase force balance (:mod:`identification.converter`)
that pitch noise cannot bias.

The force balance regresses the wheel force on m g sin θ among its other terms. Taken from
a noisy VDS pitch (SPN 583; a real inclinometer scatters by 0.1–0.5°, more in vibration),
the grade is a regressor measured with error, and least squares attenuates its coefficient
1/η by the reliability ratio var θ / (var θ + σ_u²) (errors-in-variables: Fuller,
*Measurement Error Models*, 1987, §1.1). On a gentle route the noise is as large as the
grade signal and 1/η comes out near 0.6 where ~1.05 is true. Two ways round it, in order:

* **DEM** (``--dem``): the grade the road stage takes from SRTM tiles at the GPS positions
  (:func:`identification.road.identify`: interval means of the elevation over distance, a
  smoothing spline, its derivative). Its error is that of a smoothed profile, not the
  pitch's white noise, so it enters the balance as the regressor.
* **pitch, instrumented by its own distance profile**: the grade is a smooth function of
  the distance along the route; the pitch's noise is not. The drive's samples are split
  into two folds of interleaved time blocks (``grade_fold_s``); each fold's pitch, averaged
  over distance bins (``grade_bin_m``), gives a cubic smoothing spline over distance
  (:func:`scipy.interpolate.make_smoothing_spline`, penalised second derivative; Wahba
  1990), and the *other* fold's spline at a sample's distance is that sample's instrument:
  it follows the grade and shares none of the sample's noise (samples within
  ``grade_fold_guard_s`` of a block edge are kept out of the splines, as their smoothing
  window reaches into the other fold). Two-stage least squares
  (:class:`statsmodels.sandbox.regression.gmm.IV2SLS`) of the wheel force on the measured
  regressors with the instrument in place of the pitch is then consistent whatever the
  spline's smoothing (Carroll, Ruppert, Stefanski & Crainiceanu, *Measurement Error in
  Nonlinear Models*, 2nd ed., 2006, ch. 6; cross-fitted instruments as in Chernozhukov et
  al., Econometrics J. 21, 2018). The spline's λ is the one that predicts the other fold's
  pitch best (a cross-validation the pitch's noise cannot fool: generalised cross-validation
  on 10 Hz samples, whose noise is correlated through the alignment's interpolation,
  undersmooths). The pitch's scatter about the other fold's spline is the noise estimate σ_u
  (°, as aligned; an upper bound, as it holds the spline's own error too: on city12's hilly,
  winding route 0.17° for 0.09°, on the gentle one within 3 %). The spline of all samples
  is the grade estimate the turbine torques and the gear factors are computed with.

Units: distance m, pitch and grade profiles in degrees, sin θ dimensionless, λ of the spline
in the units of :func:`~scipy.interpolate.make_smoothing_spline` with x in m.

Either way the coefficients' 95 % intervals come from a block bootstrap over time blocks of
``ci_block_s`` (non-overlapping blocks resampled with replacement, Carlstein, Ann. Stat. 14,
1986), which carries the residuals' correlation along the drive; μ(ν) is not identified when
the interval of 1/η is wider than ±``max_grade_ci_half_width`` or the instrument is weak
(first-stage F below ``min_first_stage_f``; Staiger & Stock, Econometrica 65, 1997).

Not modelled: a body pitch that follows the acceleration (squat; none in the synthetic bus)
would correlate the pitch's error with m a; a constant mounting offset of the sensor goes
into the rolling term f/η, not 1/η.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from acquisition.errors import InputError


# ---- the DEM's grade ---------------------------------------------------------------------------
def dem_grade(df, road_cfg: dict, dem: Path, recording: Path | None = None) -> dict:
    """sin θ per aligned sample from the DEM grade (:func:`identification.road.identify`,
    its settings ``road_cfg`` = ``[identification.road]``), with the figures of the road
    profile; ``{"why": ...}`` when the road stage cannot give it (no positions, voids)."""
    from identification.road import identify

    try:
        road, _, ident, _, counts = identify(df, road_cfg, Path(dem), recording)
    except InputError as err:
        return {"why": f"no DEM grade ({err})"}
    grade = road["grade"].cast(float).fill_null(float("nan")).to_numpy()
    return {"sin_theta": np.sin(np.arctan(grade)),
            "figures": {"elevation_source": ident["elevation_source"],
                        "position_source": ident["position_source"],
                        "tiles": ident["tiles"], "grade_rms_pct": ident["grade"]["rms_pct"],
                        "smoothing": ident["smoothing"],
                        "dem_void_or_outside": counts.get("dem_void_or_outside")}}


# ---- the pitch's distance profile --------------------------------------------------------------
def folds(t: np.ndarray, block_s: float, guard_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(fold 0/1 of each sample: interleaved blocks of ``block_s`` seconds, whether the
    sample is at least ``guard_s`` inside its block)."""
    pos = (t - t[0]) / block_s
    block = np.floor(pos).astype(int)
    frac = (pos - block) * block_s
    return block % 2, (frac >= guard_s) & (block_s - frac >= guard_s)


def bin_means(distance_m: np.ndarray, pitch_deg: np.ndarray, keep: np.ndarray, bin_m: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean distance m, mean pitch °, samples) of the kept samples per distance bin of
    ``bin_m``, bins without samples left out. Each sample weighs alike: the noise is per
    sample, and at a stop (no distance) many samples see one place's grade."""
    ok = keep & np.isfinite(pitch_deg) & np.isfinite(distance_m)
    k = np.floor(distance_m[ok] / bin_m).astype(int)
    n = np.bincount(k)
    with np.errstate(invalid="ignore", divide="ignore"):
        centre = np.bincount(k, weights=distance_m[ok]) / n
        mean = np.bincount(k, weights=pitch_deg[ok]) / n
    have = n > 0
    return centre[have], mean[have], n[have]


def spline(bins: tuple, lam: float):
    """The cubic smoothing spline through the bin means (weights = samples per bin)."""
    from scipy.interpolate import make_smoothing_spline

    x, y, n = bins
    return make_smoothing_spline(x, y, w=n / n.mean(), lam=lam)


def _at(fit, bins: tuple, d: np.ndarray) -> np.ndarray:
    """The spline at distances ``d``, held beyond its first and last bin."""
    return fit(np.clip(d, bins[0][0], bins[0][-1]))


def cross_fitted_profile(t: np.ndarray, distance_m: np.ndarray, pitch_deg: np.ndarray,
                         cfg: dict) -> dict:
    """The other fold's pitch profile at each sample (the instrument, °), the profile of all
    samples (the grade estimate, °), the λ that predicts the other fold's pitch best, and
    the pitch's scatter about the other fold's profile (σ_u, °, as aligned); ``{"why": ...}``
    when a fold has fewer than ``min_grade_bins`` bins with a pitch."""
    fold, inner = folds(t, cfg["grade_fold_s"], cfg["grade_fold_guard_s"])
    parts = [bin_means(distance_m, pitch_deg, inner & (fold == f), cfg["grade_bin_m"])
             for f in (0, 1)]
    if min(len(b[0]) for b in parts) < cfg["min_grade_bins"]:
        return {"why": f"fewer than {cfg['min_grade_bins']} distance bins of "
                       f"{cfg['grade_bin_m']:g} m with a pitch in each fold"}
    log_lam, mse = _best_lambda(lambda e: _cross_mse(parts, fold, inner, distance_m,
                                                     pitch_deg, 10.0 ** e),
                                cfg["grade_lambda_log10"])
    lam = 10.0 ** log_lam
    every = bin_means(distance_m, pitch_deg, np.ones(len(t), bool), cfg["grade_bin_m"])
    lo, hi = cfg["grade_lambda_log10"]
    return {"instrument_deg": _other_fold(parts, fold, distance_m, lam),
            "profile_deg": _at(spline(every, lam), every, distance_m),
            "lambda": lam, "noise_deg": float(np.sqrt(mse)),
            "lambda_at_bound": bool(min(log_lam - lo, hi - log_lam) < 0.1),
            "bins_per_fold": [len(b[0]) for b in parts]}


def _best_lambda(score, bounds: list[float]) -> tuple[float, float]:
    """(log10 λ, score) minimising ``score(log10 λ)`` in ``bounds``: the best of a grid of
    whole decades, refined by bounded Brent (:func:`scipy.optimize.minimize_scalar`) within
    a decade either side."""
    from scipy.optimize import minimize_scalar

    lo, hi = bounds
    grid = np.arange(lo, hi + 1e-9, 1.0)
    scores = [score(e) for e in grid]
    k = int(np.argmin(scores))
    fit = minimize_scalar(score, bounds=(max(lo, grid[k] - 1), min(hi, grid[k] + 1)),
                          method="bounded", options={"xatol": 0.05})
    return (float(fit.x), float(fit.fun)) if fit.fun <= scores[k] else (float(grid[k]), scores[k])


def _other_fold(parts: list, fold: np.ndarray, d: np.ndarray, lam: float) -> np.ndarray:
    fits = [_at(spline(b, lam), b, d) for b in parts]
    return np.where(fold == 0, fits[1], fits[0])


def _cross_mse(parts, fold, inner, d, pitch, lam) -> float:
    """Mean squared difference of the inner samples' pitch from the other fold's profile."""
    e = pitch - _other_fold(parts, fold, d, lam)
    ok = inner & np.isfinite(e)
    return float(np.mean(e[ok] ** 2))


# ---- the coefficients' intervals ---------------------------------------------------------------
def block_bootstrap(fit, t: np.ndarray, cfg: dict) -> np.ndarray:
    """Coefficient draws of ``fit(rows) -> coef`` on the rows resampled in whole time blocks
    of ``ci_block_s`` (``bootstrap_draws`` of them, seed ``bootstrap_seed``)."""
    block = np.floor((t - t.min()) / cfg["ci_block_s"]).astype(int)
    rows = [np.flatnonzero(block == b) for b in np.unique(block)]
    rng = np.random.default_rng(cfg["bootstrap_seed"])
    draws = [fit(np.concatenate([rows[i] for i in rng.integers(0, len(rows), len(rows))]))
             for _ in range(int(cfg["bootstrap_draws"]))]
    return np.array(draws)


def percentile_ci(draws: np.ndarray, level: float = 0.95) -> list[list[float]]:
    """[low, high] per column of the draws (percentile interval)."""
    a = 100 * (1 - level) / 2
    return np.percentile(draws, [a, 100 - a], axis=0).T.tolist()


def first_stage(x_grade: np.ndarray, z: np.ndarray) -> dict:
    """OLS of the measured grade regressor on all instruments (statsmodels): the
    instrument's slope and its F (= t², one instrument); a weak instrument (F < 10) biases
    two-stage least squares towards least squares (Staiger & Stock 1997)."""
    import statsmodels.api as sm

    fit = sm.OLS(x_grade, z).fit()
    return {"slope": float(fit.params[1]), "f": float(fit.tvalues[1] ** 2)}


def unidentified_why(est: dict, cfg: dict) -> str | None:
    """Why the grade coefficient 1/η is not identified by this drive (None: it is)."""
    lo, hi = est["ci95"]["1/eta"]
    half = (hi - lo) / 2
    weak = est.get("first_stage") and est["first_stage"]["f"] < cfg["min_first_stage_f"]
    if half <= cfg["max_grade_ci_half_width"] and not weak:
        return None
    if est["source"] == "vds_pitch":
        what = (f"VDS pitch noise σ {est['pitch_noise_deg']:.2f}° against a grade signal of "
                f"{est['grade_signal_deg']:.2f}° (SD of its distance profile where locked)")
    else:
        what = f"DEM grade signal {est['grade_signal_deg']:.2f}° (SD where locked)"
    if weak:
        return (f"{what}: the pitch's profile is a weak instrument (first-stage F "
                f"{est['first_stage']['f']:.1f} < {cfg['min_first_stage_f']:g})")
    return (f"{what}: grade coefficient 1/η = {est['coefficients']['1/eta']:.3f}, 95 % CI "
            f"[{lo:.3f}, {hi:.3f}] wider than ±{cfg['max_grade_ci_half_width']:g}")


__all__ = ["dem_grade", "cross_fitted_profile", "block_bootstrap", "percentile_ci",
           "first_stage", "unidentified_why"]
