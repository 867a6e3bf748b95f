"""``busmap synth -o DIR``: drive the truth bus and write what a logger on its CAN bus records.

DIR gets recording.mcap (and recording.log, candump -L), truth.json, the truth maps
(truth.vmap, truth.vfld, truth.vtcc), truth_trace.parquet (the simulated drive with its
true position, altitude and grade) and the SRTM elevation tile under the route; with
``--random-bus SEED`` also DIR/bus/ (the drawn bus file and its maps,
:mod:`simulation.random_bus`).
"""
from __future__ import annotations

from pathlib import Path

from acquisition.errors import BusmapError
from acquisition.settings import Settings


def synth_command(sub) -> None:
    p = sub.add_parser("synth", help="a synthetic J1939 recording with a known truth",
                       description="Simulate the truth bus on a drive cycle and write the J1939 "
                                   "frames a logger would record (MCAP and candump -L), with "
                                   "noise, jitter and faults, the truth (truth.json, VECTO maps) "
                                   "and an SRTM elevation tile of the route.")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder to write into")
    p.add_argument("--cycle", default=None,
                   help="route (a ~20 min city route), sort1, sort2, sort3, or a CSV trace "
                        "(time s, speed km/h[, grade %%]); default [synth] cycle")
    p.add_argument("--minutes", type=float, default=None,
                   help="length of the drive (SORT cycles are repeated; a CSV is cut); "
                        "default [synth] minutes, a CSV in full")
    p.add_argument("--effects", default=None,
                   help="comma-separated effects to switch on (alternator, fan, aircon, "
                        "air_compressor, steering, ambient), 'none', or 'bus' for the bus "
                        "file's own; default [synth] effects")
    p.add_argument("--seed", type=int, default=None, help="random seed (default [synth] seed)")
    p.add_argument("--bus", type=Path, default=None, help="bus TOML (default [synth] bus)")
    p.add_argument("--random-bus", type=int, default=None, metavar="SEED",
                   help="drive a random truth bus instead: drawn from pipeline.toml "
                        "[synth.random_bus] (10.5-18.75 m diesel city buses, its ECUs' "
                        "conventions and sensors), written to DIR/bus/ (bus.toml and its "
                        "VECTO maps), the whole draw in truth.json; the same SEED gives the "
                        "same bus (--seed still sets the drive); vehicle id random-bus-SEED")
    p.add_argument("--no-noise", action="store_true",
                   help="a clean bus: no sensor or GPS noise (faults and jitter stay)")
    p.add_argument("--no-log", action="store_true", help="write no candump -L copy")
    p.add_argument("--no-effect-fuel", action="store_true",
                   help="truth.json's effects without their fuel (saves one simulation per "
                        "effect; [synth] effect_fuel)")
    p.add_argument("--omit", default=None,
                   help="comma-separated messages (VW, EC1, ...) to leave out, or MESSAGE.signal "
                        "to send as 'not available' (e.g. VDS.pitch_deg); 'none' for nothing; "
                        "default [synth] omit")
    p.add_argument("--known", default=None,
                   help="what the engine controller knows of (in SPN 514/2978): 'all' (the "
                        "recording hides nothing), 'none', 'bus' (the bus file's), or a "
                        "comma-separated list of auxiliaries/effects; default [synth] known")
    p.add_argument("--passengers", type=int, default=None, metavar="MAX",
                   help="passengers boarding and alighting at every stop (0..MAX; the mass "
                        "changes per stop-to-stop segment, VW reports it); default [synth] "
                        "passengers_max")
    p.add_argument("--vehicle", default=None,
                   help="vehicle id in the recording's metadata (default [synth] vehicle)")
    p.add_argument("--attack", default=None, metavar="CLASS[,CLASS]",
                   help="attack traffic to put on the bus (docs/attacks.md): flood, fuzz, hijack, "
                        "tp_exhaustion, malicious_cts, bam_blocking, request_overload, tsc1, "
                        "'all' or 'none'; settings in [synth.attacks.CLASS]; what was sent in "
                        "truth.json injected.attacks; default [synth.attacks] classes")
    p.add_argument("--vin", default=None,
                   help="a VIN the bus sends as VI (PGN 65260, SPN 237; by BAM when over 7 "
                        "characters), as imported logs without metadata are named by; "
                        "default [synth] vin (none)")
    p.add_argument("--start-ns", type=int, default=None, metavar="NS",
                   help="epoch of the first frame, ns (default [synth] start_ns)")
    p.set_defaults(func=run)


