"""align: the decoded J1939 tables on one time base, with the derived channels.

Reads the folder ``busmap decode`` wrote (one parquet table per message, columns
``timestamp_s``, ``source_address`` and the DBC signals in physical units) and returns one
table with a row every ``dt_s`` from the first to the last EEC1 frame of the engine
(docs/identification.md, "aligned.parquet"). Every message is taken from the one source
address that really sends it (:func:`choose_source`); continuous signals are interpolated
linearly, states held; across a gap longer than ``max_gap_s`` (or ``max_gap_periods`` of the
message's own period, whichever is longer) a signal is null.

Derived channels follow SAE J1939-71: SPN 513 (EEC1 actual engine torque) is the indicated
torque in % of SPN 544 (EC1 reference engine torque); SPN 514 (EEC3 nominal friction torque)
is the engine's friction plus the auxiliaries the ECU knows of; SPN 2978 (EEC3 estimated
engine parasitic losses) is those auxiliaries alone.

The LFE fuel rate (SPN 183) lags the engine's fuelling (the ECU filters its injection
estimate); :func:`estimate_fuel_lag` identifies a first-order-plus-dead-time response and
``fuel_rate_g_per_h`` is the raw rate advanced by its mean delay.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import InputError
from identification.impostor import separate
from identification.smoothing import centred_mean

#: Messages whose absence costs something, and what.
NEEDED = {
    "EEC1": "engine speed and indicated torque (SPN 190, 513): no time base, no engine channels",
    "EEC3": "friction and parasitic torque (SPN 514, 2978): no brake, map or friction torque",
    "EC1": "reference torque (SPN 544) from the bus: torques use pipeline.toml's fallback",
    "LFE": "fuel rate (SPN 183): no fuel channels, no fuel-signal delay",
    "ETC1": "input/output shaft speeds (SPN 161, 191): no converter speed ratio, gearbox ratio",
    "CCVS": "vehicle speed (SPN 84): no vehicle speed or acceleration",
}

#: What align cannot derive without these messages (besides their own columns).
LOST = {"EEC3": "engine brake, map and friction torque (SPN 514, 2978)",
        "ETC1": "converter speed ratio and gearbox ratio (SPN 161, 191)",
        "CCVS": "vehicle speed and acceleration (SPN 84)"}

#: (column, message, DBC signal, scale, kind): kind "lin" = interpolated, "hold" = held state.
CHANNELS = [
    ("engine_speed_rpm", "EEC1", "engine_speed_rpm", 1.0, "lin"),
    ("actual_torque_pct", "EEC1", "actual_engine_torque_pct", 1.0, "lin"),
    ("engine_torque_mode", "EEC1", "engine_torque_mode", 1.0, "hold"),
    ("friction_torque_pct", "EEC3", "nominal_friction_torque_pct", 1.0, "lin"),
    ("parasitic_loss_pct", "EEC3", "est_parasitic_loss_pct", 1.0, "lin"),
    ("fuel_rate_l_per_h", "LFE", "fuel_rate_l_per_h", 1.0, "lin"),
    ("input_shaft_speed_rpm", "ETC1", "input_shaft_speed_rpm", 1.0, "lin"),
    ("output_shaft_speed_rpm", "ETC1", "output_shaft_speed_rpm", 1.0, "lin"),
    ("lockup_engaged", "ETC1", "converter_lockup_engaged", 1.0, "hold"),
    ("shift_in_process", "ETC1", "shift_in_process", 1.0, "hold"),
    ("driveline_engaged", "ETC1", "driveline_engaged", 1.0, "hold"),
    ("current_gear", "ETC2", "current_gear", 1.0, "hold"),
    ("selected_gear", "ETC2", "selected_gear", 1.0, "hold"),
    ("vehicle_speed_m_per_s", "CCVS", "wheel_based_speed_km_per_h", 1 / 3.6, "lin"),
    ("brake_switch", "CCVS", "brake_switch", 1.0, "hold"),
    ("accelerator_pedal_pct", "EEC2", "accelerator_pedal_pct", 1.0, "lin"),
    ("brake_pedal_pct", "EBC1", "brake_pedal_position_pct", 1.0, "lin"),
    ("coolant_temp_degc", "ET1", "coolant_temp_degc", 1.0, "lin"),
    ("ambient_air_temp_degc", "AMB", "ambient_air_temp_degc", 1.0, "lin"),
    ("barometric_pressure_kpa", "AMB", "barometric_pressure_kpa", 1.0, "lin"),
    ("fan_speed_rpm", "FD", "fan_speed_rpm", 1.0, "lin"),
    ("fan_drive_state", "FD", "fan_drive_state", 1.0, "hold"),
    ("air_supply_pressure_kpa", "AIR1", "pneumatic_supply_kpa", 1.0, "lin"),
    ("latitude_deg", "VP", "latitude_deg", 1.0, "lin"),
    ("longitude_deg", "VP", "longitude_deg", 1.0, "lin"),
    ("altitude_m", "VDS", "altitude_m", 1.0, "lin"),
    ("pitch_deg", "VDS", "pitch_deg", 1.0, "lin"),
    ("navigation_speed_m_per_s", "VDS", "navigation_speed_km_per_h", 1 / 3.6, "lin"),
]

#: Signals whose lone spikes are rejected (continuous signals of fast messages).
DESPIKED = ("EEC1", "ETC1", "LFE", "CCVS")

#: Column order of aligned.parquet (docs/identification.md).
COLUMNS = [
    "time_s", "engine_speed_rpm", "actual_torque_pct", "friction_torque_pct",
    "parasitic_loss_pct", "reference_torque_nm", "engine_indicated_torque_nm",
    "engine_brake_torque_nm", "engine_parasitic_torque_nm", "engine_map_torque_nm",
    "engine_net_torque_nm", "engine_known_auxiliary_torque_nm", "engine_friction_torque_nm",
    "engine_friction_raw_torque_nm", "engine_power_kw", "fuel_rate_raw_g_per_h",
    "fuel_rate_g_per_h", "input_shaft_speed_rpm", "output_shaft_speed_rpm",
    "converter_speed_ratio", "gearbox_ratio", "current_gear", "selected_gear",
    "lockup_engaged", "shift_in_process", "driveline_engaged", "vehicle_speed_m_per_s",
    "acceleration_m_per_s2", "accelerator_pedal_pct", "brake_pedal_pct", "brake_switch",
    "engine_torque_mode", "coolant_temp_degc", "ambient_air_temp_degc",
    "barometric_pressure_kpa", "fan_speed_rpm", "fan_drive_state", "air_supply_pressure_kpa",
    "vehicle_mass_kg",
    "latitude_deg", "longitude_deg", "altitude_m", "pitch_deg", "pitch_raw_deg",
    "navigation_speed_m_per_s",
]


# ---- reading the decoded folder -------------------------------------------------------------
def read_decoded(folder: str | Path, messages) -> dict[str, pl.DataFrame]:
    """The decoded tables of ``messages`` that exist in ``folder`` (absent ones left out)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("not a folder of decoded tables (busmap decode REC -o DIR)", path=folder)
    tables = {}
    for name in messages:
        path = folder / f"{name}.parquet"
        if path.is_file():
            try:
                tables[name] = pl.read_parquet(path)
            except Exception as err:  # a truncated or foreign file: say which
                raise InputError(f"not a readable parquet table: {err}", path=path) from None
            if "timestamp_s" not in tables[name].columns:
                raise InputError("no timestamp_s column: not a busmap decode table", path=path)
    return tables


