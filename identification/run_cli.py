"""``busmap run REC [--dem DIR] [--config FILE] -o OUT``: all identification stages."""
from __future__ import annotations

import sys
from pathlib import Path

from acquisition.errors import BusmapError, InputError
from acquisition.settings import Settings


def run_command(sub) -> None:
    p = sub.add_parser("run", help="run every identification stage: recording to maps, "
                                   "bus.toml and report",
                       description="decode, align, points, outliers, torque, fuelmap, "
                                   "driveline, converter, maps, road, roadload, fuelmodel, "
                                   "report ([identification] "
                                   "stages), each through its own command, into one run "
                                   "folder. A stage that cannot identify something says so "
                                   "and the run goes on.")
    p.add_argument("recording", type=Path, help="an .mcap file, a folder of them, or a log "
                                                 "busmap imports")
    p.add_argument("-o", "--output", type=Path, required=True, help="the run folder")
    p.add_argument("--dem", type=Path, default=None,
                   help="folder of SRTM elevation tiles for the road stage (without it "
                        "the road stage uses the GPS altitude)")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.run import EXIT_INTERNAL, exit_status, internal_errors, print_where, run_all

    if not args.recording.exists():
        raise InputError("no such recording", path=args.recording)
    if args.dem is not None and not args.dem.is_dir():
        raise InputError("--dem: not a folder", path=args.dem)
    settings = Settings.load(args.config)
    stages = list(settings.get("identification.stages"))
    config = str(settings.path)
    log = run_all(args.recording, args.output, stages, config=config, dem=args.dem,
                  progress=lambda line: print(line, file=sys.stderr, flush=True))
    print_where(args.output, log)
    status = exit_status(log)
    if status == EXIT_INTERNAL:
        names = ", ".join(s["stage"] for s in internal_errors(log))
        print(f"busmap run: internal error in {names} (a bug of busmap's, not of the data: "
              f"the traceback is in {args.output}/logs/); the other stages ran", file=sys.stderr)
        return status
    if status:
        raise BusmapError(f"{args.recording}: nothing could be identified: decode failed "
                          f"({log['stages'][0].get('error')})")
    return 0
