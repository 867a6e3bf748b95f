"""Identification accuracy against the truth, as issue 7 states its goals: `busmap run` on
40-minute `busmap synth` drives of both truth buses (city12, artic18), two seeds each, the
same pipeline.toml; the fuel map at the visited points inside the hull beside the naive
baseline (bin means + scipy griddata) and their ratio, and the fuel-signal delay
(bench/accuracy.py)."""
from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.accuracy import fuel_delay_error_s, fuel_map_accuracy  # noqa: E402

BUSMAP = str(Path(sys.executable).with_name("busmap"))


def run(minutes: float, seeds: list[int]) -> dict:
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for bus in ("city12", "artic18"):
            for seed in seeds:
                folder = Path(tmp) / f"{bus}_{seed}"
                subprocess.run([BUSMAP, "synth", "-o", str(folder), "--bus",
                                f"simulation/buses/{bus}.toml", "--minutes", str(minutes),
                                "--seed", str(seed), "--no-log"], cwd=REPO, check=True,
                               capture_output=True)
                subprocess.run([BUSMAP, "run", str(folder / "recording.mcap"), "-o",
                                str(folder / "run")], cwd=REPO, check=True, capture_output=True)
                results.append({"bus": bus, "seed": seed,
                                "fuel_map": fuel_map_accuracy(folder / "run", folder),
                                "fuel_signal_delay_error_s": round(
                                    fuel_delay_error_s(folder / "run", folder), 4)})
    return {"minutes": minutes, "goal": {"median_abs_pct": 1.0, "p95_abs_pct": 3.0,
                                         "delay_s": 0.1}, "runs": results}


if __name__ == "__main__":
    import json

    print(json.dumps(run(40.0, [5, 9]), indent=1))
