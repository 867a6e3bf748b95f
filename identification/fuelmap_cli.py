"""``busmap fuelmap OUT/outliers --torque OUT/torque -o OUT/fuelmap``: the kriged fuel map."""
from __future__ import annotations

from pathlib import Path

from acquisition.settings import Settings


def fuelmap_command(sub) -> None:
    p = sub.add_parser("fuelmap", help="Kriging fuel-rate / BSFC map over the whole operating range",
                       description="Fit a Willans (ISFC) trend plus ordinary kriging of its "
                                   "residuals to the clean steady-state bins, cross-validate it "
                                   "and tabulate fuel rate, BSFC and kriging std from idle to "
                                   "cut-off, motoring (fuel 0) to full load; cells outside the "
                                   "measured hull are flagged extrapolated.")
    p.add_argument("outliers", type=Path, help="the outliers stage's folder (or its clean.parquet)")
    p.add_argument("--torque", type=Path, required=True,
                   help="the torque stage's folder (or its torque.json)")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder for the fuel map")
    p.add_argument("--quiet", action="store_true", help="print no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.fuelmap import run_stage

    settings = Settings.load(args.config)
    report = run_stage(args.outliers, args.torque, args.output,
                       settings.section("identification.fuelmap"), config_path=settings.path)
    if not args.quiet:
        print(summary(report))
        print(f"grid, cv, fuelmap.json and plots in {args.output}")
    return 0


def summary(report: dict) -> str:
    """A few lines: status, CV error against the baseline's, the BSFC minimum, cell counts."""
    if report["status"] != "ok":
        return "fuelmap: not identified: " + "; ".join(x["why"] for x in report["not_identified"])
    ident, counts = report["identified"], report["counts"]
    cv, base = ident["cv"], ident["cv"]["baseline"]
    lines = [f"fuelmap: {counts['bins_used']} bins ({counts['samples_used']} samples), "
             f"variogram {ident['variogram']['model']} nugget share "
             f"{ident['variogram']['nugget_share']:.2f}",
             f"  {cv['k']}-fold CV: median |error| {cv['median_abs_pct']:.2f} %, "
             f"p95 {cv['p95_abs_pct']:.2f} %, RMSE {cv['rmse_g_per_h']:.1f} g/h "
             f"(griddata baseline inside its hull: median {base['median_abs_pct']:.2f} %, "
             f"p95 {base['p95_abs_pct']:.2f} %)"]
    if ident["bsfc_min"]:
        b = ident["bsfc_min"]
        lines.append(f"  BSFC min {b['g_per_kwh']:.1f} g/kWh at {b['speed_rpm']:.0f} rpm, "
                     f"{b['torque_nm']:.0f} N m")
    lines.append(f"  grid {counts['cells']} cells: {counts['cells_inside_hull']} inside the "
                 f"measured hull, {counts['cells_extrapolated']} extrapolated "
                 f"({counts['cells_motoring']} on the motoring curve, fuel 0)")
    return "\n".join(lines)
