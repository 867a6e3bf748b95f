"""``busmap fleet DIR -o OUT [--scheduler ADDRESS | --workers N]``: every recording of a
fleet through the identification stages on Dask (identification/fleet.py, docs/fleet.md)."""
from __future__ import annotations

import sys
from pathlib import Path

from acquisition.errors import InputError
from acquisition.settings import Settings


def fleet_command(sub) -> None:
    p = sub.add_parser("fleet", help="a fleet's recordings on Dask: per vehicle and per series "
                                     "run folders, a hive parquet dataset",
                       description="Find every recording under DIR ([fleet] pattern; the "
                                   "vehicle from each file's metadata, else its VIN, "
                                   "--vehicle-from, its engine's NAME, its folder or its "
                                   "stem), decode, align and bin "
                                   "each as a Dask task into OUT/dataset (hive: "
                                   "<table>/vehicle=/date=) and OUT/parts, then merge per "
                                   "vehicle (OUT/<vehicle>/) and per series (OUT/series/<name>/, "
                                   "from DIR/fleet.toml [series]) and run the remaining stages "
                                   "as busmap run does. A second run processes only new or "
                                   "changed files (OUT/manifest.json); OUT/fleet.json reports "
                                   "failed files, retried tasks and throughput.")
    p.add_argument("root", type=Path, metavar="DIR", help="folder of recordings (any depth)")
    p.add_argument("-o", "--output", type=Path, required=True, help="the fleet folder")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="a running Dask scheduler (tcp://host:8786), e.g. from "
                            "dask-jobqueue or dask-kubernetes; OUT must be on storage its "
                            "workers share")
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help="worker processes of a LocalCluster on this machine "
                            "(default [fleet] workers)")
    p.add_argument("--vehicle-from", default=None, metavar="REGEX",
                   help="for files whose metadata names no vehicle (imported logs): a regex "
                        "searched in each file's path under DIR, its group 'vehicle' (else "
                        "its first group) the vehicle, e.g. '(?P<vehicle>bus-[0-9]+)'; a VIN "
                        "on the bus still wins, the engine's NAME, the folder and the stem "
                        "come after it (default [fleet] vehicle_from)")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.fleet import find_recordings, make_client, run_fleet
    from identification.vehicle_id import compile_vehicle_from

    settings = Settings.load(args.config)
    # a bad regex fails before any work
    compile_vehicle_from(args.vehicle_from if args.vehicle_from is not None
                         else settings.get("fleet.vehicle_from"))
    pattern = settings.get("fleet.pattern")
    if not find_recordings(args.root, pattern):  # before a cluster is started for nothing
        raise InputError(f"no recording matching {pattern}", path=args.root)
    client, cluster = make_client(settings, args.scheduler, args.workers)
    try:
        report = run_fleet(args.root, args.output, client, settings,
                           progress=lambda line: print(line, file=sys.stderr, flush=True),
                           vehicle_from=args.vehicle_from)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    f = report["files"]
    print(f"fleet: {f['total']} files ({f['processed']} processed, {f['unchanged']} unchanged): "
          f"{f['ok']} ok, {f['partial']} partial, {f['failed']} failed")
    print("  vehicles named by " + ", ".join(f"{source} ({n} files)" for source, n
                                           in report["vehicle_sources"].items()))
    for item in report["failed"]:
        print(f"  failed {item['file']}: {item['reason']}")
    for item in report["retried"]:
        print(f"  retried {item['file']}: {item['attempts']} attempts")
    t = report["throughput"]
    if t["frames_per_s"]:
        print(f"  {t['frames']:,} frames in {t['map_s']:.1f} s: {t['frames_per_s']:,.0f} frames/s")
    for g in report["groups"]:
        folder = args.output / g["folder"]
        print(f"  {g['kind']:7} {g['name']}: {folder}" + ("  (unchanged)" if g.get("reused") else ""))
    print(f"{args.output / 'fleet.json'}, {args.output / 'manifest.json'}, "
          f"{args.output / 'dataset'}")
    return 0
