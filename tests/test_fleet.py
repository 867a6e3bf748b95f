"""busmap fleet on a Dask LocalCluster of 2 worker processes: synthetic buses of two series
(city12 and artic18 from busmap synth, several days each, one day as two rotated files),
merged per vehicle and per series; merge equals whole; an incremental second run; a worker
killed mid-run; corrupt and truncated files among good ones; the hive dataset."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest

ROOT = Path(__file__).resolve().parents[1]
BUSMAP = str(ROOT / ".venv" / "bin" / "busmap")
BUSES = ROOT / "simulation" / "buses"
START_NS = 1765000000000000000
DAY_NS = 86400 * 10**9

#: vehicle: (truth bus, [(day, minutes, seed)]). Series by bus model (fleet.toml).
FLEET = {
    "city-a": ("city12", [(0, 5, 31), (1, 5, 32)]),
    "city-b": ("city12", [(0, 8, 33)]),            # one day, logged as two rotated files
    "artic-a": ("artic18", [(0, 5, 41), (1, 5, 42)]),
    "artic-b": ("artic18", [(0, 5, 43), (2, 5, 44)]),
}
#: held back for the incremental run: city-a's third day
LATE = ("city-a", "city12", 2, 5, 35)


def busmap(*args, check=True):
    res = subprocess.run([BUSMAP, *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    if check and res.returncode != 0:
        raise AssertionError(f"busmap {' '.join(map(str, args))}: exit {res.returncode}\n"
                             f"{res.stderr[-3000:]}")
    return res


def _synth_all(jobs, scratch: Path) -> None:
    """busmap synth for each (vehicle, bus, day, minutes, seed), in parallel."""
    procs = []
    for vehicle, bus, day, minutes, seed in jobs:
        folder = scratch / f"{vehicle}-{day}"
        procs.append(subprocess.Popen(
            [BUSMAP, "synth", "-o", str(folder), "--bus", str(BUSES / f"{bus}.toml"),
             "--minutes", str(minutes), "--seed", str(seed), "--no-log", "--vehicle", vehicle,
             "--start-ns", str(START_NS + day * DAY_NS + seed * 10**9)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
    for p in procs:
        _, err = p.communicate()
        assert p.returncode == 0, err[-2000:]


def _split(src: Path, first: Path, second: Path) -> None:
    """Two rotated files of one recording, cut at its middle frame time, metadata kept."""
    from acquisition.formats import write_frames
    from acquisition.mcap_format import iter_batches, read_metadata, summarize

    meta = read_metadata(src)["busmap.recording"]
    info = summarize(src)
    cut = (info["start_ns"] + info["end_ns"]) // 2
    write_frames(first, iter_batches(src, end_ns=cut), metadata=meta)
    write_frames(second, iter_batches(src, start_ns=cut), metadata=meta)


@pytest.fixture(scope="session")
def fleet_dir(tmp_path_factory):
    base = tmp_path_factory.mktemp("fleet")
    scratch, root = base / "synth", base / "fleet"
    jobs = [(v, bus, d, m, s) for v, (bus, days) in FLEET.items() for d, m, s in days]
    _synth_all([*jobs, LATE], scratch)
    for vehicle, bus, day, _, _ in jobs:
        (root / vehicle).mkdir(parents=True, exist_ok=True)
        rec = scratch / f"{vehicle}-{day}" / "recording.mcap"
        if vehicle == "city-b":
            _split(rec, root / vehicle / f"day{day}_000.mcap", root / vehicle / f"day{day}_001.mcap")
        else:
            shutil.copy(rec, root / vehicle / f"day{day}.mcap")
    (root / "fleet.toml").write_text('[series]\ncity12 = ["city-a", "city-b"]\n'
                                     'artic18 = ["artic-a", "artic-b"]\n')
    return base, root, scratch


#: What the reduce step leaves out in these tests (minutes each per group on a loaded
#: 2-core machine); the whole run of the merge check leaves out the same.
SKIPPED = ["road", "roadload", "fuelmodel"]


@pytest.fixture(scope="session")
def config(tmp_path_factory) -> Path:
    """pipeline.toml with ``[fleet] skip_stages`` = SKIPPED and ``[identification] stages``
    without them (for busmap run), path settings made absolute (the copy is elsewhere)."""
    import tomllib

    text = (ROOT / "pipeline.toml").read_text()
    doc = tomllib.loads(text)
    stages = [s for s in doc["identification"]["stages"] if s not in SKIPPED]
    assert "skip_stages = []" in text
    text = text.replace("skip_stages = []", f"skip_stages = {json.dumps(SKIPPED)}")
    # paths are relative to the settings file: those of the project's files made absolute
    text = re.sub(r'= "([\w.-]+/[\w./-]+)"',
                  lambda m: f'= "{ROOT / m[1]}"' if (ROOT / m[1]).exists() else m[0], text)
    path = tmp_path_factory.mktemp("config") / "pipeline.toml"
    path.write_text(text)
    return path, stages


@pytest.fixture(scope="session")
def settings(config):
    from acquisition.settings import Settings

    return Settings.load(config[0])


@pytest.fixture(scope="session")
def client(settings):
    from identification.fleet import make_client

    client, cluster = make_client(settings, workers=2)
    yield client
    client.close()
    cluster.close()


@pytest.fixture(scope="session")
def fleet_runs(fleet_dir, client, settings):
    """A first run over every file but the late one, then a second with it added."""
    from identification.fleet import run_fleet

    base, root, scratch = fleet_dir
    out = base / "out"
    lines1, lines2 = [], []
    first = run_fleet(root, out, client, settings, progress=lines1.append)
    shutil.copytree(out / "city-a", base / "first-city-a")  # two days, for the multi-day check
    vehicle, _, day, _, _ = LATE
    shutil.copy(scratch / f"{vehicle}-{day}" / "recording.mcap", root / vehicle / f"day{day}.mcap")
    second = run_fleet(root, out, client, settings, progress=lines2.append)
    return out, first, second, lines1, lines2


def test_first_run_processes_every_file(fleet_runs):
    out, first, _, lines, _ = fleet_runs
    files = sum(len(days) for _, days in FLEET.values()) + 1  # city-b's day is two files
    assert first["files"] == {"total": files, "processed": files, "unchanged": 0, "ok": files,
                              "partial": 0, "failed": 0}, first["files"]
    assert first["vehicles"] == {"artic-a": 2, "artic-b": 2, "city-a": 2, "city-b": 2}
    assert first["series"] == {"artic18": ["artic-a", "artic-b"], "city12": ["city-a", "city-b"]}
    # progress: files done/total, frames per second, the dashboard
    assert any(f"files {files}/{files}" in ln and "frames/s" in ln for ln in lines), lines
    assert "dashboard http" in lines[0], lines[0]
    assert first["throughput"]["frames_per_s"] > 0 and first["workers"] == 2
    groups = {(g["kind"], g["name"]): g for g in first["groups"]}
    assert len(groups) == 6
    for g in groups.values():
        bad = {s: st for s, st in g["stages"].items() if st not in ("ok", "partial")}
        assert not bad, (g["name"], bad, g["errors"])


def test_second_run_processes_only_the_new_file(fleet_runs):
    """Only the new file is decoded (a day later: no other file's halo reaches it); city-a's
    fuel-signal delay is fitted again over its three files, so its files' points are made
    again with it (and only those), and only city-a and its series are merged again."""
    _, first, second, _, lines = fleet_runs
    assert second["files"]["processed"] == 1 and second["files"]["failed"] == 0, second["files"]
    assert second["steps"]["decoded"] == 1 and second["steps"]["points_made"] == 3, second["steps"]
    assert second["fuel_lag_refitted"] == ["city-a"], second["fuel_lag_refitted"]
    assert {v: d for v, d in second["fuel_lag"].items() if v != "city-a"} == \
        {v: d for v, d in first["fuel_lag"].items() if v != "city-a"}
    assert any("fuel-signal delay of city-a" in ln for ln in lines), lines
    assert second["vehicles"]["city-a"] == 3
    merged = {(g["kind"], g["name"]) for g in second["groups"] if not g.get("reused")}
    assert merged == {("vehicle", "city-a"), ("series", "city12")}, merged
    assert any("files 1/1" in ln for ln in lines), lines


def test_run_folders_look_like_busmap_run(fleet_runs):
    from test_run import RUN_FILES  # tests/ is on sys.path under pytest

    out = fleet_runs[0]
    for folder in ("city-a", "artic-b", "series/city12", "series/artic18"):
        missing = [f for f in RUN_FILES if not (out / folder / f).is_file()]
        assert not missing, (folder, missing)
        run = json.loads((out / folder / "run.json").read_text())
        assert run["stages"]["fuelmap"]["status"] in ("ok", "partial"), folder


def test_dataset_is_hive_partitioned(fleet_runs):
    """polars reads the dataset without busmap: vehicle and date from the paths."""
    out = fleet_runs[0]
    eec1 = pl.scan_parquet(out / "dataset" / "EEC1" / "**" / "*.parquet",
                           hive_partitioning=True)
    per = (eec1.group_by("vehicle", "date").agg(pl.len().alias("frames")).collect()
           .sort("vehicle", "date"))
    got = {(r["vehicle"], str(r["date"])) for r in per.iter_rows(named=True)}
    want = {(v, f"2025-12-{6 + d:02d}") for v, (_, days) in FLEET.items() for d, _, _ in days}
    want.add((LATE[0], f"2025-12-{6 + LATE[2]:02d}"))
    assert got == want
    manifest = json.loads((out / "manifest.json").read_text())
    total = sum(r["frames"] for r in manifest["files"].values())
    summaries = sum(json.loads((out / r["part"] / "decoded" / "summary.json").read_text())
                    ["frames"] for r in manifest["files"].values())
    assert total == summaries > 0
    aligned = pl.scan_parquet(out / "dataset" / "aligned" / "**" / "*.parquet",
                              hive_partitioning=True).select(pl.len()).collect().item()
    assert aligned == sum(r["rows"] for r in manifest["files"].values())


def _bins(folder: Path) -> pl.DataFrame:
    return pl.read_parquet(folder / "points" / "bins.parquet").sort("speed_bin", "torque_bin")


def test_vehicle_points_are_the_sum_of_its_files(fleet_runs):
    """The reduce step is exact: a vehicle's bins are the sums of its files' bins."""
    out = fleet_runs[0]
    manifest = json.loads((out / "manifest.json").read_text())
    parts = [pl.read_parquet(out / r["part"] / "points" / "bins.parquet")
             for r in manifest["files"].values() if r["vehicle"] == "artic-b"]
    summed = (pl.concat(parts).group_by("speed_bin", "torque_bin")
              .agg(pl.all().sum()).sort("speed_bin", "torque_bin"))
    got = _bins(out / "artic-b")
    assert got["n"].to_list() == summed["n"].to_list()
    np.testing.assert_allclose(got["sum_fuel_g_per_h"], summed["sum_fuel_g_per_h"], rtol=1e-12)


@pytest.fixture(scope="session")
def whole_city_b(fleet_dir, config):
    """busmap run (the stages the fleet ran) on the concatenation of city-b's two rotated
    files."""
    from identification.run import run_all

    base, root, _ = fleet_dir
    log = run_all(root / "city-b", base / "whole-city-b", config[1], config=str(config[0]),
                  progress=lambda _: None)
    assert all(s["status"] in ("ok", "partial") for s in log["stages"]), log["stages"]
    return base / "whole-city-b"


def _assert_same_points(a: Path, b: Path) -> None:
    """The same steady samples in the same bins: n identical, sums to rounding."""
    pa, pb = _bins(a), _bins(b)
    assert pa.select("speed_bin", "torque_bin", "n").equals(pb.select("speed_bin", "torque_bin", "n"))
    for col in ("sum_speed_rpm", "sum_indicated_torque_nm", "sum_fuel_g_per_h", "sum2_fuel_g_per_h"):
        np.testing.assert_allclose(pa[col], pb[col], rtol=1e-9, err_msg=col)
    lag_a, lag_b = (json.loads((f / "aligned.json").read_text())["identified"]["fuel_lag"]
                    for f in (a, b))
    assert lag_a["delay_s"] is not None and abs(lag_a["delay_s"] - lag_b["delay_s"]) < 1e-9
    assert lag_a["samples"] == lag_b["samples"], (lag_a, lag_b)


def test_merge_equals_whole(fleet_runs, whole_city_b):
    """city-b's fleet result against busmap run on the concatenation of its two rotated
    files, to floating-point noise: each file was aligned with the edges of its neighbour
    (the halo) on the absolute grid and counted only the samples it owns, the fuel-signal
    delay was fitted once to the files' concatenated fit inputs, and the vehicle's
    aligned table is every owned row with the friction curve of all of them. Sums are
    summed in another order (rtol 1e-9); the maps are fitted to them (rtol 1e-6)."""
    from simulation.maps import read_vfld, read_vmap, read_vtcc

    fleet = fleet_runs[0] / "city-b"
    _assert_same_points(fleet, whole_city_b)
    ta = pl.read_parquet(fleet / "aligned.parquet")
    tb = pl.read_parquet(whole_city_b / "aligned.parquet")
    assert ta.columns == tb.columns and ta.height == tb.height > 1000
    for col in ta.columns:
        x, y = (t[col].cast(pl.Float64).to_numpy() for t in (ta, tb))
        np.testing.assert_array_equal(np.isnan(x), np.isnan(y), err_msg=col)
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9, equal_nan=True, err_msg=col)
    fa, fb = read_vfld(fleet / "maps" / "engine.vfld"), read_vfld(whole_city_b / "maps" / "engine.vfld")
    np.testing.assert_array_equal(fa.speed_rpm, fb.speed_rpm)
    np.testing.assert_allclose(fa.full_load_torque_nm, fb.full_load_torque_nm, rtol=1e-6)
    np.testing.assert_allclose(fa.motoring_torque_nm, fb.motoring_torque_nm, rtol=1e-6)
    ca, cb = read_vtcc(fleet / "maps" / "converter.vtcc"), read_vtcc(whole_city_b / "maps" / "converter.vtcc")
    np.testing.assert_allclose(ca.torque_ratio, cb.torque_ratio, rtol=1e-6)
    ma, mb = read_vmap(fleet / "maps" / "engine.vmap"), read_vmap(whole_city_b / "maps" / "engine.vmap")
    np.testing.assert_array_equal(ma.speed_rpm, mb.speed_rpm)
    np.testing.assert_array_equal(ma.torque_nm, mb.torque_nm)
    np.testing.assert_allclose(ma.fuel_g_per_h, mb.fuel_g_per_h, rtol=1e-6, atol=1e-6)


def test_points_own_pieces_sum_to_the_whole(whole_city_b, config, tmp_path):
    """busmap points --own: the whole aligned table cut at its middle, each piece counted
    with all samples labelled; merged, the pieces are the whole's bins and counts, and the
    pieces' points.json is the stage's (coverage, steady share, the span owned)."""
    aligned = whole_city_b / "aligned.parquet"
    t = pl.read_parquet(aligned, columns=["time_s"])["time_s"].to_numpy()
    cut = float(t[len(t) // 2])
    for name, span in (("first", f"{t[0] - 1.0},{cut}"), ("second", f"{cut},inf")):
        busmap("--config", config[0], "points", aligned, "--own", span, "-o", tmp_path / name,
               "--quiet")
    busmap("--config", config[0], "points", "--merge", tmp_path / "first", tmp_path / "second",
           "-o", tmp_path / "merged" / "points", "--quiet")
    whole = pl.read_parquet(whole_city_b / "points" / "bins.parquet").sort("speed_bin", "torque_bin")
    merged = _bins(tmp_path / "merged")
    assert merged.select("speed_bin", "torque_bin", "n").equals(whole.select("speed_bin", "torque_bin", "n"))
    np.testing.assert_allclose(merged["sum_fuel_g_per_h"], whole["sum_fuel_g_per_h"], rtol=1e-9)
    doc = json.loads((tmp_path / "second" / "points.json").read_text())
    want = json.loads((whole_city_b / "points" / "points.json").read_text())
    assert doc["identified"]["owned_s"] == [cut, float("inf")]
    assert set(doc["identified"]) - {"owned_s"} == set(want["identified"])
    assert set(doc["counts"]) == set(want["counts"])
    halves = [json.loads((tmp_path / n / "points.json").read_text())["counts"]
              for n in ("first", "second")]
    assert sum(c["samples"] for c in halves) == want["counts"]["samples"]
    assert sum(c["steady"] for c in halves) == want["counts"]["steady"]
    res = busmap("--config", config[0], "points", aligned, "--own", "5,1", "-o", tmp_path / "bad",
                 check=False)
    assert res.returncode == 2 and "Traceback" not in res.stderr and "T0" in res.stderr, res.stderr


def test_file_points_are_written_by_the_points_stage(fleet_runs, whole_city_b):
    """A file's points.json in the fleet has the keys busmap points writes (one writer),
    with the span the file owns."""
    out = fleet_runs[0]
    want = json.loads((whole_city_b / "points" / "points.json").read_text())
    manifest = json.loads((out / "manifest.json").read_text())["files"]
    for rel, r in manifest.items():
        doc = json.loads((out / r["part"] / "points" / "points.json").read_text())
        assert set(doc) == set(want) and set(doc["counts"]) == set(want["counts"]), rel
        assert doc["identified"]["owned_s"] == r["own_s"], rel
        assert doc["identified"]["coverage"]["bins"] > 0, rel


@pytest.fixture(scope="session")
def whole_city_a(fleet_dir, config):
    """busmap run on a folder of city-a's first two days (a day of silence between them)."""
    from identification.run import run_all

    base, root, _ = fleet_dir
    days = base / "city-a-two-days"
    days.mkdir()
    for day in (0, 1):
        shutil.copy(root / "city-a" / f"day{day}.mcap", days / f"day{day}.mcap")
    log = run_all(days, base / "whole-city-a", config[1], config=str(config[0]),
                  progress=lambda _: None)
    return base / "whole-city-a", log


def test_run_on_a_multi_day_folder(fleet_runs, fleet_dir, whole_city_a, whole_city_b):
    """busmap run on two days of one bus finds the EC1 and EEC3 senders (their rate is over
    the time the bus was heard, not over the night between) and identifies as on one day:
    every stage runs, the same points and fuel delay as the fleet's city-a (both days,
    first run), the map as accurate against the truth as a one-day run."""
    folder, log = whole_city_a
    bad = {s["stage"]: s.get("error") for s in log["stages"] if s["status"] not in ("ok", "partial")}
    assert not bad, bad
    ident = json.loads((folder / "aligned.json").read_text())["identified"]
    for msg in ("EC1", "EEC3", "EEC1", "LFE"):
        assert ident["sources"][msg]["source_address"] is not None, ident["sources"][msg]
        assert msg not in ident["missing_messages"], ident["missing_messages"]
    assert ident["reference_torque_nm"]["source"] == "EC1 SPN 544"
    _assert_same_points(fleet_dir[0] / "first-city-a", folder)
    truth = fleet_dir[2] / "city-a-0" / "truth.vmap"
    single = _map_error_pct(whole_city_b, truth)
    assert _map_error_pct(folder, truth) <= max(1.5 * single, 1.5), single


def _map_error_pct(folder: Path, truth_vmap: Path) -> float:
    """Median |map − truth| / truth in % over the run's accepted bins."""
    from simulation.engine import FuelInterpolator
    from simulation.maps import read_vmap

    clean = pl.read_parquet(folder / "outliers" / "clean.parquet").filter(~pl.col("rejected"))
    n, t = clean["engine_speed_rpm"].to_numpy(), clean["torque_nm"].to_numpy()
    ours = FuelInterpolator(read_vmap(folder / "maps" / "engine.vmap"))(n, t, outside="nan")
    truth = FuelInterpolator(read_vmap(truth_vmap))(n, t, outside="nan")
    keep = np.isfinite(ours) & np.isfinite(truth) & (truth > 0)
    assert keep.sum() > 10, folder
    return float(np.median(np.abs(ours[keep] - truth[keep]) / truth[keep]) * 100)


def test_vehicle_and_series_maps_against_truth(fleet_runs, fleet_dir, whole_city_b):
    """Each vehicle's map as accurate as a single-recording run (city-b's busmap run), and
    each series map close to its buses' maps."""
    from simulation.engine import FuelInterpolator
    from simulation.maps import read_vmap

    out = fleet_runs[0]
    scratch = fleet_dir[2]
    truth = {"city12": scratch / "city-b-0" / "truth.vmap",
             "artic18": scratch / "artic-a-0" / "truth.vmap"}
    single = _map_error_pct(whole_city_b, truth["city12"])
    errors = {v: _map_error_pct(out / v, truth[bus]) for v, (bus, _) in FLEET.items()}
    series = {s: _map_error_pct(out / "series" / s, truth[s]) for s in truth}
    print("single-recording", single, "vehicles", errors, "series", series)
    for v, err in errors.items():
        assert err <= max(1.5 * single, 1.5), (v, err, single)
    for s, err in series.items():
        assert err <= max(1.5 * single, 1.5), (s, err, single)
        smap = FuelInterpolator(read_vmap(out / "series" / s / "maps" / "engine.vmap"))
        for v, (bus, _) in FLEET.items():
            if bus != s:
                continue
            clean = pl.read_parquet(out / v / "outliers" / "clean.parquet").filter(~pl.col("rejected"))
            n, t = clean["engine_speed_rpm"].to_numpy(), clean["torque_nm"].to_numpy()
            vmap = FuelInterpolator(read_vmap(out / v / "maps" / "engine.vmap"))(n, t, outside="nan")
            rel = np.abs(smap(n, t, outside="nan") - vmap) / np.maximum(vmap, 1.0)
            rel = rel[np.isfinite(rel)]
            assert rel.size > 10 and np.median(rel) < 0.02, (s, v, np.median(rel))


def test_worker_killed_mid_run(fleet_dir, fleet_runs, client, settings):
    """One of the two worker processes killed while files are processed: its tasks run
    elsewhere, every file's statistics equal the undisturbed run's, the report says so."""
    import signal

    from identification.fleet import run_fleet

    base, root, _ = fleet_dir
    out = base / "killed"
    killed = []

    def kill_one(line: str) -> None:
        if killed or "files 1/" not in line:
            return
        busy = {w: keys for w, keys in client.processing().items() if keys}
        pids = client.run(os.getpid)
        victim = next(iter(busy), None) or next(iter(pids))
        os.kill(pids[victim], signal.SIGKILL)
        killed.append(victim)

    report = run_fleet(root, out, client, settings, groups=False, progress=kill_one)
    assert killed
    assert report["files"]["failed"] == 0 and report["files"]["processed"] == report["files"]["total"]
    assert report["retried"], "the report names the retried files"
    assert all(r["attempts"] >= 2 for r in report["retried"])
    undisturbed = json.loads((fleet_runs[0] / "manifest.json").read_text())["files"]
    again = json.loads((out / "manifest.json").read_text())["files"]
    assert set(again) == set(undisturbed)
    for rel, r in again.items():
        assert r["sha256"] == undisturbed[rel]["sha256"] and r["frames"] == undisturbed[rel]["frames"]
        a = pl.read_parquet(out / r["part"] / "points" / "bins.parquet")
        b = pl.read_parquet(fleet_runs[0] / undisturbed[rel]["part"] / "points" / "bins.parquet")
        assert a.equals(b), rel


def test_corrupt_and_truncated_files_are_reported(fleet_dir, client, settings):
    from identification.fleet import run_fleet

    base, root, _ = fleet_dir
    bad = base / "bad"
    (bad / "city-a").mkdir(parents=True)
    good = root / "city-a" / "day0.mcap"
    shutil.copy(good, bad / "city-a" / "day0.mcap")
    rng = np.random.default_rng(1)
    (bad / "city-a" / "junk.mcap").write_bytes(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    _rewrite_small_chunks(root / "artic-a" / "day0.mcap", base / "chunked.mcap")
    data = (base / "chunked.mcap").read_bytes()  # a logger that died: cut mid-chunk
    (bad / "city-a" / "cut.mcap").write_bytes(data[: int(len(data) * 0.6)])
    (bad / "city-a" / "empty.mcap").write_bytes(b"")
    report = run_fleet(bad, base / "bad-out", client, settings, groups=False,
                       progress=lambda line: None)
    failed = {f["file"]: f["reason"] for f in report["failed"]}
    assert set(failed) == {"city-a/junk.mcap", "city-a/empty.mcap"}, failed
    assert all(name.split("/")[-1] in why for name, why in failed.items()), failed
    notes = {n["file"]: n["note"] for n in report["notes"]}
    assert "city-a/cut.mcap" in notes and "cut off" in notes["city-a/cut.mcap"], notes
    assert report["files"]["ok"] + report["files"]["partial"] == 2
    assert report["vehicles"] == {"city-a": 1, "artic-a": 1}
    on_disk = json.loads((base / "bad-out" / "fleet.json").read_text())
    assert on_disk["failed"] == report["failed"]
    # a file gone from DIR leaves the manifest and the dataset; nothing else is read again
    fid = json.loads((base / "bad-out" / "manifest.json").read_text())["files"]["city-a/day0.mcap"]["id"]
    assert list((base / "bad-out" / "dataset").rglob(f"{fid}.parquet"))
    (bad / "city-a" / "day0.mcap").unlink()
    again = run_fleet(bad, base / "bad-out", client, settings, groups=False,
                      progress=lambda line: None)
    assert again["removed"] == ["city-a/day0.mcap"] and again["files"]["processed"] == 0
    assert not list((base / "bad-out" / "dataset").rglob(f"{fid}.parquet"))
    assert {f["file"] for f in again["failed"]} == set(failed)


#: The VIN of the VI-sending drive of the imported-logs test (ISO 3779, 17 characters).
VIN = "YS2K4X20001857341"


def _import_log(src: Path, dest: Path, scratch: Path, **span) -> None:
    """What a user brings from another logger: ``src``'s frames (of ``span``) as candump -L
    text, read back by ``busmap import`` without --vehicle (no vehicle in the metadata)."""
    import argparse

    from acquisition.commands import run_import
    from acquisition.formats import write_frames
    from acquisition.mcap_format import iter_batches

    log = scratch / (dest.stem + ".log")
    write_frames(log, iter_batches(src, **span), fmt="candump")
    dest.parent.mkdir(parents=True, exist_ok=True)
    run_import(argparse.Namespace(inputs=[str(log)], output=str(dest), format=None, bus=None,
                                  vehicle=None, strict=False))


@pytest.fixture(scope="session")
def imported_fleet(fleet_dir, run_cache, tmp_path_factory):
    """A folder of imported logs: a VI-sending bus and a city12 bus (its engine claims
    address 0x00 at power-on) each logged as two rotated files, two artic18 buses (engine
    at 0x01: no engine NAME), in vehicle folders and flat."""
    import runcache
    from acquisition.mcap_format import summarize

    _, root, _ = fleet_dir
    vin_rec = run_cache.get(runcache.synth_recipe(
        "fleet-vin", "--minutes", 4, "--seed", 46, "--vin", VIN, "--vehicle", "vin-bus",
        "--bus", runcache.bus_file("city12"))) / "recording.mcap"
    base = tmp_path_factory.mktemp("imported")
    bare, scratch = base / "fleet", base / "logs"
    scratch.mkdir()
    info = summarize(vin_rec)
    cut = (info["start_ns"] + info["end_ns"]) // 2
    _import_log(vin_rec, bare / "depot" / "vin-a.mcap", scratch, end_ns=cut)
    _import_log(vin_rec, bare / "depot" / "vin-b.mcap", scratch, start_ns=cut)
    city = summarize(root / "city-a" / "day0.mcap")  # logged as two: claims in the first
    cut = (city["start_ns"] + city["end_ns"]) // 2
    _import_log(root / "city-a" / "day0.mcap", bare / "bus-77" / "monday.mcap", scratch,
                end_ns=cut)
    _import_log(root / "city-a" / "day0.mcap", bare / "bus-77" / "monday-late.mcap", scratch,
                start_ns=cut)
    _import_log(root / "artic-b" / "day0.mcap", bare / "bus-88" / "evening.mcap", scratch)
    _import_log(root / "artic-a" / "day0.mcap", bare / "loose-log.mcap", scratch)
    return base, bare


def test_imported_logs_are_named_without_metadata(imported_fleet, client, settings):
    """No file has a vehicle in its metadata: every one is processed, the VIN-bearing
    bus's two files are one vehicle, its VIN; the others are named by the engine's NAME
    (the city bus's second file, without the claims, by its folder-mate's), their folder
    or their stem (with a note); fleet.json says which source named each."""
    from acquisition.mcap_format import read_metadata
    from identification.fleet import run_fleet
    from simulation.synth import ecu_name, vehicle_serial
    from identification.vehicle_id import engine_name_id

    base, bare = imported_fleet
    files = sorted(str(p.relative_to(bare)) for p in bare.rglob("*.mcap"))
    assert not any((read_metadata(bare / f).get("busmap.recording") or {}).get("vehicle")
                   for f in files)
    report = run_fleet(bare, base / "out", client, settings, groups=False,
                       progress=lambda line: None)
    assert report["failed"] == [], report["failed"]
    assert report["files"]["processed"] == report["files"]["total"] == len(files) == 6
    assert report["files"]["ok"] + report["files"]["partial"] == 6
    engine = engine_name_id(ecu_name(0x00, 0, vehicle_serial("city-a")))  # city-a's engine
    assert report["vehicles"] == {VIN: 2, engine: 2, "bus-88": 1, "loose-log": 1}
    assert report["vehicle_sources"] == {"vin": 2, "engine name": 2, "folder": 1, "file name": 1}
    assert report["vehicle_named_by"] == [
        {"file": "bus-77/monday-late.mcap", "vehicle": engine, "from": "engine name",
         "via": "folder"},
        {"file": "bus-77/monday.mcap", "vehicle": engine, "from": "engine name",
         "engine_name": engine},
        {"file": "bus-88/evening.mcap", "vehicle": "bus-88", "from": "folder"},
        {"file": "depot/vin-a.mcap", "vehicle": VIN, "from": "vin", "vin": VIN,
         "engine_name": engine_name_id(ecu_name(0x00, 0, vehicle_serial("vin-bus")))},
        {"file": "depot/vin-b.mcap", "vehicle": VIN, "from": "vin", "vin": VIN},
        {"file": "loose-log.mcap", "vehicle": "loose-log", "from": "file name"}]
    notes = [n for n in report["notes"] if n["file"] == "loose-log.mcap"]
    assert len(notes) == 1 and "named by its file stem" in notes[0]["note"], report["notes"]
    # each bus's two rotated files are one vehicle's chain: the second read the first's edge
    manifest = json.loads((base / "out" / "manifest.json").read_text())["files"]
    for second in ("depot/vin-b.mcap", "bus-77/monday-late.mcap"):
        assert manifest[second]["prepared"]["edges"]["before"]["frames"] > 0, second
    assert {rel: f["vehicle_source"] for rel, f in manifest.items()} == {
        r["file"]: r["from"] for r in report["vehicle_named_by"]}
    on_disk = json.loads((base / "out" / "fleet.json").read_text())
    assert on_disk["vehicle_named_by"] == report["vehicle_named_by"]

    # --vehicle-from: beats the engine NAME and the folder, not the VIN; a renamed file
    # moves in the dataset, and only it is decoded again
    monday = manifest["bus-77/monday.mcap"]["id"]
    again = run_fleet(bare, base / "out", client, settings, groups=False,
                      progress=lambda line: None, vehicle_from=r"(?P<vehicle>bus-\d+)/")
    assert again["vehicles"] == {VIN: 2, "bus-77": 2, "bus-88": 1, "loose-log": 1}
    assert again["vehicle_sources"] == {"vin": 2, "regex": 3, "file name": 1}
    assert again["renamed"] == [
        {"file": "bus-77/monday-late.mcap", "from": engine, "to": "bus-77"},
        {"file": "bus-77/monday.mcap", "from": engine, "to": "bus-77"}]
    assert again["steps"]["scanned"] == 6 and again["steps"]["decoded"] == 2, again["steps"]
    held = {p.parent.parent.name for p in (base / "out" / "dataset").rglob(f"{monday}.parquet")}
    assert held == {"vehicle=bus-77"}, held


def _rewrite_small_chunks(src: Path, dest: Path) -> None:
    """The recording in 64 KiB chunks, as the logger flushes them (not synth's one chunk)."""
    from acquisition.mcap_format import McapFrameWriter, iter_batches, read_metadata

    with McapFrameWriter(dest, metadata=read_metadata(src)["busmap.recording"],
                         chunk_size=64 * 1024) as writer:
        for batch in iter_batches(src):
            writer.write(batch)


def test_cli_errors_are_one_line(tmp_path):
    res = busmap("fleet", tmp_path / "nowhere", "-o", tmp_path / "o", check=False)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "nowhere" in res.stderr and "not a folder" in res.stderr
    (tmp_path / "empty").mkdir()
    res = busmap("fleet", tmp_path / "empty", "-o", tmp_path / "o", "--workers", "1", check=False)
    assert res.returncode == 2 and "no recording" in res.stderr, res.stderr[-500:]
    res = busmap("fleet", tmp_path / "empty", "-o", tmp_path / "o", "--vehicle-from", "(bus",
                 check=False)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-500:]
    assert "--vehicle-from '(bus': not a regular expression" in res.stderr, res.stderr
