"""Issue 18's benchmark: identification and the gap workflow on a family of random truth
buses (`busmap synth --random-bus SEED`, simulation/random_bus.py), each a fixed seed, the
drive seed fixed (DRIVE_SEED), the same pipeline.toml. Per bus, jobs of `busmap synth` then
`busmap gap REC -o OUT` (which runs the identification first):

* **control** (``--known all``: nothing hidden), always run. The gap's baseline
  |cumulative fuel error| (goal ≤ 1.5 %) and whether it added nothing (goal: in ≥ 90 % of the
  buses); its fuel-rate RMSE over the truth floor — the truth bus itself (OUT/rec/bus/bus.toml)
  driving the same recorded drive through the gap's own simulation and RMSE
  (identification/gap.py build_drive, evaluate) — goal ≤ 1.3× (beside it, as diagnoses: the
  truth bus on the true grade, and the LFE noise floor, the truth trace's own fuel through
  the gap's sensor view). The identification against
  the truth: road-load force at 20/40/60 km/h (roadload.json) within 5 % of the truth bus's
  at its air density; each gear's driveline efficiency (gear × axle) within 2 %; μ(ν) RMSE
  ≤ 0.05 against truth.vtcc or the converter said not identified with a reason; full load
  within 3 % where the data support it; the fuel map at the visited points, median ≤ 1 %,
  p95 ≤ 3 % (bench/accuracy.py).
* **hidden effects**, one a job: fan, aircon, air_compressor, alternator (``--known`` all but
  it), grade (``--omit VDS.pitch_deg``, no --dem), mass (``--omit VW --passengers N``). Goals:
  the effect named first (the names of tests/test_gap.py CASES), cumulative fuel error ≥ 3×
  and RMSE ≥ 1.5× smaller. Each effect's true share of the fuel is recorded (the issue sizes
  them at 3-5 %) and a case outside that band is marked, not rescaled: an auxiliary's from the
  truth trace (its power through the truth map's fuel), the grade's from the truth bus
  re-simulated with and without the true grade, the passengers' from the truth fuel of the
  mass job against the control's. Only N is sized: PASSENGER_MASS_SHARE below.

The summary gives per figure the median, the worst and the share of buses within the goal
(and, for the hidden effects, the share among the buses whose effect is in the band). A
stage that exits ≠ 0 (or a figure that cannot be computed) is recorded in its job with the
command and the stderr tail. Settings: pipeline.toml [bench] random_buses_*.

    python bench/bench_random_buses.py [--minutes 40] [--seeds 101,102 | --buses 12]
        [--cases fan,aircon,... | none] [--workers 2] [--keep DIR] [-o OUT.json]
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import subprocess
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.accuracy import converter_accuracy, curves_accuracy, fuel_map_accuracy  # noqa: E402
from bench.common import machine, save  # noqa: E402

BUSMAP = [sys.executable, "-m", "acquisition.cli"]
DRIVE_SEED = 11                  # tests/test_gap.py's
AUXILIARIES = ("alternator", "fan", "aircon", "air_compressor", "steering")
#: case -> (auxiliary left out of --known, --omit, effects that count as named first)
CASES = {"control": (None, None, []),
         "fan": ("fan", None, ["cooling_fan"]),
         "aircon": ("aircon", None, ["aircon_compressor"]),
         "air_compressor": ("air_compressor", None, ["air_compressor"]),
         "alternator": ("alternator", None, ["alternator_load"]),
         "grade": (None, "VDS.pitch_deg", ["road_grade"]),
         "mass": (None, "VW", ["passenger_mass", "vehicle_mass"])}
#: The mass job's --passengers N: the walk 0..N has the mean N/2, so the passengers weigh this
#: share of the bus's mass on average (~2/3 of a city bus's fuel scales with mass: 3-5 %).
PASSENGER_MASS_SHARE = 0.06
SHARE_BAND_PCT = (3.0, 5.0)
RAD_S_PER_RPM = math.pi / 30.0


# ---- one job: synth, gap, figures ---------------------------------------------------------
def _busmap(*args) -> dict | None:
    """Run a busmap command; None if it exits 0, else what failed."""
    argv = [*BUSMAP, *map(str, args)]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True)
    if done.returncode == 0:
        return None
    return {"command": " ".join(argv), "returncode": done.returncode,
            "stderr_tail": done.stderr[-2000:]}


def passengers(seed: int) -> int:
    from acquisition.settings import Settings
    from simulation.random_bus import draw_bus

    settings = Settings.load(REPO / "pipeline.toml")
    mass = draw_bus(seed, settings)["bus"]["vehicle"]["mass_kg"]
    return round(2 * PASSENGER_MASS_SHARE * mass / settings.get("synth.passenger_mass_kg"))


def commands(seed: int, case: str, minutes: float, folder: Path) -> dict:
    hidden, omit, _ = CASES[case]
    known = "all" if hidden is None else ",".join(a for a in AUXILIARIES if a != hidden)
    return {"synth": ["synth", "--random-bus", seed, "--seed", DRIVE_SEED, "--minutes", minutes,
                      "--no-log", "-o", folder / "rec", "--known", known, "--passengers",
                      passengers(seed) if case == "mass" else 0,
                      *(["--omit", omit] if omit else [])],
            "gap": ["gap", folder / "rec" / "recording.mcap", "-o", folder / "out"]}


def job(seed: int, case: str, minutes: float, folder: Path) -> dict:
    """One (bus, case): the commands, then the figures; failures recorded, never raised."""
    folder = Path(folder) / case
    result = {"seed": seed, "case": case, "timings_s": {}}
    start = time.perf_counter()
    for name, argv in commands(seed, case, minutes, folder).items():
        t = time.perf_counter()
        failed = _busmap(*argv)
        result["timings_s"][name] = round(time.perf_counter() - t, 1)
        if failed:
            result["failed"] = failed
            break
    else:
        t = time.perf_counter()
        try:
            result.update(figures(case, folder))
        except Exception:  # a missing stage output: record it, the bench goes on
            result["failed"] = {"command": f"figures of {folder}",
                                "stderr_tail": traceback.format_exc()[-2000:]}
        result["timings_s"]["figures"] = round(time.perf_counter() - t, 1)
    result["timings_s"]["total"] = round(time.perf_counter() - start, 1)
    return result


def figures(case: str, folder: Path) -> dict:
    rec, out = folder / "rec", folder / "out"
    report = json.loads((out / "gap_report.json").read_text(encoding="utf-8"))
    log = json.loads((out / "run_log.json").read_text(encoding="utf-8"))
    trace = pl.read_parquet(rec / "truth_trace.parquet", columns=["time_s", "fuel_rate_g_per_h"])
    fig = {"gap": gap_figures(report, CASES[case][2]),
           "stages_not_ok": [{k: s.get(k) for k in ("stage", "status", "error")}
                             for s in log["stages"] if s.get("status") != "ok"],
           "truth_fuel_g": float(np.sum(trace["fuel_rate_g_per_h"].to_numpy()
                                        * np.gradient(trace["time_s"].to_numpy())) / 3600.0)}
    if case == "control":
        fig["identification"] = identification_figures(out, rec)
        fig["truth_floor"] = truth_resim(folder)
        fig["truth_floor_true_grade"] = truth_resim(folder, true_grade=True)  # diagnoses
        fig["sensor_floor"] = sensor_floor(folder)
    elif CASES[case][0]:
        fig["share_pct"] = auxiliary_share_pct(rec, CASES[case][0])
    elif case == "grade":
        fig["share_pct"] = grade_share_pct(folder)
    return fig


def gap_figures(report: dict, expected: list[str]) -> dict:
    head = lambda m: {k: round(m[k], 4) for k in ("fuel_rate_rmse_g_per_h",  # noqa: E731
                                                  "cumulative_fuel_error_pct", "r2")}
    b, f = report["baseline"], report["final"]
    steps = [s["effect"] for s in report["steps"]]
    return {"baseline": head(b), "final": head(f), "steps": steps,
            "named_first": bool(steps) and steps[0] in expected,
            "cumulative_shrink": round(abs(b["cumulative_fuel_error_pct"])
                                       / max(abs(f["cumulative_fuel_error_pct"]), 1e-9), 3),
            "rmse_shrink": round(b["fuel_rate_rmse_g_per_h"] / f["fuel_rate_rmse_g_per_h"], 3),
            "verdict": report["verdict"]["kind"], "timings_s": report["timings_s"]}


# ---- the identification against the truth -------------------------------------------------
def identification_figures(out: Path, rec: Path) -> dict:
    return {"road_load": _guarded(roadload_figures, out, rec),
            "converter": _guarded(converter_figures, out, rec),
            "curves": _guarded(curves_accuracy, out, rec),
            "fuel_map": _guarded(lambda *a: fuel_map_accuracy(*a)["busmap"], out, rec)}


def roadload_figures(out: Path, rec: Path) -> dict:
    """roadload.json's force at 20/40/60 km/h against the truth bus's R(v) at its air
    density, and each gear's driveline efficiency against its gear × axle efficiency (the
    drive's one η against the mean gear's × the axle's when no gear has its own), %."""
    from identification.roadload_structure import road_load_force_n
    from simulation.bus import load_bus

    doc = json.loads((out / "roadload" / "roadload.json").read_text())["identified"]
    bus = load_bus(rec / "bus" / "bus.toml")
    r, part, gb = bus.road, doc["road_load"], bus.gearbox
    force = {f"{row['speed_km_per_h']:g}": round((row["force_n"] / float(road_load_force_n(
        row["speed_km_per_h"] / 3.6, r.mass_kg, r.f, r.k_s_per_m, r.w_s2_per_m2,
        r.cd * r.frontal_area_m2, bus.ambient.air_density_kg_per_m3)) - 1) * 100, 3)
        for row in doc["road_load_force_n"]}
    eta = {g: round((row["value"] / (gb.efficiencies[int(g) - 1] * gb.axle_efficiency) - 1)
                    * 100, 3) for g, row in part["driveline_efficiency_per_gear"].items()}
    true_eta = float(np.mean(gb.efficiencies)) * gb.axle_efficiency
    drive = round((part["driveline_efficiency"] / true_eta - 1) * 100, 3)
    told = part["driveline_efficiency_identified"]
    return {"force_pct": force, "force_max_abs_pct": max(abs(v) for v in force.values()),
            "driveline_efficiency_identified": told, "driveline_efficiency_drive_pct": drive,
            "driveline_efficiency_per_gear_pct": eta, "driveline_efficiency_max_abs_pct": (
                max(map(abs, eta.values())) if eta else abs(drive)) if told else None}