def read_claims(folder: str | Path) -> pl.DataFrame | None:
    """address_claims.parquet of the decoded folder (J1939-81 claims), if any."""
    path = Path(folder) / "address_claims.parquet"
    return pl.read_parquet(path) if path.is_file() else None


def read_contests(folder: str | Path) -> dict[int, list[dict]]:
    """The address-claim hijacks decode counted (summary.json ``anomalies``), by address."""
    import json

    path = Path(folder) / "summary.json"
    if not path.is_file():
        return {}
    try:
        summary = json.loads(path.read_text())
    except ValueError as err:
        raise InputError(f"not a readable decode summary: {err}", path=path) from None
    hijacks = (((summary.get("anomalies") or {}).get("classes") or {}).get("hijack") or {})
    out: dict[int, list[dict]] = {}
    for item in hijacks.get("intervals", []):
        out.setdefault(int(item["source_address"], 16), []).append(item)
    return out


def keep_genuine(table: pl.DataFrame, name: str, contest: dict, cfg: dict
                 ) -> tuple[pl.DataFrame, dict | None]:
    """The frames of message ``name`` from a claimed-over address that are the genuine
    sender's (:func:`identification.impostor.separate`), and what align says about it:
    when the other NAME claimed, which stream was kept and why, what was left out. A
    message that gained no frames after the claim (``extra_rate_margin``) is left as it is."""
    signals = [c[2] for c in CHANNELS if c[1] == name and c[4] == "lin" and c[2] in table.columns]
    table = table.sort("timestamp_s", maintain_order=True)
    t = table["timestamp_s"].to_numpy()
    t_claim = float(contest["start_s"])
    before, after = t[t < t_claim], t[t >= t_claim]
    if not signals or len(before) < 2 or len(after) < 2:
        return table, None
    rate_before = (len(before) - 1) / max(before[-1] - before[0], 1e-9)
    rate_after = (len(after) - 1) / max(after[-1] - after[0], 1e-9)
    if rate_after <= (1.0 + cfg["extra_rate_margin"]) * rate_before:
        return table, None
    values = np.column_stack([table[s].cast(pl.Float64).fill_null(np.nan).to_numpy()
                              for s in signals])
    sep = separate(t, values, t_claim, cfg)
    sa = contest["source_address"]
    why = (f"NAME {contest['claimant_name']} claimed {sa} at {t_claim:.2f} s, held by NAME "
           f"{contest['holder_name']} since {contest['holder_claimed_at_s']:.2f} s; {name} from "
           f"{sa} then came at {rate_after:.1f}/s instead of {rate_before:.1f}/s. ")
    if sep.period_s is None:
        why += sep.why
    else:
        why += (f"Kept the first claimant's frames: its period {1e3 * sep.period_s:.1f} ms "
                f"(±{1e3 * sep.tolerance_s:.1f} ms) of before the claim and, where two frames "
                f"shared a slot, the one continuing its values; rejected {sep.rejected} frames"
                + (f" (median spacing {1e3 * sep.impostor_period_s:.1f} ms, the last at "
                   f"{sep.impostor_last_s:.2f} s)" if sep.impostor_period_s else ""))
    entry = {"message": name, "source_address": sa, "claimed_at_s": t_claim,
             "genuine_name": contest["holder_name"], "impostor_name": contest["claimant_name"],
             "kept_frames": int(sep.keep.sum()), "rejected_frames": sep.rejected,
             "genuine_period_s": sep.period_s, "tolerance_s": sep.tolerance_s,
             "impostor_period_s": sep.impostor_period_s, "impostor_last_s": sep.impostor_last_s,
             "ambiguous_slots": sep.ambiguous_slots,
             "left_out_s": [list(x) for x in sep.left_out], "why": why}
    return table.filter(pl.Series(sep.keep)), entry


# ---- source selection --------------------------------------------------------------------
def silent_gaps(tables: dict[str, pl.DataFrame], min_gap_s: float) -> np.ndarray:
    """(start, end) times, s, of every stretch longer than ``min_gap_s`` in which no frame
    of any of ``tables`` was heard: the logger or the bus was off (between drives, between
    the days of a multi-day folder). Shape (gaps, 2)."""
    stamps = [tb["timestamp_s"].to_numpy() for tb in tables.values() if tb.height]
    if not stamps:
        return np.empty((0, 2))
    t = np.unique(np.concatenate(stamps))
    i = np.flatnonzero(np.diff(t) > min_gap_s)
    return np.stack([t[i], t[i + 1]], axis=1)


def active_span_s(t0: float, t1: float, gaps: np.ndarray | None) -> float:
    """The time in [t0, t1] the bus was heard, s: the span less the silent ``gaps`` in it."""
    span = t1 - t0
    if gaps is None or not len(gaps):
        return span
    overlap = np.clip(np.minimum(gaps[:, 1], t1) - np.maximum(gaps[:, 0], t0), 0.0, None)
    return span - float(overlap.sum())


