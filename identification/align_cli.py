"""``busmap align DECODED -o OUT/aligned.parquet``: the decoded tables on one time base."""
from __future__ import annotations

import json
import os
from pathlib import Path

from acquisition.settings import Settings


def align_command(sub) -> None:
    p = sub.add_parser("align", help="decoded tables on one time base, with derived channels",
                       description="Put the decoded J1939 tables on one time base "
                                   "([identification.align] dt_s), each message from the one "
                                   "source address that really sends it; derive brake and map "
                                   "torque, power, acceleration, speed ratios; estimate and "
                                   "compensate the fuel-rate signal's delay. Writes the table "
                                   "and aligned.json beside it.")
    p.add_argument("decoded", type=Path, help="folder written by busmap decode")
    p.add_argument("-o", "--output", type=Path, required=True, help="aligned.parquet to write")
    p.add_argument("--quiet", action="store_true", help="print no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.align import align

    settings = Settings.load(args.config)
    cfg = settings.section("identification.align")
    assumed = settings.section("identification.assumed")
    result = align(args.decoded, cfg, assumed)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    result.table.write_parquet(out)
    doc = stage_json("align", [_relative(args.decoded, out.parent)], cfg, result.report)
    write_json(doc, out.with_suffix(".json"))
    if not args.quiet:
        print(summary(doc, out))
    return 0


def stage_json(stage: str, inputs: list[str], settings: dict, report: dict,
               plots: list | None = None) -> dict:
    """The common keys of every stage's JSON (docs/identification.md)."""
    return {"stage": stage, "version": 1, "inputs": inputs, "settings": settings,
            "status": report["status"], "identified": report["identified"],
            "not_identified": report["not_identified"], "counts": report["counts"],
            "plots": plots or report.get("plots", []), "elapsed_s": report["elapsed_s"]}


def write_json(doc: dict, path: Path) -> None:
    path.write_text(json.dumps(doc, indent=1, default=_plain) + "\n")


def _plain(value):
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _relative(path: Path, base: Path) -> str:
    try:
        return os.path.relpath(Path(path).resolve(), Path(base).resolve())
    except ValueError:
        return str(path)


def summary(doc: dict, out: Path) -> str:
    ident = doc["identified"]
    lines = [f"align: {doc['status']}, {doc['counts']['rows']} rows at {ident['dt_s']} s"]
    ref = ident["reference_torque_nm"]
    lines.append(f"  reference torque {ref['value']} N m ({ref['source']})")
    lag = ident["fuel_lag"]
    if lag["delay_s"] is not None:
        lines.append(f"  fuel signal delay {lag['delay_s']:.3f} s (dead time {lag['dead_time_s']:.2f} s"
                     f" + lag {lag['time_constant_s']:.2f} s, r = {lag['correlation']:.4f})")
    for msg, src in ident["sources"].items():
        rej = ", ".join(f"{r['source_address']} ({r['why']})" for r in src["rejected"])
        lines.append(f"  {msg:5s} from {src['source_address']}: {src['reason']}"
                     + (f"; rejected {rej}" if rej else ""))
    for msg, what in ident["missing_messages"].items():
        lines.append(f"  missing {msg}: {what}")
    for item in doc["not_identified"]:
        lines.append(f"  not identified: {item['what']} ({item['why']})")
    if doc["counts"]["spikes_rejected"]:
        lines.append(f"  spikes rejected: {doc['counts']['spikes_rejected']}")
    lines.append(f"{out} and {out.with_suffix('.json').name}")
    return "\n".join(lines)