def _guarded(figure, *args) -> dict:
    """A figure group, or why it could not be computed (e.g. no supported full-load point)."""
    try:
        return figure(*args)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def converter_figures(out: Path, rec: Path) -> dict:
    """bench/accuracy.py's converter figures, or what converter.json says it could not."""
    doc = json.loads((out / "converter" / "converter.json").read_text())
    why = [f"{x['what']}: {x['why']}" for x in doc["not_identified"]]
    if not doc["identified"].get("torque_ratio"):
        return {"status": doc["status"], "torque_ratio_rmse": None, "not_identified": why}
    return {"status": doc["status"], **converter_accuracy(out, rec), "not_identified": why}


def _gap_drive(folder: Path):
    """The gap's drive of OUT (identification/gap.py build_drive), its settings and windows,
    and the truth trace's times of its grid."""
    from acquisition.settings import Settings
    from identification.gap import Windows, build_drive, gap_settings

    settings = Settings.load(REPO / "pipeline.toml")
    cfg = gap_settings(settings)
    drive = build_drive(folder / "out", cfg, settings)
    windows = Windows.of(drive.time_s, drive.measured_fuel_g_per_h, cfg["window_s"])
    t0 = pl.read_parquet(folder / "out" / "aligned.parquet", columns=["time_s"])["time_s"][0]
    return cfg, drive, windows, drive.time_s + float(t0) - settings.get("synth.start_ns") / 1e9