def choose_source(table: pl.DataFrame, signals: list[str], claims: pl.DataFrame | None,
                  min_rate_hz: float, gaps: np.ndarray | None = None) -> dict | None:
    """The source address that really sends this message, and the candidates rejected.

    A candidate whose signals are all null (a node that sends every SPN as 0xFF "not
    available", J1939-71 §5.1.4), that lost its address claim (J1939-81 "cannot claim") or
    sends slower than ``min_rate_hz`` is rejected; of the rest the one with the most valid
    frames wins. The rate is over the time the bus was heard (:func:`active_span_s` with
    the recording's silent ``gaps``), so that the nights of a multi-day folder do not make
    a 1 Hz sender look like one frame an hour. Returns ``{source_address, frames, rate_hz,
    reason, rejected}`` or None when no candidate is left."""
    present = [s for s in signals if s in table.columns]
    if table.height == 0 or not present:
        return None
    valid = pl.any_horizontal([pl.col(s).is_not_null() for s in present])
    per_sa = (table.group_by("source_address")
              .agg(pl.len().alias("frames"), valid.sum().alias("valid"),
                   pl.col("timestamp_s").min().alias("t0"), pl.col("timestamp_s").max().alias("t1"))
              .sort("source_address"))
    lost = set()
    if claims is not None and "cannot_claim" in claims.columns:
        lost = set(claims.filter(pl.col("cannot_claim"))["source_address"].to_list())
    candidates, rejected = [], []
    for row in per_sa.iter_rows(named=True):
        span = active_span_s(row["t0"], row["t1"], gaps)
        rate = (row["frames"] - 1) / span if span > 0 else None
        entry = {"source_address": f"0x{row['source_address']:02X}", "frames": row["frames"],
                 "valid_frames": row["valid"], "rate_hz": None if rate is None else round(rate, 3)}
        if row["valid"] == 0:
            rejected.append({**entry, "why": "every signal not available (all 0xFF)"})
        elif row["source_address"] in lost:
            rejected.append({**entry, "why": "its address claim failed (cannot claim)"})
        elif rate is not None and rate < min_rate_hz:
            rejected.append({**entry, "why": f"sends at {rate:.3g} Hz < min_rate_hz {min_rate_hz}"})
        else:
            candidates.append((row["valid"], row["source_address"], entry))
    if not candidates:
        return {"source_address": None, "rejected": rejected,
                "reason": "no plausible sender"}
    candidates.sort(key=lambda c: (-c[0], c[1]))
    best = candidates[0]
    for _, _, entry in candidates[1:]:
        rejected.append({**entry, "why": "fewer valid frames than the chosen sender"})
    reason = f"most valid frames ({best[0]})"
    if claims is not None and best[1] in set(claims["source_address"].to_list()):
        reason += ", address claimed"
    return {**best[2], "source_address_int": best[1], "reason": reason, "rejected": rejected}


# ---- resampling --------------------------------------------------------------------------
def despike(t: np.ndarray, x: np.ndarray, fraction: float, noise_factor: float = 0.0
            ) -> tuple[np.ndarray, int]:
    """Lone spikes set to NaN: a sample further than d from both neighbours, on the same
    side, while the neighbours agree within d/2; d is ``fraction`` × the signal's p1–p99
    range, and at least ``noise_factor`` × the robust spread of its successive differences
    (1.4826 × MAD), so that a noisy signal's own jitter is never taken for spikes.
    A physical signal sampled at tens of Hz does not leave and come back in one frame; a
    corrupted frame (bit error passed by CRC, ECU glitch) does. Returns (x, spikes)."""
    ok = np.isfinite(x)
    if ok.sum() < 3 or fraction <= 0:
        return x, 0
    xv = x[ok]
    lo, hi = np.percentile(xv, [1, 99])
    step = np.diff(xv)
    noise = 1.4826 * np.median(np.abs(step - np.median(step)))
    d = max(fraction * (hi - lo), noise_factor * noise)
    if d <= 0:
        return x, 0
    a, b, c = xv[:-2], xv[1:-1], xv[2:]
    up = (b - a > d) & (b - c > d)
    down = (a - b > d) & (c - b > d)
    spike = (up | down) & (np.abs(a - c) < d / 2)
    idx = np.flatnonzero(ok)[1:-1][spike]
    out = x.copy()
    out[idx] = np.nan
    return out, int(spike.sum())


def resample_linear(t: np.ndarray, x: np.ndarray, grid: np.ndarray, max_gap_s: float) -> np.ndarray:
    """x(t) interpolated linearly at ``grid``; NaN outside the samples and where the
    neighbouring valid samples are more than ``max_gap_s`` apart."""
    ok = np.isfinite(x)
    t, x = t[ok], x[ok]
    out = np.full(len(grid), np.nan)
    if len(t) == 0:
        return out
    i = np.searchsorted(t, grid, side="right")
    inside = (i > 0) & ((i < len(t)) | (grid == t[-1]))
    j = np.clip(i, 1, len(t) - 1)
    gap = t[j] - t[j - 1]
    exact = (i > 0) & (grid == t[np.clip(i - 1, 0, len(t) - 1)])
    keep = inside & ((gap <= max_gap_s) | exact)
    out[keep] = np.interp(grid[keep], t, x)
    return out


def resample_hold(t: np.ndarray, x: np.ndarray, grid: np.ndarray, max_gap_s: float) -> np.ndarray:
    """The last valid value at or before each ``grid`` time, NaN when older than ``max_gap_s``
    (a state is held until the next frame says otherwise)."""
    ok = np.isfinite(x)
    t, x = t[ok], x[ok]
    out = np.full(len(grid), np.nan)
    if len(t) == 0:
        return out
    i = np.searchsorted(t, grid, side="right") - 1
    keep = (i >= 0) & (grid - t[np.clip(i, 0, None)] <= max_gap_s)
    out[keep] = x[i[keep]]
    return out


def with_high_resolution_torque(eec1: pl.DataFrame) -> pl.DataFrame:
    """EEC1 with ``actual_engine_torque_pct`` = SPN 513 + SPN 4154 (the fractional percent,
    0.125 % steps, J1939-71) where the engine sends SPN 4154; SPN 513 alone where it does
    not (not available): the whole percent steps of SPN 513 alone are 13 N m on a 1300 N m
    engine, too coarse for the fuel map at idle."""
    if "actual_torque_high_res_pct" not in eec1.columns:
        return eec1
    return eec1.with_columns(pl.col("actual_engine_torque_pct")
                             + pl.col("actual_torque_high_res_pct").fill_null(0.0))


def allowed_gap_s(t: np.ndarray, max_gap_s: float, max_gap_periods: float) -> float:
    """The longest gap between frames across which a message's signals are still
    interpolated or held, s: ``max_gap_periods`` of the message's own period (median frame
    spacing, so that a 1 s message with jitter is not null half the time), at least
    ``max_gap_s``."""
    spacing = np.diff(np.unique(t))
    period = float(np.median(spacing)) if len(spacing) else 0.0
    return max(max_gap_s, max_gap_periods * period)


def _series(table: pl.DataFrame, signal: str) -> tuple[np.ndarray, np.ndarray]:
    t = table["timestamp_s"].to_numpy()
    x = table[signal].cast(pl.Float64).fill_null(np.nan).to_numpy()
    order = np.argsort(t, kind="stable")
    return t[order], x[order]


