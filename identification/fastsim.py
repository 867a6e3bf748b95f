"""``busmap fastsim``: the identified bus as a FASTSim-3 conventional vehicle (issue 21).

FASTSim-3 (NREL; ``fastsim`` on PyPI) is a backward, power-flow vehicle model. Its
conventional vehicle (Rust ``ConventionalVehicle``, serde ``deny_unknown_fields``) has:

* a fuel converter whose efficiency is a 1-D table over output power as a share of its rated
  power, ``pwr_fuel = max((P_prop + P_aux / alt_eff) / η(P / P_rated), pwr_idle_fuel)``
  (``fuel_converter.rs`` ``FuelConverter::solve``), no engine speed;
* one transmission efficiency (a constant), no converter, no gears, no shift schedule;
* a constant auxiliary power ``pwr_aux_base``;
* deceleration fuel cut-off (DFCO): the converter is off (no fuel, no auxiliaries) while the
  trace decelerates above a speed with no tractive power asked;
* a chassis road load ``m g c_rr cos θ + ½ ρ Cd A v² + m g sin θ + m a`` + wheel inertia,
  with ρ = 1.2 kg/m³ under the default ``SimParams`` (``f2_const_air_density``).

busmap's bus (``OUT/bus.toml``) has more: a 2-D fuel map, a torque converter μ(ν), a gearbox
with a shift schedule and per-gear efficiencies, a speed-linear road-load term. Each is
reduced here to FASTSim's form, and the reduction is fitted on the drive itself:

* **fuel converter** — the identified map read at the operating points the bus actually
  drove (``aligned.parquet``: EEC1 SPN 190 × the map-axis torque, firing samples with
  output power); fuel power fitted piecewise linear in output power by least squares (a
  point's error counts in fuel: the powers where the drive burns its fuel weigh most, and
  the fit keeps their total), written as efficiency on a finer table, the last efficiency
  held beyond the drive's highest power; ``pwr_idle_fuel`` is the map's fuel at idle and
  zero torque;
* **transmission** — busmap's bus model drives the recorded trace backwards
  (:func:`identification.gap.simulate_drive`, bus.toml's shift schedule unless
  ``[fastsim] recorded_gears``): positive wheel work over positive pump work, converter,
  gear and axle losses in one constant;
* **auxiliaries** — the same run's mean auxiliary power over its fuelled steps;
* **road load** — k v is split into a constant and a v² part by least squares weighted by
  the drive's speed (energy weight); the v² part and w join the drag at FASTSim's density;
* **DFCO** — the minimum speed at which FASTSim's rule cuts the fuel on the trace as long
  as busmap's engine is in fuel cut on the same drive (:func:`dfco_speed`).

:func:`reduction_costs` says what the reductions cost before FASTSim runs;
:func:`difference_by_regime` splits FASTSim − busmap step by step once it has.
"""
from __future__ import annotations

import importlib.util
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import BusmapError, InputError

RAD_S_PER_RPM = 2.0 * math.pi / 60.0
G_M_PER_S2 = 9.80665
#: FASTSim-3's DFCO default ``stopped_speed_threshold`` (conv.rs), m/s.
STOPPED_M_PER_S = 0.05
#: FASTSim-3's air density under its default SimParams (``f2_const_air_density``), kg/m³.
FASTSIM_AIR_DENSITY_KG_PER_M3 = 1.2
RUNNER = Path(__file__).with_name("fastsim_runner.py")
REPORT = "fastsim.json"
#: What FASTSim-3's conventional vehicle cannot represent (fastsim.json, vehicle.yaml).
DROPPED = {
    "fuel_map_2d": "FASTSim's fuel converter has one efficiency per output power; busmap's "
                   "map is fuel over engine speed and torque. The curve is the map fitted on "
                   "this drive's operating points: another drive, shift schedule or gear "
                   "would put the engine elsewhere at the same power.",
    "torque_converter": "no torque converter: its slip losses at launch are averaged into "
                        "the one transmission efficiency, its creep load is absent.",
    "shift_schedule": "no gears and no shift schedule: engine speed does not exist in "
                      "FASTSim, so neither does the choice of gear.",
    "gear_efficiencies": "one transmission efficiency instead of one per gear and the axle.",
    "auxiliaries": "a constant auxiliary power: no fan, A/C, compressor or alternator "
                   "switching; none while DFCO is on.",
    "engine_limits": "the full-load curve becomes one power limit at every speed (its peak, "
                     "or what the trace asks through the one efficiency); no motoring curve "
                     "(FASTSim has no engine braking); no turbo lag.",
    "road_load_linear_term": "no k v rolling term: split into the constant and v² terms.",
    "ambient_correction": "no full-load correction to ambient air; constant air density.",
}