def _truth_on(folder: Path, t: np.ndarray, column: str) -> np.ndarray:
    trace = pl.read_parquet(folder / "rec" / "truth_trace.parquet", columns=["time_s", column])
    return np.interp(t, trace["time_s"].to_numpy(), trace[column].cast(pl.Float64).to_numpy())


def truth_resim(folder: Path, true_grade: bool = False) -> dict:
    """The truth bus (rec/bus/bus.toml) on the gap's drive through the gap's own simulation,
    sensor view and windows: its metrics. ``true_grade``: on the truth's road grade instead
    of the drive's."""
    from identification.gap import evaluate
    from simulation.bus import load_bus

    cfg, drive, windows, t = _gap_drive(folder)
    if true_grade:
        drive.cycle = replace(drive.cycle, grade=_truth_on(folder, t, "road_grade"))
    state = evaluate(load_bus(folder / "rec" / "bus" / "bus.toml"), drive, windows,
                     windows.mean(drive.measured_fuel_g_per_h), cfg)
    return {k: round(v, 4) for k, v in state.metrics.items()}


def sensor_floor(folder: Path) -> dict:
    """The truth drive's own fuel rate (truth_trace.parquet) through the gap's sensor view
    and windows against the measured: the metrics of the LFE signal's noise alone."""
    from identification.gap import metrics, sensor_view

    cfg, drive, windows, t = _gap_drive(folder)
    fuel = sensor_view(_truth_on(folder, t, "fuel_rate_g_per_h"), drive, cfg["dt_s"])
    return {k: round(v, 4) for k, v in metrics(windows.mean(drive.measured_fuel_g_per_h),
                                               windows.mean(fuel), cfg["window_s"]).items()}