def vehicle_mass(table: pl.DataFrame, grid: np.ndarray, max_gap_s: float,
                 max_gap_periods: float) -> np.ndarray:
    """VW (PGN 65258): the sum over axles (SPN 928 location) of each one's latest weight
    (SPN 582), kg; NaN until every axle has been heard, or when one is older than its
    :func:`allowed_gap_s`."""
    if "axle_location" not in table.columns or "axle_weight_kg" not in table.columns:
        return np.full(len(grid), np.nan)
    total = np.zeros(len(grid))
    axles = table.filter(pl.col("axle_location").is_not_null())["axle_location"].unique().to_list()
    if not axles:
        return np.full(len(grid), np.nan)
    for axle in axles:
        t, x = _series(table.filter(pl.col("axle_location") == axle), "axle_weight_kg")
        total += resample_hold(t, x, grid, allowed_gap_s(t, max_gap_s, max_gap_periods))
    return total


# ---- fuel-signal delay -------------------------------------------------------------------
@dataclass
class FuelLag:
    """First-order-plus-dead-time response of the LFE fuel rate to the engine's fuelling.

    The fuelling is not measured; a static quadratic of indicated power P = T_ind·ω and
    speed ω stands for it (Willans line with curvature: fuel ≈ a + b·P + c·P² + d·ω + e·ω²,
    Heywood, *Internal Combustion Engine Fundamentals*, 2nd ed., §15.6). The response
    H(f) = exp(−i2πfθ) / (1 + i2πfτ) (dead time θ, time constant τ) is fitted by output
    error (Ljung, *System Identification*, 2nd ed., §7): for each τ on a grid the lagged
    proxy is cross-correlated with the fuel rate (FFT), the best θ is the correlation peak
    (refined by a parabola through its neighbours), and the (θ, τ) with the highest
    normalised correlation wins; then the quadratic is refitted on the lagged, delayed
    features and the search repeated once. ``delay_s_`` = θ + τ is the mean delay of the
    response (its impulse response's centroid)."""

    step_s: float
    max_s: float
    tau_step_s: float
    dead_time_s_: float = field(default=math.nan, init=False)
    time_constant_s_: float = field(default=math.nan, init=False)
    delay_s_: float = field(default=math.nan, init=False)
    correlation_: float = field(default=math.nan, init=False)
    samples_: int = field(default=0, init=False)

    def fit(self, t_engine, speed_rpm, indicated_nm, t_fuel, fuel) -> "FuelLag":
        return self.fit_inputs(self.inputs(t_engine, speed_rpm, indicated_nm, t_fuel, fuel))

    def inputs(self, t_engine, speed_rpm, indicated_nm, t_fuel, fuel,
               own: tuple[float, float] | None = None) -> pl.DataFrame:
        """What the fit reads: on the absolute grid ``k``·step_s (so that recordings cut
        anywhere land on the same grid points), ``w`` engine speed (rad/s / 100), ``p``
        indicated power (kW / 1000) and ``y`` the LFE rate; rows where all three are NaN
        left out, and with ``own`` = (t0, t1) only the grid points in [t0, t1). The inputs
        of consecutive pieces of a recording, concatenated, are the whole's (each piece
        read with enough of its neighbours: the resampling reaches 1 s), so that the fit of
        many files is :meth:`fit_inputs` of their concatenation (busmap fleet)."""
        t0, t1 = t_engine[0], min(t_engine[-1], t_fuel[-1])
        k = np.arange(math.ceil(t0 / self.step_s), math.ceil(t1 / self.step_s), dtype=np.int64)
        grid = k * self.step_s
        w = resample_linear(t_engine, speed_rpm, grid, 1.0) * 2 * math.pi / 60 / 100.0
        p = resample_linear(t_engine, indicated_nm, grid, 1.0) * w / 10.0
        y = resample_linear(t_fuel, fuel, grid, 1.0)
        keep = np.isfinite(w) | np.isfinite(p) | np.isfinite(y)
        if own is not None:
            keep &= (grid >= own[0]) & (grid < own[1])
        return pl.DataFrame({"k": k[keep], "w": w[keep], "p": p[keep], "y": y[keep]})

    def fit_inputs(self, inputs: pl.DataFrame) -> "FuelLag":
        """Fit to :meth:`inputs` (of one recording, or concatenated over many). A silence
        longer than the response's reach is shortened to that reach, so that the fit does
        not depend on how long the bus was off (nor a multi-day folder make a multi-day
        FFT)."""
        inputs = inputs.sort("k")
        margin = int(math.ceil(2 * self.max_s / self.step_s)) + 1
        if inputs.height < 200:
            return self
        pos = np.concatenate([[0], np.cumsum(np.minimum(np.diff(inputs["k"].to_numpy()),
                                                        margin + 1))])
        n = int(pos[-1]) + 1
        w, p, y = (np.full(n, np.nan) for _ in range(3))
        w[pos], p[pos], y[pos] = (inputs[c].to_numpy() for c in ("w", "p", "y"))
        grid = np.arange(n)
        feats = np.stack([p, p * p, w, w * w])
        ok = np.isfinite(feats).all(axis=0) & np.isfinite(y)
        # edges: the response reaches max_s back, and the shift wraps round the FFT
        ok[:margin] = False
        ok[-margin:] = False
        if ok.sum() < 200:
            return self
        feats = np.where(np.isfinite(feats), feats, np.nanmean(feats, axis=1, keepdims=True))
        X = np.vstack([np.ones(len(grid)), feats])
        beta = np.linalg.lstsq(X[:, ok].T, y[ok], rcond=None)[0]
        theta = tau = 0.0
        for _ in range(2):
            theta, tau, _ = self._search(X.T @ beta, y, ok)
            lagged = np.stack([self._respond(f, theta, tau) for f in feats])
            Xl = np.vstack([np.ones(len(grid)), lagged])
            beta = np.linalg.lstsq(Xl[:, ok].T, y[ok], rcond=None)[0]
        self.dead_time_s_, self.time_constant_s_ = float(theta), float(tau)
        self.delay_s_ = float(theta + tau)
        pred = Xl.T @ beta
        self.correlation_ = float(np.corrcoef(pred[ok], y[ok])[0, 1])
        self.samples_ = int(ok.sum())
        return self

    def summary(self) -> dict:
        """aligned.json ``fuel_lag`` (delay_s None before a successful fit)."""
        if not math.isfinite(self.delay_s_):
            return {"delay_s": None, "dead_time_s": None, "time_constant_s": None,
                    "method": None, "correlation": None}
        return {"delay_s": round(self.delay_s_, 4), "dead_time_s": round(self.dead_time_s_, 4),
                "time_constant_s": round(self.time_constant_s_, 4),
                "method": "FOPDT least squares on a quadratic of indicated power and speed",
                "correlation": round(self.correlation_, 5), "samples": self.samples_}

    def _spectrum(self, n: int):
        size = 1 << int(math.ceil(math.log2(2 * n)))
        return size, np.fft.rfftfreq(size, self.step_s)

    def _respond(self, u: np.ndarray, theta: float, tau: float) -> np.ndarray:
        """u through exp(−sθ)/(1 + sτ), mean removed before and restored after."""
        size, f = self._spectrum(len(u))
        m = u.mean()
        U = np.fft.rfft(u - m, size)
        s = 2j * np.pi * f
        return np.fft.irfft(U * np.exp(-s * theta) / (1 + s * tau), size)[:len(u)] + m

    def _search(self, u: np.ndarray, y: np.ndarray, ok: np.ndarray) -> tuple[float, float, float]:
        size, f = self._spectrum(len(u))
        s = 2j * np.pi * f
        yc = np.where(ok, y - y[ok].mean(), 0.0)
        Y = np.fft.rfft(yc, size)
        U = np.fft.rfft(u - u.mean(), size)
        lags = int(round(self.max_s / self.step_s))
        syy = float((yc ** 2).sum())
        best = (-math.inf, 0.0, 0.0)
        for tau in np.arange(0.0, self.max_s + 1e-9, self.tau_step_s):
            Ul = U / (1 + s * tau)
            # energy of the lagged proxy by Parseval (one FFT less per τ; the few masked
            # samples change it alike for every τ)
            e = np.abs(Ul) ** 2
            var = float((2 * e.sum() - e[0] - e[-1]) / size) * ok.mean()
            # c[k] = sum_t y(t) u(t - k): the proxy k steps earlier
            c = np.fft.irfft(Y * np.conj(Ul), size)[:lags + 1]
            k = int(np.argmax(c))
            r = c[k] / math.sqrt(var * syy) if var > 0 and syy > 0 else -math.inf
            if r > best[0]:
                frac = 0.0
                if 0 < k < lags:
                    den = c[k - 1] - 2 * c[k] + c[k + 1]
                    frac = 0.5 * (c[k - 1] - c[k + 1]) / den if den < 0 else 0.0
                best = (r, (k + frac) * self.step_s, float(tau))
        return best[1], best[2], best[0]


