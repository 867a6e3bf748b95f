"""``busmap torque OUT/aligned.parquet -o OUT/torque``: full-load and motoring curves of the
bare engine (docs/identification.md, identification/torque.py)."""
from __future__ import annotations

from pathlib import Path

from acquisition.settings import Settings


def torque_command(sub) -> None:
    p = sub.add_parser("torque", help="identify the full-load and motoring curves",
                       description="Full-load curve (upper envelope of the map torque at full "
                                   "pedal, checked against the EC1 torque-curve points, on the "
                                   "indicated or brake basis the data show; EC1 carries it "
                                   "beyond the measured speeds) and "
                                   "motoring curve (EEC3 friction, checked at fuel cut), each "
                                   "with the speed range the data support.")
    p.add_argument("aligned", type=Path, help="aligned.parquet (aligned.json beside it)")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder for torque.json")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.torque import run_stage

    settings = Settings.load(args.config)
    doc = run_stage(args.aligned, args.output, settings.section("identification.torque"),
                    settings.section("identification.assumed"))
    if not args.quiet:
        print(summary(doc))
    return 0


def summary(doc: dict) -> str:
    ident = doc["identified"]
    lines = [f"torque: {doc['status']}"]
    fl = ident.get("full_load")
    if fl:
        sup = fl["supported_rpm"]
        where = f"{sup[0]:.0f}-{sup[1]:.0f} rpm measured" if sup else "none measured"
        lines.append(f"  full load: max {max(fl['torque_nm']):.0f} N m, {where} ({fl['source']})")
        if (fl.get("ec1") or {}).get("basis"):
            lines.append(f"    EC1 basis {fl['ec1']['decision']}")
        for c in fl["ec1_check"]:
            if c["diff_pct"] is not None:
                lines.append(f"    EC1 {c['speed_rpm']:.0f} rpm: {c['ec1_nm']:.0f} N m, "
                             f"measured {c['measured_nm']:.0f} ({c['diff_pct']:+.1f} %)")
    mo = ident.get("motoring")
    if mo:
        sup = mo["supported_rpm"]
        lines.append(f"  motoring: {min(mo['torque_nm']):.0f} to {max(mo['torque_nm']):.0f} N m, "
                     f"supported {sup[0]:.0f}-{sup[1]:.0f} rpm")
    for item in doc["not_identified"]:
        lines.append(f"  not identified: {item['what']}: {item['why']}")
    return "\n".join(lines)
