"""``busmap fuelmodel OUT/aligned.parquet [--road OUT/road] -o OUT/fuelmodel``: VT-CPFM-1 and
CMEM calibrated on one drive, or with ``--series`` on several (identification/fuelmodel.py)."""
from __future__ import annotations

from pathlib import Path

from acquisition.errors import InputError
from acquisition.settings import Settings


def fuelmodel_command(sub) -> None:
    p = sub.add_parser("fuelmodel", help="calibrate and validate VT-CPFM-1 and CMEM fuel models",
                       description="Vehicle power from the road-load equation (Wang & Rakha "
                                   "2016 Eq. 5-6), VT-CPFM-1 (a0 + a1 P + a2 P², a2 bounded "
                                   "above 0) and CMEM's heavy-duty fuel rate fitted to the "
                                   "measured fuel rate; R² and slope after exponential "
                                   "smoothing, the fuel-optimal cruise speed, and the same "
                                   "for busmap's bus model when bus.toml exists.")
    p.add_argument("aligned", type=Path, nargs="+",
                   help="aligned.parquet (several with --series: one model over all)")
    p.add_argument("--series", action="store_true",
                   help="calibrate one model over all the aligned files (a bus series)")
    p.add_argument("--road", type=Path, action="append",
                   help="road.parquet or its folder (busmap road), once per aligned file")
    p.add_argument("--bus", type=Path, help="bus.toml of the identified bus (default: "
                   "bus.toml beside the first aligned file, when it exists)")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder for fuelmodel.json")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.fuelmodel import run_stage

    if len(args.aligned) > 1 and not args.series:
        raise InputError("several aligned files need --series (one model over all of them)")
    settings = Settings.load(args.config)
    bus = args.bus or Path(args.aligned[0]).parent / "bus.toml"
    doc = run_stage(list(args.aligned), args.output, settings.section("identification.fuelmodel"),
                    settings.section("identification.assumed"), args.road, bus)
    if not args.quiet:
        print(summary(doc))
    return 0


def summary(doc: dict) -> str:
    ident = doc["identified"]
    vt, cm = ident["vtcpfm"], ident["cmem"]
    lines = [f"fuelmodel: {doc['status']} ({vt['mode']}, {vt['n']} s)",
             f"  VT-CPFM-1: a0 {vt['a0_g_per_s']:.4g} g/s, a1 {vt['a1_g_per_s_per_kw']:.4g} g/s/kW, "
             f"a2 {vt['a2_g_per_s_per_kw2']:.3g} g/s/kW² (bound {vt['a2_min_g_per_s_per_kw2']:.2g}"
             f"{', active' if vt['a2_bound_active'] else ''}; unconstrained "
             f"{vt['a2_unconstrained_g_per_s_per_kw2']:.3g})",
             f"  CMEM: K {cm['k_kj_per_rev_l']:.4g} kJ/(rev l) at V {cm['displacement_l']} l, "
             f"eta {cm['efficiency']}",
             "  model               R²     slope  (alpha 0.1)  R² unsmoothed  best alpha"]
    for r in ident["validation"]:
        lines.append(f"  {r['model']:<18} {r['r2'] or float('nan'):6.3f} {r['slope'] or float('nan'):6.3f}"
                     f"               {r['r2_unsmoothed'] or float('nan'):6.3f}         {r['alpha_best']:.2f}")
    lines.append("  fuel-optimal cruise speed: " + ", ".join(
        f"{k} {v:.0f} km/h" for k, v in ident["cruise_optimum_km_per_h"].items()))
    for item in doc["not_identified"]:
        lines.append(f"  not identified: {item['what']}: {item['why']}")
    return "\n".join(lines)
