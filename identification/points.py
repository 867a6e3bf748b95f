"""points: steady-state operating points, binned over engine speed × map torque.

A sample of aligned.parquet is *steady* when engine speed and map torque hold still over a
centred window (``window_s``; speed range ≤ ``max_speed_change_rpm``, torque range ≤
``max_torque_change_pct`` of the reference torque SPN 544), no shift is in process or
the gear changes in the window, the fuel is not cut, and every signal is valid; the fuel
rate is the delay-compensated ``fuel_rate_g_per_h`` of align. Every other sample is a
transient with one reason, counted (docs/identification.md, "points/").

Steady-state mapping from on-road data follows the usual practice of engine-map
identification from vehicle logs (e.g. Zhou et al., *Applied Energy* 2016; the VECTO
engine tool's steady-point averaging): stationary windows, binning on the two map axes,
robust per-bin statistics (median, MAD).

The statistics are *sufficient and mergeable*: per bin counts and sums (``bins``) and the
fuel-rate histogram at ``fuel_quantum_g_per_h`` (``hist``), so that the median and MAD of a
bin are exact to the quantum, and many recordings (or the parts of one) merge by summing
(:func:`merge_points`; map → reduce).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import InputError
from identification.align import FrictionCurve, friction_bins

#: Transient reasons, in the order they are judged (a sample gets the first that applies).
REASONS = ("missing_signal", "engine_off", "fuel_cut", "shift", "transient_speed",
           "transient_torque")

#: aligned.parquet columns the stage needs.
NEEDED = ("time_s", "engine_speed_rpm", "engine_map_torque_nm", "engine_indicated_torque_nm",
          "engine_friction_raw_torque_nm", "actual_torque_pct", "reference_torque_nm",
          "fuel_rate_g_per_h")

BIN_KEYS = ["speed_bin", "torque_bin"]


@dataclass
class PointStats:
    """Per-bin sufficient statistics: ``bins`` (speed_bin, torque_bin, n, time_s,
    sum_speed_rpm, sum_indicated_torque_nm, sum_fuel_g_per_h, sum2_fuel_g_per_h), ``hist``
    (speed_bin, torque_bin, fuel_q, count), ``friction`` (the reported friction per speed
    bin, :func:`identification.align.friction_bins`) and ``counts`` (samples per reason).

    The torque bins are over *indicated* torque (SPN 513 × SPN 544), which every recording
    states on its own; the bare-engine torque of a bin, indicated − friction, is made in
    :func:`bin_table` from the friction curve of the (merged) friction statistics, so that
    the parts of a fleet bin exactly as their whole."""

    bins: pl.DataFrame
    hist: pl.DataFrame
    friction: pl.DataFrame
    counts: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)


def stage_settings(settings) -> dict:
    """The settings of the stage: [identification.points] with the friction curve's
    ([identification.align.friction]) under ``friction``."""
    return {**settings.section("identification.points"),
            "friction": settings.section("identification.align.friction")}


# ---- steady-state labels -----------------------------------------------------------------
def label_steady(aligned: pl.DataFrame, cfg: dict, dt_s: float | None = None) -> pl.DataFrame:
    """aligned.parquet with ``steady`` (bool) and ``reason`` (null when steady, else one of
    :data:`REASONS`) per sample. Windows are centred, ``window_s`` long (rounded to an odd
    number of samples); a window reaching past the table's ends or over a gap is a
    ``missing_signal``."""
    missing = [c for c in NEEDED if c not in aligned.columns]
    if missing:
        raise InputError(f"not an aligned table: no column(s) {', '.join(missing)}")
    if aligned.height < 2:
        return aligned.with_columns(pl.lit(False).alias("steady"),
                                    pl.lit("missing_signal").alias("reason"))
    dt = dt_s or grid_step(aligned["time_s"].to_numpy())
    w = max(3, int(round(cfg["window_s"] / dt)) | 1)
    roll = dict(window_size=w, center=True, min_samples=w)
    speed, torque = pl.col("engine_speed_rpm"), pl.col("engine_map_torque_nm")
    ref = pl.col("reference_torque_nm")
    valid = (speed.is_not_null() & torque.is_not_null() & pl.col("fuel_rate_g_per_h").is_not_null()
             & ref.is_not_null())
    shift = pl.lit(False)
    if "shift_in_process" in aligned.columns:
        shift = pl.col("shift_in_process").fill_null(0).cast(pl.Float64).rolling_max(**roll) > 0
    if "current_gear" in aligned.columns:
        g = pl.col("current_gear").cast(pl.Float64).fill_null(-1.0)
        shift = shift | (g.rolling_max(**roll) != g.rolling_min(**roll))
    # fuel cut: the engine is dragged (no indicated torque: J1939-71 SPN 513 ≤ 0) or the
    # ECU reports no fuel flowing
    cut = (pl.col("actual_torque_pct") <= cfg["fuel_cut_torque_pct"]) | (
        pl.col("fuel_rate_g_per_h") <= cfg["fuel_cut_g_per_h"])
    cut_w = cut.fill_null(True).cast(pl.Float64).rolling_max(**roll) > 0
    all_valid = valid.cast(pl.Float64).rolling_min(**roll) > 0
    labelled = aligned.with_columns(all_valid.alias("_valid"), cut_w.alias("_cut"),
                                    shift.fill_null(True).alias("_shift"),
                                    speed.rolling_min(**roll).alias("_speed_min"))
    n_rate, n_res = window_line(labelled["engine_speed_rpm"].to_numpy(), w, dt)
    ref_nm = labelled["reference_torque_nm"].to_numpy()
    # indicated torque, not the bare-engine torque: the friction curve that makes the latter
    # belongs to the whole data set, the labels to each recording alone
    q_rate, q_res = window_line(labelled["actual_torque_pct"].to_numpy(), w, dt)
    moving_speed = ~((np.abs(n_rate) <= cfg["max_speed_rate_rpm_per_s"])
                     & (n_res <= cfg["max_speed_residual_rpm"]))
    moving_torque = ~((np.abs(q_rate) <= cfg["max_torque_rate_pct_per_s"])
                      & (q_res <= cfg["max_torque_residual_pct"]))
    reason = (pl.when(pl.col("_valid").is_null() | ~pl.col("_valid")).then(pl.lit("missing_signal"))
              .when(pl.col("_speed_min") < cfg["min_engine_speed_rpm"]).then(pl.lit("engine_off"))
              .when(pl.col("_cut")).then(pl.lit("fuel_cut"))
              .when(pl.col("_shift")).then(pl.lit("shift"))
              .when(pl.Series(moving_speed)).then(pl.lit("transient_speed"))
              .when(pl.Series(moving_torque)).then(pl.lit("transient_torque"))
              .otherwise(pl.lit(None, pl.String)))
    return (labelled.with_columns(reason.alias("reason"))
            .drop("_valid", "_cut", "_shift", "_speed_min")
            .with_columns(pl.col("reason").is_null().alias("steady")))


def grid_step(time_s: np.ndarray) -> float:
    """The time step of an aligned table's grid, s: the median spacing rounded to 1 µs (on
    epoch seconds the spacing of k·dt jitters by float rounding, ~0.2 µs; a piece of a
    recording and the whole then use the same step)."""
    return round(float(np.median(np.diff(time_s))), 6)


def window_line(x: np.ndarray, w: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares line through each centred window of ``w`` samples (w odd): its slope
    (per second) and the RMS residual about it; NaN where the window holds a NaN or
    reaches past the ends. A linear ramp has zero residual: through a linear time-invariant
    filter of unit gain (the fuel signal's lag) a ramp comes out as the same ramp delayed
    by the filter's mean delay, which align compensates, so ramps are quasi-steady."""
    n = len(x)
    slope = np.full(n, np.nan)
    rms = np.full(n, np.nan)
    h = w // 2
    if n < w:
        return slope, rms
    j = np.arange(-h, h + 1, dtype=float)
    stt = float((j * j).sum())
    # correlate: sum over the window of x and of j·x (np.convolve flips its kernel)
    sx = np.convolve(x, np.ones(w), "valid")
    sjx = np.convolve(x, j[::-1], "valid")
    sxx = np.convolve(x * x, np.ones(w), "valid")
    sse = sxx - sx * sx / w - sjx * sjx / stt
    slope[h:n - h] = sjx / stt / dt_s
    rms[h:n - h] = np.sqrt(np.clip(sse, 0.0, None) / w)
    return slope, rms


