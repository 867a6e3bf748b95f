"""`busmap run` end to end on 40-minute synthetic recordings of two different truth buses,
several seeds, one pipeline.toml: the fuel map and the fuel-signal delay against the truth.

Tolerances are issue 7's: at the operating points the bus visited, inside the measured hull,
the fuel map's median |error| ≤ 1 % and its 95th percentile ≤ 3 % of the true fuel rate; the
fuel-signal delay within 0.1 s. The naive baseline (bin means + scipy griddata) is computed in
the same run; busmap's map must not be worse than it.
"""
from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.accuracy import fuel_delay_error_s, fuel_map_accuracy  # noqa: E402

BUSMAP = str(Path(sys.executable).with_name("busmap"))
CASES = [("city12", 5), ("city12", 9), ("artic18", 5), ("artic18", 9)]
MINUTES = 40


def _make(base: Path, bus: str, seed: int) -> Path:
    folder = base / f"{bus}_{seed}"
    subprocess.run([BUSMAP, "synth", "-o", str(folder), "--bus", f"simulation/buses/{bus}.toml",
                    "--minutes", str(MINUTES), "--seed", str(seed), "--no-log"],
                   cwd=REPO, check=True, capture_output=True, timeout=600)
    out = subprocess.run([BUSMAP, "run", str(folder / "recording.mcap"), "-o", str(folder / "run")],
                         cwd=REPO, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    return folder


@pytest.fixture(scope="session")
def runs(tmp_path_factory) -> dict[tuple[str, int], Path]:
    base = tmp_path_factory.mktemp("e2e")
    with ThreadPoolExecutor(2) as pool:
        folders = list(pool.map(lambda case: _make(base, *case), CASES))
    return dict(zip(CASES, folders))


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[f"{b}-seed{s}" for b, s in CASES])
def test_fuel_map_within_issue_tolerance_at_visited_points(runs, case):
    folder = runs[case]
    acc = fuel_map_accuracy(folder / "run", folder)
    ours, base = acc["busmap"], acc["baseline"]
    assert ours["points"] > 1000, acc
    assert ours["median_abs_pct"] <= 1.0, acc
    assert ours["p95_abs_pct"] <= 3.0, acc
    assert ours["p95_abs_pct"] <= base["p95_abs_pct"], acc


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[f"{b}-seed{s}" for b, s in CASES])
def test_fuel_signal_delay_within_a_tenth_of_a_second(runs, case):
    folder = runs[case]
    assert abs(fuel_delay_error_s(folder / "run", folder)) <= 0.1


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES[::2], ids=["city12", "artic18"])
def test_run_folder_is_complete(runs, case):
    run = runs[case] / "run"
    for name in ("aligned.parquet", "aligned.json", "points/bins.parquet", "points/hist.parquet",
                 "outliers/clean.parquet", "fuelmap/grid.parquet", "torque/torque.json",
                 "driveline/driveline.json", "converter/converter.json", "maps/engine.vmap",
                 "maps/engine.vfld", "maps/converter.vtcc", "maps/maps.json", "maps/lookup.mat",
                 "bus.toml", "report.html", "run.json"):
        assert (run / name).is_file(), name
