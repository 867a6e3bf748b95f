"""Where the residual (measured − simulated fuel rate) lives: by regime, gear, bands of
vehicle speed, grade, engine speed, coolant and ambient temperature, time since braking, and
stop-to-stop segment; and the verdict (within the noise, explained, structured but
unexplained).

A row's significance is its mean residual over the standard error of that mean, with the
windows' autocorrelation accounted for by an effective sample size n_eff = n (1 − ρ₁)/(1 + ρ₁)
(ρ₁: the lag-one autocorrelation of the residual; Bartlett 1946, the AR(1) variance
inflation). The noise level of the residual is its white part, std(Δr)/√2 (the first
differences of an AR-free residual have twice its variance; von Neumann 1941).
"""
from __future__ import annotations

import math

import numpy as np


def white_noise_level(r: np.ndarray) -> float:
    """std(Δr)/√2: the residual's white-noise standard deviation, g/h."""
    return float(np.std(np.diff(r)) / math.sqrt(2.0)) if r.size > 2 else float("nan")


def lag_one(r: np.ndarray) -> float:
    if r.size < 3 or np.std(r) == 0:
        return 0.0
    x = r - r.mean()
    return float(np.clip((x[1:] @ x[:-1]) / (x @ x), -0.99, 0.99))


def _bands(x: np.ndarray, edges: list[float], unit: str, fmt: str = "{:g}") -> list:
    labels = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        labels.append(((x >= lo) & (x < hi), f"{fmt.format(lo)}–{fmt.format(hi)} {unit}"))
    return labels