def grade_share_pct(folder: Path) -> float:
    """1 − the truth bus's fuel on the drive without a grade (no pitch, no DEM: the gap's
    drive) over its fuel on the true grade, %."""
    flat, hilly = truth_resim(folder), truth_resim(folder, true_grade=True)
    return round((1 - flat["simulated_fuel_g"] / hilly["simulated_fuel_g"]) * 100, 3)


def auxiliary_share_pct(rec: Path, name: str) -> float:
    """The auxiliary's share of the truth drive's fuel, %: Σ [F(n, T) − F(n, T − P/ω)] dt over
    the fuelled steps of truth_trace.parquet (P its <name>_power_w, F the truth map, T the
    map torque) over Σ fuel dt."""
    from simulation.engine import FuelInterpolator
    from simulation.maps import read_map

    tr = pl.read_parquet(rec / "truth_trace.parquet")
    vmap = read_map(rec / "truth.vmap")
    rpm = tr["engine_speed_rpm"].to_numpy()
    n = np.maximum(rpm, vmap.speed_rpm.min())
    torque = (tr["engine_indicated_torque_nm"] - tr["engine_friction_torque_nm"]).to_numpy()
    aux_nm = tr[f"{name}_power_w"].to_numpy() / np.maximum(rpm * RAD_S_PER_RPM, 1.0)
    fuel, burnt = FuelInterpolator(vmap), tr["fuel_rate_g_per_h"].to_numpy()
    saved = np.where(burnt > 0, fuel(n, torque, outside="nearest")
                     - fuel(n, torque - aux_nm, outside="nearest"), 0.0)
    dt = np.gradient(tr["time_s"].to_numpy())
    return round(float(np.sum(saved * dt) / np.sum(burnt * dt)) * 100, 3)


# ---- per bus, and over the buses ----------------------------------------------------------
def _ident(key: str, *path):
    def get(j):
        x = j["identification"][key]
        for k in path:
            x = x[k]
        return x
    return get


