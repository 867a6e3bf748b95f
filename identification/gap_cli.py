"""``busmap gap REC [--dem DIR] -o OUT``: find where the identified bus and the recording
disagree, name the missing effect, add it, show the gap shrink (identification/gap.py)."""
from __future__ import annotations

from pathlib import Path

from acquisition.settings import Settings


def gap_command(sub) -> None:
    p = sub.add_parser("gap", help="where simulation and measurement disagree, and why",
                       description="Simulate the recorded drive with the bus identified from "
                                   "it (busmap run, when OUT has no bus.toml yet), find where "
                                   "the fuel disagrees, fit the catalogue's candidate effects "
                                   "to the residual, add the winner to a bus file and repeat. "
                                   "Writes OUT/gap_report.json, OUT/gap_report.html, "
                                   "OUT/gap/bus_stepK.toml and OUT/bus_gap.toml.")
    p.add_argument("recording", type=Path, nargs="?", default=None,
                   help="the recording (MCAP or candump); optional when OUT holds a run")
    p.add_argument("--dem", type=Path, help="folder of SRTM tiles: the grade from the DEM")
    p.add_argument("-o", "--output", type=Path, required=True, help="the run folder")
    p.add_argument("--quiet", action="store_true", help="print only the headline")
    p.set_defaults(func=run)


def headline(report: dict) -> str:
    """Which effects were found and how far the gap shrank."""
    b, f = report["baseline"], report["final"]
    found = ", ".join(s["effect"] for s in report["steps"]) or "nothing added"
    return (f"gap: {found}; fuel-rate RMSE {b['fuel_rate_rmse_g_per_h']:.0f} -> "
            f"{f['fuel_rate_rmse_g_per_h']:.0f} g/h, cumulative fuel error "
            f"{b['cumulative_fuel_error_pct']:+.2f} % -> {f['cumulative_fuel_error_pct']:+.2f} %"
            f"\n     {report['verdict']['text']}")


def run(args) -> int:
    from identification.gap import run_gap

    settings = Settings.load(args.config)
    report = run_gap(args.output, settings, recording=args.recording, dem=args.dem,
                     config=args.config, progress=(lambda s: None) if args.quiet else print)
    print(headline(report))
    return 0
