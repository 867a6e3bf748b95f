"""busmap road: grade and elevation from GPS and SRTM tiles against the synthetic truth.

One 40-minute synthetic drive on the hilly city route, the bus sending no VDS pitch
(``--omit VDS.pitch_deg``), decoded and aligned once per session. Tolerances (issue 8):
with the DEM, grade RMS error <= 0.3 percentage points and elevation RMS <= 1.5 m; without
it (GPS/VDS altitude only, 3 m noise correlated over ~30 s) the grade is far noisier: it
must stay below 8 pp and the elevation below 4 m RMS, and be reported as such.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from acquisition.errors import InputError
from acquisition.settings import Settings
from acquisition.srtm import SrtmTile, read_hgt, tile_from_function, write_hgt
from identification.road import run_stage

BUSMAP = [sys.executable, "-m", "acquisition.cli"]
START_S = 1765000000.0   # [synth] start_ns: the truth trace's time 0


def _busmap(*args):
    exe = Path(sys.executable).with_name("busmap")
    subprocess.run([str(exe), *map(str, args)], check=True, capture_output=True, text=True)


@pytest.fixture(scope="session")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("road")
    rec = root / "rec"
    _busmap("synth", "-o", rec, "--minutes", 40, "--seed", 3, "--no-log", "--omit", "VDS.pitch_deg")
    _busmap("decode", rec / "recording.mcap", "-o", root / "out" / "decoded")
    _busmap("align", root / "out" / "decoded", "-o", root / "out" / "aligned.parquet")
    dem = root / "dem"
    dem.mkdir()
    shutil.copy(rec / "N44E020.hgt.zip", dem)
    return {"root": root, "rec": rec, "aligned": root / "out" / "aligned.parquet", "dem": dem,
            "trace": pl.read_parquet(rec / "truth_trace.parquet"),
            "cfg": Settings.load().section("identification.road")}


def _errors(road: pl.DataFrame, trace: pl.DataFrame) -> tuple[float, float]:
    """(grade RMS error pp, elevation RMS error m) against the truth, over time."""
    tt = trace["time_s"].to_numpy() + START_S
    t = road["time_s"].to_numpy()
    g = np.interp(t, tt, trace["road_grade"].to_numpy())
    z = np.interp(t, tt, trace["altitude_m"].to_numpy())
    eg = road["grade"].to_numpy() - g
    ez = road["elevation_smoothed_m"].to_numpy() - z
    return float(100 * np.sqrt(np.mean(eg ** 2))), float(np.sqrt(np.mean(ez ** 2)))


def _run(drive, name, dem, aligned=None, cfg=None):
    out = drive["root"] / name / "road"
    doc = run_stage(aligned or drive["aligned"], out, cfg or drive["cfg"], dem)
    return doc, pl.read_parquet(out.parent / "road.parquet")


@pytest.fixture(scope="session")
def with_dem(drive):
    return _run(drive, "dem", drive["dem"])


def test_grade_and_elevation_from_the_dem_meet_the_issue_tolerances(drive, with_dem):
    doc, road = with_dem
    grade_pp, elev_m = _errors(road, drive["trace"])
    print(f"DEM: grade RMS error {grade_pp:.3f} pp, elevation RMS error {elev_m:.3f} m")
    assert grade_pp <= 0.3
    assert elev_m <= 1.5
    ident = doc["identified"]
    assert ident["elevation_source"] == "dem" and ident["tiles"] == ["N44E020.hgt"]
    assert doc["status"] in ("ok", "partial")
    # the bus sends no pitch: said, not guessed
    assert any(i["what"] == "pitch comparison" for i in doc["not_identified"])
    assert road.height == pl.read_parquet(drive["aligned"]).height
    for c in ("time_s", "distance_m", "elevation_m", "elevation_smoothed_m", "grade", "grade_pct",
              "gps_altitude_m"):
        assert c in road.columns
    assert (drive["root"] / "dem" / "road" / "road.png").stat().st_size > 10_000
    assert (drive["root"] / "dem" / "road" / "profile.parquet").is_file()
    json.loads((drive["root"] / "dem" / "road" / "road.json").read_text())


def test_distance_matches_truth_and_gps(drive, with_dem):
    doc, road = with_dem
    truth_m = float(drive["trace"]["distance_m"][-1])
    assert road["distance_m"][-1] == pytest.approx(truth_m, rel=0.005)
    assert np.all(np.diff(road["distance_m"].to_numpy()) >= 0)   # standstill adds nothing
    assert doc["identified"]["distance_check"]["gps_over_wheel"] == pytest.approx(1.0, abs=0.02)


def test_gps_altitude_agrees_with_the_dem_within_its_noise(with_dem):
    gd = with_dem[0]["identified"]["agreement"]["gps_minus_dem_m"]
    # synth GPS altitude noise: 1.5 x 2 m, correlated; the offset is noise, not a bias
    assert abs(gd["mean"]) < 1.5 and 1.0 < gd["std"] < 6.0


def test_without_a_dem_the_gps_altitude_is_used_and_said_to_be_noisier(drive, with_dem):
    doc, road = _run(drive, "nodem", None)
    grade_pp, elev_m = _errors(road, drive["trace"])
    print(f"GPS altitude only: grade RMS error {grade_pp:.2f} pp, elevation RMS error {elev_m:.2f} m")
    assert doc["identified"]["elevation_source"] == "gps_altitude"
    assert any(i["what"] == "DEM elevation" for i in doc["not_identified"])
    assert grade_pp <= 8.0 and elev_m <= 4.0
    assert grade_pp > _errors(with_dem[1], drive["trace"])[0]


def _shifted_tiles(tile: SrtmTile, folder: Path, shift_samples: int, zipped: bool) -> None:
    """The tile's terrain moved east by ``shift_samples`` (exactly, on the sample grid) and
    cut into the two tiles it then covers: a route crossing 21° E."""
    n = tile.samples - 1
    z = tile.elevation_m
    west = np.full_like(z, 100)
    east = np.full_like(z, 100)
    west[:, shift_samples:] = z[:, :n + 1 - shift_samples]
    east[:, :n + 1 - (n - shift_samples)] = z[:, n - shift_samples:]
    write_hgt(folder, SrtmTile(tile.lat0_deg, tile.lon0_deg, west), zipped=zipped)
    write_hgt(folder, SrtmTile(tile.lat0_deg, tile.lon0_deg + 1, east), zipped=zipped)


def test_a_route_across_a_tile_edge_reads_both_tiles_and_gives_the_same_profile(drive, with_dem):
    tile = read_hgt(drive["dem"] / "N44E020.hgt.zip")
    shift = 660   # 0.55 deg at 1200 samples per degree: the route (~20.43-20.47 E) straddles 21 E
    folder = drive["root"] / "dem2"
    folder.mkdir()
    _shifted_tiles(tile, folder, shift, zipped=False)
    aligned = pl.read_parquet(drive["aligned"]).with_columns(pl.col("longitude_deg") + shift / 1200)
    moved = drive["root"] / "moved" / "aligned.parquet"
    moved.parent.mkdir()
    aligned.write_parquet(moved)
    doc, road = _run(drive, "moved", folder, aligned=moved)
    assert doc["identified"]["tiles"] == ["N44E020.hgt", "N44E021.hgt"]
    lon = road["longitude_deg"].drop_nulls().to_numpy()
    assert (lon < 21).any() and (lon > 21).any()
    ref = with_dem[1]
    # block boundaries of the DEM smoothing fall elsewhere after the shift: a few cm
    assert np.nanmax(np.abs(road["elevation_smoothed_m"].to_numpy()
                            - ref["elevation_smoothed_m"].to_numpy())) < 0.3
    assert 100 * np.sqrt(np.nanmean((road["grade"].to_numpy() - ref["grade"].to_numpy()) ** 2)) < 0.1


def test_one_arcsecond_unzipped_tile_with_voids(drive):
    tile = read_hgt(drive["dem"] / "N44E020.hgt.zip")
    lookup = SrtmTile(tile.lat0_deg, tile.lon0_deg, tile.elevation_m)
    fine = tile_from_function(44, 20, lambda la, lo: np.nan_to_num(lookup.elevation_at(la, lo)),
                              arcsec=1)
    z = fine.elevation_m.copy()
    # a void of 5 x 5 samples (150 m) on the route's start
    r, c = int(round((45 - 44.80) * 3600)), int(round((20.45 - 20) * 3600))
    z[r - 2:r + 3, c - 2:c + 3] = -32768
    folder = drive["root"] / "dem1"
    folder.mkdir()
    write_hgt(folder, SrtmTile(44, 20, z), zipped=False)
    assert (folder / "N44E020.hgt").stat().st_size == 2 * 3601 ** 2
    doc, road = _run(drive, "fine", folder)
    assert doc["counts"]["dem_void_or_outside"] > 0
    grade_pp, elev_m = _errors(road, drive["trace"])
    print(f"SRTM1 with a void: grade RMS error {grade_pp:.3f} pp, elevation {elev_m:.3f} m")
    assert grade_pp <= 0.3 and elev_m <= 1.5


def test_a_dem_folder_without_the_needed_tile_names_it(drive, tmp_path):
    write_hgt(tmp_path, SrtmTile(10, 10, np.zeros((1201, 1201), np.int16)), zipped=True)
    with pytest.raises(InputError, match=r"needs SRTM tile N44E020\.hgt"):
        run_stage(drive["aligned"], tmp_path / "out", drive["cfg"], tmp_path)
    with pytest.raises(InputError, match="no such folder"):
        run_stage(drive["aligned"], tmp_path / "out", drive["cfg"], tmp_path / "none")


def test_cli_writes_road_parquet_beside_its_folder(drive):
    out = drive["root"] / "cli"
    _busmap("road", drive["aligned"], "--dem", drive["dem"], "-o", out / "road", "--quiet")
    assert (out / "road.parquet").is_file() and (out / "road" / "road.json").is_file()
    bad = subprocess.run([str(Path(sys.executable).with_name("busmap")), "road",
                          drive["root"] / "nothing.parquet", "-o", out / "x"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr and "nothing.parquet" in bad.stderr
