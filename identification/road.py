"""Road grade and distance of a recorded drive: position from GPS, elevation from a DEM,
a smoothed elevation profile over distance and its derivative as the grade.

The method is that of the Belgrade line-83 study (``shared/seeds/002``, §2.2): the route's
elevation, taken from SRTM tiles at the GPS positions, is averaged over ~200 intervals of
the distance, smoothed by a cubic smoothing spline and differentiated to the road slope.
Here:

* **distance** is the integral of the wheel-based vehicle speed (CCVS SPN 84, trapezoidal):
  it does not drift with GPS noise and stands still at a stop. The GPS path length over the
  same samples is computed beside it and their ratio reported (a wrong tyre size shows there).
* **position** is the GPS fix: the recording's ``/gps/nmea`` GGA sentences when
  ``--recording`` is given and has them, else J1939 VP (SPN 584/585) and VDS altitude
  (SPN 580), as aligned. Samples without a fix (dropouts) carry no elevation; intervals
  with none are left out of the spline, which bridges them (counted).
* **elevation** is the bilinear DEM elevation (:class:`acquisition.srtm.Dem`, several tiles
  where the route crosses an edge, voids counted and left out). Without a DEM the GPS/VDS
  altitude is used the same way (GPS altitude is 1.5-2x noisier than its horizontal
  position, so this grade is noisier; the JSON says which source was used).
* **interval means** are weighted by the distance each sample stands for (v Δt), so a stop
  (no distance) weighs nothing however long it lasts. The number of intervals is
  ``intervals``, but no interval is longer than ``max_interval_m`` (the grade of a street
  changes at each turn: intervals much longer than a block would smooth that away).
* **smoothing**: :func:`scipy.interpolate.make_smoothing_spline` (cubic, penalised second
  derivative, Wahba 1990), λ chosen by generalised cross-validation (Craven & Wahba 1979)
  unless ``smoothing_lambda`` sets it; the grade is the spline's derivative dz/ds (rise
  over along-road distance; within 0.2 % of rise/run below 6 %), mapped back onto each
  sample's distance and so onto time.
* **VDS pitch** (SPN 583), where the bus sends it, is compared (tan pitch vs grade, RMS) and
  never used: a pitch sensor also sees the body's pitch under acceleration and load.

Reference: SRTM: T. G. Farr et al., "The Shuttle Radar Topography Mission", Rev. Geophys.
45 (2007) RG2004. Spline: G. Wahba, "Spline Models for Observational Data", SIAM 1990.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import InputError
from identification.driveline import col, read_aligned, stage_document, write_json

#: IUGG mean Earth radius, m (Moritz, "Geodetic Reference System 1980", J. Geodesy 74, 2000).
EARTH_RADIUS_M = 6371008.8


# ---------------------------------------------------------------------------- distance
def distance_from_speed(time_s: np.ndarray, speed_m_per_s: np.ndarray) -> tuple[np.ndarray, int]:
    """Distance travelled, m, the trapezoidal integral of the speed; gaps in the speed are
    bridged linearly in time (their count is returned). Negative speeds count as 0, and so
    does a time step that is not forward: a series' aligned table runs back in time where
    one bus's drive follows another's (busmap fleet), and the distance goes on."""
    t = np.asarray(time_s, float)
    v = np.asarray(speed_m_per_s, float)
    ok = np.isfinite(v)
    if not ok.any():
        raise InputError("no vehicle speed (CCVS SPN 84): the road stage needs the distance")
    filled = int((~ok).sum())
    v = np.interp(t, t[ok], v[ok]) if filled else v
    v = np.maximum(v, 0.0)
    step = 0.5 * (v[1:] + v[:-1]) * np.maximum(np.diff(t), 0.0)
    return np.concatenate([[0.0], np.cumsum(step)]), filled


def haversine_m(lat1, lon1, lat2, lon2) -> np.ndarray:
    """Great-circle distance on the mean-radius sphere, m (Sinnott, Sky Telesc. 68, 1984)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp, dl = p2 - p1, np.radians(np.asarray(lon2) - np.asarray(lon1))
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0, 1)))


