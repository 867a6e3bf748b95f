"""`busmap fleet` on this machine: the map step with 1 and with 2 Dask workers on the same
files, its cost per stage (align runs twice per file), the reduce step, the bytes per file,
and the overhead against `busmap run` on one file.

Files: ``[fleet.bench] vehicles`` synthetic drives of ``minutes`` (busmap synth, a day
apart), padded to ``frames_per_hour`` with copies of every frame from other source
addresses (bench_identify.padded: other ECUs sending the same messages, the ~7 M frames an
hour of a real bus; 0 keeps synth's rate), each written as ``pieces`` rotated files (the
logger's hourly rotation: each file's task reads its neighbours' edges). Measured:

* the map step (scan, phase 1, the fuel-lag fits, phase 2; the cluster's start apart): wall
  time, frames per second, and the CPU seconds of the worker processes
  (``getrusage(RUSAGE_SELF)`` in each worker, all its threads; the scheduler and the client
  in this process counted apart), hence frames per core-second — the figure that holds on
  a loaded machine, where wall time does not;
* the peak resident memory of each worker process;
* the seconds of each step of a file's task summed over the files (manifest ``stages``):
  decode, the halo's edges, the extended tables, align for the fit inputs (phase 1),
  moving the tables into the dataset, align with the vehicle's delay (phase 2), points;
* bytes per file: its MCAP (read), what it writes to shared storage (dataset and part, by
  kind) and what crosses the network as task arguments and results (fleet.json
  ``throughput.task_bytes``: pickled, Dask's own messages apart);
* the reduce step's wall time per group, and per stage for one vehicle of
  ``reduce_hours`` (unpadded: the stages read the 10 Hz aligned table, not frames);
* `busmap fleet` on one file against `busmap run` on it (both as commands, wall time).

docs/fleet.md turns these into the cost model of a 100-bus month.
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acquisition.settings import Settings  # noqa: E402

BUSMAP = str(Path(sys.executable).with_name("busmap"))
START_NS = 1765000000000000000
DAY_NS = 86400 * 10**9
#: The per-file steps in the order a file's tasks run them (identification/fleet.py).
STEPS = ("decode", "halo", "extend", "align_inputs", "dataset", "align", "points")


def _synth(root: Path, vehicles: int, minutes: float, pieces: int,
           frames_per_hour: float) -> list[Path]:
    """One drive of ``minutes`` per vehicle (busmap synth, in parallel), padded to
    ``frames_per_hour``, written as ``pieces`` rotated files of equal time (a logger's
    rotation: the frames continue across each cut, so the halo is read)."""
    procs, drives = [], []
    for k in range(vehicles):
        folder = root / "synth" / f"{k}"
        procs.append(subprocess.Popen(
            [BUSMAP, "synth", "-o", str(folder), "--minutes", str(minutes), "--seed", str(100 + k),
             "--no-log", "--vehicle", f"bench-{k}", "--start-ns", str(START_NS + k * DAY_NS)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        drives.append((folder / "recording.mcap", root / "fleet" / f"bench-{k}"))
    for p in procs:
        if p.wait() != 0:
            raise RuntimeError(f"busmap synth failed: {p.stderr.read()[-1000:]}")
    files = []
    for src, dest in drives:
        files += _rotated(src, dest, pieces, frames_per_hour)
        shutil.rmtree(src.parent)
    return files


def _rotated(src: Path, dest: Path, pieces: int, frames_per_hour: float) -> list[Path]:
    """The recording, with copies of its frames from other source addresses up to
    ``frames_per_hour`` over its span (0: as it is), cut into ``pieces`` files of equal
    time; its metadata (the vehicle) kept in each."""
    import numpy as np

    from acquisition.frames import concat
    from acquisition.mcap_format import McapFrameWriter, iter_batches, read_metadata
    from bench.bench_identify import padded

    frames = concat(list(iter_batches(src)))
    t = frames.timestamp_ns
    if frames_per_hour > 0:
        frames = padded(frames, int(frames_per_hour * (int(t[-1]) - int(t[0])) / 3.6e12))
        # padded() keeps its selection in concatenation order (the copies after the
        # originals); a logger writes in time order, and the cuts need it
        frames = frames.take(np.argsort(frames.timestamp_ns, kind="stable"))
        t = frames.timestamp_ns
    cuts = np.linspace(int(t[0]), int(t[-1]) + 1, pieces + 1).astype(np.int64)
    bounds = np.searchsorted(t, cuts)
    dest.mkdir(parents=True, exist_ok=True)
    meta = read_metadata(src)["busmap.recording"]
    out = []
    for i in range(pieces):
        path = dest / f"part{i:03d}.mcap"
        with McapFrameWriter(path, metadata=meta) as writer:
            for start in range(int(bounds[i]), int(bounds[i + 1]), 1_000_000):
                writer.write(frames.take(slice(start, min(start + 1_000_000, int(bounds[i + 1])))))
        out.append(path)
    return out


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _map_step(root: Path, out: Path, settings, workers: int) -> dict:
    from identification.fleet import make_client, run_fleet

    t0 = time.perf_counter()
    client, cluster = make_client(settings, workers=workers)
    started = time.perf_counter() - t0
    load = os.getloadavg()[0]
    try:
        cpu0, own0 = client.run(_cpu_s), _cpu_s()
        report = run_fleet(root, out, client, settings, groups=False, progress=lambda _: None)
        cpu1, own1 = client.run(_cpu_s), _cpu_s()
        rss = sorted(client.run(_peak_rss_mb).values())
    finally:
        client.close()
        cluster.close()
    t = report["throughput"]
    cpu = sum(cpu1[w] - cpu0[w] for w in cpu1)
    return {"workers": workers, "cluster_start_s": round(started, 2), "map_s": t["map_s"],
            "frames": t["frames"], "frames_per_s": t["frames_per_s"],
            "frames_per_s_per_worker": round(t["frames_per_s"] / workers, 1),
            "worker_cpu_s": round(cpu, 2),
            "frames_per_core_s": round(t["frames"] / cpu, 1),
            "scheduler_and_client_cpu_s": round(own1 - own0, 2),
            "worker_peak_rss_mb": [round(r, 1) for r in rss],
            "load_average_1min": [round(load, 2), round(os.getloadavg()[0], 2)],
            "task_bytes": t["task_bytes"]}


def _steps(out: Path, hours: float) -> dict:
    """Seconds of each step of the files' tasks, summed over the files, and per recorded
    hour; the share of align (it runs twice per file)."""
    manifest = json.loads((out / "manifest.json").read_text())["files"]
    total = {s: 0.0 for s in STEPS}
    for r in manifest.values():
        for s in STEPS:
            total[s] += float((r["stages"].get(s) or {}).get("elapsed_s") or 0.0)
    whole = sum(total.values())
    align = total["align_inputs"] + total["align"]
    return {"seconds": {s: round(v, 3) for s, v in total.items()},
            "seconds_per_recorded_hour": {s: round(v / hours, 3) for s, v in total.items()},
            "align_twice_s": round(align, 3), "align_twice_share": round(align / whole, 3),
            "second_align_share": round(total["align_inputs"] / whole, 3)}


def _size(paths) -> int:
    return sum(f.stat().st_size for f in paths if f.is_file())


def _bytes_per_file(out: Path, files: list[Path], wire: dict) -> dict:
    manifest = json.loads((out / "manifest.json").read_text())["files"]
    n = len(files)
    frames = sum(r["frames"] for r in manifest.values())
    mcap = _size(files)
    dataset = _size((out / "dataset").rglob("*.parquet"))
    aligned = _size((out / "dataset" / "aligned").rglob("*.parquet"))
    parts = {k: 0 for k in ("extended", "halo", "fuel_lag_inputs", "points", "other")}
    for f in (out / "parts").rglob("*"):
        if f.is_file():
            kind = f.relative_to(out / "parts").parts[1]
            kind = kind.removesuffix(".parquet") if kind != "points" else kind
            parts[kind if kind in parts else "other"] += f.stat().st_size
    per_file = {k: v for k, v in wire.items() if k in ("scan", "files", "fuel_lag", "points")}
    return {"mcap_read": mcap // n, "frames": frames // n,
            "mcap_bytes_per_frame": round(mcap / frames, 2),
            "written": dataset // n + sum(parts.values()) // n,
            "dataset_written": dataset // n, "decoded_tables": (dataset - aligned) // n,
            "aligned": aligned // n,
            "part_written": {k: v // n for k, v in parts.items()},
            "aligned_rows": sum(r["rows"] for r in manifest.values()) // n,
            "to_workers_per_file": sum(w["args_bytes"] for w in per_file.values()) // n,
            "to_client_per_file": sum(w["result_bytes"] for w in per_file.values()) // n,
            "task_bytes": per_file}


def _timed(*args) -> float:
    t0 = time.perf_counter()
    res = subprocess.run([BUSMAP, *map(str, args)], capture_output=True, text=True,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    if res.returncode != 0:
        raise RuntimeError(f"busmap {' '.join(map(str, args))}: {res.stderr[-1500:]}")
    return round(time.perf_counter() - t0, 2)


def _reduce_scaling(tmp: Path, settings, hours: float) -> dict:
    """The reduce step of one vehicle of ``hours`` of recording (busmap synth's own rate,
    hourly files; its cost follows the aligned rows, 10 Hz whatever the frame rate), on
    one worker: its wall time, each stage's, the rows read, the worker's peak memory."""
    from identification.fleet import make_client, run_fleet

    pieces = max(int(round(hours)), 1)
    _synth(tmp, 1, hours * 60.0, pieces, 0.0)
    client, cluster = make_client(settings, workers=1)
    try:
        report = run_fleet(tmp / "fleet", tmp / "out", client, settings, progress=lambda _: None)
        rss = max(client.run(_peak_rss_mb).values())
    finally:
        client.close()
        cluster.close()
    g = report["groups"][0]
    log = json.loads((tmp / "out" / g["folder"] / "run_log.json").read_text())
    return {"recorded_hours": hours, "files": pieces, "aligned_rows": g["aligned_rows_used"],
            "aligned_parquet_mb": round((tmp / "out" / g["folder"] / "aligned.parquet")
                                        .stat().st_size / 1e6, 1),
            "reduce_s": g["elapsed_s"],
            "stages_s": {s["stage"]: s.get("elapsed_s") for s in log["stages"]
                         if s["stage"] not in ("decode", "align")},
            "worker_peak_rss_mb": round(rss, 1),
            "load_average_1min": round(os.getloadavg()[0], 2)}


def _versions() -> dict:
    from importlib.metadata import version

    return {p: version(p) for p in ("dask", "distributed")}


def run(settings) -> dict:
    b = settings.section("fleet.bench")
    vehicles, minutes, pieces = int(b["vehicles"]), float(b["minutes"]), int(b["pieces"])
    with tempfile.TemporaryDirectory(prefix="busmap-bench-fleet-") as tmp:
        tmp = Path(tmp)
        files = _synth(tmp, vehicles, minutes, pieces, float(b["frames_per_hour"]))
        root = tmp / "fleet"
        one = _map_step(root, tmp / "out1", settings, 1)
        two = _map_step(root, tmp / "out2", settings, 2)
        manifest = json.loads((tmp / "out2" / "manifest.json").read_text())["files"]
        hours = sum(r["end_ns"] - r["start_ns"] for r in manifest.values()) / 3.6e12
        steps = _steps(tmp / "out1", hours)
        # the reduce step on the map step's parts (2 workers): a vehicle per group
        from identification.fleet import make_client, run_fleet

        client, cluster = make_client(settings, workers=2)
        try:
            full = run_fleet(root, tmp / "out2", client, settings, progress=lambda _: None)
        finally:
            client.close()
            cluster.close()
        traffic = _bytes_per_file(tmp / "out2", files, two["task_bytes"])
        groups = [{"group": f"{g['kind']}/{g['name']}", "files": g["files"], "s": g["elapsed_s"],
                   "stages": g["stages"]} for g in full["groups"]]
        single = tmp / "single"
        single.mkdir()
        (single / files[0].name).symlink_to(files[0])
        run_s = _timed("run", files[0], "-o", tmp / "run-one")
        fleet_s = _timed("fleet", single, "-o", tmp / "fleet-one", "--workers", "1")
        long_h = float(b["reduce_hours"])
        scaling = _reduce_scaling(tmp / "long", settings, long_h) if long_h > 0 else None
    return {
        "vehicles": vehicles, "minutes_per_vehicle": minutes, "files": len(files),
        "minutes_per_file": round(minutes / pieces, 2), "recorded_hours": round(hours, 3),
        "frames_per_hour": round(one["frames"] / hours),
        "versions": _versions(),
        "command": ".venv/bin/python bench/bench_fleet.py (make bench runs it too)",
        "map_step": {"1_worker": one, "2_workers": two,
                     "speedup_2_over_1": round(two["frames_per_s"] / one["frames_per_s"], 2)},
        "steps_1_worker": steps,
        "bytes_per_file": traffic,
        "reduce_step": {"groups": groups, "reduce_s": full["throughput"]["reduce_s"],
                        "task_bytes": full["throughput"]["task_bytes"].get("groups"),
                        "one_long_vehicle": scaling},
        "one_file": {"busmap_run_s": run_s, "busmap_fleet_1_worker_s": fleet_s,
                     "overhead_s": round(fleet_s - run_s, 2),
                     "overhead_pct": round(100 * (fleet_s - run_s) / run_s, 1)},
    }


if __name__ == "__main__":
    from bench.common import save

    result = run(Settings.load(REPO / "pipeline.toml"))
    print(json.dumps(result, indent=1))
    print(save("fleet", result))