def parse_effects(text, known) -> set[str] | None:
    """``'fan,aircon'`` -> {'fan', 'aircon'}; ``'none'`` -> set(); ``'bus'``/None -> None."""
    if text is None or text == "bus":
        return None
    if isinstance(text, (list, tuple)):
        names = {str(x).strip() for x in text}
    elif text.strip().lower() == "none":
        return set()
    else:
        names = {x.strip() for x in text.split(",") if x.strip()}
    bad = sorted(names - set(known))
    if bad:
        raise BusmapError(f"unknown effect(s) {', '.join(bad)}; known: {', '.join(sorted(known))}")
    return names


def parse_known(text):
    """``'bus'``/None -> None (the bus file's); ``'all'``, ``'none'``; ``'a,b'`` -> {'a', 'b'}."""
    if text is None or (isinstance(text, str) and text.strip() == "bus"):
        return None
    if isinstance(text, (list, tuple)):
        return {str(x).strip() for x in text}
    text = text.strip()
    if text in ("all", "none"):
        return text
    return {x.strip() for x in text.split(",") if x.strip()}


def run(args) -> int:
    from simulation.bus import EFFECTS, load_bus
    from simulation.synth import generate, synth_config

    settings = Settings.load(args.config)
    cfg = synth_config(settings)
    if args.vehicle is not None:
        cfg["vehicle"] = args.vehicle
    if args.start_ns is not None:
        cfg["start_ns"] = args.start_ns
    from simulation.attacks import parse_attacks
    cfg["attacks"] = parse_attacks(args.attack if args.attack is not None else cfg["attacks"])
    if args.vin is not None:
        cfg["vin"] = args.vin
    check_vin(cfg["vin"])
    if args.passengers is not None:
        if args.passengers < 0:
            raise BusmapError(f"--passengers must be 0 or more, not {args.passengers}")
        cfg["passengers_max"] = args.passengers
    try:
        from simulation.vehicle import simulate
    except ImportError as err:
        raise BusmapError(f"the bus model is not available ({err})") from None
    cycle = args.cycle or cfg["cycle"]
    if cycle not in ("route", "sort1", "sort2", "sort3") and not Path(cycle).is_file():
        raise BusmapError(f"--cycle {cycle}: not route, sort1, sort2, sort3 or a CSV file")
    minutes = args.minutes
    if minutes is None and cycle in ("route", "sort1", "sort2", "sort3"):
        minutes = cfg["minutes"]
    if minutes is not None and minutes <= 0:
        raise BusmapError(f"--minutes must be positive, not {minutes:g}")
    bus_path, extra = random_bus(args, settings, cfg) if args.random_bus is not None else (
        args.bus or settings.resolve(cfg["bus"]), None)
    bus = load_bus(bus_path)
    effects = parse_effects(args.effects if args.effects is not None else cfg["effects"],
                            EFFECTS | bus.effect_names)
    omit = args.omit if args.omit is not None else cfg["omit"]
    omit = None if isinstance(omit, str) and omit.strip().lower() == "none" else omit
    known = parse_known(args.known if args.known is not None else cfg["known"])
    generate(args.output, bus=bus, cfg=cfg, cycle_arg=cycle, minutes=minutes, omit=omit,
             known=known,
             seed=cfg["seed"] if args.seed is None else args.seed, effects=effects,
             simulate_fn=simulate, noise=False if args.no_noise else None,
             write_log=False if args.no_log else None, extra_truth=extra,
             effect_runs=bool(cfg["effect_fuel"]) and not args.no_effect_fuel)
    return 0


def check_vin(vin: str) -> None:
    """A VIN VI can carry (SPN 237, J1939-71): printable ASCII, at most 200 characters,
    without its '*' delimiter."""
    if len(vin) > 200 or not vin.isascii() or not vin.isprintable() or "*" in vin:
        raise BusmapError(f"--vin / [synth] vin {vin!r}: printable ASCII without '*' (SPN "
                          f"237's delimiter), at most 200 characters")


def random_bus(args, settings, cfg) -> tuple[Path, dict]:
    """``--random-bus SEED``: draw the bus, write it to DIR/bus/, print it; returns the bus
    file and truth.json's ``random_bus`` entry (the whole draw)."""
    from simulation.random_bus import draw_bus, summary, write_bus

    if args.bus is not None:
        raise BusmapError("give --bus or --random-bus, not both")
    drawn = draw_bus(args.random_bus, settings)
    path = write_bus(drawn, Path(args.output) / "bus")
    if args.vehicle is None:
        cfg["vehicle"] = f"random-bus-{drawn['seed']}"
    print(summary(drawn))
    return path, {"random_bus": drawn}