def bin_index(values: pl.Expr, width: float) -> pl.Expr:
    """Integer bin index floor(value / width): bin k covers [k·width, (k+1)·width)."""
    return (values / width).floor().cast(pl.Int32)


def accumulate(labelled: pl.DataFrame, cfg: dict, dt_s: float) -> PointStats:
    """Per-bin sufficient statistics of the steady samples of a labelled table (the *map*
    step: any split of the samples accumulates to parts whose :func:`merge_points` is the
    whole)."""
    steady = steady_samples(labelled, cfg)
    bins = (steady.group_by(BIN_KEYS)
            .agg(pl.len().cast(pl.Int64).alias("n"),
                 (pl.len() * dt_s).alias("time_s"),
                 pl.col("engine_speed_rpm").sum().alias("sum_speed_rpm"),
                 pl.col("engine_indicated_torque_nm").sum().alias("sum_indicated_torque_nm"),
                 pl.col("fuel_rate_g_per_h").sum().alias("sum_fuel_g_per_h"),
                 (pl.col("fuel_rate_g_per_h") ** 2).sum().alias("sum2_fuel_g_per_h"))
            .sort(BIN_KEYS))
    hist = (steady.group_by([*BIN_KEYS, "fuel_q"]).agg(pl.len().cast(pl.Int64).alias("count"))
            .sort([*BIN_KEYS, "fuel_q"]))
    reasons = labelled["reason"].value_counts()
    counts = {"samples": labelled.height, "steady": int(labelled["steady"].sum()),
              "transient": {r: 0 for r in REASONS}}
    for r, k in reasons.iter_rows():
        if r is not None:
            counts["transient"][r] = int(k)
    running = labelled.filter(pl.col("engine_speed_rpm") >= cfg["min_engine_speed_rpm"])
    friction = friction_bins(running["engine_speed_rpm"].to_numpy(),
                             running["engine_friction_raw_torque_nm"].to_numpy(),
                             cfg["friction"]["bin_rpm"])
    return PointStats(bins, hist, friction, counts, dict(cfg))


