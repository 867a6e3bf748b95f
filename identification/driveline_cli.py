"""``busmap driveline OUT/aligned.parquet -o OUT/driveline``: gear ratios, wheel, idle, lockup,
shift speeds and mass from the aligned signals (docs/identification.md)."""
from __future__ import annotations

from pathlib import Path

from acquisition.settings import Settings


def driveline_command(sub) -> None:
    p = sub.add_parser("driveline", help="identify gear ratios, wheel radius/axle ratio, idle, "
                                         "lockup, shift speeds and mass",
                       description="Driveline identification from aligned.parquet: gear ratios "
                                   "per ETC2 gear, r_dyn/i_axle from CCVS speed, idle speed, "
                                   "lockup slip and speeds, shift speeds vs pedal, mass from VW.")
    p.add_argument("aligned", type=Path, help="aligned.parquet (aligned.json beside it)")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder for driveline.json")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.driveline import run_stage

    settings = Settings.load(args.config)
    doc = run_stage(args.aligned, args.output, settings.section("identification.driveline"),
                    settings.section("identification.assumed"))
    if not args.quiet:
        print(summary(doc))
    return 0


def summary(doc: dict) -> str:
    ident = doc["identified"]
    lines = [f"driveline: {doc['status']}"]
    for row in ident.get("gear_ratios") or []:
        lines.append(f"  gear {row['gear']}: ratio {row['ratio']:.4f}  (n={row['n']}, "
                     f"spread {row['spread'] * 100:.2f} %)")
    k = ident.get("wheel_radius_over_axle_ratio_m")
    if k:
        lines.append(f"  r_dyn / i_axle: {k * 1000:.3f} mm")
    if ident.get("axle_ratio"):
        a = ident["axle_ratio"]
        lines.append(f"  axle ratio: {a['value']:.3f} (assumed r_dyn {a['assumed_dynamic_radius_m']:.3f} m)")
    if ident.get("idle_speed_rpm"):
        lines.append(f"  idle: {ident['idle_speed_rpm']['value_rpm']:.0f} rpm")
    if ident.get("mass_kg"):
        lines.append(f"  mass: {ident['mass_kg']['median']:.0f} kg over "
                     f"{ident['mass_kg']['segments']} segments")
    for item in doc["not_identified"]:
        lines.append(f"  not identified: {item['what']}: {item['why']}")
    return "\n".join(lines)