def gps_path_length_m(lat_deg: np.ndarray, lon_deg: np.ndarray, distance_m: np.ndarray,
                      moving: np.ndarray, step_m: float) -> tuple[float, float]:
    """(GPS path length, wheel distance), m, over the moving samples with a fix, taking one
    fix every ``step_m`` of wheel distance: GPS noise between close fixes would add a
    random-walk length of its own (at 5 Hz and 0.5 m noise, ~10 %), a coarse step cuts
    corners; a few tens of metres is the usual compromise."""
    ok = np.isfinite(lat_deg) & np.isfinite(lon_deg) & moving
    idx = np.flatnonzero(ok)
    if len(idx) < 2:
        return float("nan"), float("nan")
    mark = np.floor(distance_m[idx] / step_m)
    idx = idx[np.concatenate([[True], np.diff(mark) > 0])]
    if len(idx) < 2:
        return float("nan"), float("nan")
    gps = haversine_m(lat_deg[idx[:-1]], lon_deg[idx[:-1]], lat_deg[idx[1:]], lon_deg[idx[1:]])
    wheel = np.diff(distance_m[idx])
    # a pair across a stretch without a fix, or a stop, is not compared
    keep = wheel < 3 * step_m
    return float(gps[keep].sum()), float(wheel[keep].sum())


# ---------------------------------------------------------------------------- NMEA
def nmea_track(recording: str | Path, time_s: np.ndarray) -> dict | None:
    """GGA fixes of the recording's ``/gps/nmea`` channel interpolated onto ``time_s``:
    ``latitude_deg``, ``longitude_deg``, ``altitude_m`` (NaN between fixes further apart
    than 2 s and outside them), and counts; None when the channel has no valid GGA."""
    from acquisition.gps import fixes, read_gps

    path = Path(recording)
    if not path.is_file():
        raise InputError("no such recording (--recording)", path=path)
    messages = read_gps(path)
    gga = [f for f in fixes(messages) if f["type"] == "GGA" and (f.get("fix_quality") or 0) > 0
           and f.get("latitude_deg") is not None and f.get("longitude_deg") is not None]
    counts = {"nmea_sentences": len(messages), "gga_fixes": len(gga),
              "rejected_sentences": len(messages) - len(fixes(messages))}
    if not gga:
        return None
    tf = np.array([f["receive_time_ns"] for f in gga], float) * 1e-9
    order = np.argsort(tf, kind="stable")
    tf = tf[order]
    out = {"counts": counts}
    for key in ("latitude_deg", "longitude_deg", "altitude_m"):
        y = np.array([np.nan if gga[i].get(key) is None else gga[i][key] for i in order], float)
        out[key] = _interp_with_gaps(time_s, tf, y, max_gap_s=2.0)
    return out


def _interp_with_gaps(t: np.ndarray, tf: np.ndarray, y: np.ndarray, max_gap_s: float) -> np.ndarray:
    ok = np.isfinite(y)
    tf, y = tf[ok], y[ok]
    if len(tf) < 2:
        return np.full(len(t), np.nan)
    out = np.interp(t, tf, y)
    j = np.clip(np.searchsorted(tf, t), 1, len(tf) - 1)
    gap = (tf[j] - tf[j - 1]) > max_gap_s
    return np.where(gap | (t < tf[0]) | (t > tf[-1]), np.nan, out)


# ---------------------------------------------------------------------------- profile
def interval_edges(total_m: float, intervals: int, max_interval_m: float) -> np.ndarray:
    """Edges of equal distance intervals: ``intervals`` of them, more if they would be
    longer than ``max_interval_m``."""
    n = max(int(intervals), int(math.ceil(total_m / max_interval_m)), 1)
    return np.linspace(0.0, total_m, n + 1)


