"""``busmap converter OUT/aligned.parquet --driveline OUT/driveline [--dem DIR] -o OUT/converter``:
the torque converter's μ(ν) and MP1000(ν) while unlocked (identification/converter.py)."""
from __future__ import annotations

from pathlib import Path

from acquisition.settings import Settings


def converter_command(sub) -> None:
    p = sub.add_parser("converter", help="identify the torque converter's μ(ν) and MP1000(ν)",
                       description="Torque ratio and capacity of the converter while the "
                                   "lockup is open: pump torque from the engine, turbine torque "
                                   "from the vehicle's force balance calibrated on locked phases; "
                                   "medians per speed-ratio bin with their scatter.")
    p.add_argument("aligned", type=Path, help="aligned.parquet (aligned.json beside it)")
    p.add_argument("--driveline", type=Path, required=True,
                   help="folder of driveline.json (busmap driveline)")
    p.add_argument("--dem", type=Path, help="folder of SRTM .hgt / .hgt.zip tiles covering the "
                   "route: the force balance takes the DEM grade (as busmap road computes it); "
                   "without it, the VDS pitch instrumented by its own distance profile")
    p.add_argument("--recording", type=Path,
                   help="with --dem: the MCAP recording, for its /gps/nmea positions (else VP)")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder for converter.json")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.converter import run_stage

    settings = Settings.load(args.config)
    doc = run_stage(args.aligned, args.driveline, args.output,
                    settings.section("identification.converter"),
                    settings.section("identification.assumed"),
                    settings.section("identification.road"), args.dem, args.recording)
    if not args.quiet:
        print(summary(doc))
    return 0


def summary(doc: dict) -> str:
    ident = doc["identified"]
    lines = [f"converter: {doc['status']}"]
    if ident.get("speed_ratio"):
        mu = ident.get("torque_ratio") or [float("nan")] * len(ident["speed_ratio"])
        lines.append("  nu      mu     MP1000 N m    n")
        for nu, m, mp, n in zip(ident["speed_ratio"], mu, ident["mp1000_nm"], ident["n"]):
            lines.append(f"  {nu:5.3f}  {m:5.3f}  {mp:8.1f}  {n:5d}")
    est = ident.get("grade_estimator") or {}
    if "ci95" in est:
        lo, hi = est["ci95"]["1/eta"]
        naive = (est.get("naive") or {}).get("1/eta")
        lines.append(f"  grade: {est['grade']}; 1/eta {est['coefficients']['1/eta']:.3f} "
                     f"[{lo:.3f}, {hi:.3f}]" + (f" (naive on the pitch {naive:.3f})"
                                                if naive is not None else ""))
    for item in doc["not_identified"]:
        lines.append(f"  not identified: {item['what']}: {item['why']}")
    return "\n".join(lines)
