"""``busmap maps OUT``: VECTO files, CSV grids, maps.json, lookup.mat and OUT/bus.toml."""
from __future__ import annotations

from pathlib import Path

from acquisition.errors import InputError
from acquisition.settings import Settings


def maps_command(sub) -> None:
    p = sub.add_parser("maps", help="write the identified maps (VECTO, CSV, JSON, .mat) and "
                                    "bus.toml of a run folder",
                       description="Read the fuelmap, torque, converter, driveline and align "
                                   "results of a run folder and write OUT/maps/ (engine.vmap, "
                                   "engine.vfld, converter.vtcc, CSV grids, maps.json, "
                                   "lookup.mat) and OUT/bus.toml ([identification.maps]).")
    p.add_argument("out", type=Path, help="the run folder (busmap run -o OUT)")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.maps import build_maps

    if not args.out.is_dir():
        raise InputError("not a run folder", path=args.out)
    doc = build_maps(args.out, Settings.load(args.config))
    print(format_doc(doc))
    return 0


def format_doc(doc: dict) -> str:
    """Status, the files written and what could not be written."""
    lines = [f"maps: {doc['status']}"]
    lines += [f"  {kind:16} {path}" for kind, path in doc["identified"].get("files", {}).items()]
    lines += [f"  not identified: {m['what']}: {m['why']}" for m in doc["not_identified"]]
    return "\n".join(lines)