def interval_means(distance_m: np.ndarray, value: np.ndarray, edges: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance-weighted mean of ``value`` per interval: (centre m, mean, covered m).

    Each sample stands for the distance to the next one (v Δt), so standing still adds
    nothing; samples with a NaN value cover nothing. Centre is the covered distance's mean.
    """
    d = np.asarray(distance_m, float)
    w = np.diff(d, append=d[-1])
    ok = np.isfinite(value) & (w > 0)
    k = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, len(edges) - 2)
    n = len(edges) - 1
    cover = np.bincount(k[ok], weights=w[ok], minlength=n)
    s = np.bincount(k[ok], weights=(w * value)[ok], minlength=n)
    sd = np.bincount(k[ok], weights=(w * (d + w / 2))[ok], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return sd / cover, s / cover, cover


class ProfileSpline:
    """Cubic smoothing spline of elevation over distance (scikit-learn-like).

    ``fit(distance_m, elevation_m, weight)``: :func:`scipy.interpolate.make_smoothing_spline`
    with λ = ``lam`` or, when None, by generalised cross-validation (scipy does not return
    the λ GCV chose). Learned: ``spline_``, ``residual_rms_m_``, ``range_m_``.
    ``predict(d)`` elevation, m; ``grade(d)`` dz/ds, fraction.
    """

    def __init__(self, lam: float | None = None) -> None:
        self.lam = lam

    def fit(self, distance_m, elevation_m, weight=None) -> "ProfileSpline":
        from scipy.interpolate import make_smoothing_spline

        x = np.asarray(distance_m, float)
        y = np.asarray(elevation_m, float)
        w = None if weight is None else np.asarray(weight, float)
        if len(x) < 5:
            raise ValueError(f"a smoothing spline needs at least 5 intervals, got {len(x)}")
        w = None if w is None else w / np.mean(w)
        self.spline_ = make_smoothing_spline(x, y, w=w, lam=self.lam)
        self.residual_rms_m_ = float(np.sqrt(np.mean((self.spline_(x) - y) ** 2)))
        self.range_m_ = (float(x[0]), float(x[-1]))
        return self

    def predict(self, distance_m) -> np.ndarray:
        return self.spline_(np.clip(distance_m, *self.range_m_))

    def grade(self, distance_m) -> np.ndarray:
        # beyond the first/last interval centre the grade is held, not extrapolated
        return self.spline_.derivative()(np.clip(distance_m, *self.range_m_))


def agreement(a: np.ndarray, b: np.ndarray) -> dict:
    """Mean, standard deviation and RMS of a − b where both are finite, and n."""
    d = np.asarray(a, float) - np.asarray(b, float)
    d = d[np.isfinite(d)]
    if not len(d):
        return {"n": 0, "mean": None, "std": None, "rms": None}
    return {"n": int(len(d)), "mean": float(d.mean()), "std": float(d.std()),
            "rms": float(np.sqrt(np.mean(d ** 2)))}


# ---------------------------------------------------------------------------- the stage
def identify(df: pl.DataFrame, cfg: dict, dem_dir: Path | None = None,
             recording: Path | None = None) -> tuple[pl.DataFrame, pl.DataFrame, dict, list, dict]:
    """(road per time, profile per interval, identified, not_identified, counts)."""
    t = col(df, "time_s")
    v = col(df, "vehicle_speed_m_per_s")
    distance, speed_filled = distance_from_speed(t, v)
    moving = np.diff(distance, append=distance[-1]) > 0
    counts = {"samples": len(t), "speed_filled": speed_filled,
              "standstill_samples": int((~moving).sum())}
    not_identified: list[dict] = []

    lat, lon, alt = col(df, "latitude_deg"), col(df, "longitude_deg"), col(df, "altitude_m")
    position_source = "J1939 VP SPN 584/585"
    altitude_source = "J1939 VDS SPN 580"
    if recording is not None:
        track = nmea_track(recording, t)
        if track is None:
            not_identified.append({"what": "NMEA position", "why": "the recording's /gps/nmea "
                                   "channel has no valid GGA fix: J1939 VP/VDS used"})
        else:
            counts.update(track["counts"])
            lat, lon, alt = track["latitude_deg"], track["longitude_deg"], track["altitude_m"]
            position_source = altitude_source = "NMEA GGA (/gps/nmea)"
    has_fix = np.isfinite(lat) & np.isfinite(lon)
    counts["no_position"] = int((~has_fix).sum())
    counts["no_gps_altitude"] = int((~np.isfinite(alt)).sum())

    dem = None
    dem_elev = np.full(len(t), np.nan)
    if dem_dir is not None:
        from acquisition.srtm import Dem

        dem = Dem(dem_dir)
        dem_elev = dem.smoothed_elevation_at(lat, lon, cfg["dem_noise_m"])
        counts["dem_void_or_outside"] = int((has_fix & ~np.isfinite(dem_elev)).sum())

    if dem is not None:
        source, elevation = "dem", dem_elev
    elif np.isfinite(alt).any():
        source, elevation = "gps_altitude", alt
        not_identified.append({"what": "DEM elevation", "why": "no --dem folder: grade from "
                               f"the GPS altitude ({altitude_source}), noisier than from a DEM"})
    else:
        raise InputError("neither a DEM (--dem) nor a GPS altitude (VDS SPN 580 / NMEA GGA): "
                         "no elevation to take the grade from")

    edges = interval_edges(float(distance[-1]), cfg["intervals"], cfg["max_interval_m"])
    centre, mean, cover = interval_means(distance, elevation, edges)
    use = cover > cfg["min_interval_coverage"] * np.diff(edges)
    counts["intervals"] = len(edges) - 1
    counts["intervals_without_elevation"] = int((~use).sum())
    if use.sum() < cfg["min_intervals"]:
        raise InputError(f"only {int(use.sum())} distance intervals have an elevation "
                         f"(at least {cfg['min_intervals']} needed): too short a drive or no GPS")
    lam = cfg["smoothing_lambda"]
    lam = None if isinstance(lam, str) and lam.lower() == "gcv" else float(lam)
    spline = ProfileSpline(lam).fit(centre[use], mean[use], cover[use])

    smooth = spline.predict(distance)
    grade = spline.grade(distance)
    pitch = col(df, "pitch_deg")
    pitch_grade = np.tan(np.radians(pitch))

    road = pl.DataFrame({
        "time_s": t, "distance_m": distance, "vehicle_speed_m_per_s": v,
        "latitude_deg": lat, "longitude_deg": lon, "elevation_m": dem_elev,
        "gps_altitude_m": alt, "elevation_smoothed_m": smooth, "grade": grade,
        "grade_pct": 100 * grade, "pitch_grade": pitch_grade,
    }).with_columns(pl.all().fill_nan(None))
    gps_c, gps_mean, _ = interval_means(distance, alt, edges)
    profile = pl.DataFrame({
        "distance_m": 0.5 * (edges[1:] + edges[:-1]), "start_m": edges[:-1], "end_m": edges[1:],
        "covered_m": cover, "used": use,
        "elevation_mean_m": mean, "gps_altitude_mean_m": gps_mean,
        "elevation_smoothed_m": spline.predict(0.5 * (edges[1:] + edges[:-1])),
        "grade": spline.grade(0.5 * (edges[1:] + edges[:-1])),
    }).with_columns((100 * pl.col("grade")).alias("grade_pct"), pl.col(pl.Float64).fill_nan(None))

    gps_path, wheel_moving = gps_path_length_m(lat, lon, distance,
                                               moving & (v > cfg["gps_min_speed_m_per_s"]),
                                               cfg["gps_check_step_m"])
    identified = {
        "elevation_source": source,
        "position_source": position_source,
        "altitude_source": altitude_source,
        "tiles": dem.tiles_needed(lat, lon) if dem is not None else [],
        "distance_m": float(distance[-1]),
        "distance_check": {
            "wheel_m": wheel_moving, "gps_m": gps_path,
            "gps_over_wheel": gps_path / wheel_moving if wheel_moving > 0 else None,
            "note": "one fix every gps_check_step_m of wheel distance, moving faster than "
                    "gps_min_speed_m_per_s"},
        "smoothing": {"method": "gcv" if lam is None else "set", "lambda": lam,
                      "intervals": int(use.sum()), "interval_m": float(np.diff(edges)[0]),
                      "residual_rms_m": spline.residual_rms_m_},
        "elevation_m": {"min": float(np.nanmin(smooth)), "max": float(np.nanmax(smooth)),
                        "start": float(smooth[0]), "end": float(smooth[-1])},
        "grade": {"max_abs_pct": float(100 * np.nanmax(np.abs(grade))),
                  "rms_pct": float(100 * np.sqrt(np.nanmean(grade ** 2)))},
        "agreement": {
            # GPS altitude is over the WGS84 ellipsoid or the geoid depending on the
            # receiver, SRTM over the EGM96 geoid: the mean is an offset, the std the noise.
            "gps_minus_dem_m": agreement(alt, dem_elev) if dem is not None else None,
            "gps_minus_smoothed_m": agreement(alt, smooth),
            "dem_minus_smoothed_m": agreement(dem_elev, smooth) if dem is not None else None,
            "pitch_minus_grade_pct": (
                {k: (None if x is None else 100 * x) if k != "n" else x
                 for k, x in agreement(pitch_grade, grade).items()}
                if np.isfinite(pitch).any() else None),
        },
    }
    if not np.isfinite(pitch).any():
        not_identified.append({"what": "pitch comparison", "why": "the bus sends no VDS pitch"})
    return road, profile, identified, not_identified, counts


def plot(road: pl.DataFrame, profile: pl.DataFrame, ident: dict, path: Path) -> None:
    """Elevation and grade over distance, and grade over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = road["distance_m"].to_numpy()
    fig, ax = plt.subplots(3, 1, figsize=(10, 9))
    step = max(1, len(d) // 5000)
    if road["elevation_m"].null_count() < road.height:
        ax[0].plot(d[::step], road["elevation_m"].to_numpy()[::step], ".", ms=1, color="0.6",
                   label="DEM at the GPS positions")
    ax[0].plot(d[::step], road["gps_altitude_m"].to_numpy()[::step], ".", ms=1, color="tab:orange",
               alpha=0.4, label="GPS altitude")
    used = profile.filter(pl.col("used"))
    ax[0].plot(used["distance_m"], used["elevation_mean_m"], "o", ms=3, color="k",
               label=f"interval means ({ident['elevation_source']})")
    ax[0].plot(profile["distance_m"], profile["elevation_smoothed_m"], "-", color="tab:blue",
               label="smoothing spline")
    ax[0].set(xlabel="distance (m)", ylabel="elevation (m)")
    ax[0].legend(fontsize=8)
    ax[1].plot(profile["distance_m"], profile["grade_pct"], color="tab:blue", label="grade")
    if road["pitch_grade"].null_count() < road.height:
        ax[1].plot(d[::step], 100 * road["pitch_grade"].to_numpy()[::step], ".", ms=1,
                   color="tab:red", alpha=0.3, label="VDS pitch (not used)")
    ax[1].set(xlabel="distance (m)", ylabel="grade (%)")
    ax[1].legend(fontsize=8)
    t = road["time_s"].to_numpy()
    ax[2].plot((t - t[0]) / 60, road["grade_pct"], color="tab:blue")
    ax[2].set(xlabel="time (min)", ylabel="grade (%)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run_stage(aligned: Path, out: Path, cfg: dict, dem: Path | None = None,
              recording: Path | None = None) -> dict:
    """Write ``OUT/road.parquet`` (beside the stage folder ``out``), ``out/profile.parquet``,
    ``out/road.json`` and ``out/road.png``; returns the JSON document."""
    started = time.monotonic()
    df, _ = read_aligned(aligned)
    road, profile, ident, not_ident, counts = identify(df, cfg, dem, recording)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    road_path = out.parent / "road.parquet"
    road.write_parquet(road_path)
    profile.write_parquet(out / "profile.parquet")
    plot(road, profile, ident, out / "road.png")
    inputs = ["aligned.parquet"] + (["dem"] if dem is not None else []) + (
        ["recording"] if recording is not None else [])
    doc = stage_document("road", inputs, cfg, ident, not_ident, counts,
                         [{"file": f"{out.name}/road.png",
                           "title": "Elevation and grade over distance and time"}],
                         started, essential=["distance_m", "grade"])
    doc["outputs"] = [road_path.name, f"{out.name}/profile.parquet"]
    write_json(doc, out / "road.json")
    return doc


def read_road(path: str | Path) -> pl.DataFrame:
    """road.parquet (the file, or a folder holding it or its stage folder beside it)."""
    path = Path(path)
    if path.is_dir():
        path = path / "road.parquet" if (path / "road.parquet").is_file() else path.parent / "road.parquet"
    if not path.is_file():
        raise InputError("no such file (run `busmap road` first)", path=path)
    try:
        df = pl.read_parquet(path)
    except Exception as err:  # polars raises several types for a damaged file
        raise InputError(f"not a readable parquet table: {err}".splitlines()[0], path=path) from None
    if not {"time_s", "grade"} <= set(df.columns):
        raise InputError("no time_s or grade column: not a road.parquet", path=path)
    return df