# ---- the stage ---------------------------------------------------------------------------
@dataclass
class Aligned:
    table: pl.DataFrame
    report: dict
    fuel_lag_inputs: pl.DataFrame | None = None


def align(folder: str | Path, cfg: dict, assumed: dict, *, fuel_lag: dict | None = None,
          own: tuple[float, float] | None = None) -> Aligned:
    """The aligned table and the ``identified``/``counts``/``not_identified`` parts of
    aligned.json, from a decoded folder. ``cfg`` is [identification.align], ``assumed``
    [identification.assumed] of pipeline.toml.

    The grid is on absolute multiples of ``dt_s`` (a recording cut in two aligns onto the
    whole's grid points). ``fuel_lag``: a fuel-signal delay fitted elsewhere (busmap fleet:
    once over all of a vehicle's files) used instead of fitting one; ``own`` = (t0, t1):
    the fuel-lag inputs (``Aligned.fuel_lag_inputs``) kept only in [t0, t1)."""
    started = time.perf_counter()
    messages = sorted({c[1] for c in CHANNELS} | {"EC1", "VW"})
    tables = read_decoded(folder, messages)
    claims = read_claims(folder)
    contests = read_contests(folder)
    contested: list[dict] = []
    gaps = silent_gaps(tables, cfg["active_gap_s"])
    sources, series, missing, not_identified = {}, {}, {}, []
    spikes, why_missing = {}, {}
    for name in messages:
        signals = [c[2] for c in CHANNELS if c[1] == name]
        if name == "EC1":
            signals = ["reference_engine_torque_nm"]
        if name == "VW":
            signals = ["axle_weight_kg"]
        table = tables.get(name)
        choice = None if table is None else choose_source(table, signals, claims, cfg["min_rate_hz"],
                                                            gaps)
        if choice is None or choice["source_address"] is None:
            why = "no frames" if choice is None else "no plausible sender: " + "; ".join(
                f"{r['source_address']} {r['why']}" for r in choice["rejected"])
            missing[name] = NEEDED.get(name, "its columns are null") + f" ({why})"
            why_missing[name] = f"{name}: {why}"
            if choice is not None:
                sources[name] = {k: v for k, v in choice.items() if k != "source_address_int"}
            continue
        sa = choice.pop("source_address_int")
        sources[name] = choice
        series[name] = table.filter(pl.col("source_address") == sa)
        for contest in contests.get(sa, []):  # another NAME claimed the address (J1939-81)
            series[name], entry = keep_genuine(series[name], name, contest, cfg["contest"])
            if entry is not None:
                contested.append(entry)
    if "EEC1" in series:
        series["EEC1"] = with_high_resolution_torque(series["EEC1"])

    if "EEC1" in series:
        t_eec1 = np.sort(series["EEC1"]["timestamp_s"].to_numpy())
        t_start, t_end = float(t_eec1[0]), float(t_eec1[-1])
    elif series:
        longest = max(series, key=lambda m: series[m].height)
        ts = series[longest]["timestamp_s"]
        t_start, t_end = float(ts.min()), float(ts.max())
        not_identified.append({"what": "engine channels and the time base of EEC1",
                               "why": f"no EEC1 frames (PGN 61444); time base from {longest}"})
    else:
        raise InputError("no known J1939 message with a plausible sender in this folder",
                         path=folder)
    dt = cfg["dt_s"]
    grid = dt * np.arange(math.ceil(t_start / dt), math.floor(t_end / dt) + 1, dtype=np.int64)
    cols: dict[str, np.ndarray] = {"time_s": grid}
    raw: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for col, msg, sig, scale, kind in CHANNELS:
        table = series.get(msg)
        if table is None or sig not in table.columns:
            cols[col] = np.full(len(grid), np.nan)
            continue
        t, x = _series(table, sig)
        if kind == "lin" and msg in DESPIKED:
            x, k = despike(t, x, cfg["spike_fraction_of_range"], cfg["spike_noise_factor"])
            if k:
                spikes[f"{msg}.{sig}"] = k
        raw[col] = (t, x * scale)
        resample = resample_linear if kind == "lin" else resample_hold
        gap_s = allowed_gap_s(t, cfg["max_gap_s"], cfg["max_gap_periods"])
        cols[col] = resample(t, x * scale, grid, gap_s)
    cols["vehicle_mass_kg"] = (vehicle_mass(series["VW"], grid, cfg["max_gap_s"],
                                            cfg["max_gap_periods"])
                               if "VW" in series else np.full(len(grid), np.nan))

    ref, ec1 = reference_torque(series.get("EC1"), cfg)
    if ref["value"] is None:
        not_identified.append({"what": "engine torques in N m",
                               "why": "no EC1 (PGN 65251) reference torque and no "
                                      "fallback_reference_torque_nm in pipeline.toml"})
    friction_cfg = cfg["friction"]
    friction = FrictionCurve(friction_cfg["degree"], friction_cfg["min_samples"])
    if ref["value"]:
        reported = reported_friction_nm(cols, ref["value"])
        friction.fit(friction_bins(cols["engine_speed_rpm"], reported, friction_cfg["bin_rpm"]))
    derived = derive(cols, ref["value"], cfg, assumed, friction)
    cols.update(derived)
    pitch_share = correct_pitch(cols, cfg["pitch_acceleration"])

    lag = FuelLag(cfg["fuel_lag_step_s"], cfg["fuel_lag_max_s"], cfg["fuel_lag_tau_step_s"])
    lag_inputs = None
    if "fuel_rate_l_per_h" in raw and "actual_torque_pct" in raw and ref["value"]:
        t_e, n_e = raw["engine_speed_rpm"]
        t_q, q = raw["actual_torque_pct"]
        tq = resample_linear(t_q, q * ref["value"] / 100.0, t_e, cfg["max_gap_s"])
        lag_inputs = lag.inputs(t_e, n_e, tq, *raw["fuel_rate_l_per_h"], own=own)
        if fuel_lag is None:
            lag.fit_inputs(lag_inputs)
    if fuel_lag is None or lag_inputs is None:
        fuel_lag = lag.summary()
    if fuel_lag["delay_s"] is None:
        if "LFE" in series:
            not_identified.append({"what": "fuel-signal delay",
                                   "why": "no EEC1 torque or reference torque to fit it against"
                                   if "EEC1" in series else "no EEC1 frames (PGN 61444)"})
        else:
            not_identified.append({"what": "fuel rate and fuel-signal delay",
                                   "why": "no LFE frames (PGN 65266)"})
    density = assumed["fuel_density_kg_per_m3"]  # kg/m³ = g/L
    if "fuel_rate_l_per_h" in raw:
        t_f, f = raw["fuel_rate_l_per_h"]
        delay = fuel_lag["delay_s"] or 0.0
        cols["fuel_rate_raw_g_per_h"] = cols["fuel_rate_l_per_h"] * density
        cols["fuel_rate_g_per_h"] = resample_linear(t_f, f * density, grid + delay, cfg["max_gap_s"])
    else:
        cols["fuel_rate_raw_g_per_h"] = np.full(len(grid), np.nan)
        cols["fuel_rate_g_per_h"] = np.full(len(grid), np.nan)

    for entry in contested:  # where the genuine frames could not be told apart
        for lo, hi in entry["left_out_s"]:
            rows = (grid >= lo) & (grid <= hi)
            for col in cols:
                if col != "time_s":
                    cols[col] = np.where(rows, np.nan, cols[col])
            not_identified.append({"what": f"every channel from {lo:.1f} to {hi:.1f} s",
                                   "why": f"{entry['message']} from {entry['source_address']}: "
                                          "two senders' frames could not be told apart "
                                          "(same slots, plausible values alike)"})
    table = _to_frame(cols)
    for name, what in LOST.items():
        if name in missing:
            not_identified.append({"what": what, "why": why_missing[name]})
    counts = {"rows": table.height, "spikes_rejected": spikes,
              "null_rows": {c: int(table[c].null_count()) for c in COLUMNS if c != "time_s"
                            and table[c].null_count()},
              "frames_used": {m: series[m].height for m in series}}
    identified = {"reference_torque_nm": ref, "ec1": ec1,
                  "engine_inertia_kg_m2": (ec1 or {}).get("engine_moment_of_inertia_kgm2"),
                  "fuel_lag": fuel_lag, "friction": friction.summary(),
                  "pitch_acceleration_share": pitch_share, "sources": sources,
                  "contested_addresses": contested,
                  "missing_messages": missing,
                  "time_span_s": [t_start, t_end], "dt_s": dt}
    status = "ok"
    if "EEC1" not in series:
        status = "not_identified"
    elif not_identified:
        status = "partial"
    report = {"status": status, "identified": identified, "not_identified": not_identified,
              "counts": counts, "elapsed_s": round(time.perf_counter() - started, 3)}
    return Aligned(table, report, lag_inputs)


