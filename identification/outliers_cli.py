"""``busmap outliers OUT/points -o OUT/outliers``: robust (bisquare) rejection of bins."""
from __future__ import annotations

import time
from pathlib import Path

from acquisition.settings import Settings


def outliers_command(sub) -> None:
    p = sub.add_parser("outliers", help="robust rejection of operating-point bins",
                       description="Reject bins of busmap points with too few samples, without "
                                   "fuel, or far from a robust LOWESS (bisquare weights) of fuel "
                                   "per revolution over torque in their speed band; writes "
                                   "clean.parquet, outliers.json and a plot.")
    p.add_argument("points", type=Path, help="folder written by busmap points")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder to write")
    p.add_argument("--quiet", action="store_true", help="print no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.align_cli import _relative, stage_json, write_json
    from identification.outliers import plot, reject
    from identification.points import bin_table, read_points

    started = time.perf_counter()
    cfg = Settings.load(args.config).section("identification.outliers")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    table = bin_table(read_points(args.points))
    result, counts = reject(table, cfg)
    result.write_parquet(out / "clean.parquet")
    plots, not_identified = [], []
    if result.height:
        plot(result, out / "rejected.png")
        plots = [{"file": f"{out.name}/rejected.png", "title": "Accepted and rejected bins"}]
    if counts["accepted"] == 0:
        not_identified.append({"what": "accepted operating points",
                               "why": "no bins" if result.height == 0 else "every bin rejected"})
    status = "not_identified" if counts["accepted"] == 0 else "ok"
    report = {"status": status, "not_identified": not_identified, "counts": counts,
              "identified": {"accepted_bins": counts["accepted"],
                             "accepted_samples": int(result.filter(~result["rejected"])["n"].sum())
                             if result.height else 0},
              "elapsed_s": round(time.perf_counter() - started, 3)}
    doc = stage_json("outliers", [_relative(args.points, out.parent)], cfg, report, plots)
    write_json(doc, out / "outliers.json")
    if not args.quiet:
        rej = ", ".join(f"{r} {k}" for r, k in counts["rejected"].items() if k) or "none"
        print(f"outliers: {status}, {counts['accepted']} of {counts['bins']} bins accepted; "
              f"rejected: {rej}")
        print(f"{out}/clean.parquet, outliers.json" + (", rejected.png" if plots else ""))
    return 0
