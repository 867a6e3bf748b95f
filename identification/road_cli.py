"""``busmap road OUT/aligned.parquet [--dem DIR] [--recording REC] -o OUT/road``: distance,
elevation and road grade of the drive (identification/road.py)."""
from __future__ import annotations

from pathlib import Path

from acquisition.settings import Settings


def road_command(sub) -> None:
    p = sub.add_parser("road", help="road grade and distance from GPS and an elevation model",
                       description="Distance from the wheel-based speed (CCVS), position from "
                                   "GPS (NMEA of --recording, else J1939 VP/VDS), elevation from "
                                   "SRTM tiles (--dem) or else the GPS altitude, averaged over "
                                   "distance intervals, smoothed by a cubic smoothing spline "
                                   "(GCV) and differentiated to the grade. Writes OUT/road.parquet "
                                   "beside the output folder, and road.json, profile.parquet and "
                                   "road.png in it.")
    p.add_argument("aligned", type=Path, help="aligned.parquet (busmap align)")
    p.add_argument("--dem", type=Path, help="folder of SRTM .hgt / .hgt.zip tiles (1 or 3 "
                   "arc-second) covering the route; without it the GPS altitude is used")
    p.add_argument("--recording", type=Path,
                   help="the MCAP recording, for its /gps/nmea channel (else VP/VDS positions)")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder for road.json")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.road import run_stage

    settings = Settings.load(args.config)
    doc = run_stage(args.aligned, args.output, settings.section("identification.road"),
                    args.dem, args.recording)
    if not args.quiet:
        print(summary(doc))
    return 0


def summary(doc: dict) -> str:
    ident = doc["identified"]
    chk = ident["distance_check"]
    lines = [f"road: {doc['status']}  elevation from {ident['elevation_source']}, "
             f"position from {ident['position_source']}",
             f"  distance {ident['distance_m'] / 1000:.2f} km (GPS/wheel "
             f"{chk['gps_over_wheel'] or float('nan'):.3f}), "
             f"{ident['smoothing']['intervals']} intervals of {ident['smoothing']['interval_m']:.0f} m",
             f"  elevation {ident['elevation_m']['min']:.1f} … {ident['elevation_m']['max']:.1f} m, "
             f"grade max {ident['grade']['max_abs_pct']:.1f} %, RMS {ident['grade']['rms_pct']:.2f} %"]
    gd = ident["agreement"].get("gps_minus_dem_m")
    if gd and gd["n"]:
        lines.append(f"  GPS − DEM altitude: mean {gd['mean']:+.2f} m, std {gd['std']:.2f} m")
    for item in doc["not_identified"]:
        lines.append(f"  not identified: {item['what']}: {item['why']}")
    return "\n".join(lines)