def groups(drive, windows, cfg) -> dict[str, list]:
    """Masks over the windows per grouping: {grouping: [(mask, label), ...]}."""
    w = windows.mean
    s = drive.signals
    v = w(s["vehicle_speed_m_per_s"])
    a = w(s.get("acceleration_m_per_s2", np.gradient(s["vehicle_speed_m_per_s"], drive.time_s)))
    fuel = w(np.nan_to_num(drive.measured_fuel_g_per_h))
    idle = v < 0.1
    motoring = (~idle) & (fuel < 0.03 * max(float(np.percentile(fuel, 95)), 1.0))
    accel = (~idle) & (~motoring) & (a > 0.15)
    decel = (~idle) & (~motoring) & (a < -0.15)
    cruise = (~idle) & (~motoring) & ~accel & ~decel
    out = {"regime": [(idle, "idle"), (cruise, "cruise"), (accel, "acceleration"),
                      (decel, "deceleration"), (motoring, "motoring (fuel cut)")]}
    if "gear" in s:
        g = np.round(w(s["gear"]))
        out["gear"] = [(g == k, f"gear {int(k)}") for k in np.unique(g) if np.isfinite(k)]
    out["vehicle speed"] = _bands(v * 3.6, [0.0, 0.5, 15, 30, 45, 60, 200], "km/h")
    out["grade"] = _bands(100 * w(s["grade"]), [-50, -3, -1, 1, 3, 50], "%")
    alt = sorted(k for k in s if k.startswith("road_grade_"))
    if alt:
        out["altitude grade"] = _bands(100 * w(s[alt[len(alt) // 2]]), [-50, -3, -1, 1, 3, 50], "%")
    if "engine_speed_rpm" in s:
        out["engine speed"] = _bands(w(s["engine_speed_rpm"]), [0, 700, 900, 1100, 1300, 1600,
                                                                  5000], "rpm")
    if "coolant_temp_degc" in s:
        out["coolant"] = _bands(w(s["coolant_temp_degc"]), [-50, 60, 80, 85, 90, 95, 200], "°C")
    if "ambient_temp_degc" in s:
        out["ambient"] = _bands(w(s["ambient_temp_degc"]), [-50, 0, 10, 20, 25, 30, 60], "°C")
    if "fan_drive_state" in s:
        f = w(s["fan_drive_state"])
        out["fan state (FD)"] = [(f < 0.5, "fan off"), (f >= 0.5, "fan engaged")]
    if "brake_pedal_pct" in s:
        since = time_since(drive.time_s, s["brake_pedal_pct"] > 1.0)
        out["time since braking"] = _bands(w(since), [0, 5, 15, 30, 60, 120, 1e9], "s")
    from identification.gap_effects import stop_to_stop_segments

    starts = np.asarray(stop_to_stop_segments(drive, cfg["catalogue"]["min_segment_s"]))
    seg = np.searchsorted(starts, w(drive.time_s), side="right") - 1
    out["segment"] = [(seg == k, f"segment {k + 1} ({starts[k] / 60:.1f} min)")
                      for k in range(len(starts))]
    return out


def time_since(t: np.ndarray, event: np.ndarray) -> np.ndarray:
    """Seconds since ``event`` was last true (large before the first), s."""
    last = np.where(event, t, -np.inf)
    last = np.maximum.accumulate(last)
    return np.where(np.isfinite(last), t - last, 1e9)


def regime_table(drive, windows, r: np.ndarray, cfg) -> list[dict]:
    """Rows {grouping, group, windows, time_share_pct, mean_residual_kg_per_h, t,
    share_of_error_pct (the row's Σr over the whole drive's Σ|r|), significant}, ranked by
    the row's contribution |Σ r|."""
    rho = lag_one(r)
    inflate = (1 - rho) / (1 + rho)
    total_abs = float(np.abs(r).sum()) or 1.0
    material = cfg["material_residual_pct"] / 100.0 * float(
        np.mean(windows.mean(np.nan_to_num(drive.measured_fuel_g_per_h))))
    sd = float(np.std(r)) or 1.0
    rows = []
    for grouping, items in groups(drive, windows, cfg).items():
        for mask, label in items:
            n = int(mask.sum())
            if n < cfg["min_group_windows"]:
                continue
            mean = float(r[mask].mean())
            se = sd / math.sqrt(max(n * inflate, 1.0))
            rows.append({"grouping": grouping, "group": label, "windows": n,
                         "time_share_pct": round(100.0 * n / r.size, 1),
                         "mean_residual_kg_per_h": round(mean / 1000.0, 3),
                         "t": round(mean / se, 2),
                         "share_of_error_pct": round(100.0 * float(r[mask].sum()) / total_abs, 1),
                         "significant": bool(abs(mean / se) >= cfg["group_t_min"]
                                             and abs(mean) >= material)})
    rows.sort(key=lambda x: -abs(x["share_of_error_pct"]))
    return rows


def headline(row: dict) -> str:
    """'+2.1 kg/h at idle (regime), 18 % of the cumulative error'."""
    return (f"{row['mean_residual_kg_per_h']:+.2f} kg/h at {row['group']} ({row['grouping']}), "
            f"{row['share_of_error_pct']:.0f} % of the cumulative error")


def verdict(steps: list, table: list[dict], state, cfg) -> dict:
    """Within the noise (residual white, no significant row), explained (effects added and
    what is left is within the noise), or structured but unexplained (say where)."""
    r = state.residual
    noise = white_noise_level(r)
    rms = float(np.sqrt(np.mean(r ** 2)))
    ratio = rms / noise if noise > 0 else float("inf")
    # Where: significant rows that single a part of the drive out (not nearly all of it).
    where = [row for row in table if row["significant"]
             and row["time_share_pct"] <= cfg["where_max_time_share_pct"]][:5]
    if not where:
        where = [row for row in table if row["significant"]][:1]
    white = ratio <= cfg["noise_ratio_max"]
    if white and not where:
        kind = "explained" if steps else "within_noise"
        text = ("the model agrees with the measurement within the noise"
                + (f" after adding {', '.join(s['effect'] for s in steps)}" if steps else
                   ": nothing to add"))
    else:
        kind = "structured_unexplained"
        text = ("the residual is structured but no catalogue effect explains it"
                + (f" (after adding {', '.join(s['effect'] for s in steps)})" if steps else "")
                + (": " + "; ".join(headline(x) for x in where) if where else
                   f": RMS {rms:.0f} g/h is {ratio:.1f}× its white-noise level"))
    return {"kind": kind, "text": text, "residual_rms_g_per_h": round(rms, 1),
            "white_noise_g_per_h": round(noise, 1), "rms_over_noise": round(ratio, 2),
            "lag_one_autocorrelation": round(lag_one(r), 3), "where": where}