#: figure -> (the case it comes from, its value from that job, (kind, goal)): kind "max"
#: (value ≤ goal), "min" (≥), "yes" (true; goal: the share of buses), "band" (lo ≤ v ≤ hi).
FIGURES = {
    "control_cumulative_abs_pct": ("control", lambda j: abs(
        j["gap"]["baseline"]["cumulative_fuel_error_pct"]), ("max", 1.5)),
    "control_nothing_added": ("control", lambda j: not j["gap"]["steps"], ("yes", 0.9)),
    "control_rmse_over_truth_floor": ("control", lambda j: round(
        j["gap"]["baseline"]["fuel_rate_rmse_g_per_h"]
        / j["truth_floor"]["fuel_rate_rmse_g_per_h"], 3), ("max", 1.3)),
    "road_load_force_max_abs_pct": ("control", _ident("road_load", "force_max_abs_pct"),
                                    ("max", 5.0)),
    "driveline_efficiency_max_abs_pct": ("control", _ident(
        "road_load", "driveline_efficiency_max_abs_pct"), ("max", 2.0)),
    "converter_mu_rmse": ("control", _ident("converter", "torque_ratio_rmse"), ("max", 0.05)),
    "full_load_max_abs_pct": ("control", _ident("curves", "full_load", "max_abs_pct"),
                              ("max", 3.0)),
    "fuel_map_median_abs_pct": ("control", _ident("fuel_map", "median_abs_pct"), ("max", 1.0)),
    "fuel_map_p95_abs_pct": ("control", _ident("fuel_map", "p95_abs_pct"), ("max", 3.0)),
    **{f"{c}_{name}": (c, get, goal) for c in CASES if c != "control" for name, get, goal in (
        ("named_first", lambda j: j["gap"]["named_first"], ("yes", None)),
        ("cumulative_shrink", lambda j: j["gap"]["cumulative_shrink"], ("min", 3.0)),
        ("rmse_shrink", lambda j: j["gap"]["rmse_shrink"], ("min", 1.5)),
        ("share_pct", lambda j: j["share_pct"], ("band", SHARE_BAND_PCT)))},
}


def _met(name: str, kind: str, goal, value, job: dict | None) -> bool:
    if value is None:  # not measured: met only by a converter that says why it could not be
        conv = ((job or {}).get("identification") or {}).get("converter") or {}
        return name == "converter_mu_rmse" and bool(conv.get("not_identified"))
    return {"max": lambda: value <= goal, "min": lambda: value >= goal, "yes": lambda: bool(value),
            "band": lambda: goal[0] <= value <= goal[1]}[kind]()


def combine(seed: int, jobs: dict) -> dict:
    """One bus: its jobs, and every figure (None where its job failed) with whether it met
    its goal; the passengers' share from the mass job's truth fuel against the control's."""
    from acquisition.settings import Settings
    from simulation.random_bus import draw_bus, summary

    ok = {c: j for c, j in jobs.items() if "failed" not in j}
    if "mass" in ok and "control" in ok:
        ok["mass"]["share_pct"] = round((1 - ok["control"]["truth_fuel_g"]
                                         / ok["mass"]["truth_fuel_g"]) * 100, 3)
    figs, met = {}, {}
    for name, (case, get, (kind, goal)) in FIGURES.items():
        if case in jobs:
            try:
                figs[name] = get(ok[case]) if case in ok else None
            except (KeyError, TypeError):  # e.g. a figure group that could not be computed
                figs[name] = None
            met[name] = _met(name, kind, goal, figs[name], ok.get(case))
    drawn = draw_bus(seed, Settings.load(REPO / "pipeline.toml"))
    return {"seed": seed, "bus": summary(drawn).splitlines(), "figures": figs, "met": met,
            "failed": sorted(c for c in jobs if c not in ok), "jobs": jobs}


def summarise(runs: list[dict]) -> dict:
    """Per figure over the buses: median, worst, the share within its goal (for a hidden
    effect also among the buses whose effect is in the 3-5 % band)."""
    out = {}
    for name, (case, _, (kind, goal)) in FIGURES.items():
        rows = [r for r in runs if name in r["figures"]]
        if not rows:
            continue
        nums = [float(r["figures"][name]) for r in rows if r["figures"][name] is not None]
        entry = {"kind": kind, "goal": goal, "buses": len(rows), "measured": len(nums),
                 "within_goal": round(float(np.mean([r["met"][name] for r in rows])), 3)}
        if kind == "yes" and goal is not None:  # the goal is a share of the buses
            entry["goal_met"] = entry["within_goal"] >= goal
        if nums and kind != "yes":
            entry.update(median=round(float(np.median(nums)), 4), min=min(nums), max=max(nums),
                         worst={"max": max, "min": min}.get(kind, lambda x: None)(nums))
        band = [r for r in rows if r["met"].get(f"{case}_share_pct")]
        if case != "control" and not name.endswith("share_pct"):
            entry["within_goal_in_band"] = (round(float(np.mean([r["met"][name] for r in band])),
                                                  3) if band else None)
        out[name] = entry
    return out


