"""Benchmark of the decoded export for Foxglove (identification/foxglove.py).

Decodes a synthetic recording (``busmap synth``, ``minutes`` long) once, then times
writing its decoded tables as MCAP (one JSON channel per message, LocationFix for GPS):
decoded rows per second and recording frames per second, and the time of
``busmap export REC --decoded`` end to end (decode + MCAP).

``python bench/bench_foxglove.py [minutes]`` prints the result as JSON.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script from the repository
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from acquisition.settings import Settings  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _busmap(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "acquisition.cli", *args], check=True, cwd=REPO,
                   stdout=subprocess.DEVNULL)


def run(minutes: float = 40.0) -> dict:
    from identification.foxglove import export_decoded

    settings = Settings.load(REPO / "pipeline.toml")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _busmap("synth", "-o", str(tmp / "rec"), "--minutes", str(minutes), "--seed", "3", "--no-log")
        rec = tmp / "rec" / "recording.mcap"
        _busmap("decode", str(rec), "-o", str(tmp / "decoded"), "--quiet")
        frames = json.loads((tmp / "decoded" / "summary.json").read_text())["frames"]
        t = time.perf_counter()
        result = export_decoded(tmp / "decoded", tmp / "decoded.mcap", settings)
        write_s = time.perf_counter() - t
        t = time.perf_counter()
        _busmap("export", str(rec), "--decoded", "-o", str(tmp / "export.mcap"))
        end_to_end_s = time.perf_counter() - t
        size = (tmp / "decoded.mcap").stat().st_size
    return {
        "recording_minutes": minutes,
        "frames": frames,
        "decoded_rows": result["rows"],
        "messages_written": result["messages"],
        "channels": len(result["channels"]),
        "mcap_write_s": round(write_s, 3),
        "rows_per_s": round(result["rows"] / write_s),
        "frames_per_s": round(frames / write_s),
        "export_decoded_end_to_end_s": round(end_to_end_s, 3),
        "export_frames_per_s": round(frames / end_to_end_s),
        "mcap_bytes": size,
        "bytes_per_message": round(size / result["messages"], 1),
        "settings": {k: v for k, v in settings.section("foxglove").items()},
    }


if __name__ == "__main__":
    print(json.dumps(run(float(sys.argv[1]) if len(sys.argv) > 1 else 40.0), indent=2))
