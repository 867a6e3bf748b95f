"""`busmap fleet` on this machine: the map step with 1 and with 2 Dask workers on the same
files, the reduce step, and the overhead against `busmap run` on one file.

Files: ``[fleet.bench] files`` synthetic recordings of ``minutes`` each (busmap synth,
two vehicles, one day apart). Measured: the map step's wall time and frames per second
(decode → align → points per file as Dask tasks on a LocalCluster; the cluster's start
apart), the peak resident memory of each worker process, the bytes each file moves (read:
its MCAP; written to shared storage: its dataset and part files; to the scheduler: the
pickled task result), the reduce step's wall time per group, and `busmap fleet` on one
file against `busmap run` on it (both as commands, wall time). docs/fleet.md turns these
into the cost model of a 100-bus month.
"""
from __future__ import annotations

import json
import pickle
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


def _synth(root: Path, n_files: int, minutes: float) -> list[Path]:
    procs, files = [], []
    for k in range(n_files):
        vehicle, day = f"bench-{k % 2}", k // 2
        folder = root / "synth" / f"{k}"
        procs.append(subprocess.Popen(
            [BUSMAP, "synth", "-o", str(folder), "--minutes", str(minutes), "--seed", str(100 + k),
             "--no-log", "--vehicle", vehicle, "--start-ns", str(START_NS + day * DAY_NS)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        files.append((folder / "recording.mcap", root / "fleet" / vehicle / f"day{day}.mcap"))
    for p in procs:
        if p.wait() != 0:
            raise RuntimeError(f"busmap synth failed: {p.stderr.read()[-1000:]}")
    for src, dest in files:
        dest.parent.mkdir(parents=True, exist_ok=True)
        src.rename(dest)
    return [dest for _, dest in files]


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _map_step(root: Path, out: Path, settings, workers: int) -> dict:
    from identification.fleet import make_client, run_fleet

    t0 = time.perf_counter()
    client, cluster = make_client(settings, workers=workers)
    started = time.perf_counter() - t0
    try:
        report = run_fleet(root, out, client, settings, groups=False, progress=lambda _: None)
        rss = sorted(client.run(_peak_rss_mb).values())
    finally:
        client.close()
        cluster.close()
    t = report["throughput"]
    return {"workers": workers, "cluster_start_s": round(started, 2), "map_s": t["map_s"],
            "frames": t["frames"], "frames_per_s": t["frames_per_s"],
            "frames_per_s_per_worker": round(t["frames_per_s"] / workers, 1),
            "worker_peak_rss_mb": [round(r, 1) for r in rss]}


def _bytes_per_file(out: Path, files: list[Path]) -> dict:
    manifest = json.loads((out / "manifest.json").read_text())["files"]
    dataset = sum(f.stat().st_size for f in (out / "dataset").rglob("*.parquet"))
    aligned = sum(f.stat().st_size for f in (out / "dataset" / "aligned").rglob("*.parquet"))
    parts = sum(f.stat().st_size for f in (out / "parts").rglob("*") if f.is_file())
    result = [len(pickle.dumps(json.loads((out / r["part"] / "result.json").read_text())))
              for r in manifest.values()]
    n = len(files)
    frames = sum(r["frames"] for r in manifest.values())
    return {"mcap_read": sum(f.stat().st_size for f in files) // n,
            "dataset_written": dataset // n, "aligned_of_which": aligned // n,
            "part_written": parts // n, "result_to_scheduler": sum(result) // n,
            "frames": frames // n, "mcap_bytes_per_frame": round(sum(f.stat().st_size for f in files) / frames, 2),
            "aligned_rows": sum(r["rows"] for r in manifest.values()) // n}


def _timed(*args) -> float:
    t0 = time.perf_counter()
    res = subprocess.run([BUSMAP, *map(str, args)], capture_output=True, text=True,
                         env={"MPLBACKEND": "Agg", **__import__("os").environ})
    if res.returncode != 0:
        raise RuntimeError(f"busmap {' '.join(map(str, args))}: {res.stderr[-1500:]}")
    return round(time.perf_counter() - t0, 2)


def run(settings) -> dict:
    n_files = int(settings.get("fleet.bench.files"))
    minutes = float(settings.get("fleet.bench.minutes"))
    with tempfile.TemporaryDirectory(prefix="busmap-bench-fleet-") as tmp:
        tmp = Path(tmp)
        files = _synth(tmp, n_files, minutes)
        root = tmp / "fleet"
        one = _map_step(root, tmp / "out1", settings, 1)
        two = _map_step(root, tmp / "out2", settings, 2)
        traffic = _bytes_per_file(tmp / "out2", files)
        # the reduce step on the map step's parts (2 workers): a vehicle per group
        from identification.fleet import make_client, run_fleet

        client, cluster = make_client(settings, workers=2)
        try:
            full = run_fleet(root, tmp / "out2", client, settings, progress=lambda _: None)
        finally:
            client.close()
            cluster.close()
        groups = [{"group": f"{g['kind']}/{g['name']}", "files": g["files"], "s": g["elapsed_s"]}
                  for g in full["groups"]]
        single = tmp / "single"
        single.mkdir()
        (single / files[0].name).symlink_to(files[0])
        run_s = _timed("run", files[0], "-o", tmp / "run-one")
        fleet_s = _timed("fleet", single, "-o", tmp / "fleet-one", "--workers", "1")
    return {
        "files": n_files, "minutes_per_file": minutes,
        "map_step": {"1_worker": one, "2_workers": two,
                     "speedup_2_over_1": round(two["frames_per_s"] / one["frames_per_s"], 2)},
        "bytes_per_file": traffic,
        "reduce_step": {"groups": groups, "reduce_s": full["throughput"]["reduce_s"]},
        "one_file": {"busmap_run_s": run_s, "busmap_fleet_1_worker_s": fleet_s,
                     "overhead_s": round(fleet_s - run_s, 2),
                     "overhead_pct": round(100 * (fleet_s - run_s) / run_s, 1)},
    }


if __name__ == "__main__":
    from bench.common import save

    result = run(Settings.load(REPO / "pipeline.toml"))
    print(json.dumps(result, indent=1))
    print(save("fleet", result))
