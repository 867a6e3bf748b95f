"""busmap's identified bus in FASTSim-3 (issue 21): on both truth buses and a random bus,
40-minute drives with every auxiliary known to the engine controller (``--known all``),
``busmap run`` then ``busmap fastsim``: FASTSim-3's total fuel on the recorded trace beside
the measured fuel (the claim: within ``[fastsim] max_fuel_error_pct``) and beside
``busmap simulate`` on the same bus and trace, with what each of FASTSim's reductions
costs in fuel (fastsim.json ``reduction_costs``) and FASTSim − busmap step by step by
regime (``fastsim_minus_busmap_by_regime_g``: traction, firing without traction, where
DFCO and busmap's fuel cut disagree).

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


def busmap(*args: str) -> None:
    res = subprocess.run([sys.executable, "-m", "acquisition.cli", *args], cwd=REPO,
                         capture_output=True, text=True)
    if res.returncode:
        raise RuntimeError(f"busmap {' '.join(args)}: exit {res.returncode}\n{res.stderr[-3000:]}")


def one_bus(bus_args: list[str], label: str, minutes: float, tmp: Path) -> dict:
    rec, out = tmp / f"{label}-rec", tmp / f"{label}-run"
    busmap("synth", "-o", str(rec), "--minutes", str(minutes), "--seed", "11", "--known", "all",
           "--no-log", *bus_args)
    busmap("run", str(rec / "recording.mcap"), "-o", str(out))
    start = time.perf_counter()
    busmap("fastsim", str(out), "--quiet")
    elapsed = time.perf_counter() - start
    doc = json.loads((out / "fastsim" / "fastsim.json").read_text())
    v = doc["vehicle"]
    return {"bus": label, "fastsim_s": round(elapsed, 2), "fuel_g": doc["fuel_g"],
            "difference_pct": doc["difference_pct"], "reduction_costs": doc["reduction_costs"],
            "fastsim_minus_busmap_by_regime_g": doc.get("fastsim_minus_busmap_by_regime_g"),
            "fastsim": {k: doc["fastsim"].get(k) for k in ("ran", "fastsim_version", "trace_met")},
            "exported": {k: v[k] for k in ("rated_power_w", "transmission_efficiency",
                                           "aux_power_w", "rolling_coef", "drag_coef",
                                           "dfco", "idle_fuel_w", "mass_kg")}}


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
                "fastsim_minus_busmap_by_regime_g, the parts sum to the difference: "
                "traction_fuel_map_2d_g (the 1-D efficiency against the 2-D map at busmap's "
                "operating points), traction_crank_power_g (one driveline efficiency for "
                "converter, gears and axle, a constant auxiliary power, no engine inertia), "
                "fired_without_traction_g (the curve at the auxiliary power against the map "
                "at idle speed), dfco_where_busmap_fires_g and fuel_where_busmap_cuts_g "
                "(FASTSim's DFCO rule against busmap's fuel cut by lockup and gear)")}


if __name__ == "__main__":
    print(json.dumps(run(float(sys.argv[1]) if len(sys.argv) > 1 else 40.0,
                         int(sys.argv[2]) if len(sys.argv) > 2 else 101), indent=1))
