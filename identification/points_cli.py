"""``busmap points OUT/aligned.parquet -o OUT/points``: steady operating points, binned;
``busmap points --merge DIR DIR ... -o DIR``: the statistics of many recordings;
``--own T0,T1``: count only the samples of that span (a piece of a recording aligned with
its neighbours' edges: busmap fleet's phase 2, which calls :func:`points_stage`).
:func:`write_stage` is the one writer of a points folder."""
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
    p.add_argument("--own", type=owned_span, metavar="T0,T1",
                   help="label every sample (the windows see all of them) but count only those "
                        "with T0 <= time_s < T1 (s, as in aligned.parquet; T1 may be inf): a "
                        "piece of a recording aligned with its neighbours' edges around it "
                        "(busmap fleet), whose pieces then sum to the whole")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder to write")
    p.add_argument("--quiet", action="store_true", help="print no summary")
    p.set_defaults(func=run)


def owned_span(text: str) -> tuple[float, float]:
    """``--own T0,T1``: two times, s, T0 < T1 (``inf`` allowed for T1)."""
    import argparse
    import math

    try:
        t0, t1 = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give two times T0,T1 in s") from None
    if math.isnan(t0) or math.isnan(t1) or not t0 < t1:
        raise argparse.ArgumentTypeError(f"{text!r}: T0 must be less than T1")
    return t0, t1


def run(args) -> int:
    from identification.align_cli import _relative
    from identification.points import merge_points, read_points, stage_settings

    started = time.perf_counter()
    settings = Settings.load(args.config)
    cfg = stage_settings(settings)
    out = Path(args.output)
    if (args.aligned is None) == (args.merge is None):
        raise InputError("give either aligned.parquet or --merge DIR ...", path=out)
    if args.merge and args.own:
        raise InputError("--own counts samples of one aligned table, not of --merge", path=out)
    if args.merge:
        stats = merge_points([read_points(d) for d in args.merge])
        doc = write_stage(stats, out, cfg, [_relative(d, out) for d in args.merge],
                          started=started)
    else:
        doc = points_stage(_read_aligned(args.aligned), out, cfg,
                           [_relative(args.aligned, out.parent)], own=args.own,
                           missing_messages=_missing_messages(args.aligned), started=started)
    if not args.quiet:
        _print_summary(doc, out)
    return 0


def points_stage(aligned, out: Path, cfg: dict, inputs: list[str], *,
                 own: tuple[float, float] | None = None, dt_s: float | None = None,
                 missing_messages: dict | None = None, started: float | None = None) -> dict:
    """The points stage on an aligned table (in memory): labels, the statistics of the
    samples with ``own[0] <= time_s < own[1]`` (all without ``own``), the stage's files in
    ``out`` (:func:`write_stage`). ``missing_messages``: aligned.json's, to say why a null
    column leaves points unidentified. Returns points.json."""
    from identification.points import points

    started = time.perf_counter() if started is None else started
    not_identified = _missing(aligned, missing_messages or {})
    stats, samples = points(aligned, cfg, dt_s, own)
    return write_stage(stats, out, cfg, inputs, samples, not_identified, started, own)


def write_stage(stats, out: Path, cfg: dict, inputs: list[str], samples=None,
                not_identified: list[dict] | None = None, started: float | None = None,
                own: tuple[float, float] | None = None) -> dict:
    """The one writer of a points folder (docs/identification.md, "points/"): bins, hist,
    friction and samples parquet (:func:`identification.points.write_points`) and
    points.json (status, coverage, counts with the steady share; ``owned_s`` under
    ``identified`` when only a span was counted). Returns points.json."""
    from identification.align_cli import stage_json, write_json
    from identification.points import bin_table, coverage, write_points

    started = time.perf_counter() if started is None else started
    not_identified = list(not_identified or [])
    write_points(stats, out, samples)
    steady = stats.counts.get("steady", 0)
    if steady == 0 and not not_identified:
        not_identified.append({"what": "steady operating points",
                               "why": "no sample held engine speed and torque still"})
    status = "not_identified" if steady == 0 else ("partial" if not_identified else "ok")
    identified = {"coverage": coverage(bin_table(stats))}
    if own is not None:
        identified["owned_s"] = list(own)
    report = {"status": status, "not_identified": not_identified, "identified": identified,
              "counts": {**stats.counts,
                         "steady_share": round(steady / max(stats.counts.get("samples", 0), 1), 4)},
              "elapsed_s": round(time.perf_counter() - started, 3)}
    doc = stage_json("points", inputs, stats.settings or cfg, report)
    write_json(doc, out / "points.json")
    return doc


def _print_summary(doc: dict, out: Path) -> None:
    c = doc["counts"]
    print(f"points: {doc['status']}, {c['steady']} steady of {c['samples']} samples "
          f"({100 * c['steady_share']:.1f} %) in {doc['identified']['coverage']['bins']} bins")
    print("  transients: " + ", ".join(f"{r} {k}" for r, k in c["transient"].items() if k))
    cov = doc["identified"]["coverage"]
    if cov.get("bins"):
        print(f"  speed {cov['speed_rpm'][0]:.0f}-{cov['speed_rpm'][1]:.0f} rpm, torque "
              f"{cov['torque_nm'][0]:.0f}-{cov['torque_nm'][1]:.0f} N m, "
              f"{cov['bins_with_10_samples']} bins with >= 10 samples")
    for item in doc["not_identified"]:
        print(f"  not identified: {item['what']} ({item['why']})")
    print(f"{out}/bins.parquet, hist.parquet, samples.parquet, points.json")


def _read_aligned(path: Path):
    import polars as pl

    if not Path(path).is_file():
        raise InputError("no such file (busmap align DECODED -o aligned.parquet)", path=path)
    try:
        return pl.read_parquet(path)
    except Exception as err:
        raise InputError(f"not a readable parquet table: {err}", path=path) from None


def _missing_messages(path: Path) -> dict:
    """aligned.json's ``missing_messages`` next to aligned.parquet ({} without one)."""
    meta = Path(path).with_suffix(".json")
    if meta.is_file():
        try:
            return json.loads(meta.read_text())["identified"].get("missing_messages", {})
        except (ValueError, KeyError):
            pass
    return {}


def _missing(aligned, missing: dict) -> list[dict]:
    """What cannot be identified because align had no signal for it (all-null columns),
    with the message aligned.json says is missing (``missing``)."""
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
