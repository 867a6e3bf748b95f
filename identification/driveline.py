"""Driveline identification: gear ratios, wheel radius / axle ratio, idle, lockup, shifts, mass.

Everything here is read from the bus's own frames (docs/identification.md, aligned.parquet):

* gear ratios — i_g = n_in / n_out (ETC1 SPN 161 / SPN 191) clustered per ETC2 current gear
  (SPN 523), robust (median, IQR) and away from shifts and low output speeds; without ETC2
  the clusters are found as peaks of the ratio histogram and numbered by falling ratio;
* r_dyn / i_axle — from v = ω_out · r_dyn / i_axle (CCVS SPN 84 against SPN 191), m; the
  axle ratio alone needs a dynamic radius the bus does not send
  (``[identification.assumed] tyre_size`` or ``tyre_dynamic_radius_m``);
* idle speed — engine speed (EEC1 SPN 190) at standstill with the pedal released;
* lockup — slip 1 − ν while ETC1 SPN 573 says locked, and the turbine (input-shaft) speeds
  where it closes and opens, per gear (the TCU's lockup_on_rpm / lockup_off_rpm);
* shifts — turbine speeds at up- and downshifts against the pedal (EEC2 SPN 91), in the
  terms of :class:`simulation.gearbox.ShiftSchedule`;
* mass — VW axle weights summed (SPN 582 by SPN 928), median per stop-to-stop segment
  (passengers board and alight at stops).

The helpers at the top (reading aligned.parquet, the stage JSON, which message a column
comes from) are shared by the torque, driveline and converter stages.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from acquisition.errors import InputError

RAD_S_PER_RPM = 2.0 * math.pi / 60.0

#: Message (and PGN) behind each aligned column, to say what is missing (J1939-71).
SOURCE_OF = {
    "engine_speed_rpm": ("EEC1", 61444), "actual_torque_pct": ("EEC1", 61444),
    "engine_torque_mode": ("EEC1", 61444), "engine_brake_torque_nm": ("EEC1", 61444),
    "engine_map_torque_nm": ("EEC1", 61444),
    "friction_torque_pct": ("EEC3", 65247), "engine_friction_torque_nm": ("EEC3", 65247),
    "accelerator_pedal_pct": ("EEC2", 61443),
    "fuel_rate_g_per_h": ("LFE", 65266), "fuel_rate_raw_g_per_h": ("LFE", 65266),
    "input_shaft_speed_rpm": ("ETC1", 61442), "output_shaft_speed_rpm": ("ETC1", 61442),
    "converter_speed_ratio": ("ETC1", 61442), "lockup_engaged": ("ETC1", 61442),
    "shift_in_process": ("ETC1", 61442), "driveline_engaged": ("ETC1", 61442),
    "current_gear": ("ETC2", 61445), "selected_gear": ("ETC2", 61445),
    "vehicle_speed_m_per_s": ("CCVS", 65265), "acceleration_m_per_s2": ("CCVS", 65265),
    "brake_switch": ("CCVS", 65265), "brake_pedal_pct": ("EBC1", 61441),
    "vehicle_mass_kg": ("VW", 65258), "pitch_deg": ("VDS", 65256),
    "coolant_temp_degc": ("ET1", 65262),
}


# ---- shared by the stages of issue 7 ---------------------------------------------------------
def read_aligned(path: str | Path) -> tuple[pl.DataFrame, dict]:
    """aligned.parquet and the ``identified`` part of the aligned.json beside it.

    A missing or unreadable file is an :class:`InputError` naming it; a missing aligned.json
    gives an empty dict (the stages then say what they could not take from it).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "aligned.parquet"
    if not path.is_file():
        raise InputError("no such file (run `busmap align` first)", path=path)
    try:
        df = pl.read_parquet(path)
    except Exception as err:  # polars raises several types for a damaged file
        raise InputError(f"not a readable parquet table: {err}".splitlines()[0], path=path) from None
    if "time_s" not in df.columns or df.height == 0:
        raise InputError("no rows or no time_s column: not an aligned table", path=path)
    meta_path = path.with_name("aligned.json")
    meta: dict = {}
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text()).get("identified", {}) or {}
        except (json.JSONDecodeError, AttributeError) as err:
            raise InputError(f"not valid JSON: {err}", path=meta_path) from None
    return df, meta


