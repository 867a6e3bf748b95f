"""`busmap run` end to end on 40-minute synthetic recordings of two different truth buses,
several seeds, one pipeline.toml: the fuel map and the fuel-signal delay against the truth.

Tolerances are issue 7's: at the operating points the bus visited, inside the measured hull,
the fuel map's median |error| ≤ 1 % and its 95th percentile ≤ 3 % of the true fuel rate; the
fuel-signal delay within 0.1 s. The naive baseline (bin means + scipy griddata) is computed in
the same run; busmap's map must not be worse than it.
"""
from __future__ import annotations

import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import runcache

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.accuracy import fuel_delay_error_s, fuel_map_accuracy  # noqa: E402

#: `make test`: one seed of each truth bus; the same claims on four more seeds (9 was here
#: before issue 17) are `make test-long`'s (:data:`LONG_CASES`).
CASES = [("city12", 5), ("artic18", 5)]
MINUTES = 40


def recipe(bus: str, seed: int) -> runcache.Recipe:
    """``busmap synth`` of the truth bus (the recording in the entry), ``busmap run`` in
    ``run/`` (tests/runcache.py: built once, exit 0 or not built)."""
    return runcache.synth_recipe(f"e2e-{bus}-{seed}", "--bus", runcache.bus_file(bus),
                                 "--minutes", MINUTES, "--seed", seed, run="run")


@pytest.fixture(scope="session")
def runs(run_cache) -> dict[tuple[str, int], Path]:
    with ThreadPoolExecutor(2) as pool:
        folders = list(pool.map(lambda case: run_cache.get(recipe(*case)), CASES))
    for folder in folders:
        assert "Traceback" not in runcache.output(folder, "run")
    return dict(zip(CASES, folders))


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[f"{b}-seed{s}" for b, s in CASES])
def test_fuel_map_within_issue_tolerance_at_visited_points(runs, case):
    _check_fuel_map(runs[case])


def _check_fuel_map(folder: Path) -> None:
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
@pytest.mark.parametrize("case", CASES, ids=["city12", "artic18"])
def test_run_folder_is_complete(runs, case):
    run = runs[case] / "run"
    for name in ("aligned.parquet", "aligned.json", "points/bins.parquet", "points/hist.parquet",
                 "outliers/clean.parquet", "fuelmap/grid.parquet", "torque/torque.json",
                 "driveline/driveline.json", "converter/converter.json", "maps/engine.vmap",
                 "maps/engine.vfld", "maps/converter.vtcc", "maps/maps.json", "maps/lookup.mat",
                 "bus.toml", "report.html", "run.json"):
        assert (run / name).is_file(), name


#: `make test-long`: the same fuel-map and fuel-delay claims on more seeds of both buses.
LONG_CASES = [("city12", 3), ("city12", 9), ("city12", 13), ("artic18", 3), ("artic18", 9),
              ("artic18", 13)]


@pytest.fixture(scope="session")
def long_runs(run_cache) -> dict[tuple[str, int], Path]:
    with ThreadPoolExecutor(2) as pool:
        folders = list(pool.map(lambda case: run_cache.get(recipe(*case)), LONG_CASES))
    return dict(zip(LONG_CASES, folders))


@pytest.mark.long
@pytest.mark.parametrize("case", LONG_CASES, ids=[f"{b}-seed{s}" for b, s in LONG_CASES])
def test_more_seeds_fuel_map_and_delay_within_issue_tolerance(long_runs, case):
    folder = long_runs[case]
    _check_fuel_map(folder)
    assert abs(fuel_delay_error_s(folder / "run", folder)) <= 0.1


def test_the_known_auxiliaries_mean_per_speed_is_the_map_axis_without_2978():
    """bench/accuracy.py's map axis on a bus without SPN 2978: the bare torque less the known
    auxiliaries' mean at that speed (busmap fits them over speed with the friction), not
    their value at the sample (a load switching in time)."""
    import numpy as np
    import polars as pl

    from acquisition.settings import SHIPPED, Settings
    from bench.accuracy import known_by_speed_nm

    t = np.arange(0.0, 3600.0, 0.1)
    n = 1300.0 + 600.0 * np.sin(t / 53.0)
    mean = 20.0 + 0.02 * n
    switched = np.random.default_rng(2).random(int(t[-1] / 0.5) + 1) < 0.5  # per 0.5 s
    known = mean + np.where(switched[(t / 0.5).astype(int)], 10.0, -10.0)
    trace = pl.DataFrame({"engine_speed_rpm": n, "aux_known_torque_nm": known})
    f = known_by_speed_nm(trace, Settings.load(SHIPPED))
    grid = np.linspace(800.0, 1800.0, 11)
    np.testing.assert_allclose(f(grid), 20.0 + 0.02 * grid, atol=2.5)