def steady_samples(labelled: pl.DataFrame, cfg: dict) -> pl.DataFrame:
    """The steady samples with their bin indices and quantised fuel (``fuel_q``)."""
    return (labelled.filter(pl.col("steady"))
            .select("time_s", "engine_speed_rpm", "engine_map_torque_nm",
                    "engine_indicated_torque_nm", "fuel_rate_g_per_h")
            .with_columns(bin_index(pl.col("engine_speed_rpm"), cfg["speed_bin_rpm"]).alias("speed_bin"),
                          bin_index(pl.col("engine_indicated_torque_nm"), cfg["torque_bin_nm"]).alias("torque_bin"),
                          (pl.col("fuel_rate_g_per_h") / cfg["fuel_quantum_g_per_h"]).round()
                          .cast(pl.Int64).alias("fuel_q")))


# ---- merge and per-bin table ---------------------------------------------------------------
def merge_points(parts: list[PointStats]) -> PointStats:
    """The statistics of many recordings (or parts of one): bins and histograms summed,
    counts added (the *reduce* step). The parts must share bin widths and fuel quantum."""
    if not parts:
        raise InputError("nothing to merge: no point statistics given")
    keys = ("speed_bin_rpm", "torque_bin_nm", "fuel_quantum_g_per_h", "friction")
    first = parts[0].settings
    for p in parts[1:]:
        for k in keys:
            if k in first and k in p.settings and first[k] != p.settings[k]:
                raise InputError(f"cannot merge points binned with different {k}: "
                                 f"{first[k]} and {p.settings[k]}")
    sums = [c for c in parts[0].bins.columns if c not in BIN_KEYS]
    bins = (pl.concat([p.bins for p in parts]).group_by(BIN_KEYS)
            .agg([pl.col(c).sum() for c in sums]).sort(BIN_KEYS))
    hist = (pl.concat([p.hist for p in parts]).group_by([*BIN_KEYS, "fuel_q"])
            .agg(pl.col("count").sum()).sort([*BIN_KEYS, "fuel_q"]))
    friction = (pl.concat([p.friction for p in parts]).group_by("friction_bin")
                .agg(pl.col("n", "sum_speed_rpm", "sum_friction_nm").sum()).sort("friction_bin"))
    counts = {"samples": 0, "steady": 0, "transient": {r: 0 for r in REASONS}, "parts": len(parts)}
    for p in parts:
        counts["samples"] += p.counts.get("samples", 0)
        counts["steady"] += p.counts.get("steady", 0)
        for r, k in p.counts.get("transient", {}).items():
            counts["transient"][r] = counts["transient"].get(r, 0) + k
    return PointStats(bins, hist, friction, counts, dict(first))


