"""`make bench`: run every benchmark and write bench/results/<name>.json."""
from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acquisition.settings import Settings  # noqa: E402
from bench import bench_decode, bench_foxglove, bench_fuelmap, bench_identify, bench_logger, bench_mcap, bench_sim  # noqa: E402
from bench import bench_hybrid  # noqa: E402
from bench import bench_gap  # noqa: E402
from bench import bench_fleet  # noqa: E402
from bench import bench_accuracy  # noqa: E402
from bench import bench_random_buses  # noqa: E402
from bench import bench_fastsim  # noqa: E402
from bench.common import save  # noqa: E402


def main() -> int:
    settings = Settings.load(REPO / "pipeline.toml")
    results = {
        "mcap": bench_mcap.run(settings.get("bench.decode_frames")),
        "decode": bench_decode.run(settings.get("bench.decode_frames"), settings.get("bench.cantools_frames")),
        "sim": bench_sim.run(settings.get("simulation.bench.hours")),
        "logger": bench_logger.run(),
        "identify": bench_identify.run(settings.get("bench.identify_minutes"), settings.get("bench.identify_padded_frames")),
        "foxglove": bench_foxglove.run(settings.get("bench.foxglove_minutes")),
        "fuelmap": bench_fuelmap.run(settings),
        "hybrid": bench_hybrid.run(settings.get("simulation.study.hybrid.minutes")),
        "gap": bench_gap.run(settings.get("bench.gap_minutes")),
        "fleet": bench_fleet.run(settings),
        "accuracy": bench_accuracy.run(settings.get("bench.accuracy_minutes"), settings.get("bench.accuracy_seeds")),
        "random_buses": bench_random_buses.run(
            settings.get("bench.random_buses_minutes"), settings.get("bench.random_buses_seeds"),
            settings.get("bench.random_buses_gap_cases"), settings.get("bench.random_buses_workers")),
        "fastsim": bench_fastsim.run(settings.get("bench.fastsim_minutes"),
                                     settings.get("bench.fastsim_random_bus")),
    }
    for name, result in results.items():
        path = save(name, result)
        print(f"{name}: {json.dumps(result)}\n  -> {path.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
