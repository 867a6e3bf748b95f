"""Identification accuracy against the truth, as issue 7 states its goals: `busmap run` on
40-minute `busmap synth --known all` drives of both truth buses (city12, artic18), several
seeds, the same pipeline.toml. Per run: the fuel map at the visited points inside the hull
beside the naive baseline (bin means + scipy griddata) and their ratio; the fuel-signal
delay; full-load and motoring curves where supported; gear ratios and r_dyn/i_axle; the
converter's μ(ν) RMSE and MP1000; and `busmap simulate --bus OUT/bus.toml` on the
recording's own trace against the recorded fuel (bench/accuracy.py). ``--known all``: the
engine controller counts every auxiliary in SPN 514, so the recording hides nothing from
the identification (hidden auxiliaries are the gap workflow's job)."""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import polars as pl

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.accuracy import (converter_accuracy, curves_accuracy, driveline_accuracy,  # noqa: E402
                            fuel_delay_error_s, fuel_map_accuracy)

BUSMAP = str(Path(sys.executable).with_name("busmap"))
GOALS = {"fuel_map_median_abs_pct": 1.0, "fuel_map_p95_abs_pct": 3.0, "delay_s": 0.1,
         "full_load_max_abs_pct": 2.0, "motoring_max_abs_nm": 5.0,
         "torque_ratio_rmse": 0.03, "mp1000_max_abs_pct": 5.0, "gear_ratio_max_abs_pct": 0.5,
         "radius_over_axle_abs_pct": 1.0, "simulated_fuel_abs_pct": 3.0}


def _busmap(*args) -> None:
    subprocess.run([BUSMAP, *map(str, args)], cwd=REPO, check=True, capture_output=True)


def simulated_fuel_error_pct(folder: Path) -> float:
    """`busmap simulate --bus run/bus.toml` on the recorded trace against the recorded LFE
    total (fuel_rate_raw_g_per_h of aligned.parquet summed over its steps), %."""
    run = folder / "run"
    _busmap("cycle", "--from-recording", run / "decoded", "-o", folder / "trace.csv")
    _busmap("simulate", "--bus", run / "bus.toml", "--cycle", folder / "trace.csv",
            "-o", folder / "sim.parquet")
    simulated = json.loads((folder / "sim.summary.json").read_text())["fuel_g"]
    aligned = pl.read_parquet(run / "aligned.parquet", columns=["time_s", "fuel_rate_raw_g_per_h"])
    dt = float(np.median(np.diff(aligned["time_s"].to_numpy())))
    recorded = float(aligned["fuel_rate_raw_g_per_h"].fill_null(0.0).sum()) * dt / 3600.0
    return round((simulated / recorded - 1) * 100, 3)


def one(folder: Path, bus: str, seed: int, minutes: float) -> dict:
    _busmap("synth", "-o", folder, "--bus", f"simulation/buses/{bus}.toml", "--minutes", minutes,
            "--seed", seed, "--no-log", "--known", "all")
    _busmap("run", folder / "recording.mcap", "-o", folder / "run")
    run = folder / "run"
    return {"bus": bus, "seed": seed, "fuel_map": fuel_map_accuracy(run, folder),
            "fuel_signal_delay_error_s": round(fuel_delay_error_s(run, folder), 4),
            "curves": curves_accuracy(run, folder), "driveline": driveline_accuracy(run, folder),
            "converter": converter_accuracy(run, folder),
            "simulated_fuel_error_pct": simulated_fuel_error_pct(folder)}


def worst(runs: list[dict]) -> dict:
    """The worst figure over all runs, beside its goal."""
    pick = {"fuel_map_median_abs_pct": lambda r: r["fuel_map"]["busmap"]["median_abs_pct"],
            "fuel_map_p95_abs_pct": lambda r: r["fuel_map"]["busmap"]["p95_abs_pct"],
            "delay_s": lambda r: abs(r["fuel_signal_delay_error_s"]),
            "full_load_max_abs_pct": lambda r: r["curves"]["full_load"]["max_abs_pct"],
            "motoring_max_abs_nm": lambda r: r["curves"]["motoring"]["max_abs_nm"],
            "torque_ratio_rmse": lambda r: r["converter"]["torque_ratio_rmse"],
            "mp1000_max_abs_pct": lambda r: r["converter"]["mp1000_max_abs_pct"],
            "gear_ratio_max_abs_pct": lambda r: r["driveline"]["gear_ratio_max_abs_pct"],
            "radius_over_axle_abs_pct": lambda r: r["driveline"]["radius_over_axle_abs_pct"],
            "simulated_fuel_abs_pct": lambda r: abs(r["simulated_fuel_error_pct"])}
    return {k: {"worst": max(f(r) for r in runs), "goal": GOALS[k],
                "met": max(f(r) for r in runs) <= GOALS[k]} for k, f in pick.items()}


def run(minutes: float, seeds: list[int]) -> dict:
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for bus in ("city12", "artic18"):
            for seed in seeds:
                results.append(one(Path(tmp) / f"{bus}_{seed}", bus, seed, minutes))
    return {"minutes": minutes, "known": "all", "goal": GOALS, "worst": worst(results),
            "runs": results}


if __name__ == "__main__":
    print(json.dumps(run(40.0, [5, 9]), indent=1))
