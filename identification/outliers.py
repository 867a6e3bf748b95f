"""outliers: robust rejection of bad operating-point bins, counted per reason.

Per engine-speed band, the bins' fuel per revolution (bin-median fuel rate / engine speed,
nearly a function of torque alone: the Willans line, Heywood, *Internal Combustion Engine
Fundamentals*, 2nd ed., §15.6) is smoothed over map torque by robust LOWESS (Cleveland,
*J. Am. Stat. Assoc.* 74, 1979: local linear fits, three robustifying iterations with
bisquare weights; ``statsmodels.nonparametric.lowess(..., it=3)``). Each bin's final
bisquare weight is w = (1 − (r / (c·s))²)² for |r| < c·s, else 0, where r is its residual,
s the band's median absolute residual (floored at ``min_scale_pct`` of the fit, so that a
very clean band does not reject its noise) and c = ``bisquare_c`` (Cleveland uses 6).
A bin with weight 0 is rejected (``bisquare``), as are bins with fewer than ``min_samples``
samples (``too_few_samples``) and bins without fuel (``fuel_cut``).
"""
from __future__ import annotations

import numpy as np
import polars as pl

REASONS = ("too_few_samples", "fuel_cut", "bisquare")


def speed_bands(speed_rpm: np.ndarray, width_rpm: float, min_bins: int) -> np.ndarray:
    """Band index per bin: bands ``width_rpm`` wide from the lowest speed, a band with
    fewer than ``min_bins`` bins joined to its neighbour (so every band can be smoothed)."""
    if len(speed_rpm) == 0:
        return np.zeros(0, int)
    raw = np.floor((speed_rpm - speed_rpm.min()) / width_rpm).astype(int)
    labels = np.unique(raw)
    sizes = np.array([(raw == b).sum() for b in labels])
    group, acc, out_label = [], 0, 0
    mapping = {}
    for b, n in zip(labels, sizes):
        group.append(b)
        acc += n
        if acc >= min_bins:
            for g in group:
                mapping[g] = out_label
            out_label += 1
            group, acc = [], 0
    for g in group:  # a short last band joins the one before
        mapping[g] = max(out_label - 1, 0)
    return np.array([mapping[b] for b in raw])


def bisquare_weights(residual: np.ndarray, scale: np.ndarray, c: float) -> np.ndarray:
    """Tukey's biweight (1 − u²)², u = r / (c·s), 0 beyond |u| ≥ 1."""
    u = residual / (c * scale)
    return np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)


class RobustBands:
    """Robust LOWESS of fuel per revolution over torque per speed band (scikit-learn-like:
    fit on a bin table, learned ``fit_`` per bin, ``weight_``, ``band_``, ``scale_``)."""

    def __init__(self, band_rpm: float, min_band_bins: int, frac: float, iterations: int,
                 bisquare_c: float, min_scale_pct: float) -> None:
        self.band_rpm = band_rpm
        self.min_band_bins = min_band_bins
        self.frac = frac
        self.iterations = iterations
        self.bisquare_c = bisquare_c
        self.min_scale_pct = min_scale_pct

    def fit(self, speed_rpm, torque_nm, fuel_g_per_h) -> "RobustBands":
        from statsmodels.nonparametric.smoothers_lowess import lowess

        speed = np.asarray(speed_rpm, float)
        torque = np.asarray(torque_nm, float)
        y = np.asarray(fuel_g_per_h, float) / speed  # g/h per rpm ∝ fuel per revolution
        self.band_ = speed_bands(speed, self.band_rpm, self.min_band_bins)
        self.fit_ = np.full(len(y), np.nan)
        self.scale_ = np.full(len(y), np.nan)
        for b in np.unique(self.band_):
            i = np.flatnonzero(self.band_ == b)
            if len(i) < 3:
                self.fit_[i] = y[i]
                continue
            # lowess returns the fit sorted by x unless told otherwise
            self.fit_[i] = lowess(y[i], torque[i], frac=self.frac, it=self.iterations,
                                  return_sorted=False)
            r = y[i] - self.fit_[i]
            floor = self.min_scale_pct / 100.0 * np.abs(self.fit_[i])
            self.scale_[i] = np.maximum(np.median(np.abs(r)), floor)
        self.residual_ = y - self.fit_
        self.weight_ = np.where(np.isfinite(self.scale_),
                                bisquare_weights(self.residual_, self.scale_, self.bisquare_c), 1.0)
        self.fit_fuel_g_per_h_ = self.fit_ * speed
        return self

    def predict(self) -> np.ndarray:
        return self.fit_fuel_g_per_h_


