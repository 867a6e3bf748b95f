"""``busmap points OUT/aligned.parquet -o OUT/points``: steady operating points, binned;
``busmap points --merge DIR DIR ... -o DIR``: the statistics of many recordings."""
from __future__ import annotations

import json
import time
from pathlib import Path

from acquisition.errors import InputError
from acquisition.settings import Settings


def points_command(sub) -> None:
    p = sub.add_parser("points", help="steady-state operating points binned over speed x torque",
                       description="Label every sample of aligned.parquet steady or transient "
                                   "(with its reason), bin the steady ones over engine speed x "
                                   "map torque and write mergeable per-bin statistics "
                                   "(bins.parquet, hist.parquet), the steady samples and "
                                   "points.json. With --merge, sum the statistics of points "
                                   "folders of many recordings.")
    p.add_argument("aligned", type=Path, nargs="?", help="aligned.parquet (busmap align)")
    p.add_argument("--merge", type=Path, nargs="+", metavar="DIR",
                   help="points folders to merge instead")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder to write")
    p.add_argument("--quiet", action="store_true", help="print no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.align_cli import _relative, stage_json, write_json
    from identification.points import (bin_table, coverage, merge_points, points, read_points,
                                       stage_settings, write_points)

    started = time.perf_counter()
    settings = Settings.load(args.config)
    cfg = stage_settings(settings)
    out = Path(args.output)
    if (args.aligned is None) == (args.merge is None):
        raise InputError("give either aligned.parquet or --merge DIR ...", path=out)
    not_identified, samples = [], None
    if args.merge:
        stats = merge_points([read_points(d) for d in args.merge])
        inputs = [_relative(d, out) for d in args.merge]
    else:
        aligned = _read_aligned(args.aligned)
        inputs = [_relative(args.aligned, out.parent)]
        not_identified = _missing(aligned, args.aligned)
        stats, samples = points(aligned, cfg)
    write_points(stats, out, samples)
    table = bin_table(stats)
    steady = stats.counts.get("steady", 0)
    if steady == 0 and not not_identified:
        not_identified.append({"what": "steady operating points",
                               "why": "no sample held engine speed and torque still"})
    status = "not_identified" if steady == 0 else ("partial" if not_identified else "ok")
    report = {"status": status, "not_identified": not_identified,
              "identified": {"coverage": coverage(table)},
              "counts": {**stats.counts,
                         "steady_share": round(steady / max(stats.counts.get("samples", 0), 1), 4)},
              "elapsed_s": round(time.perf_counter() - started, 3)}
    doc = stage_json("points", inputs, stats.settings or cfg, report)
    write_json(doc, out / "points.json")
    if not args.quiet:
        c = doc["counts"]
        print(f"points: {status}, {c['steady']} steady of {c['samples']} samples "
              f"({100 * c['steady_share']:.1f} %) in {table.height} bins")
        print("  transients: " + ", ".join(f"{r} {k}" for r, k in c["transient"].items() if k))
        cov = doc["identified"]["coverage"]
        if cov.get("bins"):
            print(f"  speed {cov['speed_rpm'][0]:.0f}-{cov['speed_rpm'][1]:.0f} rpm, torque "
                  f"{cov['torque_nm'][0]:.0f}-{cov['torque_nm'][1]:.0f} N m, "
                  f"{cov['bins_with_10_samples']} bins with >= 10 samples")
        for item in not_identified:
            print(f"  not identified: {item['what']} ({item['why']})")
        print(f"{out}/bins.parquet, hist.parquet, samples.parquet, points.json")
    return 0


def _read_aligned(path: Path):
    import polars as pl

    if not Path(path).is_file():
        raise InputError("no such file (busmap align DECODED -o aligned.parquet)", path=path)
    try:
        return pl.read_parquet(path)
    except Exception as err:
        raise InputError(f"not a readable parquet table: {err}", path=path) from None


def _missing(aligned, path: Path) -> list[dict]:
    """What cannot be identified because align had no signal for it (all-null columns),
    with the message aligned.json says is missing."""
    meta = Path(path).with_suffix(".json")
    missing = {}
    if meta.is_file():
        try:
            missing = json.loads(meta.read_text())["identified"].get("missing_messages", {})
        except (ValueError, KeyError):
            missing = {}
    needs = {"engine_speed_rpm": "EEC1", "engine_map_torque_nm": "EEC3",
             "reference_torque_nm": "EC1", "fuel_rate_g_per_h": "LFE"}
    out = []
    for col, msg in needs.items():
        if col in aligned.columns and aligned[col].null_count() < aligned.height:
            continue
        why = f"no {msg} frames" if msg in missing else f"column {col} is null"
        if msg == "EC1" and msg in missing:
            why = "no EC1 reference torque (SPN 544) and no fallback in pipeline.toml"
        out.append({"what": f"steady operating points ({col})", "why": why})
    return out
