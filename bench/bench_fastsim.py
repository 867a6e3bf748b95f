"""busmap's identified bus in FASTSim-3 (issue 21): on both truth buses and a random bus,
40-minute drives with every auxiliary known to the engine controller (``--known all``),
``busmap run`` then ``busmap fastsim``: FASTSim-3's total fuel on the recorded trace beside
the measured fuel (the claim: within ``[fastsim] max_fuel_error_pct``) and beside
``busmap simulate`` on the same bus and trace, with what each of FASTSim's reductions
costs in fuel (fastsim.json ``reduction_costs``: the 2-D map, one driveline efficiency,
the road load's k v term, and the rest: DFCO and the idle fuel floor).

``python bench/bench_fastsim.py [minutes] [random-bus seed]`` prints the result as JSON.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if __package__ in (None, ""):  # run as a script from the repository
    sys.path.insert(0, str(REPO))

BUSES = ("city12", "artic18")


def one_bus(bus_args: list[str], label: str, minutes: float, tmp: Path) -> dict:
    busmap = [sys.executable, "-m", "acquisition.cli"]
    rec, out = tmp / f"{label}-rec", tmp / f"{label}-run"
    subprocess.run([*busmap, "synth", "-o", str(rec), "--minutes", str(minutes), "--seed", "11",
                    "--known", "all", "--no-log", *bus_args],
                   check=True, cwd=REPO, capture_output=True)
    subprocess.run([*busmap, "run", str(rec / "recording.mcap"), "-o", str(out)],
                   check=True, cwd=REPO, capture_output=True)
    start = time.perf_counter()
    subprocess.run([*busmap, "fastsim", str(out), "--quiet"], check=True, cwd=REPO,
                   capture_output=True)
    elapsed = time.perf_counter() - start
    doc = json.loads((out / "fastsim" / "fastsim.json").read_text())
    v = doc["vehicle"]
    return {"bus": label, "fastsim_s": round(elapsed, 2), "fuel_g": doc["fuel_g"],
            "difference_pct": doc["difference_pct"], "reduction_costs": doc["reduction_costs"],
            "fastsim": {k: doc["fastsim"].get(k) for k in ("ran", "fastsim_version", "trace_met")},
            "exported": {k: v[k] for k in ("rated_power_w", "transmission_efficiency",
                                           "aux_power_w", "rolling_coef", "drag_coef",
                                           "dfco_speed_m_per_s", "idle_fuel_w", "mass_kg")}}


def run(minutes: float = 40.0, random_seed: int = 101) -> dict:
    from acquisition.settings import Settings

    limit = Settings.load(REPO / "pipeline.toml").get("fastsim.max_fuel_error_pct")
    with tempfile.TemporaryDirectory() as tmp:
        rows = [one_bus(["--bus", str(REPO / "simulation" / "buses" / f"{b}.toml")], b, minutes,
                        Path(tmp)) for b in BUSES]
        rows.append(one_bus(["--random-bus", str(random_seed)], f"random-{random_seed}",
                            minutes, Path(tmp)))
    for r in rows:
        err = r["difference_pct"]["fastsim_vs_measured"]
        r["within_claim"] = err is not None and abs(err) <= limit
    return {"minutes": minutes, "claim_pct": limit, "buses": rows,
            "all_within_claim": all(r["within_claim"] for r in rows),
            "why_fastsim_differs_from_busmap": (
                "reduction_costs: fuel_map_2d_on_busmap_run_g (the 1-D efficiency on busmap's "
                "operating points), driveline_one_efficiency_g (converter, shift schedule and "
                "gear efficiencies as one constant), road_load_linear_term_g, "
                "fuel_cut_idle_and_rest_g (DFCO instead of busmap's fuel cut, the idle fuel "
                "floor, no auxiliaries under DFCO)")}


if __name__ == "__main__":
    print(json.dumps(run(float(sys.argv[1]) if len(sys.argv) > 1 else 40.0,
                         int(sys.argv[2]) if len(sys.argv) > 2 else 101), indent=1))
