"""busmap maps: VECTO files, CSV grids, maps.json, lookup.mat and bus.toml from stage results.

The stage results here are made from the shipped sample's *truth* maps (recordings/sample/
truth.*), in the form docs/identification.md fixes, so that what ``maps`` writes can be
checked against a known truth; the end-to-end chain is tests/test_run.py.
"""
from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from acquisition.errors import InputError
from acquisition.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample"


def _doc(stage: str, identified: dict, status: str = "ok", not_identified=()) -> dict:
    return {"stage": stage, "version": 1, "inputs": [], "settings": {}, "status": status,
            "identified": identified, "not_identified": list(not_identified), "counts": {},
            "plots": [], "elapsed_s": 0.1}


def make_run_folder(out: Path, converter_nu=(0.05, 0.95), with_torque: bool = True) -> Path:
    """A run folder with the files the stages before ``maps`` write, from the truth maps:
    fuelmap grid (truth fuel on the fuelmap stage's grid layout), torque.json (truth
    .vfld), converter.json (truth .vtcc cut to ``converter_nu``), driveline.json,
    aligned.json and a small aligned.parquet."""
    from simulation.engine import FuelInterpolator
    from simulation.maps import read_vfld, read_vmap, read_vtcc

    truth = json.loads((SAMPLE / "truth.json").read_text())
    vfld, vmap = read_vfld(SAMPLE / "truth.vfld"), read_vmap(SAMPLE / "truth.vmap")
    vtcc = read_vtcc(SAMPLE / "truth.vtcc")
    for sub in ("fuelmap", "torque", "converter", "driveline"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    if with_torque:
        supported = [700.0, 2100.0]
        (out / "torque" / "torque.json").write_text(json.dumps(_doc("torque", {
            "full_load": {"speed_rpm": vfld.speed_rpm.tolist(),
                          "torque_nm": vfld.full_load_torque_nm.tolist(),
                          "supported_rpm": supported, "source": "EEC1 at full pedal",
                          "ec1_check": []},
            "motoring": {"speed_rpm": vfld.speed_rpm.tolist(),
                         "torque_nm": vfld.motoring_torque_nm.tolist(),
                         "supported_rpm": supported, "source": "EEC3 SPN 514"}})))
    fuel = FuelInterpolator(vmap)
    rows = []
    for n in np.arange(vfld.speed_rpm.min(), vfld.speed_rpm.max() + 1, 50.0):
        mot = float(np.interp(n, vfld.speed_rpm, vfld.motoring_torque_nm))
        full = float(np.interp(n, vfld.speed_rpm, vfld.full_load_torque_nm))
        torques = [mot, *np.arange(np.floor(mot / 50) + 1, np.ceil(full / 50)) * 50, full]
        for k, t in enumerate(torques):
            f = 0.0 if k == 0 else float(fuel(n, t, outside="nearest"))
            p = n * t * 2 * math.pi / 60 / 1e3
            inside = 800 <= n <= 1900 and k > 0
            rows.append({"engine_speed_rpm": float(n), "torque_nm": float(t),
                         "fuel_rate_g_per_h": f, "bsfc_g_per_kwh": f / p if p > 0 else None,
                         "kriging_std_g_per_h": 5.0 if inside else 50.0,
                         "count": 10 if inside else 0, "inside_hull": inside,
                         "extrapolated": not inside and k > 0,
                         "region": "motoring" if k == 0 else "measured" if inside
                         else "extrapolated"})
    pl.DataFrame(rows).write_parquet(out / "fuelmap" / "grid.parquet")
    hull = [[800.0, 0.0], [1900.0, 0.0], [1900.0, 1200.0], [800.0, 1000.0]]
    (out / "fuelmap" / "fuelmap.json").write_text(json.dumps(_doc("fuelmap", {
        "hull": hull, "cv": {"method": "k-fold", "k": 5, "median_abs_pct": 1.0,
                             "p95_abs_pct": 4.0, "rmse_g_per_h": 50.0},
        "bsfc_min": {"g_per_kwh": 195.0, "speed_rpm": 1300.0, "torque_nm": 1100.0}})))
    lo, hi = converter_nu
    sel = (vtcc.speed_ratio >= lo) & (vtcc.speed_ratio <= hi)
    (out / "converter" / "converter.json").write_text(json.dumps(_doc("converter", {
        "speed_ratio": vtcc.speed_ratio[sel].tolist(), "torque_ratio": vtcc.torque_ratio[sel].tolist(),
        "mp1000_nm": vtcc.mp1000_nm[sel].tolist()})))
    ratios = truth["vehicle"]["gear_ratios"]
    radius = truth["vehicle"]["wheel_radius_m"]
    (out / "driveline" / "driveline.json").write_text(json.dumps(_doc("driveline", {
        "gear_ratios": [{"gear": g, "ratio": r, "n": 100, "spread": 0.001}
                        for g, r in enumerate(ratios, start=1)],
        "wheel_radius_over_axle_ratio_m": radius / truth["vehicle"]["axle_ratio"],
        "axle_ratio": {"value": truth["vehicle"]["axle_ratio"]},
        "idle_speed_rpm": {"value_rpm": 601.0, "n": 500},
        "lockup": {"on_rpm": 950.0, "off_rpm": 800.0, "min_gear": 2},
        "shift": {"upshift_speed_rpm": 1500.0, "downshift_speed_rpm": 600.0,
                  "light_load_upshift_drop_rpm": 250.0, "downshift_rise_rpm": None},
        "mass_kg": {"median": 15000.0, "segments": 3}})))
    (out / "aligned.json").write_text(json.dumps(_doc("align", {
        "reference_torque_nm": {"value": 1300.0, "source": "EC1 SPN 544"},
        "ec1": truth["engine"]["ec1"], "engine_inertia_kg_m2": 3.0})))
    speed = np.tile(np.linspace(600, 2000, 15), 40)
    pl.DataFrame({"time_s": np.arange(speed.size) * 0.1, "engine_speed_rpm": speed,
                  "engine_parasitic_torque_nm": 20.0 + speed / 100.0,
                  "ambient_air_temp_degc": np.full(speed.size, 21.5),
                  "barometric_pressure_kpa": np.full(speed.size, 99.0)}
                 ).write_parquet(out / "aligned.parquet")
    return out


@pytest.fixture(scope="module")
def settings():
    return Settings.load(ROOT / "pipeline.toml")


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory, settings):
    from identification.maps import build_maps

    out = make_run_folder(tmp_path_factory.mktemp("maps") / "run")
    doc = build_maps(out, settings)
    return out, doc


