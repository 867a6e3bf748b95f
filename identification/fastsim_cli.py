"""``busmap fastsim OUT [-o DIR] [--python PY]``: the identified bus as a FASTSim-3
conventional vehicle and the recorded drive as a FASTSim-3 cycle, FASTSim's fuel beside the
measured fuel and busmap's (identification/fastsim.py)."""
from __future__ import annotations

from pathlib import Path

from acquisition.settings import Settings


def fastsim_command(sub) -> None:
    p = sub.add_parser("fastsim", help="write the identified bus as a FASTSim-3 vehicle and the "
                                       "recorded drive as its cycle; run FASTSim-3 on them",
                       description="From a run folder (bus.toml, maps, aligned.parquet) write "
                                   "DIR/vehicle.yaml (a FASTSim-3 conventional vehicle: the fuel "
                                   "map reduced to an efficiency over output power on the "
                                   "drive's own operating points, fuel-weighted; converter, "
                                   "gearbox and axle as one efficiency), DIR/cycle.csv (the "
                                   "recorded trace with its grade), DIR/run_fastsim.py (needs "
                                   "only fastsim) and DIR/fastsim.json (what FASTSim cannot "
                                   "represent and what it costs in fuel on this drive). With "
                                   "fastsim installed, runs FASTSim-3 and puts its fuel beside "
                                   "the measured fuel and busmap simulate's. Settings: "
                                   "pipeline.toml [fastsim].")
    p.add_argument("out", type=Path, help="the run folder (busmap run REC -o OUT)")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="folder for the FASTSim files (default OUT/fastsim)")
    p.add_argument("--python", default=None,
                   help="the Python interpreter that has fastsim (default [fastsim] python, "
                        "else busmap's own when it has fastsim)")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.fastsim import export, summary

    settings = Settings.load(args.config)
    doc = export(args.out, args.output or args.out / "fastsim", settings, python=args.python)
    if not args.quiet:
        print(summary(doc))
    return 0