def col(df: pl.DataFrame, name: str) -> np.ndarray:
    """A column as float64 with NaN for null; all-NaN when the column is absent."""
    if name not in df.columns:
        return np.full(df.height, np.nan)
    return df[name].cast(pl.Float64).fill_null(float("nan")).to_numpy().astype(float)


def per_gear(gear: np.ndarray, values: dict, default: float = np.nan) -> np.ndarray:
    """``values[g]`` at each sample's gear g (ETC2 SPN 523, integer-valued or NaN), else
    ``default``: a lookup over arrays, not a Python loop over samples."""
    gear = np.asarray(gear, float)
    out = np.full(gear.shape, float(default))
    for g, value in values.items():
        out[np.trunc(gear) == int(g)] = value
    return out


def has(df: pl.DataFrame, name: str, minimum: int = 1) -> bool:
    """The column exists and has at least ``minimum`` finite values."""
    return int(np.isfinite(col(df, name)).sum()) >= minimum


def missing(df: pl.DataFrame, *names: str) -> str | None:
    """``"no ETC1 frames (PGN 61442)"`` for the first column that has no values, else None."""
    for name in names:
        if not has(df, name):
            msg, pgn = SOURCE_OF.get(name, (name, None))
            return f"no {msg} frames (PGN {pgn}): {name} is empty" if pgn else f"{name} is empty"
    return None


def stage_document(stage: str, inputs: list[str], settings: dict, identified: dict,
                   not_identified: list[dict], counts: dict, plots: list[dict],
                   started: float, essential: list[str]) -> dict:
    """The common JSON of docs/identification.md. ``status`` is ``not_identified`` when none
    of the ``essential`` results was identified, ``partial`` when some were or when
    anything is listed as not identified, else ``ok``."""
    got = [k for k in essential if identified.get(k) is not None]
    status = ("not_identified" if not got else
              "partial" if len(got) < len(essential) or not_identified else "ok")
    return {"stage": stage, "version": 1, "inputs": inputs, "settings": settings,
            "status": status, "identified": identified, "not_identified": not_identified,
            "counts": counts, "plots": plots, "elapsed_s": round(time.monotonic() - started, 3)}


def write_json(doc: dict, path: Path) -> None:
    """JSON with NaN written as null (JSON has no NaN)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_clean(doc), indent=1) + "\n")


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def robust_stats(x: np.ndarray) -> dict:
    """median, IQR and n of the finite values (NaN median when there are none)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return {"median": float("nan"), "iqr": float("nan"), "n": 0}
    q1, q2, q3 = np.percentile(x, [25, 50, 75])
    return {"median": float(q2), "iqr": float(q3 - q1), "n": int(len(x))}


def near_change(time_s: np.ndarray, state: np.ndarray, guard_s: float) -> np.ndarray:
    """True within ``guard_s`` of any change of ``state`` (NaN ignored)."""
    ok = np.isfinite(state)
    t, s = time_s[ok], state[ok]
    changes = t[1:][s[1:] != s[:-1]]
    if not len(changes):
        return np.zeros(len(time_s), bool)
    k = np.searchsorted(changes, time_s)
    before = np.abs(time_s - changes[np.clip(k - 1, 0, len(changes) - 1)])
    after = np.abs(changes[np.clip(k, 0, len(changes) - 1)] - time_s)
    return np.minimum(before, after) <= guard_s