def _parse_vecto(path: Path) -> tuple[str, np.ndarray]:
    """An independent reader: first non-comment line is the header, then numeric rows."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    rows = [[float(x) for x in ln.split(",")] for ln in lines[1:]]
    assert len({len(r) for r in rows}) == 1, "every row has the same number of columns"
    return lines[0], np.array(rows)


def test_stage_document(run_folder):
    out, doc = run_folder
    assert doc["status"] == "ok", doc["not_identified"]
    on_disk = json.loads((out / "maps" / "maps.json").read_text())
    for key in ("stage", "version", "inputs", "settings", "status", "identified",
                "not_identified", "counts", "plots", "elapsed_s"):
        assert key in on_disk
    for rel in on_disk["identified"]["files"].values():
        assert (out / rel).is_file(), rel


def test_vmap_vecto_rules_and_truth(run_folder):
    from simulation.engine import FuelInterpolator
    from simulation.maps import read_vfld, read_vmap

    out, _ = run_folder
    header, rows = _parse_vecto(out / "maps" / "engine.vmap")
    assert header == "engine speed [rpm],torque [Nm],fuel consumption [g/h]"
    assert rows.shape[1] == 3
    order = np.lexsort((rows[:, 1], rows[:, 0]))
    assert np.array_equal(order, np.arange(len(rows))), "sorted by speed, then torque"
    assert (rows[:, 2] >= 0).all()
    curve = read_vfld(out / "maps" / "engine.vfld")
    for s in np.unique(rows[:, 0]):
        col = rows[rows[:, 0] == s]
        top = np.interp(s, curve.speed_rpm, curve.full_load_torque_nm)
        bottom = np.interp(s, curve.speed_rpm, curve.motoring_torque_nm)
        assert col[:, 1].max() >= top - 0.5, f"{s} rpm reaches full load"
        low = col[np.argmin(col[:, 1])]
        assert low[1] <= bottom + 0.5 and low[2] == 0.0, f"{s} rpm: motoring point at 0 g/h"
    assert rows[:, 0].min() <= curve.speed_rpm.min() and rows[:, 0].max() >= curve.speed_rpm.max()
    # Against the truth it was made from: fuel within 1 % (2 g/h) inside the envelope.
    ours = FuelInterpolator(read_vmap(out / "maps" / "engine.vmap"))
    truth_map = read_vmap(SAMPLE / "truth.vmap")
    truth = FuelInterpolator(truth_map)
    n, t = np.meshgrid(np.linspace(700, 2000, 27), np.linspace(100, 1100, 21))
    top = np.interp(n, curve.speed_rpm, curve.full_load_torque_nm)
    keep = t < top
    got, want = ours(n[keep], t[keep]), truth(n[keep], t[keep])
    assert np.all(np.abs(got - want) <= np.maximum(0.01 * want, 2.0))


def test_vfld_vtcc_rules(run_folder):
    from simulation.maps import read_vfld, read_vtcc

    out, doc = run_folder
    header, rows = _parse_vecto(out / "maps" / "engine.vfld")
    assert header == "engine speed [1/min],full load torque [Nm],motoring torque [Nm],PT1 [s]"
    assert np.all(np.diff(rows[:, 0]) > 0) and (rows[:, 2] <= 0).all() and (rows[:, 1] >= 0).all()
    truth = read_vfld(SAMPLE / "truth.vfld")
    np.testing.assert_allclose(rows[:, 1], truth.full_load_torque_nm, atol=1e-6)
    np.testing.assert_allclose(rows[:, 2], truth.motoring_torque_nm, atol=1e-6)
    header, rows = _parse_vecto(out / "maps" / "converter.vtcc")
    assert header == "Speed Ratio, Torque Ratio,MP1000" and rows.shape[1] == 3
    assert rows[0, 0] == 0.0 and rows[-1, 0] >= 1.0 and np.all(np.diff(rows[:, 0]) > 0)
    assert (rows[:, 1] > 0).all()
    curve = read_vtcc(out / "maps" / "converter.vtcc")
    assert len(curve) == len(rows)
    # the fixture's table ran 0.05 ... 0.95: both ends were added and are listed
    assert doc["identified"]["vtcc_extrapolated_speed_ratio"] == [0.0, 1.0]
    assert doc["counts"]["vtcc"]["rows_added"] == 2


def test_csv_grids_and_maps_json(run_folder):
    out, doc = run_folder
    ident = doc["identified"]
    for name in ("fuel_map", "bsfc_map", "kriging_std", "count", "extrapolated"):
        lines = [ln for ln in (out / "maps" / f"{name}.csv").read_text().splitlines()
                 if not ln.startswith("#")]
        header = lines[0].split(",")
        assert header[0].startswith("engine speed [rpm]")
        assert len(header) - 1 == len(ident["grid"]["torque_nm"])
        assert len(lines) - 1 == len(ident["grid"]["speed_rpm"])
    assert ident["hull"] and ident["cv"]["median_abs_pct"] == 1.0
    count = np.array(ident["grid"]["count"])
    flags = np.array(ident["grid"]["extrapolated"])
    assert count.shape == flags.shape == (len(ident["grid"]["speed_rpm"]),
                                          len(ident["grid"]["torque_nm"]))
    assert count.max() == 10 and flags.min() == 0 and flags.max() == 1
    # cells with samples behind them are not flagged, cells without are
    assert not np.any((count > 0) & (flags == 1))


def test_lookup_mat(run_folder):
    from scipy.io import loadmat

    from simulation.engine import FuelInterpolator
    from simulation.maps import read_vmap

    out, _ = run_folder
    mat = loadmat(out / "maps" / "lookup.mat")
    speed, torque = mat["fuel_speed_rpm"].ravel(), mat["fuel_torque_nm"].ravel()
    table = mat["fuel_g_per_h"]
    assert table.shape == (speed.size, torque.size)
    for key in ("fuel_g_per_h", "kriging_std_g_per_h", "count", "extrapolated",
                "full_load_torque_nm", "motoring_torque_nm", "converter_speed_ratio",
                "converter_torque_ratio", "converter_mp1000_nm"):
        assert np.all(np.isfinite(mat[key])), key
    assert "fuel_g_per_h" in str(mat["README"])
    fuel = FuelInterpolator(read_vmap(out / "maps" / "engine.vmap"))
    i, j = speed.size // 2, torque.size // 2
    assert table[i, j] == pytest.approx(float(fuel(speed[i], torque[j])), rel=1e-9)
    assert (table[:, 0] == 0).all(), "below motoring: fuel cut"


def test_bus_toml_loads_and_every_value_has_provenance(run_folder, settings):
    from simulation.bus import default_bus, load_bus

    out, _ = run_folder
    bus = load_bus(out / "bus.toml")
    data = tomllib.loads((out / "bus.toml").read_text())
    provenance = data["provenance"]
    assumed = settings.section("identification.assumed")
    for table, values in data.items():
        if table in ("provenance", "effects"):
            continue
        for key, value in (values.items() if isinstance(values, dict) else [(None, values)]):
            if isinstance(value, dict):
                for sub in value:
                    assert f"{table}.{key}.{sub}" in provenance, f"{table}.{key}.{sub}"
                continue
            name = table if key is None else f"{table}.{key}"
            assert name in provenance, name
    for name, text in provenance.items():
        assert text.startswith(("identified: ", "assumed: ")), name
        if text.startswith("assumed: pipeline.toml [identification.assumed] "):
            first = text.split("] ", 1)[1].split()[0].split(".")[0]
            assert first in assumed, (name, first)
    assert bus.road.mass_kg == 15000.0 and "identified" in provenance["vehicle.mass_kg"]
    assert bus.gearbox.ratios == (3.36, 1.91, 1.42, 1.0, 0.72, 0.62)
    # only r / i_axle is seen on the bus (CCVS SPN 84 against ETC1 SPN 191); the axle ratio
    # follows from it with the assumed tyre, so r / i is what must come out exact
    assert bus.wheel_radius_m / bus.gearbox.axle_ratio == pytest.approx(
        default_bus().wheel_radius_m / 6.2, rel=1e-6)
    assert provenance["gearbox.axle_ratio"].startswith("identified")
    assert bus.engine.idle_speed_rpm == 600.0  # EC1's idle point wins over the observed 601
    assert bus.ambient.temperature_degc == pytest.approx(21.5)
    assert bus.ambient.pressure_kpa == pytest.approx(99.0)
    assert bus.auxiliaries.enabled == frozenset() and bus.auxiliaries.known == frozenset()
    assert provenance["fuel.lhv_j_per_g"].startswith("assumed")
    assert provenance["vehicle.cd"].startswith("assumed")
    # the engine-reported auxiliaries as data: recorded channel, table fallback P = T ω
    (effect,) = bus.effects
    assert effect.form == "cycle_channel" and effect.known_to_engine
    p = effect.parameters
    n = np.asarray(p["speed_rpm"])
    np.testing.assert_allclose(p["power_w"], (20.0 + n / 100) * n * 2 * math.pi / 60, rtol=1e-3)


def test_identified_bus_drives_like_the_truth(run_folder):
    """The engine, converter, gears and shift schedule the maps stage wrote from the truth
    maps burn what the truth bus burns on SORT 1, within 2 %. The road load, tyre and
    efficiencies in this bus.toml are [identification.assumed] (no roadload stage ran) and
    differ from the truth on purpose, so they are taken from the truth on both sides:
    this test is about the maps, not the assumptions."""
    import dataclasses

    from simulation.bus import default_bus, load_bus
    from simulation.cycles import sort_cycle
    from simulation.vehicle import simulate

    out, _ = run_folder
    ours = load_bus(out / "bus.toml")
    truth = default_bus().with_mass(ours.road.mass_kg)
    truth = truth.replace(auxiliaries=dataclasses.replace(truth.auxiliaries, enabled=frozenset()),
                          effects=())
    mixed = truth.replace(engine=ours.engine, converter=ours.converter, shift=ours.shift,
                          gearbox=dataclasses.replace(truth.gearbox, ratios=ours.gearbox.ratios))
    cycle = sort_cycle(1, 0.1)
    _, a = simulate(mixed, cycle, effects=set())
    _, b = simulate(truth, cycle, effects=set())
    assert a.fuel_g == pytest.approx(b.fuel_g, rel=0.02)


def test_missing_torque_is_said_not_raised(tmp_path, settings):
    from identification.maps import build_maps

    out = make_run_folder(tmp_path / "run", with_torque=False)
    (out / "torque").mkdir(exist_ok=True)
    (out / "torque" / "torque.json").write_text(json.dumps(_doc(
        "torque", {}, "not_identified",
        [{"what": "motoring curve", "why": "no EEC3 frames (PGN 65247)"}])))
    doc = build_maps(out, settings)
    assert doc["status"] == "partial"
    whats = " ".join(m["what"] + " " + m["why"] for m in doc["not_identified"])
    assert "EEC3" in whats and "bus.toml" in whats and "fuel map" in whats
    assert not (out / "bus.toml").exists() and not (out / "maps" / "engine.vmap").exists()
    assert (out / "maps" / "converter.vtcc").is_file()  # what the data supports is written


def test_bad_stage_json_names_the_file(tmp_path, settings):
    from identification.maps import build_maps

    out = make_run_folder(tmp_path / "run")
    (out / "torque" / "torque.json").write_text("{not json")
    with pytest.raises(InputError, match="torque.json"):
        build_maps(out, settings)


def test_maps_cli_on_a_missing_folder(tmp_path):
    import subprocess

    res = subprocess.run([str(ROOT / ".venv" / "bin" / "busmap"), "maps", str(tmp_path / "nope")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "not a run folder" in res.stderr
    assert "Traceback" not in res.stderr


def test_vtcc_stall_row_follows_the_falling_branch():
    """Bins from 0.4 up of a truth μ(ν) that falls linearly to the coupling point: the added
    ν = 0 row is the line's stall value (not the lowest bin's μ held), MP1000 the first
    row's; a rising start (no falling branch) or too few bins hold the first row's μ."""
    from identification.maps import converter_curve

    nu = np.arange(0.4, 0.95, 0.05)
    truth = np.maximum(2.5 - 1.75 * nu, 1.0)
    ident = {"speed_ratio": nu.tolist(), "torque_ratio": truth.tolist(),
             "mp1000_nm": np.linspace(450, 250, nu.size).tolist()}
    curve, extra, counts = converter_curve(ident, 4)
    assert curve.speed_ratio[0] == 0.0 and extra[0]
    assert curve.torque_ratio[0] == pytest.approx(2.5, abs=1e-9)
    assert curve.mp1000_nm[0] == pytest.approx(450.0)
    assert counts["stall_torque_ratio_from_line_through_rows"] == 4
    held, _, _ = converter_curve(ident, 1)
    assert held.torque_ratio[0] == pytest.approx(truth[0])
    rising = dict(ident, torque_ratio=(truth[0] + 0.1 * nu).tolist())
    assert converter_curve(rising, 4)[0].torque_ratio[0] == pytest.approx(truth[0] + 0.04)


def test_vtcc_without_identified_torque_ratio_takes_the_assumed_one(tmp_path, settings):
    """converter.json with MP1000 but no μ (the force balance was not physical): the .vtcc
    keeps the identified MP1000 and takes μ from pipeline.toml's assumed converter, and
    maps.json and bus.toml say so."""
    from identification.maps import build_maps
    from simulation.maps import read_vtcc

    out = make_run_folder(tmp_path / "run")
    path = out / "converter" / "converter.json"
    doc = json.loads(path.read_text())
    doc["identified"]["torque_ratio"] = None
    doc["status"] = "partial"
    doc["not_identified"] = [{"what": "torque ratio μ(ν)", "why": "the wheel-force balance "
                              "fitted where the converter is locked is not physical"}]
    path.write_text(json.dumps(doc))
    maps_doc = build_maps(out, settings)
    curve = read_vtcc(out / "maps" / "converter.vtcc")
    assumed = read_vtcc(settings.resolve(settings.get("identification.assumed.converter")))
    nu = np.array(doc["identified"]["speed_ratio"])
    inside = np.isin(curve.speed_ratio, nu)
    np.testing.assert_allclose(curve.torque_ratio[inside],
                               np.interp(curve.speed_ratio[inside], assumed.speed_ratio,
                                         assumed.torque_ratio))
    np.testing.assert_allclose(curve.mp1000_nm[inside], doc["identified"]["mp1000_nm"])
    said = " ".join(m["why"] for m in maps_doc["not_identified"])
    assert "not physical" in said and "MP1000 identified" in said
    assert "torque ratio assumed" in (out / "bus.toml").read_text()


def test_vtcc_overrun_rows_follow_the_coupling_point():
    """converter.json's overrun branch (ν > 1, MP1000 < 0) goes after the coupling point
    ν = 1 (μ 1, MP1000 0) with the given μ; without a μ for it, it is left out."""
    from identification.maps import converter_curve

    ident = {"speed_ratio": [0.5, 0.7, 0.9], "torque_ratio": [1.5, 1.25, 1.0],
             "mp1000_nm": [430.0, 390.0, 250.0],
             "overrun": {"speed_ratio": [1.3, 1.2, 1.25], "mp1000_nm": [-250.0, -150.0, 30.0]}}
    curve, extra, counts = converter_curve(ident, 2, 0.98)
    np.testing.assert_allclose(curve.speed_ratio[-3:], [1.0, 1.2, 1.3])
    np.testing.assert_allclose(curve.mp1000_nm[-3:], [0.0, -150.0, -250.0])  # MP1000 > 0: not overrun
    np.testing.assert_allclose(curve.torque_ratio[-2:], 0.98)
    assert counts["overrun_rows"] == 2 and not extra[-1] and extra[-3]
    without, _, _ = converter_curve(ident, 2, None)
    assert without.speed_ratio[-1] == 1.0


def test_known_auxiliaries_without_2978_are_the_effect_the_map_axis_lacks():
    """Without SPN 2978 (engine_parasitic_torque_nm 0) the known auxiliaries' deviation from
    their mean at each speed (align's engine_known_auxiliary_torque_nm) is what the bus
    model must add on a recorded drive: the effect's table is its median per speed (~0,
    the mean is in the friction curve), and an aligned.parquet of before that column still
    gives SPN 2978's table."""
    from identification.maps import parasitic_torque_table

    speed = np.tile(np.linspace(600, 2000, 15), 40)
    switching = np.where(np.arange(speed.size) % 7 < 3, 12.0, -9.0)
    new = pl.DataFrame({"engine_speed_rpm": speed, "engine_parasitic_torque_nm": 0.0 * speed,
                        "engine_known_auxiliary_torque_nm": switching})
    speeds, torque = parasitic_torque_table(new, 100.0, 10)
    assert len(speeds) == 15 and max(abs(t) for t in torque) <= 12.0
    old = new.drop("engine_known_auxiliary_torque_nm")
    assert parasitic_torque_table(old, 100.0, 10) is None  # SPN 2978 all 0: nothing to add