# ---- the reductions -------------------------------------------------------------------------
def rated_power_w(engine) -> float:
    """The full-load curve's peak power, W (FASTSim's ``pwr_out_max``)."""
    fl = engine.full_load
    return float(np.max(fl.full_load_torque_nm * fl.speed_rpm * RAD_S_PER_RPM))


def hat_basis(x: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation weights of ``x`` on ``nodes`` (samples × nodes)."""
    eye = np.eye(nodes.size)
    return np.stack([np.interp(x, nodes, eye[j]) for j in range(nodes.size)], axis=1)


def table_fractions(cfg: dict) -> np.ndarray:
    """The efficiency table's powers as shares of rated power: equal steps, the fit's nodes,
    and geometric steps from ``first_table_fraction`` up to ``geometric_table_top``, where
    P / F bends most (the idle fuel over a small output)."""
    return np.unique(np.concatenate([
        np.linspace(0.0, 1.0, int(cfg["table_nodes"])), cfg["power_grid_fractions"],
        np.geomspace(cfg["first_table_fraction"], cfg["geometric_table_top"],
                     int(cfg["geometric_table_nodes"]))]))


def efficiency_curve(power_w: np.ndarray, fuel_w: np.ndarray, fit_w: np.ndarray,
                     table_w: np.ndarray, zero_share: float) -> tuple[np.ndarray, np.ndarray]:
    """FASTSim's efficiency at the ``table_w`` powers from operating points (output power,
    the map's fuel power, W): fuel power piecewise linear over the ``fit_w`` nodes by least
    squares (a point's error counts in fuel, so the points where the drive burns its fuel
    weigh most; the residuals sum to zero, so the curve burns the map's total on these
    points); beyond the drive's highest power the last efficiency is held. The table is
    finer than the fit so that FASTSim's linear interpolation of efficiency follows the
    fitted fuel line. Node 0 is ``zero_share`` × the next (FASTSim divides by it; 0 W
    burns the idle fuel). Returns (efficiency at ``table_w``, the fuel share behind each
    ``fit_w`` node)."""
    phi = hat_basis(power_w, fit_w)
    behind = phi.T @ fuel_w
    used = np.flatnonzero(behind > 0)
    if used.size < 2 or fit_w[used[-1]] <= 0:
        raise BusmapError("fewer than two power nodes with a fuelled operating point: no "
                          "efficiency curve")
    g = np.linalg.lstsq(phi[:, used], fuel_w, rcond=None)[0]
    top = used[-1]
    eff_top = fit_w[top] / g[-1]
    fuel_nodes = np.interp(fit_w, fit_w[used], g)
    fuel_nodes[top + 1:] = fit_w[top + 1:] / eff_top
    with np.errstate(invalid="ignore", divide="ignore"):
        eff = np.clip(table_w / np.interp(table_w, fit_w, fuel_nodes), 0.0, 1.0)
    eff[0] = zero_share * eff[1]
    return eff, behind / behind.sum()


def converter_fuel_w(power_w, rated_w: float, fractions, eff, idle_fuel_w: float):
    """FASTSim-3's fuel power for an output power (``FuelConverter::solve``), W."""
    p = np.maximum(np.asarray(power_w, float), 0.0)
    return np.maximum(p / np.interp(p / rated_w, fractions, eff), idle_fuel_w)


def split_linear_term(speed_m_per_s: np.ndarray, force_per_speed_n_s_per_m: float):
    """(a N, b N s²/m²) with a + b v² closest to c v, least squares weighted by v over the
    moving samples (so the work c v · v dt is kept best where the bus drives)."""
    v = speed_m_per_s[speed_m_per_s > 0.5]
    if not v.size or force_per_speed_n_s_per_m == 0.0:
        return 0.0, 0.0
    x = np.column_stack([np.ones(v.size), v ** 2]) * np.sqrt(v)[:, None]
    a, b = np.linalg.lstsq(x, force_per_speed_n_s_per_m * v * np.sqrt(v), rcond=None)[0]
    return float(a), float(b)


def trace_force_n(cycle, v: dict, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(acceleration m/s², tractive force N) FASTSim asks on the cycle with the exported
    chassis: its road load at the cycle's own speed steps (backward differences), the
    wheels' inertia in the mass."""
    u = cycle.speed_m_per_s
    accel = np.diff(u, prepend=u[0]) / dt_s
    theta = np.arctan(np.nan_to_num(cycle.grade))
    m = v["mass_kg"]
    m_eff = m + v["num_wheels"] * v["wheel_inertia_kg_m2"] / v["wheel_radius_m"] ** 2
    return accel, (m_eff * accel
                   + m * G_M_PER_S2 * (v["rolling_coef"] * np.cos(theta) + np.sin(theta))
                   + 0.5 * FASTSIM_AIR_DENSITY_KG_PER_M3 * v["drag_coef"]
                   * v["frontal_area_m2"] * u ** 2)


def dfco_speed(sim: pl.DataFrame, cycle, v: dict, dt_s: float) -> dict:
    """FASTSim's DFCO minimum speed from busmap's run of the drive: FASTSim cuts the fuel
    where the trace decelerates with no tractive power asked (:func:`trace_force_n`;
    ``conv.rs`` DfcoControls); the speed above which those samples last as long as busmap's
    engine is in fuel cut while moving (its lockup, gears and fuel-cut margin decide that,
    which FASTSim has not). Without a fuel cut DFCO is off."""
    moving = sim["speed_m_per_s"].to_numpy() > STOPPED_M_PER_S
    cut_s = float(np.sum((sim["fuel_rate_g_per_h"].to_numpy() == 0) & moving) * dt_s)
    u = cycle.speed_m_per_s
    accel, force = trace_force_n(cycle, v, dt_s)
    candidates = np.sort(u[(accel <= 0) & (force <= 0) & (u > STOPPED_M_PER_S)])[::-1]
    doc = {"busmap_fuel_cut_s": cut_s, "coasting_s": float(candidates.size * dt_s)}
    if cut_s <= 0 or not candidates.size:
        return {**doc, "enabled": False, "speed_m_per_s": 0.0}
    k = min(int(round(cut_s / dt_s)), candidates.size)
    return {**doc, "enabled": True, "speed_m_per_s": float(candidates[max(k - 1, 0)])}


def converter_power_w(peak_w: float, cycle, v: dict, dt_s: float, margin: float) -> float:
    """FASTSim's ``pwr_out_max``: the full-load curve's peak, or more where the trace asks
    FASTSim's converter for more (tractive power / the one efficiency + the auxiliaries,
    ``margin`` above it): at its full-load points the real driveline loses less than the
    drive's average, so the bus drove what one efficiency cannot at the engine's peak; a
    step FASTSim misses makes it read the grade by distance for the rest of the cycle."""
    _, force = trace_force_n(cycle, v, dt_s)
    need = float(np.max(force * cycle.speed_m_per_s)) / v["transmission_efficiency"] \
        + v["aux_power_w"]
    return max(peak_w, need * (1.0 + margin))


def transmission_efficiency(sim: pl.DataFrame) -> float:
    """Positive wheel work over positive pump work of busmap's run: converter, gears and
    axle in one constant (FASTSim's ``transmission.eff_interp``)."""
    v = sim["speed_m_per_s"].to_numpy()
    p_wheel = sim["wheel_force_n"].to_numpy() * v
    p_pump = sim["pump_torque_nm"].to_numpy() * sim["engine_speed_rpm"].to_numpy() * RAD_S_PER_RPM
    pump = float(np.sum(np.maximum(p_pump, 0.0)))
    if pump <= 0:
        raise BusmapError("busmap's run of the drive put no power through the driveline")
    return min(float(np.sum(np.maximum(p_wheel, 0.0))) / pump, 1.0)


def _simulated_points(sim: pl.DataFrame, lhv_j_per_g: float):
    """busmap's run: (map-axis power W, fuel power W, aux power W, fuelled mask)."""
    w = sim["engine_speed_rpm"].to_numpy() * RAD_S_PER_RPM
    t_map = (sim["engine_indicated_torque_nm"].to_numpy()
             - sim["engine_friction_torque_nm"].to_numpy())
    fuel_w = sim["fuel_rate_g_per_h"].to_numpy() * lhv_j_per_g / 3600.0
    aux_w = sim["aux_torque_nm"].to_numpy() * w
    return np.maximum(t_map * w, 0.0), fuel_w, aux_w, fuel_w > 0


def recorded_points(aligned: pl.DataFrame, engine, lhv_j_per_g: float, path: Path):
    """The operating points the bus drove with output power (EEC1 SPN 190 ×
    ``engine_map_torque_nm`` > 0, the fuel map's axis; firing: SPN 513 > 0): (output power
    W, the identified map's fuel power there W, the firing samples at or below 0 map torque:
    FASTSim burns its idle fuel there or cuts it)."""
    need = ("engine_speed_rpm", "engine_map_torque_nm", "engine_indicated_torque_nm")
    missing = [c for c in need if c not in aligned.columns]
    if missing:
        raise InputError(f"no {', '.join(missing)}: no operating points to fit the fuel "
                         "converter on", path=path)
    n, t_map, t_i = (aligned[c].cast(pl.Float64).fill_null(np.nan).to_numpy() for c in need)
    firing = np.isfinite(n) & np.isfinite(t_map) & np.isfinite(t_i) & (t_i > 0) & (n > 0)
    ok = firing & (t_map > 0)
    if not ok.any():
        raise InputError("no firing sample (SPN 513 > 0) with speed and a map torque above "
                         "0 N m", path=path)
    n, t_map = n[ok], t_map[ok]
    fuel = engine.map_fuel_g_per_h(n, t_map, outside="nearest") * lhv_j_per_g / 3600.0
    return t_map * n * RAD_S_PER_RPM, fuel, int(firing.sum() - ok.sum())


# ---- the export -----------------------------------------------------------------------------
def _require(path: Path, what: str) -> Path:
    if not path.exists():
        raise InputError(f"no such file: {what}", path=path)
    return path


def load_run(out: Path, settings, cfg: dict):
    """(bus, drive, busmap's run of it) of a run folder, each missing file named."""
    from identification.gap import build_drive, gap_settings, simulate_drive
    from simulation.bus import load_bus

    if not out.is_dir():
        raise InputError("not a run folder (busmap run REC -o OUT)", path=out)
    bus = load_bus(_require(out / "bus.toml", "the identified bus (busmap maps / busmap run)"))
    _require(out / "aligned.parquet", "the aligned signals (busmap align / busmap run)")
    gap = gap_settings(settings)
    raw = build_drive(out, {**gap, "recorded_gears": cfg["recorded_gears"],
                            "speed_smoothing_s": 0.0}, settings)
    drive = plausible_drive(raw, cfg, gap["speed_smoothing_s"])
    return bus, drive, simulate_drive(bus, drive, cfg["dt_s"])


def _bridged(t: np.ndarray, x: np.ndarray, keep: np.ndarray) -> np.ndarray:
    return np.interp(t, t[keep], x[keep]) if keep.any() else np.zeros(t.size)


def plausible_drive(drive, cfg: dict, smoothing_s: float):
    """The recorded drive with the samples no bus can drive bridged linearly and counted in
    its notes: a speed further from its neighbours' median than ``[fastsim]
    max_abs_acceleration_m_per_s2`` allows (:func:`simulation.commands.plausible_speed`), a
    grade steeper than ``max_abs_grade`` (FASTSim cannot drive them; busmap's run beside it
    drives the same trace); then the speed averaged over ``smoothing_s`` as the gap does."""
    from dataclasses import replace

    from simulation.commands import plausible_speed, smooth_speed
    from simulation.cycles import STOP_SPEED_M_PER_S

    c = drive.cycle
    keep_v = plausible_speed(c.time_s, c.speed_m_per_s, cfg["max_abs_acceleration_m_per_s2"])
    keep_g = np.isfinite(c.grade) & (np.abs(c.grade) <= cfg["max_abs_grade"])
    speed = _bridged(c.time_s, c.speed_m_per_s, keep_v)
    cycle = replace(c, speed_m_per_s=speed, grade=_bridged(c.time_s, c.grade, keep_g),
                    stop=speed < STOP_SPEED_M_PER_S)
    if smoothing_s:
        cycle = smooth_speed(cycle, smoothing_s)
    cycle.channels["vehicle_speed_m_per_s"] = cycle.speed_m_per_s
    notes = list(drive.notes)
    notes += [f"{int((~keep).sum())} {what} samples bridged: {why}" for keep, what, why in (
        (keep_v, "speed", f"more than {cfg['max_abs_acceleration_m_per_s2']:g} m/s² from their "
                          "neighbours' median"),
        (keep_g, "grade", f"steeper than {cfg['max_abs_grade']:g} or not a number"))
        if (~keep).any()]
    return replace(drive, cycle=cycle, notes=notes)


def fit(bus, drive, sim: pl.DataFrame, aligned: pl.DataFrame, cfg: dict, aligned_path: Path,
        cycle) -> dict:
    """Every FASTSim value of the bus and the drive (SI units, names with units)."""
    lhv = bus.lhv_j_per_g
    _, _, aux_w, fuelled = _simulated_points(sim, lhv)
    road = bus.road
    m = road.mass_kg
    a_n, b_n = split_linear_term(drive.cycle.speed_m_per_s, m * G_M_PER_S2 * road.k_s_per_m)
    quad = 0.5 * bus.ambient.air_density_kg_per_m3 * road.cd * road.frontal_area_m2 \
        + m * G_M_PER_S2 * road.w_s2_per_m2 + b_n
    v = {"transmission_efficiency": transmission_efficiency(sim),
         "aux_power_w": float(np.mean(aux_w[fuelled])) if fuelled.any() else 0.0,
         "mass_kg": m, "rolling_coef": road.f + a_n / (m * G_M_PER_S2),
         "drag_coef": quad / (0.5 * FASTSIM_AIR_DENSITY_KG_PER_M3 * road.frontal_area_m2),
         "frontal_area_m2": road.frontal_area_m2, "linear_term_split_n": [a_n, b_n],
         "wheel_inertia_kg_m2": road.rotating_mass_factor * m * bus.wheel_radius_m ** 2
         / cfg["num_wheels"],
         "wheel_radius_m": bus.wheel_radius_m, "num_wheels": cfg["num_wheels"],
         "lhv_j_per_g": lhv, "fuel_density_kg_per_m3": bus.fuel_density_kg_per_m3}
    v["dfco"] = dfco_speed(sim, cycle, v, cfg["dt_s"])
    peak = rated_power_w(bus.engine)
    rated = converter_power_w(peak, cycle, v, cfg["dt_s"], cfg["power_margin_share"])
    fractions = np.asarray(cfg["power_grid_fractions"], float)
    table = table_fractions(cfg)
    p_rec, f_rec, unloaded = recorded_points(aligned, bus.engine, lhv, aligned_path)
    eff, share = efficiency_curve(p_rec, f_rec, fractions * rated, table * rated,
                                  cfg["zero_power_efficiency_share"])
    idle = float(bus.engine.map_fuel_g_per_h(np.array([bus.engine.idle_speed_rpm]),
                                             np.array([0.0]), outside="nearest")[0]) * lhv / 3600
    return {**v, "rated_power_w": rated, "full_load_peak_power_w": peak,
            "fit_power_fractions": fractions.tolist(),
            "fuel_share_behind_fit_node": share.tolist(),
            "power_grid_fractions": table.tolist(), "efficiency": eff.tolist(),
            "idle_fuel_w": idle, "recorded_points": int(p_rec.size),
            "recorded_points_without_output": unloaded}


def vehicle_document(name: str, v: dict, cfg: dict, dt_s: float) -> dict:
    """FASTSim-3's ``Vehicle`` (conventional) as its serde layout: field names with units."""
    rated = v["rated_power_w"]
    fc = {"pwr_out_max_watts": rated, "pwr_out_max_init_watts": rated,
          # busmap's engine has no turbo lag: full power within one step of the cycle
          "pwr_ramp_lag_seconds": dt_s,
          "eff_interp_from_pwr_out": {"data": {"grid": [v["power_grid_fractions"]],
                                               "values": v["efficiency"]},
                                      "strategy": "Linear", "extrapolate": "Error"},
          "pwr_idle_fuel_watts": v["idle_fuel_w"],
          "save_interval": 1}  # its per-step history: run_fastsim.py writes fastsim_steps.csv
    tank_j = cfg["fuel_tank_l"] * v["fuel_density_kg_per_m3"] * v["lhv_j_per_g"]
    fs = {"pwr_out_max_watts": 10.0 * rated, "pwr_ramp_lag_seconds": dt_s,
          "energy_capacity_joules": tank_j,
          "specific_energy_joules_per_kilogram": 1e3 * v["lhv_j_per_g"]}
    dfco = {"dfco_enabled": v["dfco"]["enabled"],
            "minimum_dfco_speed_meters_per_second": v["dfco"]["speed_m_per_s"],
            "minimum_dfco_deceleration_meters_per_second_squared": 0.0}
    chassis = {"drag_coef": v["drag_coef"], "frontal_area_square_meters": v["frontal_area_m2"],
               "wheel_rr_coef": v["rolling_coef"],
               "wheel_inertia_kilogram_square_meters": v["wheel_inertia_kg_m2"],
               "num_wheels": cfg["num_wheels"], "wheel_radius_meters": v["wheel_radius_m"],
               "cg_height_meters": cfg["cg_height_m"], "wheel_fric_coef": cfg["wheel_fric_coef"],
               "drive_type": "RWD", "drive_axle_weight_frac": cfg["drive_axle_weight_frac"],
               "wheel_base_meters": cfg["wheel_base_m"]}
    return {"name": name, "year": 0,
            "pt_type": {"Conv": {"fs": fs, "fc": fc,
                                 "transmission": {"eff_interp": v["transmission_efficiency"]},
                                 "dfco_cntrl": dfco, "alt_eff": 1.0}},
            "chassis": chassis, "mass_kilograms": v["mass_kg"],
            "pwr_aux_base_watts": v["aux_power_w"], "save_interval": 1}


# ---- the files ------------------------------------------------------------------------------
def vehicle_comments(v: dict, source: str) -> list[str]:
    """vehicle.yaml's header: where each value came from and what FASTSim drops."""
    lines = [f"FASTSim-3 conventional vehicle written by busmap fastsim from {source}.",
             "Load it with fastsim.Vehicle.from_file('vehicle.yaml'); run_fastsim.py beside it "
             "drives cycle.csv.", "",
             f"fc: rated {v['rated_power_w'] / 1e3:.1f} kW (the .vfld's peak power "
             f"{v['full_load_peak_power_w'] / 1e3:.1f} kW, or what the trace asks through "
             "one efficiency if more);", "  efficiency over output power / rated power: "
             "fuel power fitted by least squares on the identified", "  fuel map at the "
             f"{v['recorded_points']} firing operating points of this drive (the powers where it "
             "burns its fuel weigh most);",
             "  pwr_idle_fuel = the map at idle speed and 0 N m "
             f"({v['idle_fuel_w'] / 1e3:.2f} kW).",
             f"transmission: {v['transmission_efficiency']:.4f} = positive wheel work / positive "
             "pump work of busmap's model on this drive.",
             f"pwr_aux_base: {v['aux_power_w']:.0f} W, busmap's auxiliaries' mean while fuelled.",
             f"chassis: mass {v['mass_kg']:.0f} kg; c_rr and drag_coef carry busmap's f, k, w, "
             f"Cd at FASTSim's constant air density {FASTSIM_AIR_DENSITY_KG_PER_M3} kg/m3;",
             "  wheel inertia carries busmap's rotating-mass factor e.",
             f"dfco: fuel cut while decelerating without tractive power above "
             f"{v['dfco']['speed_m_per_s']:.2f} m/s: as long as busmap's", "  model of the bus "
             f"cuts its fuel on this drive ({v['dfco']['busmap_fuel_cut_s']:.0f} s while moving).",
             "",
             "What FASTSim-3 cannot represent (its cost in fuel on this drive: fastsim.json):"]
    lines += [f"  - {key}: {text}" for key, text in DROPPED.items()]
    return lines


def write_vehicle_yaml(doc: dict, comments: list[str], path: Path) -> None:
    import yaml

    head = "".join(f"# {line}\n".replace("# \n", "#\n") for line in comments)
    path.write_text(head + yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")


def write_cycle_csv(cycle, path: Path) -> None:
    """FASTSim-3's cycle CSV: time, speed and grade columns only (its reader denies any
    other column and comment lines)."""
    pl.DataFrame({"time_seconds": cycle.time_s, "speed_meters_per_second": cycle.speed_m_per_s,
                  "grade": np.nan_to_num(cycle.grade)}).write_csv(path, float_precision=6)


def fastsim_python(cfg: dict, override: str | None) -> tuple[str | None, str]:
    """The interpreter that runs FASTSim: ``--python``, else ``[fastsim] python``, else this
    one when it has ``fastsim``; (None, why) when there is none."""
    chosen = override or cfg["python"]
    if chosen:
        found = shutil.which(chosen)
        return (found, "") if found else (None, f"{chosen}: no such interpreter")
    if importlib.util.find_spec("fastsim") is None:
        return None, "fastsim is not installed (pip install 'busmap[fastsim]')"
    return sys.executable, ""


def run_fastsim(python: str, dest: Path, timeout_s: float) -> dict:
    """FASTSim-3 on ``dest`` in its own interpreter (``-I``: no busmap on its path)."""
    res = subprocess.run([python, "-I", str(dest / "run_fastsim.py"), str(dest)],
                         capture_output=True, text=True, timeout=timeout_s)
    if res.returncode != 0:
        tail = [line for line in res.stderr.splitlines() if line.strip()
                and not line.lstrip()[:1].isdigit() and not line.lstrip().startswith("at ")]
        raise BusmapError(f"FASTSim-3 did not run {dest / 'vehicle.yaml'} on "
                          f"{dest / 'cycle.csv'}:\n" + "\n".join(tail[-12:]))
    return json.loads(res.stdout)


# ---- what the reductions cost ---------------------------------------------------------------
def reduction_costs(v: dict, sim: pl.DataFrame, p_rec: np.ndarray, f_rec: np.ndarray,
                    rec_dt_s: float, dt_s: float, k_s_per_m: float) -> dict:
    """What FASTSim's forms cost before FASTSim runs, g unless named (+: more fuel):

    * ``fuel_map_2d_recorded_points_g`` — the curve against the map on the recorded points it
      was fitted on (about 0: the fit keeps their total), and the points' RMS scatter
      about it (``fuel_map_2d_point_rms_pct``, % of their mean fuel): the engine speed
      FASTSim does not know;
    * ``fuel_map_2d_busmap_run_g`` — the same curve on busmap's run of the drive;
    * ``road_load_linear_term_g`` — the work the k v split leaves over, at the drive's mean
      efficiency through the transmission."""
    args = (v["rated_power_w"], v["power_grid_fractions"], v["efficiency"], v["idle_fuel_w"])
    p_sim, f_sim, _, fuelled = _simulated_points(sim, v["lhv_j_per_g"])
    speed = sim["speed_m_per_s"].to_numpy()
    a_n, b_n = v["linear_term_split_n"]
    c = v["mass_kg"] * G_M_PER_S2 * k_s_per_m
    left_j = np.sum(np.where(speed > 0.5, (a_n + b_n * speed ** 2 - c * speed) * speed, 0.0)) * dt_s
    curve_rec = converter_fuel_w(p_rec, *args)
    return {
        "fuel_map_2d_point_rms_pct": float(100 * np.sqrt(np.mean((curve_rec - f_rec) ** 2))
                                           / np.mean(f_rec)),
        "fuel_map_2d_recorded_points_g": float((np.sum(curve_rec) - np.sum(f_rec)) * rec_dt_s
                                               / v["lhv_j_per_g"]),
        "fuel_map_2d_busmap_run_g": float((np.sum(converter_fuel_w(p_sim[fuelled], *args))
                                           - np.sum(f_sim[fuelled])) * dt_s / v["lhv_j_per_g"]),
        "road_load_linear_term_g": float(left_j / (v["transmission_efficiency"]
                                                   * np.sum(p_rec) / np.sum(f_rec))
                                         / v["lhv_j_per_g"]),
    }


def difference_by_regime(v: dict, sim: pl.DataFrame, steps: pl.DataFrame, dt_s: float) -> dict:
    """FASTSim − busmap fuel, g, step by step on the same trace, split by what each model
    does there; the parts sum to the whole difference. FASTSim's row i is the step that
    ends at i, busmap's the one that starts there.

    * ``traction_fuel_map_2d_g`` — both fire with tractive power: the curve against the map
      at busmap's operating points;
    * ``traction_crank_power_g`` — ... FASTSim's own crank power there against busmap's
      (one driveline efficiency, a constant auxiliary power, no engine inertia, the road
      load's forms);
    * ``fired_without_traction_g`` — both fire, no tractive power (idle, stops, coasting
      below the DFCO speed): the curve at the auxiliary power and the idle floor against
      the map at idle speed;
    * ``dfco_where_busmap_fires_g`` / ``fuel_where_busmap_cuts_g`` — where FASTSim's DFCO
      rule and busmap's fuel cut disagree."""
    lhv = v["lhv_j_per_g"]
    args = (v["rated_power_w"], v["power_grid_fractions"], v["efficiency"], v["idle_fuel_w"])
    shift = lambda col: np.append(steps[col].to_numpy()[1:], 0)  # noqa: E731
    n = min(steps.height, sim.height)
    f_fs, on = shift("pwr_fuel_watts")[:n], shift("fc_on").astype(bool)[:n]
    p_map, f_bm, _, fires = (x[:n] for x in _simulated_points(sim, lhv))
    traction = fires & on & (sim["wheel_force_n"].to_numpy()[:n] > 0)
    g = lambda x, m: float(np.sum(x[m]) * dt_s / lhv)  # noqa: E731
    curve = converter_fuel_w(p_map, *args)
    return {"traction_fuel_map_2d_g": g(curve, traction) - g(f_bm, traction),
            "traction_crank_power_g": g(f_fs, traction) - g(curve, traction),
            "fired_without_traction_g": g(f_fs, fires & on & ~traction)
            - g(f_bm, fires & on & ~traction),
            "dfco_where_busmap_fires_g": -g(f_bm, fires & ~on),
            "fuel_where_busmap_cuts_g": g(f_fs, ~fires & on),
            "busmap_beyond_fastsim_steps_g": g(np.asarray(sim["fuel_rate_g_per_h"].to_numpy()[n:]
                                                          * lhv / 3600.0), slice(None))}


# ---- the command ----------------------------------------------------------------------------
def _pct(a: float | None, b: float) -> float | None:
    return None if a is None or not b else 100.0 * (a - b) / b


def export(out: Path, dest: Path, settings, *, python: str | None = None) -> dict:
    """Write ``dest``/vehicle.yaml, cycle.csv, run_fastsim.py and fastsim.json from the run
    folder ``out``; run FASTSim-3 on them when an interpreter has it. Returns fastsim.json."""
    cfg = settings.section("fastsim")
    bus, drive, sim = load_run(out, settings, cfg)
    aligned_path = out / "aligned.parquet"
    aligned = pl.read_parquet(aligned_path)
    cycle = drive.cycle.resample(cfg["dt_s"])
    v = fit(bus, drive, sim, aligned, cfg, aligned_path, cycle)
    dest.mkdir(parents=True, exist_ok=True)
    write_vehicle_yaml(vehicle_document(bus.name, v, cfg, cfg["dt_s"]),
                       vehicle_comments(v, f"{out.name}/bus.toml and its maps"),
                       dest / "vehicle.yaml")
    write_cycle_csv(cycle, dest / "cycle.csv")
    shutil.copyfile(RUNNER, dest / "run_fastsim.py")
    doc = report(out, bus, drive, sim, aligned, v, cfg, len(cycle))
    py, why = fastsim_python(cfg, python)
    if py is None:
        doc["fastsim"] = {"ran": False, "reason": why}
    else:
        doc["fastsim"] = {"ran": True, **run_fastsim(py, dest, cfg["timeout_s"])}
        doc["fuel_g"]["fastsim"] = doc["fastsim"]["fuel_g"]
        doc["files"].append("fastsim_steps.csv")
        doc["fastsim_minus_busmap_by_regime_g"] = difference_by_regime(
            v, sim, pl.read_csv(dest / "fastsim_steps.csv"), cfg["dt_s"])
    f = doc["fuel_g"]
    doc["difference_pct"] = {
        "fastsim_vs_measured": _pct(f["fastsim"], f["measured"]),
        "fastsim_vs_busmap_simulate": _pct(f["fastsim"], f["busmap_simulate"]),
        "busmap_simulate_vs_measured": _pct(f["busmap_simulate"], f["measured"])}
    (dest / REPORT).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return doc


def report(out: Path, bus, drive, sim: pl.DataFrame, aligned: pl.DataFrame, v: dict, cfg: dict,
           samples: int) -> dict:
    """fastsim.json before FASTSim runs: the values, what was dropped and what it costs, the
    measured fuel (LFE SPN 183) and busmap's on the same trace."""
    from identification.roadload_fuel import cumulative_fuel_g

    t = aligned["time_s"].cast(pl.Float64).to_numpy()
    p_rec, f_rec, _ = recorded_points(aligned, bus.engine, bus.lhv_j_per_g, out / "aligned.parquet")
    measured, bridged = cumulative_fuel_g(drive.time_s, drive.measured_fuel_g_per_h)
    return {"run": str(out), "files": ["vehicle.yaml", "cycle.csv", "run_fastsim.py"],
            "vehicle": v, "dropped": DROPPED,
            "cycle": {"samples": samples, "dt_s": cfg["dt_s"], "grade_source": drive.grade_source,
                      "gears": "recorded (ETC2/ETC1)" if cfg["recorded_gears"]
                      else "bus.toml's shift schedule"},
            "reduction_costs": reduction_costs(v, sim, p_rec, f_rec, float(np.median(np.diff(t))),
                                               cfg["dt_s"], bus.road.k_s_per_m),
            "fuel_g": {"measured": float(measured[-1]), "fastsim": None,
                       "busmap_simulate": float(np.sum(sim["fuel_rate_g_per_h"].to_numpy())
                                                * cfg["dt_s"] / 3600.0)},
            "measured_fuel_bridged_samples": bridged, "notes": list(drive.notes)}


def summary(doc: dict) -> str:
    """fastsim.json as a few lines: the three fuels side by side."""
    f, d = doc["fuel_g"], doc["difference_pct"]
    lines = [f"fastsim: {doc['run']} as a FASTSim-3 conventional vehicle",
             f"  fuel measured         {f['measured']:9.1f} g",
             f"  fuel busmap simulate  {f['busmap_simulate']:9.1f} g "
             f"({d['busmap_simulate_vs_measured']:+.2f} % of measured)"]
    if f["fastsim"] is None:
        lines.append(f"  FASTSim-3 not run: {doc['fastsim']['reason']}")
    else:
        lines.append(f"  fuel FASTSim-3 {doc['fastsim']['fastsim_version']:7}{f['fastsim']:9.1f} g "
                     f"({d['fastsim_vs_measured']:+.2f} % of measured, "
                     f"{d['fastsim_vs_busmap_simulate']:+.2f} % of busmap)")
    costs = doc["reduction_costs"]
    lines.append("  the 1-D efficiency on the drive's points: "
                 f"{costs['fuel_map_2d_point_rms_pct']:.1f} % RMS scatter, "
                 f"{costs['fuel_map_2d_busmap_run_g']:+.1f} g on busmap's run")
    parts = doc.get("fastsim_minus_busmap_by_regime_g") or {}
    if parts:
        lines.append("  FASTSim - busmap by regime: " + ", ".join(
            f"{k[:-2].replace('_', ' ')} {val:+.1f} g" for k, val in parts.items() if val))
    return "\n".join(lines)