def known_auxiliary_column(columns) -> str:
    """The aligned column of the known auxiliaries the map axis does not hold:
    ``engine_known_auxiliary_torque_nm``, or in an aligned.parquet from before it
    ``engine_parasitic_torque_nm`` (SPN 2978 × SPN 544)."""
    return ("engine_known_auxiliary_torque_nm" if "engine_known_auxiliary_torque_nm" in columns
            else "engine_parasitic_torque_nm")


def known_window_rows(cfg: dict) -> int:
    """[identification.align] ``known_auxiliary_window_s`` in rows of the aligned grid (odd)."""
    return 2 * int(round(cfg["friction"]["known_auxiliary_window_s"] / cfg["dt_s"] / 2)) + 1


def with_friction_curve(table: pl.DataFrame, align_cfg: dict) -> tuple[pl.DataFrame, dict]:
    """An aligned table's ``engine_map_torque_nm``, ``engine_net_torque_nm``,
    ``engine_known_auxiliary_torque_nm`` and ``engine_friction_torque_nm`` made
    again from the :class:`FrictionCurve` fitted to its own rows, as :func:`align` makes
    them: for a table concatenated from recordings aligned one by one (busmap fleet), the
    curve of the whole instead of each piece's. Returns (table, the curve's summary)."""
    col = lambda c: table[c].cast(pl.Float64).fill_null(np.nan).to_numpy()
    speed, raw = col("engine_speed_rpm"), col("engine_friction_raw_torque_nm")
    friction_cfg = align_cfg["friction"]
    curve = FrictionCurve(friction_cfg["degree"], friction_cfg["min_samples"])
    if np.isfinite(col("reference_torque_nm")).any():
        curve.fit(friction_bins(speed, raw, friction_cfg["bin_rpm"]))
    torques = engine_torques(col("engine_indicated_torque_nm"), speed, raw,
                             col("friction_torque_pct"), col("parasitic_loss_pct"),
                             col("reference_torque_nm"), curve, known_window_rows(align_cfg))
    return table.with_columns(
        [pl.Series(name, values, dtype=pl.Float64).fill_nan(None)
         for name, values in torques.items()]), curve.summary()


