"""`busmap run` end to end: one hour of recorded traffic to all maps and the report.

Two recordings of one hour each:

* ``synthetic`` — a ``busmap synth`` drive of ``minutes`` (the synthetic bus sends about
  0.87 million frames an hour: 14 messages at their J1939 rates);
* ``padded`` — the same hour with copies of every frame from other source addresses
  (other nodes sending the same messages, as on a bus with more ECUs), interleaved in
  time, up to ``padded_frames`` frames (the goal's ~7 million an hour).

Each is run as ``busmap run REC -o OUT`` in a child process: wall time of the whole run and
of each stage (OUT/run_log.json), and the peak resident memory of that child
(``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss`` read by a wrapper process whose only
child is the run). Goal: ≤ 30 s and ≤ 2 GB on the 2-core machine.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acquisition.frames import FrameBatch, concat  # noqa: E402
from acquisition.mcap_format import McapFrameWriter, iter_batches  # noqa: E402

BUSMAP = str(Path(sys.executable).with_name("busmap"))
GOAL_S = 30.0
GOAL_RSS_MB = 2048.0
#: Source addresses of the padding copies (J1939-81: 0x40.. unused by the synthetic bus).
FIRST_PADDING_SA = 0x40

_WRAPPER = ("import json, resource, subprocess, sys, time; t = time.perf_counter(); "
            "r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
            "print(json.dumps({'rc': r.returncode, 'wall_s': time.perf_counter() - t, "
            "'maxrss_kb': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, "
            "'stderr': r.stderr[-2000:]}))")


def measured_run(recording: Path, out: Path) -> dict:
    """``busmap run`` in a child process: wall time, peak RSS, per-stage times."""
    res = subprocess.run([sys.executable, "-c", _WRAPPER, BUSMAP, "run", str(recording),
                          "-o", str(out)], capture_output=True, text=True, check=True)
    child = json.loads(res.stdout.strip().splitlines()[-1])
    log = json.loads((out / "run_log.json").read_text())
    return {"exit_status": child["rc"], "wall_s": round(child["wall_s"], 2),
            "peak_rss_mb": round(child["maxrss_kb"] / 1024, 1),
            "stages_s": {s["stage"]: s.get("elapsed_s") for s in log["stages"]},
            "stage_status": {s["stage"]: s.get("status") for s in log["stages"]},
            "meets_goal": child["rc"] == 0 and child["wall_s"] <= GOAL_S
            and child["maxrss_kb"] / 1024 <= GOAL_RSS_MB,
            "stderr_tail": child["stderr"][-600:] if child["rc"] else ""}


def padded(frames: FrameBatch, n_frames: int) -> FrameBatch:
    """The same hour with copies of every frame from other source addresses, interleaved
    (each copy a few hundred µs after its original), ``n_frames`` in all and in time order:
    the last copy is thinned evenly over the whole hour rather than the hour cut short."""
    need = max(n_frames - len(frames), 0)
    parts, k = [frames], 0
    while need > 0:
        k += 1
        take = np.arange(len(frames)) if need >= len(frames) else \
            np.unique(np.linspace(0, len(frames) - 1, need).astype(np.int64))
        src = frames.take(take)
        ids = (src.arbitration_id & np.uint32(0xFFFFFF00)) | np.uint32(FIRST_PADDING_SA + k)
        parts.append(FrameBatch(src.timestamp_ns + 211_000 * k, ids, src.flags, src.length,
                                src.data, src.bus, src.buses))
        need -= len(take)
    both = concat(parts)
    return both.take(np.argsort(both.timestamp_ns, kind="stable"))


def write(frames: FrameBatch, path: Path) -> None:
    with McapFrameWriter(path) as writer:
        for start in range(0, len(frames), 1_000_000):
            writer.write(frames.take(slice(start, start + 1_000_000)))


def run(minutes: float, padded_frames: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        subprocess.run([BUSMAP, "synth", "-o", str(tmp / "rec"), "--minutes", str(minutes),
                        "--seed", "5", "--no-log", "--known", "all"], check=True,
                       capture_output=True)
        synth_s = time.perf_counter() - t0
        rec = tmp / "rec" / "recording.mcap"
        frames = concat(list(iter_batches(rec)))
        span_s = (int(frames.timestamp_ns[-1]) - int(frames.timestamp_ns[0])) / 1e9
        result = {"minutes": minutes, "synth_seconds": round(synth_s, 1),
                  "goal": {"wall_s": GOAL_S, "peak_rss_mb": GOAL_RSS_MB},
                  "synthetic": {"frames": len(frames), "span_s": round(span_s, 1),
                                **measured_run(rec, tmp / "out")}}
        big = padded(frames, padded_frames)
        write(big, tmp / "padded.mcap")
        del frames
        result["padded"] = {"frames": len(big),
                            "source_addresses": len(np.unique(big.arbitration_id & 0xFF)),
                            **measured_run(tmp / "padded.mcap", tmp / "out_padded")}
    return result


if __name__ == "__main__":
    print(json.dumps(run(float(sys.argv[1]) if len(sys.argv) > 1 else 60.0,
                         int(sys.argv[2]) if len(sys.argv) > 2 else 7_000_000), indent=1))
