"""``busmap roadload OUT [--road OUT/road.parquet] [-o OUT/roadload]``: mass, f, k, w, e and
the driveline efficiency of the bus from its force balance, the cumulative-fuel and
coasting checks; sets them in OUT/bus.toml (identification/roadload.py)."""
from __future__ import annotations

from pathlib import Path

from acquisition.errors import InputError
from acquisition.settings import Settings


def roadload_command(sub) -> None:
    p = sub.add_parser("roadload", help="identify mass, rolling resistance f, k, w, rotating "
                                        "mass e and driveline efficiency (and say what cannot "
                                        "be told apart); update OUT/bus.toml",
                       description="Mass from VW per stop-to-stop segment (else the force "
                                   "balance); f, k, w, e and the driveline efficiency per gear "
                                   "from the force balance at the wheels with the lockup "
                                   "closed, a load at the crank the engine does not report kept "
                                   "apart (standstill in neutral, gears at one road speed, fuel "
                                   "cut, coasting), block-bootstrap intervals; the cumulative "
                                   "fuel of busmap's bus model (seed 002 §2.3) as the check; a "
                                   "coasting check. Writes OUT/roadload/roadload.json and plots "
                                   "and sets OUT/bus.toml's road load, e and gear efficiencies "
                                   "as identified. [identification.roadload] estimator = "
                                   "\"cumulative_fuel\" fits f, k, w to the fuel instead.")
    p.add_argument("out", type=Path, help="the run folder (aligned.parquet, bus.toml and maps; "
                                          "road.parquet when there)")
    p.add_argument("--road", type=Path, default=None,
                   help="road.parquet (busmap road; default OUT/road.parquet when it exists)")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="folder for roadload.json (default OUT/roadload)")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.roadload import run_stage

    if not args.out.is_dir():
        raise InputError("not a run folder", path=args.out)
    settings = Settings.load(args.config)
    doc = run_stage(args.out, settings.section("identification.roadload"),
                    settings.section("identification.assumed"), road=args.road,
                    output=args.output)
    if not args.quiet:
        print(summary(doc))
    return 0


def summary(doc: dict) -> str:
    ident = doc["identified"]
    lines = [f"roadload: {doc['status']} ({ident.get('estimator', 'force_balance')})"]
    m = ident.get("mass_kg")
    if m:
        se = m.get("std_error_kg")
        lines.append(f"  mass {m['value']:.0f} kg" + (f" ± {se:.0f}" if se else "")
                     + f" over {m['segments']} segments ({m['source'].split(':')[0]})")
    part = ident.get("road_load")
    if part:
        lines += _force_balance_lines(part)
    fit = ident.get("fuel_fit")
    if fit and not part:
        ci = fit["ci"]
        lines.append(f"  f {fit['f']:.5f} [{ci['f'][0]:.5f}, {ci['f'][1]:.5f}]  "
                     f"k {fit['k_s_per_m']:.3g} s/m [{ci['k_s_per_m'][0]:.3g}, "
                     f"{ci['k_s_per_m'][1]:.3g}]  w {fit['w_s2_per_m2']:.3g} s²/m² "
                     f"[{ci['w_s2_per_m2'][0]:.3g}, {ci['w_s2_per_m2'][1]:.3g}]")
        lines.append(f"  cumulative fuel: {fit['recorded_fuel_g']:.0f} g recorded, end "
                     f"difference {fit['fuel_final_diff_initial_g']:+.0f} g assumed -> "
                     f"{fit['fuel_final_diff_g']:+.0f} g fitted ({fit['simulations']} simulations)")
    elif fit:
        lines.append(f"  cumulative-fuel check: {fit['recorded_fuel_g']:.0f} g recorded, end "
                     f"difference {fit['fuel_final_diff_initial_g']:+.0f} g assumed, "
                     f"{fit['fuel_final_diff_g']:+.0f} g identified "
                     f"({fit['fuel_final_diff_pct']:+.1f} %), "
                     f"{fit['fuel_final_diff_with_crank_load_g']:+.0f} g with the crank load")
    if ident.get("road_load_force_n"):
        lines.append("  road load: " + ", ".join(
            f"{r['speed_km_per_h']:.0f} km/h {r['force_n']:.0f} N"
            for r in ident["road_load_force_n"]))
    coast = ident.get("coasting_check") or {}
    if coast.get("status") == "ok":
        lines.append(f"  coasting check: {len(coast['bins'])} speed bins, largest difference "
                     f"{coast['max_abs_diff_pct']:.1f} % ({'agrees' if coast['agrees'] else 'disagrees'})")
    for s in ident.get("cannot_tell_apart", []):
        lines.append(f"  {s}")
    for item in doc["not_identified"]:
        lines.append(f"  not identified: {item['what']}: {item['why']}")
    return "\n".join(lines)


def _force_balance_lines(part: dict) -> list[str]:
    ci = part["ci"]
    eta = part["driveline_efficiency"]
    gears = ", ".join(f"{g}: {v['value']:.3f}"
                      for g, v in part["driveline_efficiency_per_gear"].items())
    crank = part["crank_load"]
    cyc = crank["cycling"]
    return [
        f"  f {part['f']:.5f} [{ci['f'][0]:.5f}, {ci['f'][1]:.5f}]  "
        f"k {part['k_s_per_m']:.3g} s/m  w {part['w_s2_per_m2']:.3g} s²/m² (Cd·A held)",
        f"  e {part['rotating_mass_factor']:.3f} [{ci['rotating_mass_factor'][0]:.3f}, "
        f"{ci['rotating_mass_factor'][1]:.3f}]  η {eta:.4f}"
        + (f" [{ci['driveline_efficiency'][0]:.4f}, {ci['driveline_efficiency'][1]:.4f}]"
           f" (gears {gears})" if part["driveline_efficiency_identified"] else " (held)"),
        f"  grade: {part['grade']['description']}; crank load H: "
        + ", ".join(f"{r['speed_rpm']:.0f} rpm {r['torque_nm']:.1f} N m" for r in crank["at_speed"])
        + (f"; a cycling load of {cyc['torque_on_nm']:.0f} N m on {cyc['on_share']:.0%} of the time"
           if cyc.get("found") else "")]