def reference_torque(ec1: pl.DataFrame | None, cfg: dict) -> tuple[dict, dict | None]:
    """SPN 544 from the reassembled EC1 broadcasts (their most common value), else
    ``fallback_reference_torque_nm`` of pipeline.toml; and EC1's engine configuration with
    the torque-curve points (J1939-71 PGN 65251: idle, high idle, three curve points,
    governor kick-in) in N m."""
    if ec1 is None or ec1["reference_engine_torque_nm"].drop_nulls().len() == 0:
        fallback = cfg["fallback_reference_torque_nm"]
        value = float(fallback) if fallback and fallback > 0 else None
        return {"value": value, "source": "pipeline.toml" if value else None}, None
    mode = lambda col: ec1[col].drop_nulls().mode().sort()[0] if ec1[col].drop_nulls().len() else None
    ref = float(mode("reference_engine_torque_nm"))
    values = {c: (None if (v := mode(c)) is None else float(v))
              for c in ec1.columns if c not in ("timestamp_s", "bus", "source_address")}
    points = []
    for k, label in ((None, "idle"), (2, "high idle"), (3, "point 3"), (4, "point 4"), (5, "point 5")):
        prefix = "idle" if k is None else f"point{k}"
        speed, pct = values.get(f"{prefix}_speed_rpm"), values.get(f"{prefix}_torque_pct")
        points.append({"point": label, "speed_rpm": speed, "torque_pct": pct,
                       "torque_nm": None if pct is None else pct / 100.0 * ref})
    ec1_info = {**values, "torque_curve": points, "broadcasts": ec1.height}
    return {"value": ref, "source": "EC1 SPN 544"}, ec1_info


def friction_bins(speed_rpm: np.ndarray, friction_nm: np.ndarray, bin_rpm: float) -> pl.DataFrame:
    """Per engine-speed bin the count and sums of the reported bare-engine friction
    (SPN 514 − SPN 2978) × SPN 544: sufficient statistics of :class:`FrictionCurve`, which
    merge across recordings by summing (``friction_bin``, ``n``, ``sum_speed_rpm``,
    ``sum_friction_nm``)."""
    ok = np.isfinite(speed_rpm) & np.isfinite(friction_nm) & (speed_rpm > 0)
    table = pl.DataFrame({"friction_bin": np.floor(speed_rpm[ok] / bin_rpm).astype(np.int32),
                          "speed": speed_rpm[ok], "friction": friction_nm[ok]})
    return (table.group_by("friction_bin")
            .agg(pl.len().cast(pl.Int64).alias("n"), pl.col("speed").sum().alias("sum_speed_rpm"),
                 pl.col("friction").sum().alias("sum_friction_nm"))
            .sort("friction_bin"))


@dataclass
class FrictionCurve:
    """The bare engine's friction torque over speed, T_f(n) = a s² + b s + c, s = n/1000 rpm
    (the Chen–Flynn friction mean effective pressure, Heywood, *Internal Combustion Engine
    Fundamentals*, 2nd ed., §13.5), fitted to (SPN 514 − SPN 2978) × SPN 544.

    Why a fit and not the samples: both SPNs come in steps of 1 % of the reference torque
    (13 N m on a 1300 N m engine) and the parasitic load SPN 2978 barely moves, so their
    rounding does not average out where the engine dwells (idle): sample by sample the bare
    torque would be off by up to a step there. Friction is a smooth function of speed, so
    the mean friction of each speed bin (:func:`friction_bins`; every bin weighted alike, so
    that the hours at idle do not outweigh the rest) is fitted by least squares; the
    rounding errors of the bins, different at every speed, average out in the curve.
    """

    degree: int
    min_samples: int
    coef_: np.ndarray | None = field(default=None, init=False)
    speed_range_rpm_: tuple[float, float] | None = field(default=None, init=False)
    bins_: int = field(default=0, init=False)
    rms_residual_nm_: float = field(default=math.nan, init=False)

    def fit(self, bins: pl.DataFrame) -> "FrictionCurve":
        """Fit to the per-bin statistics of :func:`friction_bins` (of one recording or
        summed over many)."""
        use = bins.filter(pl.col("n") >= self.min_samples)
        if use.height <= self.degree:
            return self
        speed = (use["sum_speed_rpm"] / use["n"]).to_numpy()
        friction = (use["sum_friction_nm"] / use["n"]).to_numpy()
        self.coef_ = np.polyfit(speed / 1000.0, friction, self.degree)
        self.speed_range_rpm_ = (float(speed.min()), float(speed.max()))
        self.bins_ = use.height
        self.rms_residual_nm_ = float(np.sqrt(np.mean((self.predict(speed) - friction) ** 2)))
        return self

    def predict(self, speed_rpm) -> np.ndarray:
        """Friction torque, N m (positive), at ``speed_rpm``; NaN before a fit."""
        if self.coef_ is None:
            return np.full(np.shape(speed_rpm), np.nan)
        return np.polyval(self.coef_, np.asarray(speed_rpm, float) / 1000.0)

    def summary(self) -> dict:
        return {"form": f"polynomial of degree {self.degree} in s = n/1000 rpm (Chen-Flynn for 2)",
                "coefficients_nm": None if self.coef_ is None else [round(float(c), 4) for c in self.coef_],
                "speed_range_rpm": self.speed_range_rpm_, "bins": self.bins_,
                "rms_residual_nm": None if self.coef_ is None else round(self.rms_residual_nm_, 3),
                "source": "EEC3 SPN 514 - SPN 2978, x EC1 SPN 544, mean per speed bin"}


def reported_friction_nm(cols: dict[str, np.ndarray], ref_nm: float | None) -> np.ndarray:
    """The bare engine's friction as the ECU reports it, (SPN 514 − SPN 2978) × SPN 544, N m
    (SPN 2978 taken as 0 where the bus sends SPN 514 without it)."""
    fric, para = cols["friction_torque_pct"], cols["parasitic_loss_pct"]
    para = np.where(np.isfinite(fric) & ~np.isfinite(para), 0.0, para)
    return (fric - para) * (ref_nm if ref_nm else np.nan) / 100.0