def _hist_median(hist: pl.DataFrame, value: str, keys: list[str]) -> pl.DataFrame:
    """Per group the median of ``value`` weighted by ``count`` (the mean of the two middle
    samples when the count is even): exact for the samples the histogram holds."""
    h = (hist.sort([*keys, value])
         .with_columns(pl.col("count").cum_sum().over(keys).alias("_cum"),
                       pl.col("count").sum().over(keys).alias("_n")))
    lo = ((pl.col("_n") - 1) // 2)  # 0-based positions of the middle samples
    hi = pl.col("_n") // 2
    first = lambda pos: pl.col(value).filter(pl.col("_cum") > pos).first()
    return h.group_by(keys).agg(((first(lo.first()) + first(hi.first())) / 2).alias("median"))


def _hist_trimmed_mean(hist: pl.DataFrame, value: str, keys: list[str], share: float) -> pl.DataFrame:
    """Per group the mean of ``value`` weighted by ``count`` after cutting ``share`` of the
    samples off each end (a sample straddling a cut counts by the part inside): robust like
    the median, but unbiased on a quantised signal whose noise dithers it — the median of
    LFE's 0.05 L/h steps is itself a step, off by up to half a step (≈ 21 g/h), which at idle
    is a 1–2 % bias of the fuel map (Huber & Ronchetti, *Robust Statistics*, 2nd ed., §3.3)."""
    h = (hist.sort([*keys, value])
         .with_columns(pl.col("count").cum_sum().over(keys).alias("_hi"),
                       pl.col("count").sum().over(keys).alias("_n"))
         .with_columns((pl.col("_hi") - pl.col("count")).alias("_lo"),
                       (pl.col("_n") * share).alias("_cut")))
    inside = ((pl.min_horizontal(pl.col("_hi"), pl.col("_n") - pl.col("_cut"))
               - pl.max_horizontal(pl.col("_lo"), pl.col("_cut"))).clip(0.0))
    return (h.with_columns(inside.alias("_w"))
            .group_by(keys)
            .agg(((pl.col(value) * pl.col("_w")).sum() / pl.col("_w").sum()).alias("trimmed")))


def bin_table(stats: PointStats) -> pl.DataFrame:
    """Per bin: ``engine_speed_rpm`` (mean), ``torque_nm`` (the bare engine's: mean indicated
    torque − the friction curve of the statistics' friction bins at the mean speed),
    ``indicated_torque_nm`` (mean), ``fuel_rate_g_per_h`` (the
    trimmed mean, ``fuel_trim_share`` off each end: the value the fuel map is fitted to),
    ``fuel_median_g_per_h``, ``mad_g_per_h`` (median absolute deviation, unscaled), ``n``,
    ``time_s``, plus ``fuel_mean_g_per_h`` and ``fuel_std_g_per_h`` from the sums; medians
    and trimmed means exact to the fuel quantum."""
    q = stats.settings["fuel_quantum_g_per_h"]
    fc = stats.settings["friction"]
    curve = FrictionCurve(fc["degree"], fc["min_samples"]).fit(stats.friction)
    med = _hist_median(stats.hist, "fuel_q", BIN_KEYS)
    trimmed = _hist_trimmed_mean(stats.hist, "fuel_q", BIN_KEYS, stats.settings["fuel_trim_share"])
    dev = (stats.hist.join(med, on=BIN_KEYS)
           .with_columns((pl.col("fuel_q") - pl.col("median")).abs().alias("dev")))
    mad = _hist_median(dev.select(*BIN_KEYS, "dev", "count"), "dev", BIN_KEYS)
    b = stats.bins
    mean = pl.col("sum_fuel_g_per_h") / pl.col("n")
    var = (pl.col("sum2_fuel_g_per_h") - pl.col("n") * mean ** 2) / (pl.col("n") - 1)
    speed = (b["sum_speed_rpm"] / b["n"]).to_numpy()
    b = b.with_columns(pl.Series("_friction", curve.predict(speed)))
    return (b.join(med, on=BIN_KEYS).join(mad.rename({"median": "mad"}), on=BIN_KEYS)
            .join(trimmed, on=BIN_KEYS)
            .select(*BIN_KEYS,
                    (pl.col("sum_speed_rpm") / pl.col("n")).alias("engine_speed_rpm"),
                    (pl.col("sum_indicated_torque_nm") / pl.col("n") - pl.col("_friction"))
                    .alias("torque_nm"),
                    (pl.col("sum_indicated_torque_nm") / pl.col("n")).alias("indicated_torque_nm"),
                    (pl.col("trimmed") * q).alias("fuel_rate_g_per_h"),
                    (pl.col("median") * q).alias("fuel_median_g_per_h"),
                    (pl.col("mad") * q).alias("mad_g_per_h"),
                    "n", "time_s",
                    mean.alias("fuel_mean_g_per_h"),
                    pl.when(pl.col("n") > 1).then(var.clip(0.0).sqrt()).alias("fuel_std_g_per_h"))
            .sort(BIN_KEYS))


# ---- files ---------------------------------------------------------------------------------
def points(aligned: pl.DataFrame, cfg: dict, dt_s: float | None = None,
           own: tuple[float, float] | None = None) -> tuple[PointStats, pl.DataFrame]:
    """The stage on one aligned table: statistics and the steady samples. With ``own`` =
    (t0, t1) every sample is labelled, but only those with t0 <= time_s < t1 are counted:
    a piece of a recording aligned with some of its neighbours' samples around it (busmap
    fleet) has the same windows as the whole, and the pieces' counts sum to the whole's."""
    missing = [c for c in NEEDED if c not in aligned.columns]
    if missing:
        raise InputError(f"not an aligned table: no column(s) {', '.join(missing)}")
    dt = dt_s or grid_step(aligned["time_s"].to_numpy())
    labelled = label_steady(aligned, cfg, dt)
    if own is not None:
        labelled = labelled.filter((pl.col("time_s") >= own[0]) & (pl.col("time_s") < own[1]))
    return accumulate(labelled, cfg, dt), steady_samples(labelled, cfg)


def write_points(stats: PointStats, folder: Path, samples: pl.DataFrame | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    stats.bins.write_parquet(folder / "bins.parquet")
    stats.hist.write_parquet(folder / "hist.parquet")
    stats.friction.write_parquet(folder / "friction.parquet")
    if samples is not None:
        samples.write_parquet(folder / "samples.parquet")


def read_points(folder: str | Path) -> PointStats:
    """bins.parquet, hist.parquet and points.json of a points folder."""
    import json

    folder = Path(folder)
    for name in ("bins.parquet", "hist.parquet", "friction.parquet", "points.json"):
        if not (folder / name).is_file():
            raise InputError(f"no {name}: not a folder written by busmap points", path=folder)
    try:
        doc = json.loads((folder / "points.json").read_text())
        return PointStats(pl.read_parquet(folder / "bins.parquet"),
                          pl.read_parquet(folder / "hist.parquet"),
                          pl.read_parquet(folder / "friction.parquet"),
                          doc.get("counts", {}), doc.get("settings", {}))
    except Exception as err:  # a truncated or foreign file
        raise InputError(f"unreadable points files: {err}", path=folder) from None


def coverage(table: pl.DataFrame) -> dict:
    """What the bins cover: count, samples, speed and torque ranges of the bin means."""
    if table.height == 0:
        return {"bins": 0}
    return {"bins": table.height, "samples": int(table["n"].sum()),
            "time_s": float(table["time_s"].sum()),
            "speed_rpm": [float(table["engine_speed_rpm"].min()), float(table["engine_speed_rpm"].max())],
            "torque_nm": [float(table["torque_nm"].min()), float(table["torque_nm"].max())],
            "bins_with_10_samples": int((table["n"] >= 10).sum())}


def elapsed(started: float) -> float:
    return round(time.perf_counter() - started, 3)
