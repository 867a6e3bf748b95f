"""fuelmap: the fuel-rate map over the whole operating range, by regression kriging.

The measured steady-state bins (``outliers/clean.parquet``: engine speed, bare-engine map
torque, median fuel rate) cover only where the bus drove; VECTO needs a map from idle to
cut-off speed and from the motoring curve (fuel 0) up to full load (``torque/torque.json``).

Model (regression kriging, Hengl, Heuvelink & Rossiter 2007, *Computers & Geosciences* 33,
1301–1315; Cressie, *Statistics for Spatial Data*, 1993, §3.4):

* **Willans trend.**  Fuel is indicated power over indicated efficiency (Heywood, *Internal
  Combustion Engine Fundamentals*, 2nd ed., §2.7, §13.5)::

      T_i   = T − T_mot(n)                 indicated torque: map torque above the motoring curve
      P_i   = T_i · ω / 1000               indicated power, kW
      ṁ_f   = P_i · ISFC(n, T_i)           g/h, ISFC = 3600 / (η_i · LHV) in g/kWh

  ISFC is smooth and slowly varying, so it is a low-order polynomial in the normalised axes
  u = (n − n_idle)/(n_cut − n_idle), v = T_i/ΔT (ΔT: full-load minus motoring torque span),
  fitted by robust (Tukey bisquare, IRLS) weighted least squares on the fuel rate itself.
  Fuel is then exactly 0 on the motoring curve (P_i = 0) whatever the fit, and the trend
  carries the extrapolation up to full load (Willans lines: fuel linear in T_i).
* **Kriging of the residuals.**  The ISFC residuals are kriged (ordinary kriging, pykrige)
  on (u, v) with a variogram (spherical/exponential/gaussian) *with a nugget*, fitted here by
  weighted least squares on the experimental semivariogram (Cressie 1985, *Math. Geol.* 17,
  563–586: weights N_h/γ(h)²) of at most ``variogram_max_points`` points.  The nugget is kept
  above ``nugget_floor`` of the sill: it is the bins' measurement noise, and it keeps the
  kriging matrix well conditioned (a nugget-free Gaussian variogram is not).  Kriging is
  smoothing (pykrige ``exact_values=False``), not interpolating.  Kriging variance per cell is
  P_i² times the residual field's; it does not include the trend coefficients' uncertainty.
* **Many points.**  pykrige's global kriging needs all pairwise distances (O(N²) memory).
  Above ``max_kriging_points`` the residuals are first averaged (weighted) in square bins of
  ``kriging_bin`` on the normalised axes, the bin grown until few enough remain.

``FuelMapModel`` is the estimator (fit / predict / score); :func:`run_stage` reads the files,
fits, cross-validates (k-fold), builds the grid and writes ``grid.parquet``, ``cv.parquet``,
``fuelmap.json`` and the plots (docs/identification.md, "fuelmap/").
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import InputError

RPM_TO_RAD_PER_S = 2.0 * np.pi / 60.0
STAGE = "fuelmap"
VERSION = 1
#: Columns of outliers/clean.parquet this stage reads (docs/identification.md).
BIN_COLUMNS = ("engine_speed_rpm", "torque_nm", "fuel_rate_g_per_h", "n")
VARIOGRAM_MODELS = ("spherical", "exponential", "gaussian")
#: Kriging predictions run in chunks of at most this many point × query pairs (32 MB a matrix).
_CHUNK_ELEMENTS = 4_000_000


# --------------------------------------------------------------------------- physics

def power_kw(speed_rpm, torque_nm) -> np.ndarray:
    """Shaft power P = T·ω/1000, kW (ω = 2π n/60)."""
    return np.asarray(torque_nm, float) * np.asarray(speed_rpm, float) * RPM_TO_RAD_PER_S / 1e3


def bsfc_g_per_kwh(fuel_g_per_h, speed_rpm, torque_nm) -> np.ndarray:
    """Brake-specific fuel consumption BSFC = ṁ_f / P, g/kWh; NaN where P ≤ 0 (motoring,
    zero load: BSFC is undefined there)."""
    p = power_kw(speed_rpm, torque_nm)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(p > 0, np.asarray(fuel_g_per_h, float) / p, np.nan)


# --------------------------------------------------------------------------- curves

@dataclass
class TorqueCurves:
    """Full-load and motoring torque (N m, map axis, VECTO sign: motoring ≤ 0) over speed,
    from ``torque/torque.json`` (``identified.full_load`` and ``identified.motoring``)."""

    full_speed_rpm: np.ndarray
    full_torque_nm: np.ndarray
    motoring_speed_rpm: np.ndarray
    motoring_torque_nm: np.ndarray

    @property
    def speed_range_rpm(self) -> tuple[float, float]:
        """Idle … cut-off: the speeds both curves cover."""
        lo = max(self.full_speed_rpm[0], self.motoring_speed_rpm[0])
        hi = min(self.full_speed_rpm[-1], self.motoring_speed_rpm[-1])
        return float(lo), float(hi)

    def full_load(self, speed_rpm) -> np.ndarray:
        return np.interp(speed_rpm, self.full_speed_rpm, self.full_torque_nm)

    def motoring(self, speed_rpm) -> np.ndarray:
        return np.interp(speed_rpm, self.motoring_speed_rpm, self.motoring_torque_nm)

    @property
    def torque_span_nm(self) -> float:
        """Largest full-load minus smallest motoring torque: the torque normalisation."""
        return float(self.full_torque_nm.max() - self.motoring_torque_nm.min())


def read_torque_curves(path) -> tuple[TorqueCurves | None, str | None]:
    """The curves of torque.json (a file or its folder); ``(None, why)`` when the torque
    stage could not identify them.  A file that is not a torque.json raises InputError."""
    path = Path(path)
    if path.is_dir():
        path = path / "torque.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("no such file (the torque stage writes it)", path=path) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"not valid JSON: {err}", path=path) from None
    if not isinstance(data, dict) or not isinstance(data.get("identified"), dict):
        raise InputError("no 'identified' object: not a stage JSON", path=path)
    arrays = {}
    for curve in ("full_load", "motoring"):
        node = data["identified"].get(curve)
        if not isinstance(node, dict):
            return None, f"{curve} curve not identified by the torque stage ({path.name})"
        for key in ("speed_rpm", "torque_nm"):
            try:
                values = np.asarray(node[key], float)
            except (KeyError, TypeError, ValueError):
                raise InputError(f"identified.{curve}.{key} missing or not numbers",
                                 path=path) from None
            if values.ndim != 1 or len(values) < 2 or not np.isfinite(values).all():
                raise InputError(f"identified.{curve}.{key}: need ≥ 2 finite numbers",
                                 path=path)
            arrays[curve, key] = values
        speed, torque = arrays[curve, "speed_rpm"], arrays[curve, "torque_nm"]
        if len(speed) != len(torque) or np.any(np.diff(speed) <= 0):
            raise InputError(f"identified.{curve}: speed_rpm must increase strictly and "
                             f"match torque_nm in length", path=path)
    if np.any(arrays["motoring", "torque_nm"] > 0):
        raise InputError("identified.motoring.torque_nm must be ≤ 0 (VECTO sign)", path=path)
    return TorqueCurves(arrays["full_load", "speed_rpm"], arrays["full_load", "torque_nm"],
                        arrays["motoring", "speed_rpm"], arrays["motoring", "torque_nm"]), None


def read_bins(path) -> pl.DataFrame:
    """outliers/clean.parquet (a file or its folder), checked for the columns this stage
    needs; ``weight`` (1) and ``rejected`` (false) are added when absent."""
    path = Path(path)
    if path.is_dir():
        path = path / "clean.parquet"
    try:
        table = pl.read_parquet(path)
    except FileNotFoundError:
        raise InputError("no such file (the outliers stage writes it)", path=path) from None
    except Exception as err:  # polars raises several types for a file that is not parquet
        raise InputError(f"not a parquet table: {err}", path=path) from None
    missing = [c for c in BIN_COLUMNS if c not in table.columns]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}", path=path)
    if "weight" not in table.columns:
        table = table.with_columns(weight=pl.lit(1.0))
    if "rejected" not in table.columns:
        table = table.with_columns(rejected=pl.lit(False))
    return table


# --------------------------------------------------------------------------- binning

def bin_points(u, v, z, weight, bin_size: float):
    """Weighted means of (u, v, z) in square bins of ``bin_size`` on the normalised axes;
    returns (u, v, z, weight sum) per occupied bin."""
    iu = np.floor(np.asarray(u) / bin_size).astype(np.int64)
    iv = np.floor(np.asarray(v) / bin_size).astype(np.int64)
    key = (iu - iu.min()) * (iv.max() - iv.min() + 1) + (iv - iv.min())
    _, inverse = np.unique(key, return_inverse=True)
    w = np.bincount(inverse, weights=weight)
    mean = [np.bincount(inverse, weights=weight * x) / w for x in (u, v, z)]
    return mean[0], mean[1], mean[2], w


def bin_table(speed_rpm, torque_nm, fuel_g_per_h, speed_bin_rpm: float, torque_bin_nm: float,
              dt_s: float) -> pl.DataFrame:
    """Steady samples to the per-bin table of outliers/clean.parquet (mean speed and torque,
    median fuel, MAD, n, time_s), for the many-points benchmark and tests."""
    frame = pl.DataFrame({"s": np.asarray(speed_rpm, float), "t": np.asarray(torque_nm, float),
                          "f": np.asarray(fuel_g_per_h, float)})
    out = (frame.with_columns(sb=(pl.col("s") / speed_bin_rpm).floor().cast(pl.Int64),
                              tb=(pl.col("t") / torque_bin_nm).floor().cast(pl.Int64))
           .group_by("sb", "tb")
           .agg(engine_speed_rpm=pl.col("s").mean(), torque_nm=pl.col("t").mean(),
                fuel_rate_g_per_h=pl.col("f").median(),
                fuel_mean_g_per_h=pl.col("f").mean(),
                mad_g_per_h=(pl.col("f") - pl.col("f").median()).abs().median(),
                n=pl.len())
           .sort("sb", "tb"))
    return out.with_columns(time_s=pl.col("n") * dt_s, weight=pl.lit(1.0),
                            rejected=pl.lit(False), reason=pl.lit(None, pl.String))


# --------------------------------------------------------------------------- variogram

def _variogram_function(model: str):
    from pykrige import variogram_models as vm

    if model not in VARIOGRAM_MODELS:
        raise ValueError(f"variogram_model must be one of {VARIOGRAM_MODELS}, not {model!r}")
    return getattr(vm, f"{model}_variogram_model")


def experimental_variogram(u, v, z, n_lags: int, max_lag: float):
    """Matheron's semivariogram γ(h) = Σ (z_i − z_j)²/(2 N_h) in ``n_lags`` distance classes
    up to ``max_lag`` (normalised axes); returns lag centres, γ, pair counts (non-empty)."""
    from scipy.spatial.distance import pdist

    xy = np.column_stack([u, v])
    d = pdist(xy)
    g = 0.5 * pdist(np.asarray(z, float)[:, None], "sqeuclidean")
    edges = np.linspace(0.0, max_lag, n_lags + 1)
    idx = np.digitize(d, edges) - 1
    keep = (idx >= 0) & (idx < n_lags)
    count = np.bincount(idx[keep], minlength=n_lags)
    gamma = np.bincount(idx[keep], weights=g[keep], minlength=n_lags)
    lag = np.bincount(idx[keep], weights=d[keep], minlength=n_lags)
    ok = count > 0
    return lag[ok] / count[ok], gamma[ok] / count[ok], count[ok]


def fit_variogram(lag, gamma, count, model: str, nugget_floor: float, max_lag: float):
    """[psill, range, nugget] (pykrige's order) by Cressie's weighted least squares,
    weights N_h/γ_model(h)²; nugget ≥ ``nugget_floor`` × sill."""
    from scipy.optimize import least_squares

    f = _variogram_function(model)
    sill0 = max(float(np.average(gamma, weights=count)), 1e-12)

    def residual(p):
        psill, rng, nug_share = p
        sill = psill / (1.0 - nug_share)
        model_g = f([psill, rng, nug_share * sill], lag)
        return np.sqrt(count) * (gamma - model_g) / np.maximum(model_g, 1e-12 * sill0)

    start = [0.7 * sill0, 0.5 * max_lag, max(0.2, nugget_floor)]
    fit = least_squares(residual, start, bounds=([1e-12 * sill0, 1e-3 * max_lag, nugget_floor],
                                                 [10.0 * sill0, 10.0 * max_lag, 0.95]))
    psill, rng, share = fit.x
    nugget = share * psill / (1.0 - share)
    return [float(psill), float(rng), float(nugget)]


# --------------------------------------------------------------------------- trend

def trend_terms(degree: int) -> list[tuple[int, int]]:
    """Exponents (i, j) of the monomials u^i v^j with i + j ≤ degree."""
    return [(i, t - i) for t in range(degree + 1) for i in range(t, -1, -1)]


def _design(u, v, terms) -> np.ndarray:
    return np.column_stack([u ** i * v ** j for i, j in terms])


def robust_wls(design, y, weight, iterations: int, c: float) -> np.ndarray:
    """Weighted least squares, re-weighted ``iterations`` times by Tukey's bisquare of the
    residuals scaled by c × MAD (IRLS; Holland & Welsch 1977, *Commun. Stat.* 6, 813–827)."""
    w = np.asarray(weight, float)
    robust = np.ones_like(w)
    for _ in range(iterations + 1):
        sw = np.sqrt(w * robust)
        coef, *_ = np.linalg.lstsq(design * sw[:, None], y * sw, rcond=None)
        r = y - design @ coef
        scale = 1.4826 * np.median(np.abs(r[w > 0])) or 1.0
        x = r / (c * scale)
        robust = np.where(np.abs(x) < 1.0, (1.0 - x * x) ** 2, 0.0)
    return coef


# --------------------------------------------------------------------------- kriging

class MeasurementErrorKriging:
    """Ordinary kriging with a known measurement-error variance per point ("kriging with
    measurement error", Cressie 1993 §3.2.1; Delhomme 1978, *Adv. Water Resour.* 1, 251–266):
    the covariance system is C + diag(τ²_i), C from the structural (nugget-free) part of the
    variogram, τ²_i the i-th point's noise.  The predicted value is the noise-free field and
    its variance σ² = C(0) − λᵀc₀ − μ.  pykrige's ordinary kriging takes one nugget for all
    points; a bin of 2,000 idle samples is far more precise than one of 5 and must count so.
    """

    def __init__(self, u, v, z, model: str, parameters, noise_variance) -> None:
        from scipy.linalg import lu_factor
        from scipy.spatial.distance import cdist

        self._f = _variogram_function(model)
        self._psill, self._range = parameters[0], parameters[1]
        self._xy = np.column_stack([u, v])
        self._z = np.asarray(z, float)
        n = len(self._z)
        a = np.ones((n + 1, n + 1))
        a[:n, :n] = self._covariance(cdist(self._xy, self._xy))
        a[:n, :n][np.diag_indices(n)] += noise_variance
        a[n, n] = 0.0
        self._lu = lu_factor(a)

    def _covariance(self, d) -> np.ndarray:
        return self._psill - self._f([self._psill, self._range, 0.0], d)

    def execute(self, style: str, u, v):
        """Like pykrige's ``execute("points", u, v)``: values and kriging variances."""
        from scipy.linalg import lu_solve
        from scipy.spatial.distance import cdist

        c0 = self._covariance(cdist(self._xy, np.column_stack([u, v])))
        sol = lu_solve(self._lu, np.vstack([c0, np.ones((1, c0.shape[1]))]))
        lam, mu = sol[:-1], sol[-1]
        return lam.T @ self._z, self._psill - np.sum(lam * c0, axis=0) - mu


# --------------------------------------------------------------------------- the estimator

class FuelMapModel:
    """Fuel rate (g/h) over engine speed × map torque: Willans/ISFC trend + ordinary kriging
    of its residuals (see the module docstring for the model and its sources).

    Parameters
    ----------
    curves : TorqueCurves
        Full-load and motoring curves: the motoring torque defines the indicated torque
        (fuel 0 there), both define the normalised axes.
    kriging : {"measurement_error", "pykrige"}
        :class:`MeasurementErrorKriging` (each point's noise τ²_i ∝ 1/(w_i P_i²), the fitted
        nugget its mean) or pykrige's OrdinaryKriging (one nugget for all points).
    variogram_model : {"spherical", "exponential", "gaussian"}
    trend_degree : int
        Degree of the ISFC polynomial in (u, v).
    n_lags, max_lag : int, float
        Experimental variogram classes, up to ``max_lag`` on the normalised axes.
    variogram_max_points : int
        The variogram is fitted on a random subsample of at most this many points.
    nugget_floor : float
        Smallest nugget as a share of the sill.
    max_kriging_points, kriging_bin : int, float
        Above this many points the residuals are binned (start size ``kriging_bin``).
    robust_iterations, robust_c : int, float
        Bisquare IRLS of the trend.
    weight_cap : float
        A bin weighs at most ``weight_cap`` (n × its outlier weight) in the trend fit and in
        the kriging noise: the long idle must not outweigh the map, and a quantised signal's
        median does not get more precise than its quantum however long it is averaged.
    random_state : int

    No defaults: the values are [identification.fuelmap] of pipeline.toml
    (:meth:`from_settings`).

    Learned attributes: ``trend_coef_``, ``variogram_parameters_`` ([psill, range, nugget]),
    ``kriging_points_``, ``data_box_`` (the (u, v) box of the data, where the trend is
    evaluated at most), ``n_fit_``.
    """

    def __init__(self, curves: TorqueCurves, *, kriging: str, variogram_model: str, trend_degree: int,
                 n_lags: int, max_lag: float, variogram_max_points: int, nugget_floor: float,
                 max_kriging_points: int, kriging_bin: float, robust_iterations: int,
                 robust_c: float, weight_cap: float, random_state: int) -> None:
        self.curves = curves
        self.kriging = kriging
        self.variogram_model = variogram_model
        self.trend_degree = trend_degree
        self.n_lags = n_lags
        self.max_lag = max_lag
        self.variogram_max_points = variogram_max_points
        self.nugget_floor = nugget_floor
        self.max_kriging_points = max_kriging_points
        self.kriging_bin = kriging_bin
        self.robust_iterations = robust_iterations
        self.robust_c = robust_c
        self.weight_cap = weight_cap
        self.random_state = random_state

    @classmethod
    def from_settings(cls, curves: TorqueCurves, cfg: dict) -> "FuelMapModel":
        """The estimator with [identification.fuelmap] of pipeline.toml."""
        keys = ("kriging", "variogram_model", "trend_degree", "n_lags", "max_lag",
                "variogram_max_points", "nugget_floor", "max_kriging_points", "kriging_bin",
                "robust_iterations", "robust_c", "weight_cap")
        return cls(curves, **{k: cfg[k] for k in keys}, random_state=cfg["seed"])

    # axes ------------------------------------------------------------------
    def indicated_power_kw(self, speed_rpm, torque_nm) -> np.ndarray:
        """P_i = (T − T_mot(n))·ω/1000, kW (≥ 0)."""
        n = np.asarray(speed_rpm, float)
        ti = np.asarray(torque_nm, float) - self.curves.motoring(n)
        return np.maximum(ti, 0.0) * n * RPM_TO_RAD_PER_S / 1e3

    def normalised(self, speed_rpm, torque_nm) -> tuple[np.ndarray, np.ndarray]:
        """u = (n − n_idle)/(n_cut − n_idle), v = (T − T_mot(n))/ΔT."""
        n = np.asarray(speed_rpm, float)
        lo, hi = self.curves.speed_range_rpm
        u = (n - lo) / (hi - lo)
        v = (np.asarray(torque_nm, float) - self.curves.motoring(n)) / self.curves.torque_span_nm
        return u, v

    def _trend_isfc(self, u, v) -> np.ndarray:
        (u0, v0), (u1, v1) = self.data_box_
        # outside the data's box the polynomial is held at its edge: ISFC constant there,
        # fuel linear in T_i (a Willans line), instead of a polynomial's runaway.
        return _design(np.clip(u, u0, u1), np.clip(v, v0, v1), self.terms_) @ self.trend_coef_

    # fit -------------------------------------------------------------------
    def fit(self, speed_rpm, torque_nm, fuel_g_per_h, weights=None) -> "FuelMapModel":
        n = np.asarray(speed_rpm, float)
        t = np.asarray(torque_nm, float)
        fuel = np.asarray(fuel_g_per_h, float)
        w = np.ones_like(n) if weights is None else np.asarray(weights, float)
        if len(n) < 3:
            raise ValueError(f"need at least 3 points to fit, got {len(n)}")
        u, v = self.normalised(n, t)
        p_i = self.indicated_power_kw(n, t)
        if np.any(p_i <= 0):
            raise ValueError("points at or below the motoring curve: fuel per indicated "
                             "power is undefined there")
        self.terms_ = trend_terms(self.trend_degree)
        self.data_box_ = ((u.min(), v.min()), (u.max(), v.max()))
        self.trend_coef_ = robust_wls(p_i[:, None] * _design(u, v, self.terms_), fuel,
                                      np.minimum(w, self.weight_cap), self.robust_iterations,
                                      self.robust_c)
        isfc = fuel / p_i
        resid = isfc - self._trend_isfc(u, v)
        # precision of a bin's ISFC: its fuel median's variance ∝ 1/n, divided by P_i²; n
        # capped as in the trend: the median of a quantised signal (LFE: 0.05 L/h) keeps an
        # error of up to half a quantum however many samples it has
        precision = np.minimum(w, self.weight_cap)
        ku, kv, kz, kw = u, v, resid, precision
        size = self.kriging_bin
        while len(ku) > self.max_kriging_points:
            ku, kv, kz, kw = bin_points(u, v, resid, precision, size)
            size *= 1.5
        self.kriging_points_ = len(ku)
        if not getattr(self, "_keep_variogram", False):
            self.variogram_parameters_ = self._fit_variogram(ku, kv, kz)
        self._krige(ku, kv, kz, kw)
        self.n_fit_ = len(n)
        return self

    def _fit_variogram(self, u, v, z):
        rng = np.random.default_rng(self.random_state)
        if len(u) > self.variogram_max_points:
            pick = rng.choice(len(u), self.variogram_max_points, replace=False)
            u, v, z = u[pick], v[pick], z[pick]
        self.variogram_lags_ = experimental_variogram(u, v, z, self.n_lags, self.max_lag)
        return fit_variogram(*self.variogram_lags_, self.variogram_model, self.nugget_floor,
                             self.max_lag)

    def _krige(self, u, v, z, precision) -> None:
        psill, _, nugget = self.variogram_parameters_
        if self.kriging == "measurement_error":
            # τ²_i ∝ 1/precision_i, scaled so that their mean is the fitted nugget
            noise = nugget / (precision * np.mean(1.0 / precision))
            floor = self.nugget_floor * (psill + nugget)
            self.kriging_ = MeasurementErrorKriging(u, v, z, self.variogram_model,
                                                    self.variogram_parameters_,
                                                    np.maximum(noise, floor))
        elif self.kriging == "pykrige":
            from pykrige.ok import OrdinaryKriging

            # pykrige computes the experimental variogram of all points anyway; with the
            # parameters given it does not fit one.
            self.kriging_ = OrdinaryKriging(u, v, z, variogram_model=self.variogram_model,
                                            variogram_parameters=list(self.variogram_parameters_),
                                            nlags=2, exact_values=False)
        else:
            raise ValueError(f"kriging must be 'measurement_error' or 'pykrige', not {self.kriging!r}")

    def refit_keeping_variogram(self, speed_rpm, torque_nm, fuel_g_per_h, weights=None):
        """A copy fitted on other data with this model's variogram (for cross-validation)."""
        other = FuelMapModel(self.curves, **self.get_params())
        other.variogram_parameters_ = self.variogram_parameters_
        other._keep_variogram = True
        return other.fit(speed_rpm, torque_nm, fuel_g_per_h, weights)

    def get_params(self) -> dict:
        keys = ("kriging", "variogram_model", "trend_degree", "n_lags", "max_lag",
                "variogram_max_points", "nugget_floor", "max_kriging_points", "kriging_bin",
                "robust_iterations", "robust_c", "weight_cap", "random_state")
        return {k: getattr(self, k) for k in keys}

    # predict ---------------------------------------------------------------
    def predict(self, speed_rpm, torque_nm):
        """Fuel rate and kriging standard deviation, g/h; exactly 0 (and std 0) at or below
        the motoring curve, never negative."""
        n = np.asarray(speed_rpm, float).ravel()
        t = np.asarray(torque_nm, float).ravel()
        u, v = self.normalised(n, t)
        p_i = self.indicated_power_kw(n, t)
        resid = np.empty_like(u)
        var = np.empty_like(u)
        # kriging is N points × M queries in memory; pykrige also inverts its N × N matrix
        # at every call, so the chunks are as large as that memory allows
        chunk = max(1, _CHUNK_ELEMENTS // (self.kriging_points_ + 1))
        for s in range(0, len(u), chunk):
            z, ss = self.kriging_.execute("points", u[s:s + chunk], v[s:s + chunk])
            resid[s:s + chunk], var[s:s + chunk] = np.asarray(z), np.asarray(ss)
        isfc = self._trend_isfc(u, v) + resid
        fuel = np.maximum(p_i * isfc, 0.0)
        std = p_i * np.sqrt(np.maximum(var, 0.0))
        return fuel, std

    def score(self, speed_rpm, torque_nm, fuel_g_per_h) -> float:
        """Coefficient of determination R² of the predicted fuel rate."""
        pred, _ = self.predict(speed_rpm, torque_nm)
        y = np.asarray(fuel_g_per_h, float)
        return float(1.0 - np.sum((y - pred) ** 2) / np.sum((y - y.mean()) ** 2))


# --------------------------------------------------------------------------- figures

def error_figures(predicted, reference) -> dict:
    """median and 95th percentile of |error| in % of the reference, RMSE in g/h."""
    p, r = np.asarray(predicted, float), np.asarray(reference, float)
    ok = np.isfinite(p) & np.isfinite(r) & (r > 0)
    pct = 100.0 * np.abs(p[ok] - r[ok]) / r[ok]
    if not ok.any():
        return {"median_abs_pct": None, "p95_abs_pct": None, "rmse_g_per_h": None, "n": 0}
    return {"median_abs_pct": float(np.median(pct)), "p95_abs_pct": float(np.percentile(pct, 95)),
            "rmse_g_per_h": float(np.sqrt(np.mean((p[ok] - r[ok]) ** 2))), "n": int(ok.sum())}


def baseline_predict(speed_rpm, torque_nm, fuel_g_per_h, query_speed_rpm, query_torque_nm,
                     max_points: int | None = None, bin_size: float = 0.01):
    """The naive map: bin values interpolated linearly on their Delaunay triangles
    (``scipy.interpolate.griddata``, axes scaled to their ranges); NaN outside the hull.
    More than ``max_points`` points are first averaged in bins (as the model does)."""
    from scipy.interpolate import griddata

    n, t = np.asarray(speed_rpm, float), np.asarray(torque_nm, float)
    f = np.asarray(fuel_g_per_h, float)
    lo, scale = np.array([n.min(), t.min()]), np.array([np.ptp(n) or 1.0, np.ptp(t) or 1.0])
    pts = (np.column_stack([n, t]) - lo) / scale
    while max_points is not None and len(pts) > max_points:
        bu, bv, f, _ = bin_points(pts[:, 0], pts[:, 1], f, np.ones(len(f)), bin_size)
        pts, bin_size = np.column_stack([bu, bv]), bin_size * 1.5
    q = (np.column_stack([np.ravel(query_speed_rpm), np.ravel(query_torque_nm)]) - lo) / scale
    return griddata(pts, f, q, method="linear")


def kfold_indices(n: int, k: int, seed: int) -> np.ndarray:
    """Fold number of each of n points: a random partition into k near-equal folds."""
    fold = np.arange(n) % k
    np.random.default_rng(seed).shuffle(fold)
    return fold


def cross_validate(model: FuelMapModel, speed, torque, fuel, weights, k: int, seed: int):
    """k-fold cross-validation (the variogram of the full fit kept, trend and kriging refitted
    per fold) of the model and of the griddata baseline; per-point table and figures."""
    fold = kfold_indices(len(speed), k, seed)
    pred = np.full(len(speed), np.nan)
    std = np.full(len(speed), np.nan)
    base = np.full(len(speed), np.nan)
    for f in range(k):
        test, train = fold == f, fold != f
        m = model.refit_keeping_variogram(speed[train], torque[train], fuel[train], weights[train])
        pred[test], std[test] = m.predict(speed[test], torque[test])
        base[test] = baseline_predict(speed[train], torque[train], fuel[train],
                                      speed[test], torque[test], model.max_kriging_points,
                                      model.kriging_bin)
    table = pl.DataFrame({"engine_speed_rpm": speed, "torque_nm": torque,
                          "fuel_rate_g_per_h": fuel, "predicted_g_per_h": pred,
                          "kriging_std_g_per_h": std, "baseline_g_per_h": base, "fold": fold})
    table = table.with_columns(
        residual_g_per_h=pl.col("predicted_g_per_h") - pl.col("fuel_rate_g_per_h"),
        residual_pct=100.0 * (pl.col("predicted_g_per_h") - pl.col("fuel_rate_g_per_h"))
        / pl.col("fuel_rate_g_per_h"))
    inside = np.isfinite(base)  # the baseline cannot extrapolate: compare where both exist
    return table, {"method": "k-fold", "k": k, **error_figures(pred, fuel),
                   "baseline": {"method": "griddata linear", **error_figures(base[inside], fuel[inside])},
                   "model_where_baseline_defined": error_figures(pred[inside], fuel[inside])}


# --------------------------------------------------------------------------- grid

def grid_points(curves: TorqueCurves, speed_step_rpm: float, torque_step_nm: float):
    """Idle … cut-off every ``speed_step_rpm``; at each speed the motoring torque, every
    multiple of ``torque_step_nm`` strictly between, and the full-load torque."""
    lo, hi = curves.speed_range_rpm
    speeds = np.union1d(np.arange(lo, hi, speed_step_rpm), [hi])
    rows_n, rows_t, rows_mot = [], [], []
    for n in speeds:
        mot, full = float(curves.motoring(n)), float(curves.full_load(n))
        levels = np.arange(np.floor(mot / torque_step_nm) + 1, np.ceil(full / torque_step_nm))
        torques = [mot, *(levels * torque_step_nm), *([full] if full > mot else [])]
        rows_n += [n] * len(torques)
        rows_t += torques
        rows_mot += [True] + [False] * (len(torques) - 1)
    return np.array(rows_n), np.array(rows_t), np.array(rows_mot)


def hull_of(speed_rpm, torque_nm):
    """Convex hull of the measured points (rpm, N m) and a test of whether points lie in it;
    the hull is taken on range-scaled axes (scale does not change which points are inside)."""
    from scipy.spatial import ConvexHull, Delaunay

    pts = np.column_stack([speed_rpm, torque_nm])
    lo, scale = pts.min(0), np.ptp(pts, 0)
    scale[scale == 0] = 1.0
    hull = ConvexHull((pts - lo) / scale)
    tri = Delaunay((pts[hull.vertices] - lo) / scale)

    def inside(n, t) -> np.ndarray:
        q = (np.column_stack([np.ravel(n), np.ravel(t)]) - lo) / scale
        return tri.find_simplex(q, tol=1e-9) >= 0

    return pts[hull.vertices], inside


def cell_counts(grid_n, grid_t, speed, torque, samples, model: FuelMapModel) -> np.ndarray:
    """Samples behind each grid cell: each bin's n goes to its nearest cell (normalised axes)."""
    from scipy.spatial import cKDTree

    gu, gv = model.normalised(grid_n, grid_t)
    bu, bv = model.normalised(speed, torque)
    _, nearest = cKDTree(np.column_stack([gu, gv])).query(np.column_stack([bu, bv]))
    return np.bincount(nearest, weights=samples, minlength=len(grid_n)).astype(np.int64)


def build_grid(model: FuelMapModel, curves: TorqueCurves, speed, torque, samples,
               speed_step_rpm: float, torque_step_nm: float):
    """The long grid table of fuelmap/grid.parquet and its hull polygon."""
    gn, gt, on_motoring = grid_points(curves, speed_step_rpm, torque_step_nm)
    fuel, std = model.predict(gn, gt)
    fuel[on_motoring], std[on_motoring] = 0.0, 0.0
    polygon, inside = hull_of(speed, torque)
    in_hull = inside(gn, gt)
    region = np.where(on_motoring, "motoring", np.where(in_hull, "measured", "extrapolated"))
    bsfc = bsfc_g_per_kwh(fuel, gn, gt)
    grid = pl.DataFrame({
        "engine_speed_rpm": gn, "torque_nm": gt, "fuel_rate_g_per_h": fuel,
        "bsfc_g_per_kwh": pl.Series(bsfc).fill_nan(None),
        "kriging_std_g_per_h": std,
        "count": cell_counts(gn, gt, speed, torque, samples, model),
        "inside_hull": in_hull, "extrapolated": ~in_hull, "region": region})
    return grid, polygon


def bsfc_minimum(grid: pl.DataFrame) -> dict | None:
    """Lowest BSFC of the cells inside the measured hull (else of all cells, said so)."""
    for where, frame in (("inside_hull", grid.filter(pl.col("inside_hull"))), ("grid", grid)):
        frame = frame.drop_nulls("bsfc_g_per_kwh")
        if frame.height:
            best = frame.sort("bsfc_g_per_kwh").row(0, named=True)
            return {"g_per_kwh": best["bsfc_g_per_kwh"], "speed_rpm": best["engine_speed_rpm"],
                    "torque_nm": best["torque_nm"], "over": where}
    return None


# --------------------------------------------------------------------------- the stage

#: [identification.fuelmap] keys this stage reads (all of them, no defaults in code).
SETTINGS_KEYS = ("min_bins", "min_indicated_fraction", "kriging", "variogram_model", "trend_degree",
                 "n_lags", "max_lag", "variogram_max_points", "nugget_floor",
                 "max_kriging_points", "kriging_bin", "robust_iterations", "robust_c",
                 "weight_cap", "cv_folds", "seed", "grid_speed_step_rpm", "grid_torque_step_nm")


def _check_settings(cfg: dict, where) -> None:
    from acquisition.errors import BusmapError

    missing = [k for k in SETTINGS_KEYS if k not in cfg]
    if missing:
        raise BusmapError(f"{where}: missing setting(s) {', '.join(missing)} in "
                          f"[identification.fuelmap]")
    if cfg["variogram_model"] not in VARIOGRAM_MODELS:
        raise BusmapError(f"{where}: [identification.fuelmap] variogram_model must be one of "
                          f"{', '.join(VARIOGRAM_MODELS)}, not {cfg['variogram_model']!r}")


def usable_bins(table: pl.DataFrame, curves: TorqueCurves, min_indicated_fraction: float):
    """The bins the map is fitted on, and the count of every bin left out, by reason."""
    counts = {"bins_in": table.height}
    reasons = (table.filter(pl.col("rejected")).group_by("reason").len().sort("reason")
               if "reason" in table.columns else None)
    counts["rejected_upstream"] = ({str(r): int(c) for r, c in reasons.iter_rows()}
                                   if reasons is not None and reasons.height else {})
    keep = table.filter(~pl.col("rejected").fill_null(False))
    finite = keep.filter(pl.all_horizontal(pl.col(c).cast(pl.Float64).is_finite()
                                           for c in (*BIN_COLUMNS, "weight"))
                         & (pl.col("n") > 0) & (pl.col("weight") > 0))
    counts["non_finite_or_zero_weight"] = keep.height - finite.height
    n = finite["engine_speed_rpm"].to_numpy().astype(float)
    t = finite["torque_nm"].to_numpy().astype(float)
    near = (t - curves.motoring(n)) < min_indicated_fraction * curves.torque_span_nm
    counts["near_motoring"] = int(near.sum())
    used = finite.filter(pl.Series(~near))
    counts["bins_used"] = used.height
    counts["samples_used"] = int(used["n"].sum()) if used.height else 0
    return used, counts


def _relative(path: Path, root: Path) -> str:
    import os

    try:
        return os.path.relpath(path.resolve(), root.resolve())
    except ValueError:
        return str(path)


def _write_json(path: Path, data: dict) -> None:
    def clean(x):
        if isinstance(x, float) and not np.isfinite(x):
            return None
        if isinstance(x, (np.floating, np.integer)):
            return clean(x.item())
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple, np.ndarray)):
            return [clean(v) for v in x]
        return x

    path.write_text(json.dumps(clean(data), indent=2, allow_nan=False) + "\n")


def run_stage(outliers_path, torque_path, out_dir, cfg: dict, config_path="pipeline.toml") -> dict:
    """``busmap fuelmap``: read clean.parquet and torque.json, write grid.parquet, cv.parquet,
    fuelmap.json and the plots into ``out_dir``; returns the JSON written."""
    start = time.perf_counter()
    _check_settings(cfg, config_path)
    out_dir = Path(out_dir)
    bins_file = Path(outliers_path) / "clean.parquet" if Path(outliers_path).is_dir() else Path(outliers_path)
    torque_file = Path(torque_path) / "torque.json" if Path(torque_path).is_dir() else Path(torque_path)
    table = read_bins(bins_file)
    curves, why = read_torque_curves(torque_file)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = {"stage": STAGE, "version": VERSION,
              "inputs": [_relative(bins_file, out_dir.parent), _relative(torque_file, out_dir.parent)],
              "settings": dict(cfg), "status": "ok", "identified": {}, "not_identified": [],
              "counts": {"bins_in": table.height}, "plots": []}
    if curves is None:
        return _not_identified(report, out_dir, why, start)
    used, report["counts"] = usable_bins(table, curves, cfg["min_indicated_fraction"])
    if used.height < cfg["min_bins"]:
        return _not_identified(report, out_dir, f"{used.height} usable bins in {bins_file.name}, "
                               f"at least {cfg['min_bins']} needed (min_bins)", start)
    speed, torque, fuel = (used[c].to_numpy().astype(float) for c in BIN_COLUMNS[:3])
    samples = used["n"].to_numpy().astype(float)
    weight = samples * used["weight"].to_numpy().astype(float)
    model = FuelMapModel.from_settings(curves, cfg).fit(speed, torque, fuel, weight)
    cv_table, cv = cross_validate(model, speed, torque, fuel, weight, cfg["cv_folds"], cfg["seed"])
    grid, polygon = build_grid(model, curves, speed, torque, samples,
                               cfg["grid_speed_step_rpm"], cfg["grid_torque_step_nm"])
    grid.write_parquet(out_dir / "grid.parquet")
    cv_table.write_parquet(out_dir / "cv.parquet")
    report["identified"] = _identified(model, cv, polygon, grid)
    report["counts"].update(
        kriging_points=model.kriging_points_, cells=grid.height,
        cells_inside_hull=int(grid["inside_hull"].sum()),
        cells_extrapolated=int(grid["extrapolated"].sum()),
        cells_motoring=int((grid["region"] == "motoring").sum()))
    report["plots"] = plot_stage(grid, cv_table, polygon, speed, torque, samples, curves, out_dir)
    report["elapsed_s"] = round(time.perf_counter() - start, 3)
    _write_json(out_dir / "fuelmap.json", report)
    return report


def _not_identified(report: dict, out_dir: Path, why: str, start: float) -> dict:
    report.update(status="not_identified", elapsed_s=round(time.perf_counter() - start, 3))
    report["not_identified"].append({"what": "fuel map", "why": why})
    _write_json(out_dir / "fuelmap.json", report)
    return report


def _identified(model: FuelMapModel, cv: dict, polygon, grid: pl.DataFrame) -> dict:
    psill, rng, nugget = model.variogram_parameters_
    lo, hi = model.curves.speed_range_rpm
    return {
        "kriging": model.kriging,
        "variogram": {"model": model.variogram_model, "psill": psill, "range": rng,
                      "nugget": nugget, "sill": psill + nugget,
                      "nugget_share": nugget / (psill + nugget),
                      "quantity": "residual of ISFC = fuel / indicated power, g/kWh",
                      "axes": f"u = (n - {lo:g} rpm)/{hi - lo:g} rpm, "
                              f"v = (T - T_motoring(n))/{model.curves.torque_span_nm:g} N m",
                      "parameters_of": "pykrige [psill, range, nugget]"},
        "trend": {"model": "fuel = P_i * ISFC(u, v), ISFC polynomial (bisquare IRLS)",
                  "degree": model.trend_degree,
                  "terms": [f"u^{i} v^{j}" for i, j in model.terms_],
                  "coefficients_g_per_kwh": model.trend_coef_.tolist()},
        "cv": cv,
        "hull": polygon.round(3).tolist(),
        "bsfc_min": bsfc_minimum(grid),
        "grid": {"speed_range_rpm": [lo, hi], "cells": grid.height,
                 "torque_range_nm": [float(grid["torque_nm"].min()), float(grid["torque_nm"].max())]},
    }


# --------------------------------------------------------------------------- plots

def plot_stage(grid, cv_table, polygon, speed, torque, samples, curves, out_dir: Path) -> list[dict]:
    """bsfc.png (BSFC contour, measured points, hull, curves) and cv.png (CV residuals)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plots = []
    fig, ax = plt.subplots(figsize=(9, 6), dpi=110)
    pos = grid.drop_nulls("bsfc_g_per_kwh")
    b = pos["bsfc_g_per_kwh"].to_numpy()
    # BSFC soars toward zero load; the colour scale covers the useful part of the map
    lo, top = float(b.min()), float(np.percentile(b, 85))
    cs = ax.tricontourf(pos["engine_speed_rpm"].to_numpy(), pos["torque_nm"].to_numpy(), b,
                        levels=np.linspace(lo, max(top, lo * 1.01), 15), cmap="viridis_r",
                        extend="max")
    fig.colorbar(cs, ax=ax, label="BSFC [g/kWh]")
    ns = np.linspace(*curves.speed_range_rpm, 200)
    ax.plot(ns, curves.full_load(ns), "k-", label="full load")
    ax.plot(ns, curves.motoring(ns), "k--", label="motoring (fuel 0)")
    ax.scatter(speed, torque, s=4 + 30 * samples / samples.max(), c="w", edgecolors="k",
               linewidths=0.3, label="measured bins")
    ring = np.vstack([polygon, polygon[:1]])
    ax.plot(ring[:, 0], ring[:, 1], "r-", lw=1.2, label="measured hull")
    ax.set(xlabel="engine speed [rpm]", ylabel="torque [N m]",
           title="BSFC (kriged; outside the red hull extrapolated)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "bsfc.png")
    plt.close(fig)
    plots.append({"file": f"{out_dir.name}/bsfc.png", "title": "BSFC map with measured points and hull"})

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5), dpi=110)
    a1.scatter(cv_table["fuel_rate_g_per_h"], cv_table["residual_pct"], s=6, label="kriging")
    a1.scatter(cv_table["fuel_rate_g_per_h"],
               100 * (cv_table["baseline_g_per_h"] - cv_table["fuel_rate_g_per_h"])
               / cv_table["fuel_rate_g_per_h"], s=6, alpha=0.5, label="griddata baseline")
    a1.axhline(0, color="k", lw=0.8)
    a1.set(xlabel="measured fuel rate [g/h]", ylabel="CV error [%]", title="k-fold CV residuals")
    a1.legend(fontsize=8)
    sc = a2.scatter(cv_table["engine_speed_rpm"], cv_table["torque_nm"],
                    c=cv_table["residual_pct"], cmap="coolwarm", vmin=-3, vmax=3, s=10)
    fig.colorbar(sc, ax=a2, label="CV error [%]")
    a2.set(xlabel="engine speed [rpm]", ylabel="torque [N m]", title="CV error over the map")
    fig.tight_layout()
    fig.savefig(out_dir / "cv.png")
    plt.close(fig)
    plots.append({"file": f"{out_dir.name}/cv.png", "title": "Cross-validated fuel-rate error"})
    return plots