def counted_torque_nm(friction_nm: np.ndarray, reported_nm: np.ndarray,
                      friction_pct: np.ndarray, parasitic_pct: np.ndarray, ref_nm,
                      known_window: int) -> np.ndarray:
    """What SPN 514 counts at each sample, N m: the bare engine's friction ``friction_nm``
    (the friction curve T_f(n), :class:`FrictionCurve`, which spares SPN 514's 1 % steps)
    plus the auxiliaries the engine controller knows of (J1939-71). Where SPN 2978 is sent
    those are SPN 2978 × SPN 544. Without SPN 2978 they are inside SPN 514, and they switch
    in time (an A/C clutch, the alternator's electrical load), which a curve over speed
    cannot follow: there the centred mean over ``known_window`` samples of the sample's own
    difference to the curve, i.e. SPN 514 as sent, averaged over that window (measured on
    random buses: the steady points' net torque 6-9 N m RMS off the truth, against 30-42 N m
    with the curve alone). ``reported_nm``: (SPN 514 − SPN 2978) × SPN 544, SPN 2978 taken as
    0 where absent (:func:`reported_friction_nm`). NaN where SPN 514 is."""
    para = np.asarray(parasitic_pct, float)
    without_2978 = np.isfinite(friction_pct) & ~np.isfinite(para)
    ref = np.nan if ref_nm is None else np.asarray(ref_nm, float)
    known = np.where(without_2978, 0.0, para * ref / 100.0)
    if without_2978.any():
        deviation = centred_mean(np.where(without_2978, np.asarray(reported_nm, float)
                                          - friction_nm, np.nan), known_window)
        known = np.where(without_2978 & np.isfinite(deviation), deviation, known)
    return friction_nm + known


def engine_torques(indicated_nm: np.ndarray, speed_rpm: np.ndarray, reported_nm: np.ndarray,
                   friction_pct: np.ndarray, parasitic_pct: np.ndarray, ref_nm,
                   curve: FrictionCurve | None, known_window: int) -> dict[str, np.ndarray]:
    """The torques that the friction curve makes, N m: ``engine_friction_torque_nm`` (T_f(n)
    where SPN 514 is sent; without a fitted curve the samples' own SPN 514 − SPN 2978),
    ``engine_map_torque_nm`` (indicated − T_f), ``engine_net_torque_nm`` (indicated − what
    SPN 514 counts, :func:`counted_torque_nm`) and ``engine_known_auxiliary_torque_nm``
    (their difference: the known auxiliaries the map axis does not hold)."""
    friction = np.asarray(reported_nm, float)
    if curve is not None and curve.coef_ is not None:
        friction = np.where(np.isfinite(friction_pct), curve.predict(speed_rpm), np.nan)
    counted = counted_torque_nm(friction, reported_nm, friction_pct, parasitic_pct, ref_nm,
                                known_window)
    return {"engine_map_torque_nm": indicated_nm - friction,
            "engine_net_torque_nm": indicated_nm - counted,
            "engine_known_auxiliary_torque_nm": counted - friction,
            "engine_friction_torque_nm": friction}


def derive(cols: dict[str, np.ndarray], ref_nm: float | None, cfg: dict, assumed: dict,
           friction: FrictionCurve | None = None) -> dict:
    """Derived channels (docs/identification.md): torques in N m from the % of SPN 544,
    power, speed ratios and acceleration. NaN where an input is. With a fitted
    ``friction`` curve the bare engine's torque is indicated − T_f(n) (see
    :class:`FrictionCurve`); without one, the samples' own SPN 514 − SPN 2978."""
    n = len(cols["time_s"])
    ref = np.full(n, ref_nm if ref_nm else np.nan)
    act, fric = cols["actual_torque_pct"], cols["friction_torque_pct"]
    para = np.where(np.isfinite(fric) & ~np.isfinite(cols["parasitic_loss_pct"]), 0.0,
                    cols["parasitic_loss_pct"])
    out_raw = reported_friction_nm(cols, ref_nm)
    indicated = act * ref / 100.0
    out = {"reference_torque_nm": ref,
           "engine_indicated_torque_nm": indicated,
           "engine_brake_torque_nm": (act - fric) * ref / 100.0,
           "engine_parasitic_torque_nm": para * ref / 100.0,
           **engine_torques(indicated, cols["engine_speed_rpm"], out_raw, fric,
                            cols["parasitic_loss_pct"], ref_nm, friction, known_window_rows(cfg)),
           "engine_friction_raw_torque_nm": out_raw}
    omega = cols["engine_speed_rpm"] * 2 * math.pi / 60
    out["engine_power_kw"] = out["engine_brake_torque_nm"] * omega / 1000.0
    eng, inp, outp = cols["engine_speed_rpm"], cols["input_shaft_speed_rpm"], cols["output_shaft_speed_rpm"]
    with np.errstate(divide="ignore", invalid="ignore"):
        out["converter_speed_ratio"] = np.where(eng >= cfg["min_engine_speed_rpm"], inp / eng, np.nan)
        out["gearbox_ratio"] = np.where(outp >= cfg["min_output_rpm"], inp / outp, np.nan)
    out["acceleration_m_per_s2"] = centred_slope(cols["vehicle_speed_m_per_s"], cfg["dt_s"],
                                                 cfg["accel_window_s"])
    return out


def correct_pitch(cols: dict[str, np.ndarray], cfg: dict) -> dict | None:
    """Take out of ``pitch_deg`` (VDS SPN 583) the share of the acceleration an
    accelerometer-based pitch reads (:mod:`identification.pitch_acceleration`), in place;
    ``pitch_raw_deg`` keeps the pitch as sent. Returns the estimate (None without a pitch)."""
    from identification.pitch_acceleration import corrected_pitch_deg, pitch_acceleration_share
    from identification.road import distance_from_speed

    pitch, v = cols["pitch_deg"], cols["vehicle_speed_m_per_s"]
    cols["pitch_raw_deg"] = pitch.copy()
    if not (np.isfinite(pitch).any() and np.isfinite(v).any()):
        return None
    distance, _ = distance_from_speed(cols["time_s"], v)
    share = pitch_acceleration_share(distance, v, cols["acceleration_m_per_s2"], pitch, cfg)
    if share["applied"]:
        cols["pitch_deg"] = np.where(np.isfinite(pitch), corrected_pitch_deg(
            pitch, cols["acceleration_m_per_s2"], share["k"]), np.nan)
    return share


def centred_slope(x: np.ndarray, dt_s: float, window_s: float) -> np.ndarray:
    """(x(t + W/2) − x(t − W/2)) / W: the derivative averaged over a centred window W
    (a moving average of dx/dt; W rounded to an even number of steps, at least 2)."""
    h = max(1, int(round(window_s / dt_s / 2)))
    out = np.full(len(x), np.nan)
    if len(x) > 2 * h:
        out[h:-h] = (x[2 * h:] - x[:-2 * h]) / (2 * h * dt_s)
    return out


def _to_frame(cols: dict[str, np.ndarray]) -> pl.DataFrame:
    states = {"current_gear", "selected_gear", "lockup_engaged", "shift_in_process",
              "driveline_engaged", "brake_switch", "engine_torque_mode", "fan_drive_state"}
    data = {}
    for c in COLUMNS:
        s = pl.Series(c, cols[c], dtype=pl.Float64).fill_nan(None)
        data[c] = s.cast(pl.Int16) if c in states else s
    return pl.DataFrame(data)
