"""Run FASTSim-3 on a folder that ``busmap fastsim`` wrote: ``python -I fastsim_runner.py DIR``.

This file imports nothing of busmap, only ``fastsim`` (NREL's FASTSim-3, ``pip install
fastsim``) and the standard library, so that it runs in an environment that has FASTSim and
nothing else; ``busmap fastsim`` copies it into DIR as ``run_fastsim.py`` beside the files it
reads. It loads ``DIR/vehicle.yaml`` (``fastsim.Vehicle.from_file``) and ``DIR/cycle.csv``
(``fastsim.Cycle.from_file``), drives the cycle with FASTSim's default ``SimParams`` (its
air density is then a constant 1.2 kg/m³, which vehicle.yaml's drag coefficient allows
for) but one: a step the vehicle cannot follow at full power is allowed within FASTSim's
own trace-miss tolerances (``trace_miss_opts = "AllowChecked"``; the default ``Error``
stops there) and counted, and prints one JSON object: the fuel energy FASTSim's fuel
converter burned, J, the fuel mass by the fuel storage's specific energy, the distance and
the duration; and writes ``DIR/fastsim_steps.csv``, FASTSim's power flows at each step
(vehicle.yaml's ``save_interval: 1`` keeps them).
"""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path


def conventional(sim: dict) -> dict:
    """The ``Conv`` powertrain of a SimDrive's dictionary (FASTSim-3's serde layout)."""
    pt = sim["veh"]["pt_type"]
    if "Conv" not in pt:
        raise SystemExit(f"not a conventional vehicle: pt_type {sorted(pt)}")
    return pt["Conv"]


#: fastsim_steps.csv's columns: (column, the SimDrive history it comes from).
STEPS = (("time_seconds", ("veh", "history", "time_seconds")),
         ("speed_ach_meters_per_second", ("veh", "history", "speed_ach_meters_per_second")),
         ("pwr_tractive_watts", ("veh", "history", "pwr_tractive_watts")),
         ("cyc_met", ("veh", "history", "cyc_met")),
         ("fc_on", ("fc", "history", "fc_on")),
         ("pwr_prop_watts", ("fc", "history", "pwr_prop_watts")),
         ("pwr_aux_watts", ("fc", "history", "pwr_aux_watts")),
         ("pwr_fuel_watts", ("fc", "history", "pwr_fuel_watts")))


def write_steps(sim: dict, conv: dict, path: Path) -> int:
    """FASTSim's per-step history as CSV; the number of rows (0 without a history)."""
    roots = {"veh": sim["veh"], "fc": conv["fc"]}
    try:
        columns = [roots[a][b][c] for _, (a, b, c) in STEPS]
    except KeyError:
        return 0
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow([name for name, _ in STEPS])
        out.writerows(zip(*columns))
    return len(columns[0])


def missed_steps(sim: dict) -> int | None:
    """Steps whose achieved speed fell short of the cycle's by more than 1 mm/s."""
    history = sim["veh"].get("history")
    if not history:
        return None
    return sum(ach < cyc - 1e-3 for ach, cyc in zip(history["speed_ach_meters_per_second"],
                                                    sim["cyc"]["speed_meters_per_second"]))


def run(folder: Path) -> dict:
    import fastsim

    veh = fastsim.Vehicle.from_file(folder / "vehicle.yaml")
    cyc = fastsim.Cycle.from_file(folder / "cycle.csv")
    params = fastsim.SimParams.default().to_dict()
    params["trace_miss_opts"] = "AllowChecked"
    sd = fastsim.SimDrive(veh, cyc, fastsim.SimParams.from_dict(params))
    sd.run()
    sim = sd.to_dict()
    conv = conventional(sim)
    energy_j = float(conv["fc"]["state"]["energy_fuel_joules"])
    specific = conv["fs"].get("specific_energy_joules_per_kilogram")
    state = sim["veh"]["state"]
    cycle = sim["cyc"]
    return {"fastsim_version": fastsim.__version__,
            "fuel_energy_j": energy_j,
            "fuel_g": 1e3 * energy_j / float(specific) if specific else None,
            "distance_m": float(state["dist_meters"]),
            "duration_s": float(cycle["time_seconds"][-1] - cycle["time_seconds"][0]),
            "trace_met": bool(state["cyc_met_overall"]),
            "trace_missed_steps": missed_steps(sim),
            "cycle_distance_m": float(cycle["dist_meters"][-1]) if cycle.get("dist_meters")
            else None,
            "aux_energy_j": float(conv["fc"]["state"]["energy_aux_joules"]),
            "propulsion_energy_j": float(conv["fc"]["state"]["energy_prop_joules"]),
            "steps": write_steps(sim, conv, folder / "fastsim_steps.csv")}


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -I fastsim_runner.py DIR (vehicle.yaml and cycle.csv in DIR)",
              file=sys.stderr)
        return 2
    print(json.dumps(run(Path(argv[0]))))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
