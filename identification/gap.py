"""``busmap gap``: where the identified bus and the measurement disagree, which missing effect
explains it, and the model with that effect added (issue 9).

1. **Simulate the recorded drive** (:func:`simulate_drive`): the bus identified from the
   recording (``OUT/bus.toml``) drives the recorded speed trace backwards (kinematic mode of
   :func:`simulation.vehicle.simulate`: the trace is imposed, the powertrain gives what it
   needs), with the grade the recording states (VDS pitch SPN 583, else the DEM's through
   the road stage when ``--dem`` is given, else 0), the recorded channels (ambient AMB
   SPN 171, coolant ET1 SPN 110, fan FD SPN 977/1639, brake EBC1 SPN 521, the parasitic
   power EEC3 SPN 2978 the engine knows of). The simulated fuel goes through the fuel
   signal's first-order lag (aligned.json ``fuel_lag``) so that it is compared with LFE
   SPN 183 as the sensor reports it.
2. **Residual** r = measured − simulated fuel rate, as means over ``[gap] window_s``
   windows; its metrics (RMSE, cumulative error, R²) and its table by regime and bands
   (:mod:`identification.gap_tables`).
3. **Candidates** (:mod:`identification.gap_effects`): each a physical form of
   :mod:`simulation.effects`, linearised around the simulated operating points (the
   identified map's slope ∂F/∂T), fitted by bounded least squares, ranked by the time-
   blocked cross-validated improvement and BIC, checked for plausibility.
4. The winner goes into a bus file as ``[[effects]]`` data (``OUT/gap/bus_stepK.toml``, the
   last one copied to ``OUT/bus_gap.toml``), the drive is re-simulated for real, and 2–4 repeat
   until no candidate improves the held-out fit significantly.

Nothing here knows which effect a recording hides: every candidate is tried on every drive.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import BusmapError, InputError

RAD_S_PER_RPM = 2.0 * np.pi / 60.0
REPORT_JSON = "gap_report.json"
REPORT_HTML = "gap_report.html"


# ---- the recorded drive as a cycle ----------------------------------------------------------
def _filled(df: pl.DataFrame, column: str) -> np.ndarray | None:
    """A column as float, linear across nulls, ends held; None when it has no value."""
    if column not in df.columns:
        return None
    s = df[column].cast(pl.Float64).fill_nan(None)
    if s.null_count() == s.len():
        return None
    return s.interpolate().fill_null(strategy="forward").fill_null(strategy="backward").to_numpy()


def valid_share(df: pl.DataFrame, column: str) -> float:
    """Share of rows where ``column`` holds a number."""
    if column not in df.columns or df.height == 0:
        return 0.0
    s = df[column].cast(pl.Float64).fill_nan(None)
    return 1.0 - s.null_count() / s.len()


@dataclass
class Drive:
    """The recorded drive on its 10 Hz grid: the cycle the bus model drives, the measured
    fuel and the signals the tables and candidates use."""

    cycle: object
    time_s: np.ndarray
    measured_fuel_g_per_h: np.ndarray
    signals: dict[str, np.ndarray]
    grade_source: str
    fuel_time_constant_s: float
    notes: list[str] = field(default_factory=list)


def road_grade_from_altitude(aligned_path: Path, dem: Path | None, settings) -> np.ndarray | None:
    """Grade over the aligned grid from the road stage (identification/road.py): DEM when
    ``dem`` is given, else the GPS/VDS altitude; None without any elevation."""
    from identification.road import identify, read_aligned

    df, _ = read_aligned(aligned_path)
    try:
        road, *_ = identify(df, settings.section("identification.road"), dem, None)
    except InputError:
        return None
    return road["grade"].cast(pl.Float64).fill_null(0.0).to_numpy()


def drive_distance_m(t: np.ndarray, speed_m_per_s: np.ndarray) -> np.ndarray:
    """Distance from the start, ∫ v dt (trapezoid) of the wheel-based speed (CCVS SPN 84), m
    (as :func:`simulation.effects.road_force_power_w` reads a grade profile)."""
    return np.concatenate(([0.0], np.cumsum(0.5 * (speed_m_per_s[1:] + speed_m_per_s[:-1])
                                            * np.diff(t))))


def altitude_bins(distance_m: np.ndarray, altitude_m: np.ndarray, bin_m: float):
    """The altitude averaged over ``bin_m`` intervals of distance: (edges, mean, count)."""
    edges = np.arange(0.0, distance_m[-1] + bin_m, bin_m)
    if edges.size < 2:
        edges = np.array([0.0, bin_m])
    k = np.clip(np.digitize(distance_m, edges) - 1, 0, edges.size - 2)
    ok = np.isfinite(altitude_m)
    count = np.bincount(k[ok], minlength=edges.size - 1)
    mean = np.bincount(k[ok], weights=altitude_m[ok], minlength=edges.size - 1) / np.maximum(count, 1)
    return edges, np.where(count > 0, mean, np.nan), count


def smoothed_grade_profile(edges: np.ndarray, mean_alt: np.ndarray, smoothing_m: float):
    """Grade at the interval centres from binned altitudes: a Gaussian of ``smoothing_m`` (σ)
    over distance, differentiated (dz/ds, rise/run). GPS altitude errors are walks tens of
    metres long, so the length trades noise against the street's grade changes."""
    centre = 0.5 * (edges[1:] + edges[:-1])
    ok = np.isfinite(mean_alt)
    z = np.interp(centre, centre[ok], mean_alt[ok])
    step = float(edges[1] - edges[0])
    k = np.arange(-4 * smoothing_m, 4 * smoothing_m + step, step)
    w = np.exp(-0.5 * (k / smoothing_m) ** 2)
    zs = np.convolve(np.pad(z, k.size // 2, mode="edge"), w / w.sum(), mode="valid")[:z.size]
    return centre, np.gradient(zs, step) if z.size > 1 else np.zeros(z.size)


def build_drive(out: Path, cfg: dict, settings, dem: Path | None = None) -> Drive:
    """The recorded drive of ``OUT/aligned.parquet`` as a :class:`~simulation.cycles.Cycle`
    with its measured channels (see the module docstring)."""
    from identification.align import known_auxiliary_column
    from identification.driveline import read_aligned
    from simulation.commands import smooth_speed
    from simulation.cycles import STOP_SPEED_M_PER_S, Cycle

    df, ident = read_aligned(out / "aligned.parquet")
    notes = []
    t_abs = df["time_s"].cast(pl.Float64).to_numpy()
    t = t_abs - t_abs[0]
    speed = _filled(df, "vehicle_speed_m_per_s")
    if speed is None:
        raise InputError("no vehicle speed (CCVS SPN 84): no trace to simulate",
                         path=out / "aligned.parquet")
    fuel = df["fuel_rate_g_per_h"].cast(pl.Float64).fill_nan(None).to_numpy() \
        if "fuel_rate_g_per_h" in df.columns else None
    if fuel is None or not np.isfinite(fuel).any():
        raise InputError("no fuel rate (LFE SPN 183): nothing to compare the model with",
                         path=out / "aligned.parquet")
    # Grade the recording states: pitch, else the DEM's; the GPS altitude's grade is a
    # candidate effect (the recording does not state it), not an input.
    grade, source = np.zeros(t.size), "none (no VDS pitch, no --dem): 0"
    road_grade = None
    if valid_share(df, "pitch_deg") >= cfg["min_valid_share"]:
        grade, source = np.tan(np.radians(_filled(df, "pitch_deg"))), "VDS pitch (SPN 583)"
    elif dem is not None:
        g = road_grade_from_altitude(out / "aligned.parquet", dem, settings)
        if g is not None:
            grade, source = g, "DEM (road stage)"
    else:
        alt = df["altitude_m"].cast(pl.Float64).fill_nan(None).to_numpy() \
            if "altitude_m" in df.columns else None
        if alt is None or not np.isfinite(alt).any():
            notes.append("no GPS/VDS altitude: no road-grade candidate")
        else:
            road_grade = alt
    channels = {"time_s": t}
    for name, column in (("engine_speed_rpm", "engine_speed_rpm"),
                         ("acceleration_m_per_s2", "acceleration_m_per_s2"),
                         ("coolant_temp_degc", "coolant_temp_degc"),
                         ("ambient_temp_degc", "ambient_air_temp_degc"),
                         ("fan_drive_state", "fan_drive_state"),
                         ("fan_speed_rpm", "fan_speed_rpm"),
                         ("air_supply_pressure_kpa", "air_supply_pressure_kpa"),
                         ("brake_pedal_pct", "brake_pedal_pct"),
                         ("vehicle_mass_kg", "vehicle_mass_kg")):
        values = _filled(df, column)
        if values is not None:
            channels[name] = values
        else:
            notes.append(f"aligned.parquet {column}: no value, no {name} channel")
    if "brake_pedal_pct" not in channels and _filled(df, "brake_switch") is not None:
        channels["brake_pedal_pct"] = 100.0 * _filled(df, "brake_switch")
    par = _filled(df, known_auxiliary_column(df.columns))
    if par is not None and "engine_speed_rpm" in channels:
        channels["parasitic_power_w"] = par * channels["engine_speed_rpm"] * RAD_S_PER_RPM
    if road_grade is not None:
        channels["altitude_m"] = road_grade  # not-available samples stay NaN
    channels.update(recorded_gears(df, cfg, notes))
    cycle = Cycle(t, speed, grade, speed < STOP_SPEED_M_PER_S, out.name, channels=channels)
    if cfg["speed_smoothing_s"]:
        cycle = smooth_speed(cycle, cfg["speed_smoothing_s"])
    cycle.channels["vehicle_speed_m_per_s"] = cycle.speed_m_per_s
    signals = {k: v for k, v in channels.items()}
    signals["vehicle_speed_m_per_s"] = cycle.speed_m_per_s
    signals["grade"] = grade
    gear = _filled(df, "current_gear")
    if gear is not None:
        signals["gear"] = gear
    tau = float(((ident or {}).get("fuel_lag") or {}).get("time_constant_s") or 0.0)
    return Drive(cycle, t, fuel, signals, source, tau, notes)


def _held(df: pl.DataFrame, column: str) -> np.ndarray:
    """A state column (gear, lockup) as float, held across nulls (first value backwards)."""
    s = df[column].cast(pl.Float64).fill_nan(None)
    return s.fill_null(strategy="forward").fill_null(strategy="backward").to_numpy()


def recorded_gears(df: pl.DataFrame, cfg: dict, notes: list) -> dict:
    """The gear (ETC2 SPN 523) and lockup state (ETC1 SPN 573) the bus drove in, as the
    cycle channels :mod:`simulation.vehicle`'s backward mode drives in (``[gap]
    recorded_gears``): the recording states them, so the re-simulation does not guess them
    with the identified shift schedule (whose errors would show as fuel residual); {} when
    the recording lacks either."""
    from simulation.vehicle import RECORDED_GEAR_CHANNEL, RECORDED_LOCKUP_CHANNEL

    if not cfg["recorded_gears"]:
        return {}
    have = [c for c in ("current_gear", "lockup_engaged")
            if valid_share(df, c) >= cfg["min_valid_share"]]
    if len(have) < 2:
        notes.append("no recorded gear (ETC2 SPN 523) and lockup (ETC1 SPN 573): the shift "
                     "schedule of bus.toml chooses the gears")
        return {}
    return {RECORDED_GEAR_CHANNEL: _held(df, "current_gear"),
            RECORDED_LOCKUP_CHANNEL: _held(df, "lockup_engaged")}


# ---- simulate and compare -------------------------------------------------------------------
def first_order_lag(x: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """y' = (x − y)/τ by the exact discretisation of a first-order lag (zero-order hold),
    the LFE fuel signal's lag (aligned.json ``fuel_lag.time_constant_s``)."""
    if tau_s <= 0:
        return np.asarray(x, float)
    from scipy.signal import lfilter

    a = np.exp(-dt_s / tau_s)
    x = np.asarray(x, float)
    y, _ = lfilter([1 - a], [1, -a], x, zi=[a * x[0]])
    return y


def sensor_view(x: np.ndarray, drive: Drive, dt_s: float) -> np.ndarray:
    """A simulated fuel-rate trace as the aligned measurement shows it: through the fuel
    signal's lag, then advanced by its time constant (aligned.parquet's fuel_rate_g_per_h is
    advanced by the whole delay)."""
    y = first_order_lag(x, dt_s, drive.fuel_time_constant_s)
    shift = int(round(drive.fuel_time_constant_s / dt_s))
    return np.r_[y[shift:], np.full(shift, y[-1])] if shift else y


#: road_force parameters that make an effect a mass (per stop-to-stop segment) and nothing else.
MASS_ONLY_KEYS = frozenset({"efficiency", "segment_start_s", "segment_mass_kg", "grade_channel",
                            "rolling_f", "rotating_mass_factor", "speed_channel",
                            "acceleration_channel", "time_channel"})


def is_mass_effect(effect) -> bool:
    """A ``road_force`` effect that is only an extra mass per segment (gap_effects'
    vehicle_mass / passenger_mass)."""
    return (effect.form == "road_force" and bool(len(effect.parameters.get("segment_mass_kg", ())))
            and set(effect.parameters) <= MASS_ONLY_KEYS)


def with_mass_in_the_vehicle(bus, cycle):
    """The bus and cycle to simulate, a mass effect moved into the vehicle: its Δm(t) per
    segment as the cycle's passenger-mass channel (:data:`simulation.vehicle.
    PASSENGER_MASS_CHANNEL`, added to the bus's mass in the road load), so that the
    converter and the wheel force see the heavier bus (all of m(1+e)a + m g (f cos θ + sin θ)
    Newton's second law along the road, Gillespie 1992 ch. 4) rather than a crank load."""
    from dataclasses import replace

    from simulation.vehicle import PASSENGER_MASS_CHANNEL

    masses = [e for e in bus.effects if is_mass_effect(e)]
    if not masses:
        return bus, cycle
    t = cycle.time_s
    extra = np.nan_to_num(np.asarray(cycle.channels.get(PASSENGER_MASS_CHANNEL,
                                                        np.zeros(t.size)), float))
    for e in masses:
        starts = np.asarray(e.parameters["segment_start_s"], float)
        dm = np.asarray(e.parameters["segment_mass_kg"], float)
        extra = extra + dm[np.clip(np.searchsorted(starts, t, side="right") - 1, 0, dm.size - 1)]
    cycle = replace(cycle, channels={**cycle.channels, PASSENGER_MASS_CHANNEL: extra})
    return bus.replace(effects=tuple(e for e in bus.effects if not is_mass_effect(e))), cycle


def simulate_drive(bus, drive: Drive, dt_s: float) -> pl.DataFrame:
    """Backward simulation of the recorded trace, on the drive's grid (a mass effect in the
    vehicle: :func:`with_mass_in_the_vehicle`)."""
    from simulation.vehicle import simulate

    bus, cycle = with_mass_in_the_vehicle(bus, drive.cycle)
    sim, _ = simulate(bus, cycle, mode="backward", dt_s=dt_s)
    return sim


def on_grid(sim: pl.DataFrame, drive: Drive, column: str) -> np.ndarray:
    """A simulated column at the drive's times (linear)."""
    return np.interp(drive.time_s, sim["time_s"].to_numpy(), sim[column].cast(pl.Float64).to_numpy())


@dataclass
class Windows:
    """Means over ``window_s`` windows: the index of every 10 Hz row, which windows count
    (every row has a measured fuel rate), and the window's length in rows."""

    index: np.ndarray
    count: int
    valid: np.ndarray
    rows: np.ndarray

    @classmethod
    def of(cls, time_s: np.ndarray, measured: np.ndarray, window_s: float) -> "Windows":
        idx = np.floor((time_s - time_s[0]) / window_s).astype(np.int64)
        count = int(idx[-1]) + 1
        rows = np.bincount(idx, minlength=count)
        bad = np.bincount(idx, weights=(~np.isfinite(measured)).astype(float), minlength=count)
        return cls(idx, count, (bad == 0) & (rows > 0), rows)

    def mean(self, x: np.ndarray) -> np.ndarray:
        """Window means of a 10 Hz series (only the valid windows)."""
        x = np.nan_to_num(np.asarray(x, float))
        sums = np.bincount(self.index, weights=x, minlength=self.count)
        return (sums / np.maximum(self.rows, 1))[self.valid]


def metrics(measured: np.ndarray, simulated: np.ndarray, window_s: float) -> dict:
    """RMSE of the fuel rate (g/h), cumulative fuel error (simulated − measured, % of the
    measured) and R² of the window means."""
    r = measured - simulated
    total = float(np.sum(measured))
    ss = float(np.sum((measured - measured.mean()) ** 2))
    return {"fuel_rate_rmse_g_per_h": float(np.sqrt(np.mean(r ** 2))),
            "cumulative_fuel_error_pct": float(100.0 * (np.sum(simulated) - total) / total),
            "r2": float(1.0 - np.sum(r ** 2) / ss) if ss > 0 else float("nan"),
            "measured_fuel_g": float(total * window_s / 3600.0),
            "simulated_fuel_g": float(np.sum(simulated) * window_s / 3600.0)}


def map_slope_g_per_h_per_nm(bus, sim: pl.DataFrame, step_nm: float) -> np.ndarray:
    """∂F/∂T of the identified fuel map at the simulated operating points (n, T_map), by a
    central difference of ``step_nm``; 0 where the engine is under fuel cut."""
    n = sim["engine_speed_rpm"].to_numpy()
    t_i = sim["engine_indicated_torque_nm"].to_numpy()
    t_map = t_i - sim["engine_friction_torque_nm"].to_numpy()
    eng = bus.engine
    hi = eng.map_fuel_g_per_h(n, t_map + step_nm, outside="nearest")
    lo = eng.map_fuel_g_per_h(n, t_map - step_nm, outside="nearest")
    slope = (hi - lo) / (2.0 * step_nm)
    return np.where(t_i > 0, np.maximum(slope, 0.0), 0.0)


@dataclass
class State:
    """One simulation of the drive with a bus, and its residual over the windows."""

    bus: object
    sim: pl.DataFrame
    simulated: np.ndarray      # window means, sensor view, g/h
    residual: np.ndarray       # measured − simulated, window means, g/h
    slope: np.ndarray          # ∂F/∂T on the simulation's grid (10 Hz), g/h per N m
    metrics: dict
    elapsed_s: float


def evaluate(bus, drive: Drive, windows: Windows, measured_w: np.ndarray, cfg: dict) -> State:
    start = time.perf_counter()
    sim = simulate_drive(bus, drive, cfg["dt_s"])
    fuel = sensor_view(on_grid(sim, drive, "fuel_rate_g_per_h"), drive, cfg["dt_s"])
    simulated = windows.mean(fuel)
    slope = map_slope_g_per_h_per_nm(bus, sim, cfg["slope_step_nm"])
    return State(bus, sim, simulated, measured_w - simulated, slope,
                 metrics(measured_w, simulated, cfg["window_s"]), time.perf_counter() - start)


# ---- the workflow ---------------------------------------------------------------------------
def ensure_run(recording: Path | None, out: Path, config: str | None, dem: Path | None,
               progress) -> None:
    """``busmap run``'s stages when OUT has no bus.toml yet."""
    if (out / "bus.toml").is_file() and (out / "aligned.parquet").is_file():
        return
    if recording is None:
        raise InputError("no bus.toml and aligned.parquet in the run folder, and no recording "
                         "to identify the bus from", path=out)
    from identification.run import STAGES, run_all

    progress(f"no bus.toml in {out}: running the identification first")
    run_all(recording, out, list(STAGES), config=config, dem=dem, progress=progress)
    if not (out / "bus.toml").is_file():
        raise BusmapError(f"the identification wrote no {out / 'bus.toml'} (see "
                          f"{out / 'run_log.json'})")


#: bus.toml vehicle keys -> their [identification.assumed] names.
ROAD_LOAD_ASSUMED = {"f": "rolling_resistance_f", "k_s_per_m": "k_s_per_m",
                     "w_s2_per_m2": "w_s2_per_m2", "cd": "cd", "frontal_area_m2": "frontal_area_m2",
                     "mass_kg": "mass_kg"}


def baseline_bus_file(bus_path: Path, dest: Path, assumed: dict, cfg: dict
                      ) -> tuple[Path, dict]:
    """The bus the gap starts from: ``bus.toml`` as identified, except the ``[vehicle]``
    values whose provenance says they were fitted to this drive's fuel or dynamics (``[gap]
    fitted_markers``: a road load fitted to the cumulative fuel, a mass from a force
    balance): such a fit absorbs whatever the model lacks (a hidden fan becomes a higher
    rolling resistance) — not something the recording states directly (VW states the mass),
    so the assumed value goes in (pipeline.toml [identification.assumed]) and the road-load
    and mass candidates can restore it. A road load from the wheel-and-crank force balance
    (``kept_markers``), which keeps a crank load apart, stays when VW states the mass.
    Returns (the file, {key: {"was", "now", "why"}})."""
    import re
    import tomllib

    text = bus_path.read_text(encoding="utf-8")
    data = tomllib.loads(text)
    prov = data.get("provenance", {})
    fitted = lambda why: any(m in why for m in cfg["fitted_markers"])  # noqa: E731
    mass_stated = not fitted(str(prov.get("vehicle.mass_kg", "")))
    restored = {}
    for key, name in ROAD_LOAD_ASSUMED.items():
        why = str(prov.get(f"vehicle.{key}", ""))
        if not fitted(why) or name not in assumed:
            continue
        if mass_stated and any(m in why for m in cfg["kept_markers"]):
            continue
        was = data.get("vehicle", {}).get(key)
        now = float(assumed[name])
        text, n = re.subn(rf"(?ms)(^\[vehicle\][^\[]*?^){key} = [^\n]*",
                          lambda m: m.group(1) + f"{key} = {now!r}", text, count=1)
        if n:
            restored[key] = {"was": was, "now": now, "why": why}
    if not restored:
        return bus_path, {}
    from identification.gap_effects import write_bus_with_effects

    tmp = bus_path.with_name(".bus_baseline.tmp.toml")
    tmp.write_text(text, encoding="utf-8")
    try:
        write_bus_with_effects(tmp, dest, [], bus_path.parent)
    finally:
        tmp.unlink()
    return dest, restored


def gap_settings(settings) -> dict:
    """``[gap]`` with its subtables."""
    cfg = dict(settings.section("gap"))
    return cfg


def run_gap(out: Path, settings, *, recording: Path | None = None, dem: Path | None = None,
            config: str | None = None, progress=print) -> dict:
    """The whole workflow into ``OUT`` (see the module docstring); returns the report."""
    from identification import gap_effects, gap_report, gap_tables
    from simulation.bus import load_bus

    out = Path(out)
    timings = {}
    t0 = time.perf_counter()
    ensure_run(recording, out, config, dem, progress)
    timings["identification_s"] = round(time.perf_counter() - t0, 3)
    cfg = gap_settings(settings)
    t1 = time.perf_counter()
    (out / "gap").mkdir(parents=True, exist_ok=True)
    bus_path, restored = baseline_bus_file(out / "bus.toml", out / "gap" / "bus_baseline.toml",
                                           settings.section("identification.assumed"), cfg)
    bus = load_bus(bus_path)
    drive = build_drive(out, cfg, settings, dem)
    windows = Windows.of(drive.time_s, drive.measured_fuel_g_per_h, cfg["window_s"])
    if windows.valid.sum() < cfg["min_windows"]:
        raise InputError(f"only {int(windows.valid.sum())} windows of {cfg['window_s']:g} s "
                         f"have a measured fuel rate (at least {cfg['min_windows']} needed)",
                         path=out / "aligned.parquet")
    measured_w = windows.mean(drive.measured_fuel_g_per_h)
    timings["drive_s"] = round(time.perf_counter() - t1, 3)
    gap_dir = out / "gap"
    gap_dir.mkdir(parents=True, exist_ok=True)
    state = evaluate(bus, drive, windows, measured_w, cfg)
    baseline = state
    progress(f"baseline  RMSE {state.metrics['fuel_rate_rmse_g_per_h']:7.0f} g/h  cumulative "
             f"{state.metrics['cumulative_fuel_error_pct']:+6.2f} %  R² {state.metrics['r2']:.3f}"
             f"  ({state.elapsed_s:.1f} s)")
    tables_before = gap_tables.regime_table(drive, windows, state.residual, cfg)
    steps, rejected, rankings = [], [], []
    effects = list(bus.effects)
    while len(steps) < cfg["max_steps"]:
        k = len(steps) + 1
        ts = time.perf_counter()
        ranking = gap_effects.rank_candidates(drive, windows, state, cfg)
        fit_s = time.perf_counter() - ts
        rankings.append(ranking)
        winner = next((c for c in ranking if c["accepted"]), None)
        if winner is None:
            rejected += [c for c in ranking]
            progress(f"step {len(steps) + 1}: no candidate improves the held-out fit significantly "
                     f"({fit_s:.1f} s)")
            break
        winner, new_state = _confirmed(winner, ranking, effects, bus, drive, windows,
                                       measured_w, cfg, k)
        effects.append(gap_effects.to_effect(winner, k))
        step_path = gap_dir / f"bus_step{k}.toml"
        gap_effects.write_bus_with_effects(bus_path, step_path,
                                           [e for e in effects if e not in bus.effects], out)
        steps.append({"step": k, "effect": winner["effect"], "form": winner["form"],
                      "parameters": winner["parameters"], "evidence": winner["evidence"],
                      "bus_file": str(step_path.relative_to(out)),
                      "before": state.metrics, "after": new_state.metrics,
                      "timings_s": {"candidate_fits": round(fit_s, 3),
                                    "simulation": round(new_state.elapsed_s, 3)}})
        progress(f"step {len(steps)}: {winner['effect']:22} RMSE {new_state.metrics['fuel_rate_rmse_g_per_h']:7.0f}"
                 f" g/h  cumulative {new_state.metrics['cumulative_fuel_error_pct']:+6.2f} %  "
                 f"(fits {fit_s:.1f} s, simulation {new_state.elapsed_s:.1f} s)")
        state = new_state
        rejected += [c for c in ranking if c is not winner and not c["accepted"]]
        partner = winner["evidence"].get("partner")
        if partner is not None:  # found jointly: its partner is the next step
            state, effects = _add_partner(partner, winner, state, effects, bus, bus_path, drive,
                                          windows, measured_w, cfg, steps, out, progress)
        for _ in range(int(cfg["refit_iterations"])):  # Gauss-Newton on the amplitudes
            before_rmse = state.metrics["fuel_rate_rmse_g_per_h"]
            state, effects = _refit(effects, bus, bus_path, drive, windows, measured_w, cfg,
                                    state, steps, out, progress)
            if state.metrics["fuel_rate_rmse_g_per_h"] > before_rmse * (
                    1.0 - cfg["refit_min_improvement_pct"] / 100.0):
                break
    final_tables = gap_tables.regime_table(drive, windows, state.residual, cfg)
    verdict = gap_tables.verdict(steps, final_tables, state, cfg)
    if steps:
        gap_effects.write_bus_with_effects(bus_path, out / "bus_gap.toml",
                                           [e for e in effects if e not in bus.effects], out)
    timings["total_s"] = round(time.perf_counter() - t0, 3)
    report = {
        "stage": "gap", "version": 1,
        "inputs": ["aligned.parquet", "bus.toml"] + (["dem"] if dem else []),
        "settings": cfg, "grade_source": drive.grade_source, "notes": drive.notes,
        "baseline_bus": {"file": str(bus_path.relative_to(out)), "not_used": restored},
        "baseline": _headline(baseline.metrics), "steps": steps,
        "final": _headline(state.metrics), "rejected": _rejected(rejected),
        "verdict": verdict, "regimes_before": tables_before, "regimes_after": final_tables,
        "rankings": [[_short(c) for c in r] for r in rankings],
        "bus_file": "bus_gap.toml" if steps else "bus.toml",
        "timings_s": {**timings, "baseline_simulation": round(baseline.elapsed_s, 3)},
    }
    (out / REPORT_JSON).write_text(json.dumps(report, indent=1, default=_plain) + "\n",
                                   encoding="utf-8")
    gap_report.write_html(out, report, drive, windows, measured_w, baseline, state)
    return report


def _confirmed(winner, ranking, effects, bus, drive, windows, measured_w, cfg, k):
    """The winner's form among the accepted candidates of the same effect (e.g. the grade
    from the smoothed altitude and the fused one), the one whose re-simulation leaves the
    smaller RMSE: their held-out scores come from the linearised model, which may tie where
    the real model does not (a grade that puts the engine into fuel cut). One found jointly
    is re-simulated with its partner (its amplitude was fitted beside it)."""
    from identification import gap_effects

    same = [c for c in ranking if c["accepted"] and c["effect"] == winner["effect"]]
    same = same[:int(cfg["confirm_alternatives"]) + 1]
    best = None
    for c in same:
        trial_effects = [gap_effects.to_effect(c, k)]
        if len(same) > 1 and c["evidence"].get("partner") is not None:
            trial_effects.append(gap_effects.to_effect(
                _partner_entry(c["evidence"]["partner"], c), k + 1))
        trial = evaluate(bus.replace(effects=tuple(effects) + tuple(trial_effects)),
                         drive, windows, measured_w, cfg)
        if best is None or (trial.metrics["fuel_rate_rmse_g_per_h"]
                            < best[1].metrics["fuel_rate_rmse_g_per_h"]):
            best = (c, trial)
    if len(same) > 1 and best[0]["evidence"].get("partner") is not None:  # the step alone
        best = (best[0], evaluate(bus.replace(effects=tuple(effects) + (
            gap_effects.to_effect(best[0], k),)), drive, windows, measured_w, cfg))
    return best


def _refit(effects, bus, bus_path, drive, windows, measured_w, cfg, state, steps, out,
           progress):
    """Re-fit the added effects' amplitudes together (gap_effects.refit_amplitudes) on the
    re-simulated residual, linearised again around it (one Gauss-Newton step: a fit
    linearised around the model without the effect is off where the effect is large, e.g.
    a mass that changes the converter's slip); kept when the re-simulated residual is
    smaller, recorded in the last step."""
    from identification import gap_effects

    start = time.perf_counter()
    own = [e for e in effects if e not in bus.effects]
    new = gap_effects.refit_amplitudes(own, drive, windows, state, cfg)
    trial = evaluate(bus.replace(effects=tuple(bus.effects) + tuple(new)), drive, windows,
                     measured_w, cfg)
    kept = trial.metrics["fuel_rate_rmse_g_per_h"] < state.metrics["fuel_rate_rmse_g_per_h"]
    steps[-1]["refit"] = {
        "kept": kept, "elapsed_s": round(time.perf_counter() - start, 3),
        "amplitudes": {e.name: {k: e.parameters[k] for k in gap_effects.AMPLITUDES.get(e.form, {})
                                if k in e.parameters} for e in new},
        "after": trial.metrics}
    if not kept:
        return state, effects
    steps[-1]["after"] = trial.metrics
    path = out / steps[-1]["bus_file"]
    gap_effects.write_bus_with_effects(bus_path, path, new, out)
    progress(f"        effects re-fitted together: RMSE "
             f"{trial.metrics['fuel_rate_rmse_g_per_h']:7.0f} g/h  cumulative "
             f"{trial.metrics['cumulative_fuel_error_pct']:+6.2f} %")
    return trial, list(bus.effects) + new


def _add_partner(partner, winner, state, effects, bus, bus_path, drive, windows, measured_w,
                 cfg, steps, out, progress):
    """The second effect of a pair found jointly, added as its own step."""
    from identification import gap_effects

    k = len(steps) + 1
    entry = _partner_entry(partner, winner)
    effects = effects + [gap_effects.to_effect(entry, k)]
    step_path = out / "gap" / f"bus_step{k}.toml"
    gap_effects.write_bus_with_effects(bus_path, step_path,
                                       [e for e in effects if e not in bus.effects], out)
    new_state = evaluate(bus.replace(effects=tuple(effects)), drive, windows, measured_w, cfg)
    steps.append({"step": k, "effect": partner["effect"], "form": partner["form"],
                  "parameters": partner["parameters"], "evidence": entry["evidence"],
                  "bus_file": str(step_path.relative_to(out)), "before": state.metrics,
                  "after": new_state.metrics,
                  "timings_s": {"candidate_fits": 0.0,
                                "simulation": round(new_state.elapsed_s, 3)}})
    progress(f"step {k}: {partner['effect']:22} RMSE "
             f"{new_state.metrics['fuel_rate_rmse_g_per_h']:7.0f} g/h  cumulative "
             f"{new_state.metrics['cumulative_fuel_error_pct']:+6.2f} %  (found jointly with "
             f"{winner['effect']}, simulation {new_state.elapsed_s:.1f} s)")
    return new_state, effects


def _partner_entry(partner: dict, winner: dict) -> dict:
    """The partner of a pair found jointly as a ranking entry of its own (the pair's
    evidence, its own ``uses``)."""
    return {**partner, "evidence": {**winner["evidence"], "partner": {
        "effect": winner["effect"], "parameters": winner["parameters"]},
        "ci95_half_width": {}, "uses": partner.get("uses", ""), "standstill": None}}


def _headline(m: dict) -> dict:
    return {k: m[k] for k in ("fuel_rate_rmse_g_per_h", "cumulative_fuel_error_pct", "r2",
                              "measured_fuel_g", "simulated_fuel_g")}


def _short(c: dict) -> dict:
    """A ranking row as the report lists it (``uses``: the evidence the fit read;
    ``standstill``: its fit on the standstill windows)."""
    return {**{k: c[k] for k in ("effect", "form", "accepted", "why", "cv_improvement_pct",
                                 "cv_t", "delta_bic", "plausible", "parameters")},
            "uses": c.get("uses", ""), "standstill": c.get("standstill")}


def _rejected(items: list[dict]) -> list[dict]:
    seen, out = set(), []
    for c in items:
        if c["effect"] in seen:
            continue
        seen.add(c["effect"])
        out.append({"effect": c["effect"], "why": c["why"],
                    "cv_improvement_pct": c["cv_improvement_pct"], "cv_t": c["cv_t"],
                    "parameters": c["parameters"], "uses": c.get("uses", "")})
    return out


def _plain(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")
