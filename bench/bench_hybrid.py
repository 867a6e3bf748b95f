"""Benchmark of the hybrid study: the full design sweep (pipeline.toml
[simulation.study.hybrid]: 3 reductor x 4 motsize x 5 accusize x 3 accucurrent = 180 DP
runs, each with its ECMS tuning) on a 20-minute city drive (SORT 1 repeated), in parallel
over the cores.  Goal (issue 10): at most 10 minutes on a 2-core machine.  Reports the wall
time, the time per run, and the grid size (SOC points x controls x steps).

``python bench/bench_hybrid.py`` prints the result as JSON.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script from the repository
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from acquisition.settings import Settings  # noqa: E402
from simulation.bus import load_bus  # noqa: E402
from simulation.cycles import sort_cycle  # noqa: E402
from simulation.hybrid import conventional_drive, load_motor  # noqa: E402
from simulation.hybrid_study import StudySettings, sweep  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
GOAL_S = 600.0


def run(minutes: float = 20.0) -> dict:
    settings = Settings.load(REPO / "pipeline.toml")
    section = settings.get("simulation.study.hybrid")
    st = StudySettings.from_section(section)
    bus = load_bus(settings.resolve(settings.get("simulation.bus")))
    motor = load_motor(settings.resolve(section["motor"]))
    base = sort_cycle(1)
    cycle = base.repeat(max(1, math.ceil(minutes * 60.0 / base.duration_s)))
    t0 = time.perf_counter()
    drive, _ = conventional_drive(bus, cycle, st.dt_s)
    conventional_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    table = sweep(drive, bus, motor, st)
    wall = time.perf_counter() - t0
    return {
        "drive": drive.cycle, "simulated_s": float(drive.time_s[-1] - drive.time_s[0]),
        "runs": table.height, "workers": st.workers or os.cpu_count(),
        "grid": {"soc_points": st.soc_points, "controls": st.controls, "steps": drive.steps},
        "conventional_s": conventional_s, "sweep_wall_s": wall,
        "wall_s_per_run": wall / table.height,
        "mean_dp_s_per_run": float(table["dp_time_s"].mean()),
        "mean_run_s_incl_ecms": float(table["time_s"].mean()),
        "goal_s": GOAL_S, "goal_met": wall <= GOAL_S,
        "saving_pct_range": [float(table["saving_pct"].min()), float(table["saving_pct"].max())],
    }


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