def assumed_dynamic_radius(assumed: dict) -> tuple[float | None, str]:
    """The dynamic rolling radius from ``[identification.assumed]``: ``tyre_dynamic_radius_m``
    if set, else ``tyre_size`` by the ETRTO rolling-circumference factor
    (:func:`simulation.tyres.etrto_dynamic_radius_m`); (None, why) when neither is set."""
    from simulation.bus import _wheel_radius

    if "tyre_dynamic_radius_m" in assumed:
        return float(assumed["tyre_dynamic_radius_m"]), (
            "pipeline.toml [identification.assumed] tyre_dynamic_radius_m")
    if "tyre_size" in assumed:
        r = _wheel_radius({"size": assumed["tyre_size"]}, Path("pipeline.toml"))
        return r, (f"pipeline.toml [identification.assumed] tyre_size "
                   f"'{assumed['tyre_size']}' (ETRTO factor 3.05)")
    return None, "no tyre_size or tyre_dynamic_radius_m in [identification.assumed]"


# ---- gear ratios -----------------------------------------------------------------------------
def _steady_ratio_mask(df: pl.DataFrame, cfg: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    """Samples fit for a gear ratio: output shaft fast enough, not shifting, away from gear
    changes; returns (mask, ratio, rejection counts)."""
    t = col(df, "time_s")
    n_in, n_out = col(df, "input_shaft_speed_rpm"), col(df, "output_shaft_speed_rpm")
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = n_in / n_out
    finite = np.isfinite(ratio)
    slow = finite & ~(n_out >= cfg["min_output_rpm"])
    shifting = col(df, "shift_in_process") == 1
    gear = col(df, "current_gear")
    guard = near_change(t, gear, cfg["shift_guard_s"]) if np.isfinite(gear).any() else \
        np.zeros(len(t), bool)
    mask = finite & ~slow & ~shifting & ~guard
    counts = {"no_shaft_speeds": int((~finite).sum()), "low_output_speed": int(slow.sum()),
              "shift_in_process": int((finite & ~slow & shifting).sum()),
              "near_gear_change": int((finite & ~slow & ~shifting & guard).sum())}
    return mask, ratio, counts


def gear_ratios(df: pl.DataFrame, cfg: dict) -> tuple[list[dict], dict, str]:
    """Gear ratios [{gear, ratio, n, spread}] (spread = IQR / ratio), counts, method.

    Per ETC2 current gear where it is sent; otherwise peaks of the histogram of
    log(n_in/n_out) (clusters at least ``min_gear_samples`` strong), numbered by falling ratio.
    """
    mask, ratio, counts = _steady_ratio_mask(df, cfg)
    gear = col(df, "current_gear")
    out = []
    if np.isfinite(gear[mask]).sum() >= cfg["min_gear_samples"]:
        method = "median of input/output shaft speed per ETC2 current gear"
        for g in np.unique(gear[mask & np.isfinite(gear)]):
            if not 1 <= g <= cfg["max_gear"]:
                continue
            st = robust_stats(ratio[mask & (gear == g)])
            if st["n"] < cfg["min_gear_samples"]:
                counts[f"gear_{int(g)}_too_few"] = st["n"]
                continue
            if not st["median"] > 0:  # an input shaft held at 0 (a stuck sensor) is no gear
                counts[f"gear_{int(g)}_ratio_not_positive"] = st["n"]
                continue
            out.append({"gear": int(g), "ratio": st["median"], "n": st["n"],
                        "spread": st["iqr"] / st["median"]})
    else:
        method = "peaks of the input/output shaft speed histogram (no ETC2 gear: numbers inferred)"
        out = _ratio_clusters(ratio[mask & (ratio > 0)], cfg)
    counts["used"] = int(sum(r["n"] for r in out))
    return out, counts, method


def _ratio_clusters(ratio: np.ndarray, cfg: dict) -> list[dict]:
    from scipy.signal import find_peaks

    if len(ratio) < cfg["min_gear_samples"]:
        return []
    x = np.log(ratio)
    width = math.log1p(cfg["cluster_bin_share"])
    edges = np.arange(x.min() - width, x.max() + 2 * width, width)
    hist, _ = np.histogram(x, edges)
    peaks, _ = find_peaks(np.r_[0, hist, 0], height=cfg["min_gear_samples"] / 3,
                          distance=3)
    centres = np.exp(0.5 * (edges[peaks - 1] + edges[peaks]))
    found = []
    for c in centres:
        near = ratio[np.abs(np.log(ratio / c)) < 2 * width]
        if len(near) >= cfg["min_gear_samples"]:
            st = robust_stats(near)
            found.append((st["median"], st))
    found.sort(key=lambda p: -p[0])
    return [{"gear": k + 1, "ratio": r, "n": st["n"], "spread": st["iqr"] / r}
            for k, (r, st) in enumerate(found)]


# ---- wheel -----------------------------------------------------------------------------------
def wheel_radius_over_axle_ratio(df: pl.DataFrame, cfg: dict) -> tuple[dict | None, dict]:
    """r_dyn / i_axle = v / ω_out, m (median over samples above ``min_wheel_speed_m_per_s``)."""
    v = col(df, "vehicle_speed_m_per_s")
    w = col(df, "output_shaft_speed_rpm") * RAD_S_PER_RPM
    ok = np.isfinite(v) & np.isfinite(w)
    fast = ok & (v >= cfg["min_wheel_speed_m_per_s"]) & (w > 0)
    st = robust_stats(v[fast] / w[fast])
    counts = {"used": st["n"], "missing_speed": int((~ok).sum()),
              "below_min_speed": int((ok & ~fast).sum())}
    if st["n"] < cfg["min_gear_samples"]:
        return None, counts
    return {"value_m": st["median"], "spread": st["iqr"] / st["median"], "n": st["n"]}, counts


# ---- idle, lockup, shifts --------------------------------------------------------------------
def idle_speed(df: pl.DataFrame, cfg: dict) -> dict | None:
    """Engine speed at standstill with the pedal released (running engine only), rpm."""
    n = col(df, "engine_speed_rpm")
    v = col(df, "vehicle_speed_m_per_s")
    pedal = col(df, "accelerator_pedal_pct")
    at_idle = (v < cfg["stop_speed_m_per_s"]) & (n > cfg["running_speed_rpm"])
    if np.isfinite(pedal).any():
        at_idle &= pedal <= cfg["idle_max_pedal_pct"]
    st = robust_stats(n[at_idle])
    if st["n"] < cfg["min_gear_samples"]:
        return None
    return {"value_rpm": st["median"], "iqr_rpm": st["iqr"], "n": st["n"],
            "method": "median engine speed at standstill, pedal released"}


def lockup(df: pl.DataFrame, cfg: dict) -> tuple[dict | None, dict]:
    """Slip while locked, and the turbine speeds where the lockup closes and opens."""
    lock = col(df, "lockup_engaged")
    n_e, n_t = col(df, "engine_speed_rpm"), col(df, "input_shaft_speed_rpm")
    gear = col(df, "current_gear")
    t = col(df, "time_s")
    shifting = (col(df, "shift_in_process") == 1) | (
        near_change(t, gear, cfg["shift_guard_s"]) if np.isfinite(gear).any() else False)
    locked = (lock == 1) & ~shifting & (n_e > cfg["running_speed_rpm"]) & np.isfinite(n_t)
    counts = {"locked_samples": int(locked.sum())}
    if locked.sum() < cfg["min_gear_samples"]:
        return None, counts
    slip = 1.0 - n_t[locked] / n_e[locked]
    result: dict = {"slip_median": float(np.median(slip)),
                    "slip_p95": float(np.percentile(np.abs(slip), 95)), "n": int(locked.sum())}
    locked_samples = {int(g): int(((gear == g) & locked).sum()) for g in np.unique(gear[locked])
                      if np.isfinite(g)}
    enough = [g for g, k in locked_samples.items() if k >= cfg["min_gear_samples"] and g >= 1]
    result["min_gear"] = min(enough) if enough else None
    ok = np.isfinite(lock)
    idx = np.flatnonzero(ok)
    change = idx[1:][lock[idx[1:]] != lock[idx[:-1]]]
    prev = idx[:-1][lock[idx[1:]] != lock[idx[:-1]]]
    on, off, skipped = [], [], 0
    for k, p in zip(change, prev):
        if shifting[k] or shifting[p]:
            skipped += 1
            continue
        speed = 0.5 * (n_t[k] + n_t[p])  # the TCU switched between the two samples
        (on if lock[k] == 1 else off).append((gear[k], speed))
    counts.update(lockup_closings=len(on), lockup_openings=len(off), transitions_in_shift=skipped)
    for name, events in (("on", on), ("off", off)):
        speeds = np.array([s for _, s in events], float)
        st = robust_stats(speeds)
        result[f"{name}_rpm"] = st["median"] if st["n"] >= cfg["min_events"] else None
        result[f"{name}_iqr_rpm"] = st["iqr"]
        result[f"{name}_n"] = st["n"]
        result[f"{name}_per_gear"] = [
            {"gear": int(g), **robust_stats(np.array([s for gg, s in events if gg == g]))}
            for g in sorted({g for g, _ in events if np.isfinite(g)})]
    return result, counts


def shift_events(df: pl.DataFrame, cfg: dict, ratios: list[dict] | None = None) -> list[dict]:
    """Every change between driving gears: from, to, turbine speed rpm and pedal % in the
    old gear just before the shift began.

    ETC2's gear is a held state that changes up to one message period after the gearbox
    did, so the sample taken is the last one before the change whose input/output ratio
    still matches the old gear's identified ratio (within ``shift_ratio_tolerance``) and
    that ETC1 does not mark as shift in process; events without such a sample within
    ``shift_guard_s`` are left out.
    """
    gear = col(df, "current_gear")
    n_t, pedal = col(df, "input_shaft_speed_rpm"), col(df, "accelerator_pedal_pct")
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = n_t / col(df, "output_shaft_speed_rpm")
    of_gear = {r["gear"]: r["ratio"] for r in ratios or []}
    shifting = col(df, "shift_in_process") == 1
    t = col(df, "time_s")
    idx = np.flatnonzero(np.isfinite(gear))
    events = []
    for a, b in zip(idx[:-1], idx[1:]):
        g0, g1 = gear[a], gear[b]
        if g0 == g1 or g0 < 1 or g1 < 1 or g0 > cfg["max_gear"] or g1 > cfg["max_gear"]:
            continue
        k = a
        while k > 0 and t[a] - t[k] <= cfg["shift_guard_s"] and (
                shifting[k] or (g0 in of_gear and not abs(ratio[k] / of_gear[g0] - 1)
                                <= cfg["shift_ratio_tolerance"])):
            k -= 1
        if t[a] - t[k] <= cfg["shift_guard_s"] and np.isfinite(n_t[k]):
            events.append({"from": int(g0), "to": int(g1), "time_s": float(t[b]),
                           "turbine_rpm": float(n_t[k]), "pedal_pct": float(pedal[k])})
    return events


def _load_share(pedal_pct: np.ndarray, cfg: dict) -> np.ndarray:
    """ShiftSchedule.load_share: 0 up to the light pedal, 1 from the full pedal, linear between."""
    lo, hi = cfg["pedal_light_pct"], cfg["pedal_full_pct"]
    return np.clip((np.asarray(pedal_pct, float) - lo) / (hi - lo), 0.0, 1.0)


def _speed_vs_share(speeds: np.ndarray, share: np.ndarray, cfg: dict) -> dict:
    """Least squares n = n0 + slope · share (robust: Huber, statsmodels RLM) where the
    shares spread enough to tell a slope, else the median at the shares seen."""
    ok = np.isfinite(speeds) & np.isfinite(share)
    x, y = share[ok], speeds[ok]
    out = {"n": int(len(y)), "at_share_0_rpm": None, "slope_rpm": None,
           "share_range": [float(x.min()), float(x.max())] if len(x) else None}
    if len(y) < cfg["min_events"]:
        return out
    if np.ptp(x) >= cfg["min_share_spread"] and len(y) >= 2 * cfg["min_events"]:
        import statsmodels.api as sm

        fit = sm.RLM(y, sm.add_constant(x), M=sm.robust.norms.HuberT()).fit()
        out["at_share_0_rpm"], out["slope_rpm"] = float(fit.params[0]), float(fit.params[1])
        out["residual_rpm"] = float(np.median(np.abs(fit.resid)))
    elif np.all(x <= 0):
        out["at_share_0_rpm"] = float(np.median(y))
    else:
        out["median_rpm"], out["median_share"] = float(np.median(y)), float(np.median(x))
    return out


def shift_schedule(events: list[dict], cfg: dict) -> dict:
    """The observed shift speeds in the terms of :class:`simulation.gearbox.ShiftSchedule`.

    The TCU shifts up at n_up(p) = upshift − drop · (1 − share(p)) and down at
    n_down(p) = downshift + rise · share(p), share the load share between the pedal knees
    (``pedal_light_pct``, ``pedal_full_pct``); both lines are fitted to the events' turbine
    speeds (None where the events cannot tell them). Downshifts into first gear are left
    out of the fit: the TCU's hysteresis guard, not the downshift speed, decides skips.
    """
    up = [e for e in events if e["to"] == e["from"] + 1]
    down = [e for e in events if e["to"] < e["from"] and e["to"] > 1]
    fu = _speed_vs_share(np.array([e["turbine_rpm"] for e in up], float),
                         _load_share(np.array([e["pedal_pct"] for e in up], float), cfg), cfg)
    fd = _speed_vs_share(np.array([e["turbine_rpm"] for e in down], float),
                         _load_share(np.array([e["pedal_pct"] for e in down], float), cfg), cfg)
    upshift = drop = None
    if fu["slope_rpm"] is not None:
        upshift, drop = fu["at_share_0_rpm"] + fu["slope_rpm"], fu["slope_rpm"]
    return {"upshift_speed_rpm": upshift, "light_load_upshift_drop_rpm": drop,
            "downshift_speed_rpm": fd["at_share_0_rpm"], "downshift_rise_rpm": fd["slope_rpm"],
            "upshift_fit": fu, "downshift_fit": fd,
            "pedal_knees_pct": [cfg["pedal_light_pct"], cfg["pedal_full_pct"]],
            "n_upshifts": len(up), "n_downshifts": len(down),
            "per_gear": [{"from": g, "to": h, **robust_stats(np.array(
                [e["turbine_rpm"] for e in events if (e["from"], e["to"]) == (g, h)]))}
                for g, h in sorted({(e["from"], e["to"]) for e in events})]}


# ---- mass ------------------------------------------------------------------------------------
def stop_segments(time_s: np.ndarray, speed_m_per_s: np.ndarray, stop_speed: float,
                  min_stop_s: float) -> np.ndarray:
    """Segment number of every sample: it grows by one after each stop (standstill at
    least ``min_stop_s``), so a segment runs from one stop to the next."""
    still = speed_m_per_s < stop_speed
    seg = np.zeros(len(time_s), int)
    k, start = 0, None
    for i in range(len(time_s)):
        if still[i]:
            start = time_s[i] if start is None else start
        else:
            if start is not None and time_s[i - 1] - start >= min_stop_s:
                k += 1
            start = None
        seg[i] = k
    return seg


def mass(df: pl.DataFrame, cfg: dict) -> dict | None:
    """Vehicle mass from VW per stop-to-stop segment (median of each), and their median."""
    m = col(df, "vehicle_mass_kg")
    t, v = col(df, "time_s"), col(df, "vehicle_speed_m_per_s")
    if np.isfinite(m).sum() < cfg["min_segment_samples"]:
        return None
    seg = stop_segments(t, np.nan_to_num(v, nan=0.0), cfg["stop_speed_m_per_s"],
                        cfg["min_stop_s"])
    rows = []
    for s in np.unique(seg):
        sel = (seg == s) & np.isfinite(m)
        if sel.sum() >= cfg["min_segment_samples"]:
            st = robust_stats(m[sel])
            rows.append({"segment": int(s), "start_s": float(t[seg == s][0]),
                         "end_s": float(t[seg == s][-1]), "mass_kg": st["median"],
                         "iqr_kg": st["iqr"], "n": st["n"]})
    if not rows:
        return None
    return {"median": float(np.median([r["mass_kg"] for r in rows])), "segments": len(rows),
            "per_segment": rows, "source": "VW SPN 582 summed over axles (SPN 928)"}


# ---- the stage -------------------------------------------------------------------------------
def identify(df: pl.DataFrame, meta: dict, cfg: dict, assumed: dict) -> tuple[dict, list, dict]:
    """All driveline results: (identified, not_identified, counts)."""
    ident: dict = {}
    nid: list[dict] = []
    counts: dict = {"rows": df.height}
    why = missing(df, "input_shaft_speed_rpm", "output_shaft_speed_rpm")
    if why:
        nid.append({"what": "gear ratios, lockup, shift speeds", "why": why})
        ident["gear_ratios"] = None
    else:
        ratios, c, method = gear_ratios(df, cfg)
        counts["gear_ratios"] = c
        ident["gear_ratios"] = ratios or None
        ident["gear_ratio_method"] = method
        if not ratios:
            nid.append({"what": "gear ratios", "why": "too few steady samples in any gear"})
        if not has(df, "current_gear"):
            nid.append({"what": "gear numbers", "why": "no ETC2 frames (PGN 61445): "
                        "gears numbered by falling ratio of the clusters found"})
    why = missing(df, "vehicle_speed_m_per_s", "output_shaft_speed_rpm")
    ident["wheel_radius_over_axle_ratio_m"] = None
    ident["axle_ratio"] = None
    if why:
        nid.append({"what": "wheel radius / axle ratio, axle ratio", "why": why})
    else:
        wheel, c = wheel_radius_over_axle_ratio(df, cfg)
        counts["wheel"] = c
        if wheel is None:
            nid.append({"what": "wheel radius / axle ratio", "why": "too few samples above "
                        f"{cfg['min_wheel_speed_m_per_s']} m/s"})
        else:
            ident["wheel_radius_over_axle_ratio_m"] = wheel["value_m"]
            ident["wheel"] = wheel
            r, how = assumed_dynamic_radius(assumed)
            if r is None:
                nid.append({"what": "axle ratio", "why": how})
            else:
                ident["axle_ratio"] = {"value": r / wheel["value_m"],
                                       "assumed_dynamic_radius_m": r, "assumption": how}
    why = missing(df, "engine_speed_rpm", "vehicle_speed_m_per_s")
    ident["idle_speed_rpm"] = None if why else idle_speed(df, cfg)
    if ident["idle_speed_rpm"] is None:
        nid.append({"what": "idle speed", "why": why or "no standstill with the pedal released"})
    ec1_idle = (meta.get("ec1") or {}).get("idle_speed_rpm")
    if ec1_idle is not None and ident["idle_speed_rpm"]:
        ident["idle_speed_rpm"]["ec1_idle_rpm"] = ec1_idle
    why = missing(df, "lockup_engaged", "input_shaft_speed_rpm", "engine_speed_rpm")
    ident["lockup"] = None
    if why:
        nid.append({"what": "lockup", "why": why})
    else:
        ident["lockup"], counts["lockup"] = lockup(df, cfg)
        if ident["lockup"] is None:
            nid.append({"what": "lockup", "why": "never locked (ETC1 SPN 573) long enough"})
    why = missing(df, "current_gear", "input_shaft_speed_rpm")
    ident["shift"] = None
    if why:
        nid.append({"what": "shift speeds", "why": why})
    else:
        events = shift_events(df, cfg, ident.get("gear_ratios"))
        ident["shift"] = shift_schedule(events, cfg)
        if not has(df, "accelerator_pedal_pct"):
            nid.append({"what": "shift speeds vs load", "why": missing(df, "accelerator_pedal_pct")})
    why = missing(df, "vehicle_mass_kg")
    ident["mass_kg"] = None if why else mass(df, cfg)
    if ident["mass_kg"] is None:
        nid.append({"what": "vehicle mass", "why": why or "too few VW values per segment"})
    return ident, nid, counts


def plot(df: pl.DataFrame, ident: dict, cfg: dict, path: Path) -> None:
    """Gear-ratio clusters (histogram per gear with the identified ratios) and v against ω_out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mask, ratio, _ = _steady_ratio_mask(df, cfg)
    gear = col(df, "current_gear")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    r = ratio[mask & np.isfinite(ratio) & (ratio > 0)]
    if len(r):
        bins = np.geomspace(max(r.min(), 0.1), r.max() * 1.05, 200)
        for g in np.unique(gear[mask & np.isfinite(gear)]):
            a1.hist(ratio[mask & (gear == g)], bins=bins, alpha=0.6, histtype="stepfilled",
                    label=f"gear {int(g)}")  # one polygon per gear, not 200 bars: seconds less
        if not np.isfinite(gear[mask]).any():
            a1.hist(r, bins=bins, alpha=0.6, histtype="stepfilled", label="all")
    for row in ident.get("gear_ratios") or []:
        a1.axvline(row["ratio"], color="k", lw=0.8)
    a1.set_xscale("log")
    a1.set_xlabel("input / output shaft speed (ETC1 SPN 161 / 191)")
    a1.set_ylabel("samples")
    a1.set_title("Gear-ratio clusters")
    a1.legend(fontsize=7)
    v, w = col(df, "vehicle_speed_m_per_s"), col(df, "output_shaft_speed_rpm") * RAD_S_PER_RPM
    a2.plot(w[::5], v[::5], ".", ms=1.5, alpha=0.5)
    k = ident.get("wheel_radius_over_axle_ratio_m")
    if k:
        x = np.array([0.0, np.nanmax(w) if np.isfinite(w).any() else 1.0])
        a2.plot(x, k * x, "r-", label=f"r/i = {k * 1000:.2f} mm")
        a2.legend()
    a2.set_xlabel("output shaft speed, rad/s")
    a2.set_ylabel("vehicle speed (CCVS), m/s")
    a2.set_title("Wheel: v = ω_out · r_dyn / i_axle")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_stage(aligned: Path, out: Path, cfg: dict, assumed: dict) -> dict:
    """Read aligned.parquet, identify, write driveline.json and the plot; return the JSON."""
    started = time.monotonic()
    df, meta = read_aligned(aligned)
    out.mkdir(parents=True, exist_ok=True)
    ident, nid, counts = identify(df, meta, cfg, assumed)
    plots = []
    try:
        plot(df, ident, cfg, out / "gear_ratios.png")
        plots.append({"file": f"{out.name}/gear_ratios.png",
                      "title": "Gear-ratio clusters and wheel speed"})
    except (ValueError, RuntimeError) as err:
        counts["plot_error"] = str(err)
    doc = stage_document("driveline", ["aligned.parquet"], cfg, ident, nid, counts, plots,
                         started, ["gear_ratios", "wheel_radius_over_axle_ratio_m",
                                   "idle_speed_rpm", "lockup", "mass_kg"])
    write_json(doc, out / "driveline.json")
    return doc


__all__ = ["read_aligned", "col", "has", "missing", "stage_document", "write_json",
           "robust_stats", "gear_ratios", "wheel_radius_over_axle_ratio", "idle_speed",
           "lockup", "shift_events", "shift_schedule", "mass", "identify", "run_stage",
           ]
