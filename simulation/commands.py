"""``busmap cycle``, ``busmap simulate``, ``busmap sort``, ``busmap study shift``.

Settings come from pipeline.toml ``[simulation]`` (bus file, time step, driver gains, study
settings); the command line overrides the bus file and a few choices.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from acquisition.errors import BusmapError, InputError
from acquisition.settings import Settings

SORT_NAMES = {"sort1": 1, "sort2": 2, "sort3": 3}


# ---- shared ---------------------------------------------------------------------------------
def _settings(args):
    settings = Settings.load(args.config)
    return settings, settings.section("simulation")


def _bus(args, settings, cfg):
    from simulation.bus import load_bus

    path = args.bus if getattr(args, "bus", None) else settings.resolve(cfg["bus"])
    return load_bus(path)


def _driver(cfg):
    from simulation.driver import DriverParameters

    try:
        return DriverParameters(**cfg["driver"])
    except TypeError as exc:
        raise BusmapError(f"[simulation.driver] in pipeline.toml: {exc}") from None


def _effects(text: str | None):
    if text is None:
        return None
    return {name.strip() for name in text.split(",") if name.strip()}


def _load_cycle(spec: str, dt_s: float):
    """A SORT name (sort1/2/3) or a CSV trace; returns (cycle, mass_kg or None)."""
    from simulation.cycles import read_cycle_csv, sort_cycle

    key = spec.lower().replace(" ", "").replace("_", "")
    if key in SORT_NAMES:
        return sort_cycle(SORT_NAMES[key], dt_s), None
    path = Path(spec)
    if not path.is_file():
        raise InputError("no such cycle file (or use sort1, sort2, sort3)", path=path)
    return read_cycle_csv(path), _trace_mass_kg(path)


def _trace_mass_kg(path: Path) -> float | None:
    """Median of a ``mass_kg`` column of a trace CSV (as ``busmap cycle --from-recording``
    writes), or None."""
    import polars as pl

    try:
        table = pl.read_csv(path, comment_prefix="#", infer_schema_length=1000)
    except Exception:  # noqa: BLE001 - a trace without a readable header simply has no mass
        return None
    if "mass_kg" not in table.columns:
        return None
    mass = table["mass_kg"].cast(pl.Float64, strict=False).drop_nulls().drop_nans()
    return float(mass.median()) if len(mass) else None


def _progress(text: str) -> None:
    print(f"  {text} ...", file=sys.stderr, flush=True)


# ---- busmap cycle ---------------------------------------------------------------------------
def cycle_command(sub) -> None:
    p = sub.add_parser("cycle", help="build or describe a drive cycle (SORT 1/2/3, CSV trace, "
                                     "a decoded recording)",
                       description="Build a drive cycle (sort1, sort2, sort3), describe a speed "
                                   "trace CSV (time s, speed km/h[, grade %]), or build the "
                                   "trace of a decoded recording.")
    p.add_argument("cycle", nargs="?", help="sort1, sort2, sort3 or a trace CSV")
    p.add_argument("--from-recording", type=Path, metavar="DECODED_DIR",
                   help="folder of `busmap decode` tables: speed from CCVS (or VDS), mass "
                        "from VW axle weights, grade from VDS pitch, and the channels "
                        "parasitic_power_w (EEC3 SPN 2978 x EC1 SPN 544 x EEC1 speed) and "
                        "ambient_temp_degc (AMB)")
    p.add_argument("--road", type=Path, metavar="ROAD_PARQUET",
                   help="with --from-recording: the grade from this road.parquet (busmap road: "
                        "time_s, grade from GPS and an elevation model) instead of VDS pitch")
    p.add_argument("-o", "--output", type=Path, help="write the cycle as CSV")
    p.add_argument("--json", action="store_true", help="print the statistics as JSON")
    p.set_defaults(func=run_cycle)


def run_cycle(args) -> int:
    from simulation.cycles import write_cycle_csv

    settings, cfg = _settings(args)
    if (args.cycle is None) == (args.from_recording is None):
        raise BusmapError("give a cycle (sort1, sort2, sort3, a CSV) or --from-recording DIR")
    mass = None
    if args.road is not None and args.from_recording is None:
        raise BusmapError("--road goes with --from-recording DIR")
    if args.from_recording is not None:
        cycle, mass, report = trace_from_recording(
            args.from_recording, cfg["recording"]["dt_s"],
            cfg["recording"]["max_abs_acceleration_m_per_s2"],
            speed_smoothing_s=cfg["recording"]["speed_smoothing_s"], road=args.road)
        for line in report:
            print(line, file=sys.stderr)
    else:
        cycle, mass = _load_cycle(args.cycle, cfg["dt_s"])
    stats = cycle.stats()
    if mass is not None:
        stats["mass_kg"] = mass
    if cycle.rejected_rows:
        stats["rejected_rows"] = len(cycle.rejected_rows)
    if args.output:
        write_cycle_csv(cycle, args.output)
        print(f"{cycle.name}: {len(cycle)} samples -> {args.output}", file=sys.stderr)
    if args.json:
        print(json.dumps(stats, indent=2))
    else:
        print(_format_stats(stats))
    return 0


def _format_stats(stats: dict) -> str:
    phases = stats["phase_mean_accelerations_m_per_s2"]
    acc = (", ".join(f"{a:.2f}" for a in phases) if len(phases) <= 12 else
           f"{len(phases)} phases, median {np.median(phases):.2f}, max {max(phases):.2f}")
    lines = [f"cycle           {stats['name']}",
             f"distance        {stats['distance_m']:.1f} m",
             f"duration        {stats['duration_s']:.1f} s",
             f"mean speed      {stats['mean_speed_km_per_h']:.2f} km/h (stops included)",
             f"max speed       {stats['max_speed_km_per_h']:.1f} km/h",
             f"idle share      {100 * stats['idle_share']:.1f} %",
             f"accelerations   {acc} m/s² (mean of each acceleration phase)"]
    if "mass_kg" in stats:
        lines.append(f"mass            {stats['mass_kg']:.0f} kg (median of VW axle weights)")
    return "\n".join(lines)


def trace_from_recording(folder: Path, dt_s: float, max_abs_acceleration_m_per_s2: float = 4.0,
                         *, speed_smoothing_s: float | None = None, road: Path | None = None):
    """A :class:`~simulation.cycles.Cycle` from decoded tables: speed (CCVS
    ``wheel_based_speed_km_per_h``, else VDS ``navigation_speed_km_per_h``), grade from
    ``road`` (a road.parquet of ``busmap road``: ``grade`` over ``time_s``, the decoded
    clock) when given, else VDS pitch (0 without it), and the
    bus mass (median over time of the summed VW ``axle_weight_kg``, or None).

    ``speed_smoothing_s``: the speed is averaged over a centred window this long (sensor
    noise and the 1/256 km/h quantisation of SPN 84, differentiated at 10 Hz, are an
    acceleration noise a driver model would follow, pedal and brake pumping), and a sample
    below :data:`~simulation.cycles.STOP_SPEED_M_PER_S` is a stop at 0 m/s (a bus standing
    still, as its wheel-speed sensors read it).

    The cycle carries the measured channels the recording has (:func:`recording_channels`):
    ``parasitic_power_w``, ``ambient_temp_degc`` and ``mass_kg`` (constant, the median).
    Returns (cycle, mass_kg, report lines); null (not-available) samples are dropped and
    counted in the report.
    """
    import polars as pl

    from simulation.cycles import STOP_SPEED_M_PER_S, Cycle, KMH_PER_MS

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("not a folder of decoded tables", path=folder)
    report = []
    for table, column in (("CCVS", "wheel_based_speed_km_per_h"),
                          ("VDS", "navigation_speed_km_per_h")):
        path = folder / f"{table}.parquet"
        if path.is_file():
            frame = pl.read_parquet(path, columns=["timestamp_s", column])
            break
    else:
        raise InputError("no CCVS.parquet or VDS.parquet: the recording has no vehicle speed",
                         path=folder)
    total = frame.height
    frame = frame.drop_nulls().drop_nans().sort("timestamp_s").unique("timestamp_s", keep="first",
                                                                       maintain_order=True)
    report.append(f"{path.name}: {frame.height} of {total} speed samples used "
                  f"({total - frame.height} not available or repeated)")
    if frame.height < 2:
        raise InputError(f"{column}: fewer than two speed samples", path=path)
    t = frame["timestamp_s"].to_numpy()
    speed = frame[column].to_numpy() / KMH_PER_MS
    keep = plausible_speed(t, speed, max_abs_acceleration_m_per_s2)
    report.append(f"{path.name}: {int((~keep).sum())} speed samples rejected as implausible "
                  f"(more than {max_abs_acceleration_m_per_s2:g} m/s² from their neighbours' median)")
    t, speed = t[keep], speed[keep]
    mass = _recording_mass_kg(folder, report)
    channels = recording_channels(folder, t, report)
    if mass is not None:
        channels["mass_kg"] = np.full(t.shape, mass)
    grade = (_road_grade(Path(road), t, report) if road is not None
             else _recording_grade(folder, t, report))
    cycle = Cycle(t - t[0], speed, grade, speed < STOP_SPEED_M_PER_S,
                  f"{folder.name} ({table})", channels=channels).resample(dt_s)
    if speed_smoothing_s:
        cycle = smooth_speed(cycle, speed_smoothing_s)
        report.append(f"speed averaged over {speed_smoothing_s:g} s; below "
                      f"{STOP_SPEED_M_PER_S:g} m/s a stop at 0 m/s")
    return cycle, mass, report


def smooth_speed(cycle, window_s: float):
    """The cycle with its speed averaged over a centred window of ``window_s`` (an odd
    number of samples, ends held), and 0 m/s with the stop flag below
    :data:`~simulation.cycles.STOP_SPEED_M_PER_S`. Units: s, m/s."""
    from dataclasses import replace

    from simulation.cycles import STOP_SPEED_M_PER_S

    dt = float(np.median(np.diff(cycle.time_s)))
    half = max(0, int(round(window_s / dt)) // 2)
    v = cycle.speed_m_per_s
    if half:
        pad = np.pad(v, half, mode="edge")
        v = np.convolve(pad, np.full(2 * half + 1, 1.0 / (2 * half + 1)), mode="valid")
    stop = v < STOP_SPEED_M_PER_S
    return replace(cycle, speed_m_per_s=np.where(stop, 0.0, v), stop=stop)


def _main_source(frame, column: str):
    """Rows of the source address that sends the most valid ``column`` values (a node that
    sends only "not available" has none), sorted by time."""
    import polars as pl

    good = frame.filter(pl.col(column).is_not_null() & pl.col(column).is_not_nan())
    if good.is_empty():
        return good
    sa = good.group_by("source_address").len().sort("len", descending=True)["source_address"][0]
    return good.filter(pl.col("source_address") == sa).sort("timestamp_s")


def _read(folder: Path, message: str, columns: list[str]):
    import polars as pl

    path = folder / f"{message}.parquet"
    if not path.is_file():
        return None
    have = pl.read_parquet_schema(path)
    missing = [c for c in columns if c not in have]
    if missing:
        raise InputError(f"no column(s) {', '.join(missing)}", path=path)
    return pl.read_parquet(path, columns=["timestamp_s", "source_address", *columns])


def parasitic_power_w(parasitic_loss_pct, reference_torque_nm: float, engine_speed_rpm):
    """The auxiliaries' power the engine controller reports, W: SAE J1939-71 SPN 2978
    "estimated engine parasitic losses" (% of the reference torque, SPN 544 of EC1) ×
    reference torque × ω, ω = 2π n / 60 (n: SPN 190, rpm)."""
    return (np.asarray(parasitic_loss_pct, float) / 100.0 * reference_torque_nm
            * np.asarray(engine_speed_rpm, float) * 2.0 * np.pi / 60.0)


def recording_channels(folder: Path, t: np.ndarray, report: list[str]) -> dict[str, np.ndarray]:
    """Measured channels of a decoded recording at times ``t`` (the decoded clock, s):
    ``parasitic_power_w`` (:func:`parasitic_power_w` from EEC3, EC1 and EEC1) and
    ``ambient_temp_degc`` (AMB SPN 171); each is linear between its valid samples and left
    out (with a report line saying why) when the recording lacks what it needs."""
    out: dict[str, np.ndarray] = {}
    eec3 = _read(folder, "EEC3", ["est_parasitic_loss_pct"])
    ec1 = _read(folder, "EC1", ["reference_engine_torque_nm"])
    eec1 = _read(folder, "EEC1", ["engine_speed_rpm"])
    missing = [m for m, f in (("EEC3", eec3), ("EC1", ec1), ("EEC1", eec1)) if f is None]
    if missing:
        report.append(f"{', '.join(missing)}: absent, no parasitic_power_w channel")
    else:
        loss = _main_source(eec3, "est_parasitic_loss_pct")
        ref = _main_source(ec1, "reference_engine_torque_nm")
        speed = _main_source(eec1, "engine_speed_rpm")
        if loss.height < 2 or ref.is_empty() or speed.height < 2:
            report.append("EEC3/EC1/EEC1: too few valid samples, no parasitic_power_w channel")
        else:
            ref_nm = float(ref["reference_engine_torque_nm"].median())
            ts = loss["timestamp_s"].to_numpy()
            n = np.interp(ts, speed["timestamp_s"].to_numpy(), speed["engine_speed_rpm"].to_numpy())
            power = parasitic_power_w(loss["est_parasitic_loss_pct"].to_numpy(), ref_nm, n)
            out["parasitic_power_w"] = np.interp(t, ts, power)
            report.append(f"EEC3.parquet: {loss.height} of {eec3.height} parasitic-loss samples "
                          f"used (reference torque {ref_nm:g} N m from EC1)")
    amb = _read(folder, "AMB", ["ambient_air_temp_degc"])
    if amb is None:
        report.append("AMB.parquet: absent, no ambient_temp_degc channel")
    else:
        good = _main_source(amb, "ambient_air_temp_degc")
        report.append(f"AMB.parquet: {good.height} of {amb.height} ambient temperatures used")
        if good.height >= 2:
            out["ambient_temp_degc"] = np.interp(t, good["timestamp_s"].to_numpy(),
                                                 good["ambient_air_temp_degc"].to_numpy())
    return out


def plausible_speed(t: np.ndarray, speed_m_per_s: np.ndarray, max_abs_acceleration_m_per_s2: float,
                    half_window: int = 3) -> np.ndarray:
    """True where a speed sample is physically possible: within what ``max_abs_acceleration``
    allows of the median of its ``2 * half_window + 1`` neighbours (a Hampel-type test with a
    physical bound instead of a statistical one: a bus cannot jump 50 km/h in 0.1 s).

    Units: s, m/s, m/s². Rejected samples are dropped by the caller and counted."""
    n = speed_m_per_s.size
    if n < 2 * half_window + 1:
        return np.ones(n, bool)
    pad = np.pad(speed_m_per_s, half_window, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(pad, 2 * half_window + 1)
    median = np.median(windows, axis=1)
    tpad = np.pad(t, half_window, mode="edge")
    span = np.lib.stride_tricks.sliding_window_view(tpad, 2 * half_window + 1)
    reach = max_abs_acceleration_m_per_s2 * (span[:, -1] - span[:, 0]) + 0.5  # +0.5 m/s: sensor noise
    return np.abs(speed_m_per_s - median) <= reach


def _recording_grade(folder: Path, t: np.ndarray, report: list[str]) -> np.ndarray:
    """Grade (rise/run) at times ``t`` from VDS pitch (SPN 583, deg): tan(pitch); 0 without it.

    The pitch a navigation unit reports is noisy; the road stage's grade from GPS and an
    elevation model is the better source once it exists."""
    import polars as pl

    path = folder / "VDS.parquet"
    if not path.is_file():
        report.append("VDS.parquet: absent, grade 0")
        return np.zeros_like(t)
    vds = pl.read_parquet(path, columns=["timestamp_s", "pitch_deg"])
    good = vds.drop_nulls().sort("timestamp_s")
    report.append(f"{path.name}: {good.height} of {vds.height} pitch samples used for the grade")
    if good.height < 2:
        return np.zeros_like(t)
    pitch = np.interp(t, good["timestamp_s"].to_numpy(), good["pitch_deg"].to_numpy())
    return np.tan(np.radians(pitch))


def _road_grade(path: Path, t: np.ndarray, report: list[str]) -> np.ndarray:
    """Grade (rise/run) at times ``t`` from a road.parquet (``busmap road``: the smoothed
    elevation profile's derivative, seed 002 §2.2), linear in ``time_s`` between its rows."""
    import polars as pl

    if not path.is_file():
        raise InputError("no such road.parquet (run `busmap road` first)", path=path)
    try:
        road = pl.read_parquet(path)
    except Exception as err:  # polars raises several types for a damaged file
        raise InputError(f"not a readable parquet table: {err}".splitlines()[0], path=path) from None
    if not {"time_s", "grade"} <= set(road.columns):
        raise InputError("no time_s or grade column: not a road.parquet", path=path)
    good = road.select("time_s", "grade").drop_nulls().drop_nans().sort("time_s")
    if good.height < 2:
        raise InputError("fewer than two grade samples", path=path)
    rt = good["time_s"].to_numpy()
    outside = int(((t < rt[0]) | (t > rt[-1])).sum())
    report.append(f"{path.name}: grade from {good.height} of {road.height} rows"
                  + (f"; {outside} samples outside its time span hold its end grade" if outside
                     else ""))
    return np.interp(t, rt, good["grade"].to_numpy())


def _recording_mass_kg(folder: Path, report: list[str]) -> float | None:
    import polars as pl

    path = folder / "VW.parquet"
    if not path.is_file():
        report.append("VW.parquet: absent, no mass from the recording")
        return None
    vw = pl.read_parquet(path, columns=["timestamp_s", "axle_location", "axle_weight_kg"])
    good = vw.drop_nulls()
    report.append(f"{path.name}: {good.height} of {vw.height} axle weights used")
    if good.is_empty():
        return None
    # Each axle reports in turn: hold each one's last value and sum across axles per second.
    per_second = (good.with_columns((pl.col("timestamp_s").floor()).alias("second"))
                  .group_by(["second", "axle_location"]).agg(pl.col("axle_weight_kg").last())
                  .group_by("second").agg(pl.col("axle_weight_kg").sum(),
                                          pl.col("axle_location").n_unique().alias("axles")))
    axles = per_second["axles"].max()
    full = per_second.filter(pl.col("axles") == axles)
    return float(full["axle_weight_kg"].median())


# ---- busmap simulate ------------------------------------------------------------------------
def simulate_command(sub) -> None:
    p = sub.add_parser("simulate", help="drive a cycle with a bus model",
                       description="Simulate a bus (TOML with its map files) on a cycle; print "
                                   "the summary, write one row per step as parquet.")
    p.add_argument("--bus", type=Path, help="bus TOML (default: [simulation] bus)")
    p.add_argument("--cycle", required=True, help="sort1, sort2, sort3 or a trace CSV")
    p.add_argument("--mode", choices=("forward", "backward"), help="default: [simulation] mode")
    p.add_argument("--effects", help="comma-separated effects on (default: the bus's); "
                                     "alternator,fan,aircon,air_compressor,steering,ambient")
    p.add_argument("--seed", type=int, default=None, help="seed of the random phases")
    p.add_argument("-o", "--output", type=Path, help="result parquet (summary beside it as "
                                                     "<name>.summary.json)")
    p.set_defaults(func=run_simulate)


def run_simulate(args) -> int:
    from simulation.vehicle import simulate

    settings, cfg = _settings(args)
    bus = _bus(args, settings, cfg)
    cycle, mass = _load_cycle(args.cycle, cfg["dt_s"])
    if mass is not None:
        bus = bus.with_mass(mass)
        print(f"mass {mass:.0f} kg from the trace", file=sys.stderr)
    df, summary = simulate(bus, cycle, mode=args.mode or cfg["mode"],
                           effects=_effects(args.effects), seed=args.seed,
                           driver=_driver(cfg), dt_s=cfg["dt_s"])
    print(format_summary(summary))
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        df.write_parquet(args.output)
        side = args.output.with_suffix(".summary.json")
        side.write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
        print(f"\n{df.height} rows -> {args.output}; summary -> {side}")
    return 0


def format_summary(s) -> str:
    """A SimulationSummary as a short text block."""
    mj = lambda j: f"{j / 1e6:8.3f} MJ"  # noqa: E731
    lines = [f"{s.cycle} ({s.mode}), effects: {', '.join(s.effects) or 'none'}",
             f"  fuel          {s.fuel_l:.3f} l = {s.fuel_l_per_100km:.1f} l/100 km",
             f"  distance      {s.distance_m:.0f} m in {s.duration_s:.0f} s, "
             f"mean {s.mean_speed_km_per_h:.2f} km/h, max speed error "
             f"{s.max_speed_error_km_per_h:.2f} km/h",
             f"  fuel energy   {mj(s.fuel_energy_j)}, indicated {mj(s.indicated_work_j)} "
             f"(η_i {s.indicated_efficiency:.3f})"]
    for key in ("friction_work_j", "aux_work_j", "engine_inertia_work_j", "converter_loss_j",
                "gearbox_loss_j", "axle_loss_j", "rolling_work_j", "aero_work_j",
                "grade_work_j", "kinetic_work_j", "service_brake_work_j"):
        lines.append(f"    {key[:-2].replace('_', ' '):22} {mj(getattr(s, key))}")
    lines.append(f"  balance residual {s.closure_relative:.2e} of indicated work; "
                 f"{s.gear_shifts} shifts")
    lines.extend(f"  note: {n}" for n in s.notes)
    return "\n".join(lines)


# ---- busmap sort ----------------------------------------------------------------------------
def sort_command(sub) -> None:
    p = sub.add_parser("sort", help="fuel in l/100 km and mean speed on SORT 1/2/3",
                       description="Drive SORT 1, 2 and 3 (UITP) with a bus; a table, and JSON.")
    p.add_argument("--bus", type=Path, help="bus TOML (default: [simulation] bus)")
    p.add_argument("--mode", choices=("forward", "backward"), help="default: [simulation] mode")
    p.add_argument("--effects", help="comma-separated effects on (default: the bus's)")
    p.add_argument("-o", "--output", type=Path, help="write the JSON here (else print it)")
    p.set_defaults(func=run_sort)


def run_sort(args) -> int:
    from simulation.studies import format_sort_table, sort_study

    settings, cfg = _settings(args)
    bus = _bus(args, settings, cfg)
    rows = sort_study(bus, tuple(cfg["sort"]["cycles"]), mode=args.mode or cfg["mode"],
                      effects=_effects(args.effects), driver=_driver(cfg), dt_s=cfg["dt_s"],
                      progress=_progress)
    print(f"bus {bus.name} ({bus.source.get('bus', '')})")
    print(format_sort_table(rows))
    result = {"bus": bus.name, "mode": args.mode or cfg["mode"], "cycles": rows}
    text = json.dumps(result, indent=2)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
        print(f"JSON -> {args.output}")
    else:
        print(text)
    return 0


# ---- busmap study ---------------------------------------------------------------------------
def study_command(sub) -> None:
    p = sub.add_parser("study", help="studies on the bus model (shift: upshift-speed sweep)",
                       description="Studies on the bus model.")
    kinds = p.add_subparsers(dest="study", metavar="STUDY", required=True)
    s = kinds.add_parser("shift", help="sweep the upshift speed on SORT 1: fuel vs acceleration",
                         description="Sweep the full-pedal upshift speed (pipeline.toml "
                                     "[simulation.study.shift]); pick the lowest-fuel speed "
                                     "that still meets the cycle's acceleration.")
    s.add_argument("--bus", type=Path, help="bus TOML (default: [simulation] bus)")
    s.add_argument("-o", "--output", type=Path, required=True, help="folder for JSON and PNG")
    s.set_defaults(func=run_shift_study)
    h = kinds.add_parser("hybrid", help="ultracapacitor parallel hybrid: DP fuel bound over a "
                                        "design sweep, and ECMS",
                         description="Best possible fuel (dynamic programming) of a parallel "
                                     "hybrid built on the bus, over the design sweep of "
                                     "pipeline.toml [simulation.study.hybrid]; ECMS beside it.")
    h.add_argument("--bus", type=Path, help="bus TOML (default: [simulation] bus)")
    h.add_argument("--cycle", help="sort1/2/3, a trace CSV or a decoded recording folder "
                                   "(default: [simulation.study.hybrid] cycle)")
    h.add_argument("-o", "--output", type=Path, required=True,
                   help="folder for sweep.csv, hybrid.json, traces and PNG")
    h.set_defaults(func=run_hybrid_study)


def run_shift_study(args) -> int:
    from simulation.studies import (AccelerationRule, format_shift_table, shift_study,
                                    upshift_speeds, write_shift_study)

    settings, cfg = _settings(args)
    bus = _bus(args, settings, cfg)
    sc = cfg["study"]["shift"]
    cycle, _ = _load_cycle(sc["cycle"], cfg["dt_s"])
    rule = AccelerationRule(sc["speed_tolerance_km_per_h"], sc["time_tolerance_s"],
                            sc["max_speed_error_km_per_h"])
    speeds = upshift_speeds(sc["upshift_from_rpm"], sc["upshift_to_rpm"], sc["upshift_step_rpm"])
    study = shift_study(bus, speeds, cycle, rule, driver=_driver(cfg), dt_s=cfg["dt_s"],
                        progress=_progress)
    study["bus"] = bus.name
    files = write_shift_study(study, args.output)
    print(format_shift_table(study))
    chosen = study["chosen_upshift_speed_rpm"]
    print(f"\nchosen upshift speed: {chosen:g} rpm" if chosen is not None
          else "\nno upshift speed meets the acceleration rule")
    print(f"JSON -> {files['json']}\nplot -> {files['plot']}")
    return 0


def run_hybrid_study(args) -> int:
    import math

    from simulation.hybrid import load_motor
    from simulation.hybrid_study import StudySettings, format_table, study, write_study

    settings, cfg = _settings(args)
    bus = _bus(args, settings, cfg)
    hc = cfg["study"]["hybrid"]
    st = StudySettings.from_section(hc)
    spec = args.cycle or hc["cycle"]
    if Path(spec).is_dir():
        rc = cfg["recording"]
        cycle, mass, _ = trace_from_recording(Path(spec), rc["dt_s"],
                                              rc["max_abs_acceleration_m_per_s2"],
                                              speed_smoothing_s=rc["speed_smoothing_s"])
    else:
        cycle, mass = _load_cycle(spec, st.dt_s)
        if spec.lower().replace(" ", "").replace("_", "") in SORT_NAMES:
            cycle = cycle.repeat(max(1, math.ceil(hc["minutes"] * 60.0 / cycle.duration_s)))
    if mass is not None:
        bus = bus.with_mass(mass)
    result = study(bus, cycle, load_motor(settings.resolve(hc["motor"])), st,
                   progress=_progress)
    files = write_study(result, args.output)
    print(format_table(result))
    print("\n".join(f"{k} -> {v}" for k, v in files.items()))
    return 0