def one_bus(seed: int, minutes: float, folder: Path, cases: list[str]) -> dict:
    """One bus, its jobs one after the other (the control first)."""
    return combine(seed, {c: job(seed, c, minutes, folder) for c in _cases(cases)})


def _cases(cases) -> list[str]:
    return ["control", *[c for c in cases if c != "control"]]


def run(minutes: float, seeds: list[int], gap_cases: list[str], workers: int = 1,
        folder: Path | None = None) -> dict:
    """Every (bus, case) job on ``workers`` processes; the files in ``folder`` (kept) or a
    temporary one."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="busmap-random-buses-") as tmp:
        root = Path(folder or tmp)
        todo = [(s, c) for c in _cases(gap_cases) for s in seeds]
        jobs: dict = {s: {} for s in seeds}
        # spawn: no fork of a parent whose polars/BLAS threads may hold locks (make bench)
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(job, s, c, minutes, root / str(s)): (s, c) for s, c in todo}
            for k, future in enumerate(as_completed(futures), 1):
                s, c = futures[future]
                try:
                    jobs[s][c] = future.result()
                except Exception:  # the worker itself died
                    jobs[s][c] = {"seed": s, "case": c, "failed": {
                        "command": "job", "stderr_tail": traceback.format_exc()[-2000:]}}
                r = jobs[s][c]
                print(f"[{k}/{len(todo)}] bus {s} {c}: "
                      f"{'FAILED' if 'failed' in r else 'ok'} "
                      f"{r.get('timings_s', {}).get('total', float('nan')):.0f} s", file=sys.stderr)
    runs = [combine(s, {c: jobs[s][c] for c in _cases(gap_cases)}) for s in seeds]
    return {"minutes": minutes, "drive_seed": DRIVE_SEED, "seeds": seeds,
            "cases": _cases(gap_cases), "workers": workers,
            "elapsed_s": round(time.perf_counter() - start, 1), "cases_spec": {
                c: {"known_all_but": h, "omit": o, "named_first_if": e}
                for c, (h, o, e) in CASES.items()}, "passenger_mass_share": PASSENGER_MASS_SHARE,
            "summary": summarise(runs), "runs": runs}


def main() -> int:
    from acquisition.settings import Settings

    settings = Settings.load(REPO / "pipeline.toml")
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=settings.get("bench.random_buses_minutes"))
    p.add_argument("--seeds", help="comma-separated random-bus seeds (default [bench])")
    p.add_argument("--buses", type=int, help="the first N of [bench] random_buses_seeds")
    p.add_argument("--cases", help="comma-separated hidden-effect cases besides the control "
                   f"({', '.join(c for c in CASES if c != 'control')}), or none")
    p.add_argument("--workers", type=int, default=settings.get("bench.random_buses_workers"))
    p.add_argument("--keep", type=Path, help="write the jobs' files here and keep them")
    p.add_argument("-o", "--output", type=Path, help="default bench/results/random_buses.json")
    a = p.parse_args()
    seeds = ([int(x) for x in a.seeds.split(",")] if a.seeds
             else settings.get("bench.random_buses_seeds")[:a.buses])
    cases = settings.get("bench.random_buses_gap_cases") if a.cases is None else (
        [] if a.cases.strip() == "none" else [c.strip() for c in a.cases.split(",")])
    bad = sorted(set(cases) - set(CASES))
    if bad:
        p.error(f"unknown case(s) {', '.join(bad)}; known: {', '.join(CASES)}")
    result = run(a.minutes, seeds, cases, a.workers, a.keep)
    if a.output is None:
        path = save("random_buses", result)
    else:
        path = a.output
        path.write_text(json.dumps({"benchmark": "random_buses", "machine": machine(), **result},
                                   indent=2) + "\n")
    print(json.dumps(result["summary"], indent=1))
    print(f"-> {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
