"""Benchmark of ``busmap gap`` on a 40-minute synthetic recording (goal, issue 9: ≤ 60 s on
this machine, most of it the candidate fits).

The recording is made by ``busmap synth`` (the default city bus, its fan and A/C hidden
from the engine controller as the shipped bus files do), identified by ``busmap run``
(not timed: the gap's own input), then the gap workflow is timed with its per-step
timings (baseline simulation, candidate fits and re-simulation of every step).

``python bench/bench_gap.py [minutes]`` prints the result as JSON.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if __package__ in (None, ""):  # run as a script from the repository
    sys.path.insert(0, str(REPO))

GOAL_S = 60.0


def run(minutes: float = 40.0) -> dict:
    from acquisition.settings import Settings
    from identification.gap import run_gap

    busmap = [sys.executable, "-m", "acquisition.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        rec, out = Path(tmp) / "rec", Path(tmp) / "out"
        subprocess.run([*busmap, "synth", "-o", str(rec), "--minutes", str(minutes),
                        "--seed", "5", "--no-log"], check=True, cwd=REPO, capture_output=True)
        subprocess.run([*busmap, "run", str(rec / "recording.mcap"), "-o", str(out)],
                       check=True, cwd=REPO, capture_output=True)
        start = time.perf_counter()
        report = run_gap(out, Settings.load(REPO / "pipeline.toml"), progress=lambda s: None)
        elapsed = time.perf_counter() - start
    return {"minutes": minutes, "gap_s": round(elapsed, 2), "goal_s": GOAL_S,
            "meets_goal": elapsed <= GOAL_S,
            "steps": [{"effect": s["effect"], **s["timings_s"]} for s in report["steps"]],
            "timings_s": report["timings_s"],
            "found": [s["effect"] for s in report["steps"]],
            "baseline": report["baseline"], "final": report["final"]}


if __name__ == "__main__":
    print(json.dumps(run(float(sys.argv[1]) if len(sys.argv) > 1 else 40.0), indent=1))