def reject(table: pl.DataFrame, cfg: dict) -> tuple[pl.DataFrame, dict]:
    """The bin table with ``weight``, ``rejected``, ``reason`` and ``fit_g_per_h``; and the
    counts per reason."""
    n = table.height
    reason = np.full(n, None, dtype=object)
    few = table["n"].to_numpy() < cfg["min_samples"]
    cut = table["fuel_rate_g_per_h"].to_numpy() <= 0
    reason[few] = "too_few_samples"
    reason[~few & cut] = "fuel_cut"
    judged = ~few & ~cut
    weight = np.full(n, np.nan)
    fit = np.full(n, np.nan)
    band = np.full(n, -1)
    if judged.sum():
        sub = table.filter(pl.Series(judged))
        model = RobustBands(cfg["speed_band_rpm"], cfg["min_band_bins"], cfg["lowess_frac"],
                            cfg["lowess_iterations"], cfg["bisquare_c"], cfg["min_scale_pct"])
        model.fit(sub["engine_speed_rpm"], sub["torque_nm"], sub["fuel_rate_g_per_h"])
        weight[judged] = model.weight_
        fit[judged] = model.fit_fuel_g_per_h_
        band[judged] = model.band_
        out = np.flatnonzero(judged)[model.weight_ <= 0]
        reason[out] = "bisquare"
    result = table.with_columns(pl.Series("weight", weight).fill_nan(None),
                                pl.Series("rejected", reason != None),  # noqa: E711
                                pl.Series("reason", reason.tolist(), dtype=pl.String),
                                pl.Series("fit_g_per_h", fit).fill_nan(None),
                                pl.Series("speed_band", band))
    counts = {"bins": n, "accepted": int((reason == None).sum()),  # noqa: E711
              "rejected": {r: int((reason == r).sum()) for r in REASONS},
              "samples_in_rejected_bins": {r: int(table["n"].to_numpy()[reason == r].sum())
                                           for r in REASONS},
              "bands": int(len(np.unique(band[band >= 0])))}
    return result, counts


def plot(result: pl.DataFrame, path) -> None:
    """Accepted and rejected bins: over speed × torque, and fuel per revolution over torque."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    ok = result.filter(~pl.col("rejected"))
    size = lambda t: 8 + 40 * np.sqrt(t["n"].to_numpy() / max(result["n"].max() or 1, 1))
    ax1.scatter(ok["engine_speed_rpm"], ok["torque_nm"], s=size(ok), c="tab:blue", label="accepted")
    ax2.scatter(ok["torque_nm"], ok["fuel_rate_g_per_h"] / ok["engine_speed_rpm"], s=size(ok),
                c="tab:blue", label="accepted")
    markers = {"too_few_samples": ("tab:gray", "."), "fuel_cut": ("tab:green", "v"),
               "bisquare": ("tab:red", "x")}
    for r, (color, m) in markers.items():
        bad = result.filter(pl.col("reason") == r)
        if bad.height:
            lab = f"{r} ({bad.height})"
            ax1.scatter(bad["engine_speed_rpm"], bad["torque_nm"], c=color, marker=m, label=lab)
            ax2.scatter(bad["torque_nm"], bad["fuel_rate_g_per_h"] / bad["engine_speed_rpm"],
                        c=color, marker=m, label=lab)
    fitted = result.filter(pl.col("fit_g_per_h").is_not_null()).sort("speed_band", "torque_nm")
    for b in fitted["speed_band"].unique().to_list():
        f = fitted.filter(pl.col("speed_band") == b)
        ax2.plot(f["torque_nm"], f["fit_g_per_h"] / f["engine_speed_rpm"], lw=0.8, c="k", alpha=0.5)
    ax1.set(xlabel="engine speed [rpm]", ylabel="map torque [N m]", title="Bins over the engine map")
    ax2.set(xlabel="map torque [N m]", ylabel="fuel per revolution [g/h per rpm]",
            title="Robust LOWESS per speed band (lines)")
    ax1.legend(fontsize=8)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
