"""busmap run end to end: a 40-min synthetic recording to maps, bus.toml and report; the
identified bus re-simulated on the recording's own trace; recordings lacking a message;
the real truck log; make's settings stamps."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import runcache

ROOT = Path(__file__).resolve().parents[1]
BUSMAP = str(ROOT / ".venv" / "bin" / "busmap")
TRUCK = ROOT.parent / "shared" / "data" / "real" / "csu-truck-normal.log"

#: Every file of a run folder (docs/identification.md).
RUN_FILES = (
    "decoded/summary.json", "aligned.parquet", "aligned.json", "points/bins.parquet",
    "points/hist.parquet", "points/samples.parquet", "points/points.json",
    "outliers/clean.parquet", "outliers/outliers.json", "torque/torque.json",
    "fuelmap/grid.parquet", "fuelmap/cv.parquet", "fuelmap/fuelmap.json",
    "driveline/driveline.json", "converter/converter.json", "converter/points.parquet",
    "maps/engine.vmap", "maps/engine.vfld", "maps/converter.vtcc", "maps/fuel_map.csv",
    "maps/bsfc_map.csv", "maps/kriging_std.csv", "maps/count.csv", "maps/extrapolated.csv",
    "maps/maps.json", "maps/lookup.mat", "bus.toml", "report.html", "run.json")


def busmap(*args, cwd=ROOT, check=True) -> subprocess.CompletedProcess:
    res = subprocess.run([BUSMAP, *map(str, args)], capture_output=True, text=True, cwd=cwd,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    if check and res.returncode != 0:
        raise AssertionError(f"busmap {' '.join(map(str, args))}: exit {res.returncode}\n"
                             f"{res.stderr[-3000:]}")
    return res


@pytest.fixture(scope="session")
def run40(run_cache):
    """A 40-min recording whose engine controller hides no auxiliary from SPN 514 (the
    recorded fuel is then all explained by what the bus reports), and its run folder
    (tests/runcache.py: the recording in the entry, ``busmap run`` in ``run/``, which
    exited 0 or the entry is not built); what ``busmap run`` printed on stderr."""
    entry = run_cache.get(runcache.known_all40("city12"))
    return entry, runcache.output(entry, "run")


def test_run_writes_every_file(run40):
    base, stderr = run40
    assert "Traceback" not in stderr
    out = base / "run"
    missing = [f for f in RUN_FILES if not (out / f).is_file()]
    assert not missing, (missing, stderr[-3000:])
    run = json.loads((out / "run.json").read_text())
    bad = {k: v["status"] for k, v in run["stages"].items() if v["status"] not in ("ok", "partial")}
    assert not bad, bad
    # one progress line per stage, with its time
    lines = [ln for ln in stderr.splitlines() if ln.startswith("[")]
    assert len(lines) == 13 and all(ln.rstrip().split()[-1] == "s" or " s " in ln for ln in lines)


def _recorded_fuel_g(out: Path) -> float:
    """Total fuel of the recording: LFE SPN 183 × density as aligned.parquet holds it
    (``fuel_rate_raw_g_per_h``, undelayed, with the fault spikes align rejected and counted)
    summed over its time steps."""
    aligned = pl.read_parquet(out / "aligned.parquet", columns=["time_s", "fuel_rate_raw_g_per_h"])
    dt = float(np.median(np.diff(aligned["time_s"].to_numpy())))
    return float(aligned["fuel_rate_raw_g_per_h"].fill_null(0.0).sum()) * dt / 3600.0


def test_identified_bus_burns_the_recorded_fuel(run40, tmp_path):
    """`busmap simulate --bus OUT/bus.toml` on the recording's own trace: total fuel within
    3 % of the recorded LFE total."""
    base, _ = run40
    out = base / "run"
    busmap("cycle", "--from-recording", out / "decoded", "-o", tmp_path / "trace.csv")
    busmap("simulate", "--bus", out / "bus.toml", "--cycle", tmp_path / "trace.csv",
           "-o", tmp_path / "sim.parquet")
    simulated = json.loads((tmp_path / "sim.summary.json").read_text())["fuel_g"]
    recorded = _recorded_fuel_g(out)
    truth = json.loads((base / "truth.json").read_text())["totals"]["fuel_g"]
    assert recorded == pytest.approx(truth, rel=0.01)  # the LFE total is the recording's fuel
    assert simulated == pytest.approx(recorded, rel=0.03), (simulated, recorded)


@pytest.fixture(scope="session")
def synth10(tmp_path_factory):
    return tmp_path_factory.mktemp("omit")


@pytest.mark.parametrize("message, needs", [
    ("LFE", ("fuelmap",)), ("EC1", ("torque",)), ("ETC1", ("converter", "driveline")),
    ("CCVS", ("driveline",))])
def test_a_missing_message_is_said_and_the_rest_runs(synth10, message, needs):
    rec, out = synth10 / f"rec_{message}", synth10 / f"out_{message}"
    busmap("synth", "-o", rec, "--minutes", 6, "--seed", 3, "--no-log", "--omit", message)
    res = busmap("run", rec / "recording.mcap", "-o", out, check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Traceback" not in res.stderr + res.stdout
    run = json.loads((out / "run.json").read_text())
    assert run["stages"]["decode"]["status"] == "ok"
    assert run["stages"]["align"]["status"] in ("ok", "partial")
    said = [m for m in run["not_identified"] if message in str(m["why"])]
    assert said, run["not_identified"]
    assert {m["stage"] for m in said} & set(needs + ("align",)), said
    errors = {k: v.get("not_identified") for k, v in run["stages"].items()
              if v["status"] in ("error", "not_run")}
    assert not errors, errors
    assert (out / "report.html").is_file()
    assert message in (out / "report.html").read_text()


@pytest.mark.skipif(not TRUCK.is_file(), reason=f"the real truck log is not here ({TRUCK})")
def test_real_truck_log_runs_through(tmp_path):
    res = busmap("run", TRUCK, "-o", tmp_path / "truck", check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Traceback" not in res.stderr + res.stdout
    run = json.loads((tmp_path / "truck" / "run.json").read_text())
    assert run["stages"]["decode"]["status"] == "ok"
    assert run["not_identified"], "a truck log without LFE/ETC1 must say what it cannot identify"
    assert all(m["why"] for m in run["not_identified"])
    page = (tmp_path / "truck" / "report.html").read_text()
    assert "What could not be identified" in page


def test_run_on_a_missing_recording_is_one_line(tmp_path):
    res = busmap("run", tmp_path / "nope.mcap", "-o", tmp_path / "out", check=False)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines()[-1].startswith("busmap: error:")
    assert "nope.mcap" in res.stderr and "Traceback" not in res.stderr


def test_settings_stamp_changes_only_with_its_sections(tmp_path):
    import copy

    from acquisition.settings import Settings
    from identification.run import write_stamp

    settings = Settings.load(ROOT / "pipeline.toml")
    stamp = tmp_path / "maps.json"
    assert write_stamp(settings, "maps", stamp)
    first = stamp.stat().st_mtime_ns
    assert not write_stamp(settings, "maps", stamp) and stamp.stat().st_mtime_ns == first
    other = copy.deepcopy(settings.data)
    other["identification"]["fuelmap"]["seed"] = 12345  # not a setting maps reads
    assert not write_stamp(Settings(other, settings.path), "maps", stamp)
    other["identification"]["maps"]["lookup_torque_points"] = 7
    assert write_stamp(Settings(other, settings.path), "maps", stamp)
    assert json.loads(stamp.read_text())["identification.maps"]["lookup_torque_points"] == 7


def test_an_internal_error_exits_non_zero_and_names_the_stage(tmp_path, monkeypatch, capsys):
    """A bug in a stage (here points, made to raise) does not stop the run, but `busmap run`
    exits 3 and names the stage: a data problem is a not_identified, never this."""
    import identification.points_cli as points_cli
    from acquisition.cli import main

    def broken(args):
        raise ZeroDivisionError("a planted bug")

    monkeypatch.setattr(points_cli, "run", broken)
    sample = Path(__file__).resolve().parents[1] / "recordings" / "sample" / "recording.mcap"
    code = main(["run", str(sample), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 3, err[-2000:]
    assert "internal error in points" in err
    log = json.loads((tmp_path / "out" / "run_log.json").read_text())
    points = next(s for s in log["stages"] if s["stage"] == "points")
    assert points["internal"] and "ZeroDivisionError" in points["error"]
    assert (tmp_path / "out" / "report.html").is_file()  # the other stages ran
    assert "ZeroDivisionError: a planted bug" in (tmp_path / "out" / "logs" / "points.txt").read_text()
