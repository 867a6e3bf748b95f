"""``busmap fleet DIR -o OUT``: the identification stages over a whole fleet, on Dask.

The result for one vehicle is that of ``busmap run`` on the concatenation of its files, to
floating-point noise (docs/fleet.md, "Merge equals whole"). Per file, as Dask tasks:

- :func:`scan_file`: SHA-256, vehicle, time span (the MCAP chunk index).
- :func:`prepare_file` (phase 1): decode (the tables into a hive-partitioned parquet
  dataset, ``OUT/dataset/<table>/vehicle=<v>/date=<YYYY-MM-DD>/<id>.parquet``, that polars,
  DuckDB or Spark read without busmap), plus the *halo*: the edges (:func:`halo_s`) of
  the vehicle's previous and next files, since a logger's rotation cuts a continuous
  stream of frames; the fuel-lag fit's inputs of the grid points the file owns.
- :func:`fit_vehicle_lag`: one fuel-signal delay per vehicle, fitted to its files'
  concatenated inputs (align.FuelLag.fit_inputs), as ``busmap run`` fits it on the whole.
- :func:`finish_file` (phase 2): align with that delay on the absolute grid, points of
  the owned samples (labelled with the halo around them; the points stage's own writer,
  :func:`identification.points_cli.points_stage`, as ``busmap points --own T0,T1``), the
  owned aligned rows into the dataset. Only a small summary (frames, statuses, fuel lag,
  where the part is) travels back to the scheduler.

Reduce step, one Dask task per vehicle and per series (:func:`process_group`): the
per-bin sufficient statistics of the group's files are summed (:func:`identification.points.
merge_points`, exact), the aligned samples the torque, driveline and converter stages fit
on are read back from the dataset on shared storage (what a real cluster has; a vehicle's
all, a series' at most ``[fleet] max_aligned_rows``, files spread evenly over the group's
time, counted), and the remaining stages run through the same commands as ``busmap run``,
so that ``OUT/<vehicle>/`` and ``OUT/series/<name>/`` are run folders
(docs/identification.md).

Why those stages read samples and are not reduced to statistics of their own: their fits
(gear-ratio clusters, full-load envelopes, converter ν bins) belong to their modules; the
aligned table is 10 Hz whatever the bus's frame rate (≈ 6 MB an hour, a fifth to a ninth
of a real bus's MCAP), so reading a bounded share of it per group costs less than one
file's decode.

Incremental: ``OUT/manifest.json`` holds every file's path, size, mtime, SHA-256, its halo
and where its part is, and every vehicle's fuel delay; a file whose size and mtime and
neighbours within its halo are unchanged is not decoded again; a vehicle with a new file
gets its delay fitted again and its files' phase 2 run again; a group whose members'
points and settings are unchanged is not merged again. Bad files (corrupt, truncated) are
reported in ``OUT/fleet.json`` with their name and reason; a file whose metadata names no
vehicle (an imported log) is named by its VIN, a ``--vehicle-from`` regex on its path, its
engine controller's NAME, its folder or its stem, the first that names one
(:mod:`identification.vehicle_id`; ``vehicle_source`` says which), never failed.

Dask: ``dask.distributed`` (https://distributed.dask.org): a ``LocalCluster`` of worker
processes, or any scheduler address (dask-jobqueue, dask-kubernetes). A worker that dies
mid-task has its tasks rescheduled by the scheduler; every attempt leaves a marker
(``OUT/attempts/``), so the run reports which files were tried more than once.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import math
import os
import re
import shutil
import time
from pathlib import Path

from acquisition.errors import BusmapError, InputError

#: The stages of the map step; the reduce step runs the others of [identification] stages.
FILE_STAGES = ("decode", "align", "points")
MANIFEST = "manifest.json"
REPORT = "fleet.json"
GROUP_STAMP = "fleet_group.json"
VERSION = 1


# ---- finding recordings ----------------------------------------------------------------------
def find_recordings(root: str | Path, pattern: str) -> list[Path]:
    """Every recording under ``root`` matching ``pattern`` (``[fleet] pattern``), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("not a folder of recordings", path=root)
    return sorted(p for p in root.glob(pattern) if p.is_file() and not _inside(p, root))


def _inside(path: Path, root: Path) -> bool:
    """Files of an OUT folder placed inside DIR are not recordings."""
    return any(part in ("dataset", "parts") for part in path.relative_to(root).parts[:-1])


def vehicle_of(metadata: dict) -> str | None:
    """The vehicle id the logger wrote (``busmap.recording`` metadata ``vehicle``)."""
    return (metadata.get("busmap.recording") or {}).get("vehicle") or None


def partition_value(text: str) -> str:
    """A hive partition value: anything but letters, digits, ``.``, ``_``, ``-`` as ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text) or "_"


def utc_date(t_ns: float) -> str:
    return _dt.datetime.fromtimestamp(t_ns / 1e9, _dt.timezone.utc).strftime("%Y-%m-%d")


def path_key(path: str | Path) -> str:
    return hashlib.sha256(str(Path(path).resolve()).encode()).hexdigest()[:16]


# ---- the map step: one file ------------------------------------------------------------------
_PARSER = None


def _stage_parser():
    """busmap's parser, built once per worker process."""
    global _PARSER
    if _PARSER is None:
        from identification.run import _parser

        _PARSER = _parser(io.StringIO())
    return _PARSER


def _guarded(path: str, work) -> dict:
    """``work()`` with a bad file reported (``status`` failed, ``reason``) instead of
    raised; a storage error (OSError) raised, so that Dask retries the task."""
    result = {"path": str(path), "status": "failed", "pid": os.getpid(), "worker": _worker()}
    started = time.perf_counter()
    try:
        result.update(work())
    except BusmapError as exc:
        result["reason"] = str(exc)
    except OSError:
        raise
    except Exception as exc:  # noqa: BLE001 - an unreadable file must not stop the fleet
        result["reason"] = f"{path}: unreadable: {type(exc).__name__}: {exc}"
    result["elapsed_s"] = round(time.perf_counter() - started, 3)
    return result


def scan_file(path: str, places: dict[str, str], identify: dict, known: dict | None = None) -> dict:
    """What the plan needs of a file before any work (a cheap task: the summary's chunk
    index): size, mtime, SHA-256 (``known``'s when its size and mtime are the same), first
    and last frame time, and the vehicle: the first source of
    :data:`identification.vehicle_id.SOURCES` that names one — the recording's metadata,
    else the VIN and the engine's NAME from its first frames
    (:func:`identification.vehicle_id.read_frame_ids`, ``identify`` = [fleet] with
    ``transport``), else ``places`` (:func:`identification.vehicle_id.place_names`).
    ``vehicle_source`` says which (``vehicle_own`` keeps it for
    :func:`identification.vehicle_id.link`); ``vehicle_ids`` what the frames said; a file
    named by its stem gets a ``vehicle_note``."""
    def work():
        from acquisition.mcap_format import read_metadata, sha256_file, summarize
        from identification.vehicle_id import choose, place_of, read_frame_ids

        st = os.stat(path)
        info = summarize(path)
        if not info["frames"]:
            why = [info["lost"].get(str(path)), (info["salvaged"].get(str(path)) or {}).get("text")]
            raise InputError("no CAN frames" + (f" ({'; '.join(w for w in why if w)})"
                                                if info["truncated"] else ""), path=path)
        found = {**places, "metadata": vehicle_of(read_metadata(path))}
        ids = None
        if not found["metadata"]:
            ids = read_frame_ids(path, info["start_ns"], identify, identify["transport"])
            found.update({"vin": ids["vin"], "engine name": ids["engine_name"]})
        vehicle, source = choose(found)
        same = known and known.get("size") == st.st_size and known.get("mtime_ns") == st.st_mtime_ns
        sha = known["sha256"] if same and known.get("sha256") else sha256_file(path)
        return {"status": "scanned", "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                "sha256": sha, "id": sha[:16], "vehicle": vehicle, "vehicle_source": source,
                "vehicle_own": [vehicle, source], "vehicle_place": place_of(places),
                "vehicle_ids": ids, "vehicle_note": _vehicle_note(source, ids, identify),
                "date": utc_date(info["start_ns"]), "start_ns": info["start_ns"],
                "end_ns": info["end_ns"]}
    st = os.stat(path)  # also for a bad file: it is not scanned again until it changes
    return {**_guarded(path, work), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _vehicle_note(source: str, ids: dict | None, identify: dict) -> str | None:
    """Why a file is named by its stem, or why the VIN its frames sent was not used."""
    rejected = sorted(set((ids or {}).get("vin_rejected") or []))
    why = f"; VI sent but rejected: {', '.join(rejected)}" if rejected else ""
    if source == "file name":
        return (f"no vehicle in its metadata, no VIN (PGN 65260) or claim of engine address "
                f"0x{int(identify['engine_address']):02X} in its first "
                f"{identify['identify_window_s']:g} s, no folder or --vehicle-from match: "
                f"named by its file stem{why}")
    return f"named by {source}{why}" if why and source != "vin" else None


def halo_s(settings, decoded: Path) -> float:
    """How far a sample of a file depends on frames before and after it, s: a signal is
    interpolated or held across at most the longest allowed gap of the messages align reads
    (``max_gap_s``, or ``max_gap_periods`` of the message's own period, from this bus's
    frames), the fuel rate is read ``fuel_lag_max_s`` × 2 (dead time + time constant) later,
    acceleration and the steady-state window are centred (``accel_window_s``,
    ``window_s``), and the fuel-lag fit's resampling reaches 1 s (align.FuelLag.inputs)."""
    import polars as pl

    from identification.align import CHANNELS, allowed_gap_s

    a = settings.section("identification.align")
    gap = a["max_gap_s"]
    for msg in sorted({c[1] for c in CHANNELS} | {"VW"}):
        f = decoded / f"{msg}.parquet"
        if f.is_file():
            t = pl.read_parquet(f, columns=["timestamp_s"])["timestamp_s"].to_numpy()
            gap = max(gap, allowed_gap_s(t, a["max_gap_s"], a["max_gap_periods"]))
    windows = (a["accel_window_s"] + settings.get("identification.points.window_s")) / 2
    return gap + windows + 2 * a["fuel_lag_max_s"] + 1.0 + a["dt_s"]


def prepare_file(member: dict, prev: dict | None, nxt: dict | None, out: str, config: str,
                 key: str) -> dict:
    """Phase 1 of a file: decode it (its tables into the dataset), decode the edges of its
    time neighbours of the same vehicle (``prev``'s last and ``nxt``'s first
    :func:`halo_s` seconds: the frames are continuous across a logger's rotation), and
    write ``parts/<id>/extended`` (the file's decoded tables with those edges, what align
    reads) and ``fuel_lag_inputs.parquet`` (align.FuelLag.inputs of the grid points the
    file owns, [its first frame, the next file's first frame)). The fuel-signal delay is
    then fitted once per vehicle (:func:`fit_vehicle_lag`)."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    out_p = Path(out)
    path = member["path_abs"]
    _mark_attempt(out_p, path)
    return _guarded(path, lambda: _prepare(member, prev, nxt, out_p, config, key))


def owned_span(member: dict, nxt: dict | None) -> list[float]:
    """The times a file owns, s: from its first frame to the next file's first frame."""
    return [member["start_ns"] / 1e9, math.inf if nxt is None else nxt["start_ns"] / 1e9]


def _prepare(member: dict, prev, nxt, out: Path, config: str, key: str) -> dict:
    from acquisition.settings import Settings
    from identification.align import align
    from identification.run import STAGES, run_stage

    fid = member["id"]
    part = out / "parts" / fid
    done = part / "prepared.json"
    old = _read_json(done)
    if old and old.get("key") == key and (part / "extended").is_dir():
        return {**old, "reused": True}
    path = Path(member["path_abs"])
    settings = Settings.load(config)
    if part.exists():
        shutil.rmtree(part)
    (part / "logs").mkdir(parents=True)
    parser = _stage_parser()
    stages = {}
    entry = run_stage(parser, STAGES["decode"], path, part, config)
    stages["decode"] = {k: entry[k] for k in ("status", "elapsed_s", "error") if k in entry}
    if entry["status"] != "ok":
        raise InputError(f"not decodable: {entry.get('error', entry['status'])}", path=path)
    summary = json.loads((part / "decoded" / "summary.json").read_text())
    halo = halo_s(settings, part / "decoded")
    t0 = time.perf_counter()
    edges = {}
    # a neighbour further away than the halo contributes nothing (a new day, a long stop)
    if prev is not None and prev["gap_s"] <= halo:
        edges["before"] = _decode_edge(parser, prev, part, config, "before",
                                       start_ns=member["start_ns"] - int(halo * 1e9))
    if nxt is not None and nxt["gap_s"] <= halo:
        edges["after"] = _decode_edge(parser, nxt, part, config, "after",
                                      end_ns=nxt["start_ns"] + int(halo * 1e9))
    stages["halo"] = {"status": "ok", "elapsed_s": round(time.perf_counter() - t0, 3),
                      "frames": sum(edges.values())}
    t0 = time.perf_counter()
    _extend(part, [part / "halo" / e for e, n in edges.items() if n])
    stages["extend"] = {"status": "ok", "elapsed_s": round(time.perf_counter() - t0, 3)}
    own = owned_span(member, nxt)
    cfg = settings.section("identification.align")
    empty = {"delay_s": None, "dead_time_s": None, "time_constant_s": None, "method": None,
             "correlation": None}
    t0 = time.perf_counter()
    try:
        result = align(part / "extended", cfg, settings.section("identification.assumed"),
                       fuel_lag=empty, own=tuple(own))
        if result.fuel_lag_inputs is not None:
            result.fuel_lag_inputs.write_parquet(part / "fuel_lag_inputs.parquet")
        stages["align_inputs"] = {"status": "ok", "elapsed_s": round(time.perf_counter() - t0, 3)}
    except BusmapError as exc:
        stages["align_inputs"] = {"status": "not_identified", "error": str(exc)}
    keys = {"vehicle": partition_value(member["vehicle"]), "date": member["date"]}
    t0 = time.perf_counter()
    tables = _to_dataset(part, out / "dataset", keys, fid)
    stages["dataset"] = {"status": "ok", "elapsed_s": round(time.perf_counter() - t0, 3)}
    prepared = {"status": "prepared", "key": key, "id": fid, "halo_s": round(halo, 3),
                "halo_frames": edges, "own_s": own, "frames": int(summary["frames"]),
                "stages": stages, "tables": tables, "part": f"parts/{fid}",
                "notes": summary.get("input", {}).get("notes", []),
                "fuel_lag_inputs": (part / "fuel_lag_inputs.parquet").is_file()}
    _write_json_atomic(done, prepared)
    return prepared


def _decode_edge(parser, neighbour: dict, part: Path, config: str, name: str, **span) -> int:
    """Decode a time range of a neighbouring file into ``part/halo/<name>``; its frames."""
    from acquisition.formats import write_frames
    from acquisition.mcap_format import iter_batches, read_metadata
    from identification.run import STAGES, run_stage

    folder = part / "halo"
    folder.mkdir(exist_ok=True)
    rec = folder / f"{name}.mcap"
    src = neighbour["path_abs"]
    batches = list(iter_batches(src, **span))
    frames = sum(len(b) for b in batches)
    if not frames:
        return 0
    write_frames(rec, iter(batches), metadata=read_metadata(src).get("busmap.recording"))
    (folder / name / "logs").mkdir(parents=True)
    entry = run_stage(parser, STAGES["decode"], rec, folder / name, config)
    rec.unlink()
    if entry["status"] != "ok":
        raise InputError(f"edge of the neighbouring file not decodable: "
                         f"{entry.get('error', entry['status'])}", path=src)
    shutil.move(folder / name / "decoded", folder / f"{name}.tmp")
    shutil.rmtree(folder / name)
    os.replace(folder / f"{name}.tmp", folder / name)
    return frames


def _extend(part: Path, edges: list[Path]) -> None:
    """``part/extended``: every decoded table of the file with its neighbours' edges, in
    time order (what align reads)."""
    import polars as pl

    ext = part / "extended"
    ext.mkdir()
    for f in sorted((part / "decoded").glob("*.parquet")):
        pieces = [pl.read_parquet(f)] + [pl.read_parquet(e / f.name) for e in edges
                                        if (e / f.name).is_file()]
        table = pl.concat(pieces, how="vertical_relaxed") if len(pieces) > 1 else pieces[0]
        if "timestamp_s" in table.columns and len(pieces) > 1:
            table = table.sort("timestamp_s", maintain_order=True)
        table.write_parquet(ext / f.name)


def fit_vehicle_lag(vehicle: str, members: list[dict], out: str, config: str) -> dict:
    """The fuel-signal delay of a vehicle: align.FuelLag fitted once to the concatenated
    fuel-lag inputs of all its files (what busmap run fits on the concatenation of the
    files). Reads ~1.5 MB per recorded hour of parts; returns the aligned.json fuel_lag."""
    import polars as pl

    from acquisition.settings import Settings
    from identification.align import FuelLag

    cfg = Settings.load(config).section("identification.align")
    files = [Path(out) / m["part"] / "fuel_lag_inputs.parquet" for m in members]
    files = [f for f in files if f.is_file()]
    lag = FuelLag(cfg["fuel_lag_step_s"], cfg["fuel_lag_max_s"], cfg["fuel_lag_tau_step_s"])
    if files:
        lag.fit_inputs(pl.concat([pl.read_parquet(f) for f in files]))
    doc = lag.summary()
    if doc["delay_s"] is not None:
        doc["method"] += f"; one fit over the {len(files)} files of the vehicle"
    return {"vehicle": vehicle, "fuel_lag": doc, "files": len(files)}


def finish_file(member: dict, fuel_lag: dict, out: str, config: str, key: str) -> dict:
    """Phase 2 of a file: align its extended tables with the vehicle's fuel-signal delay,
    count the steady points of the samples it owns (labelled with its neighbours' edges
    around them, as in the whole), and move its owned aligned rows into the dataset."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    return _guarded(member["path_abs"], lambda: _finish(member, fuel_lag, Path(out), config, key))


def _finish(member: dict, fuel_lag: dict, out: Path, config: str, key: str) -> dict:
    import polars as pl

    from acquisition.settings import Settings
    from identification.align import align
    from identification.align_cli import stage_json, write_json
    from identification.points import stage_settings
    from identification.points_cli import points_stage

    part = out / member["part"]
    done = part / "result.json"
    old = _read_json(done)
    if old and old.get("settings_key") == key:
        return {**old, "reused": True}
    settings = Settings.load(config)
    own = tuple(member["own_s"])
    stages = dict(member["stages"])
    cfg = settings.section("identification.align")
    t0 = time.perf_counter()
    try:
        result = align(part / "extended", cfg, settings.section("identification.assumed"),
                       fuel_lag=fuel_lag)
    except BusmapError as exc:
        stages["align"] = {"status": "not_identified", "error": str(exc)}
        return _file_result(member, stages, key, 0, done)
    table = result.table.filter((pl.col("time_s") >= own[0]) & (pl.col("time_s") < own[1]))
    report = result.report
    report["counts"] = {**report["counts"], "rows": table.height, "rows_with_edges":
                        result.table.height}
    report["identified"]["owned_s"] = list(own)
    keys = f"vehicle={partition_value(member['vehicle'])}/date={member['date']}"
    dest = out / "dataset" / "aligned" / keys / f"{member['id']}.parquet"
    dest.parent.mkdir(parents=True, exist_ok=True)
    table.write_parquet(dest)
    write_json(stage_json("align", [f"{member['part']}/extended"], cfg, report),
               part / "aligned.json")
    stages["align"] = {"status": report["status"], "elapsed_s": round(time.perf_counter() - t0, 3)}
    t0 = time.perf_counter()
    try:  # the points stage's own writer, counting the owned samples (busmap points --own)
        doc = points_stage(result.table, part / "points", stage_settings(settings),
                           [os.path.relpath(dest, part / "points")], own=own, dt_s=cfg["dt_s"],
                           missing_messages=report["identified"].get("missing_messages"),
                           started=t0)
        stages["points"] = {"status": doc["status"], "elapsed_s": doc["elapsed_s"]}
    except BusmapError as exc:
        stages["points"] = {"status": "not_identified", "error": str(exc)}
    return _file_result(member, stages, key, table.height, done)


def _file_result(member: dict, stages: dict, key: str, rows: int, done: Path) -> dict:
    ok = all(s["status"] in ("ok", "partial") for s in stages.values())
    result = {k: member.get(k) for k in ("id", "sha256", "vehicle", "vehicle_source", "date",
                                         "frames", "start_ns", "end_ns", "tables", "part",
                                         "notes", "own_s", "halo_s")}
    result.update(status="ok" if ok else "partial", settings_key=key, stages=stages, rows=rows,
                  fuel_lag=None)
    aligned = _read_json(done.parent / "aligned.json")
    if aligned:
        result["fuel_lag"] = aligned["identified"]["fuel_lag"]
    if not ok:
        bad = [f"{n}: {s.get('error', s['status'])}" for n, s in stages.items()
               if s["status"] not in ("ok", "partial")]
        result["reason"] = f"{member['path_abs']}: " + "; ".join(bad)
    _write_json_atomic(done, result)
    return result


def _write_json_atomic(path: Path, doc: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)  # the part exists whole or not at all


def _to_dataset(part: Path, dataset: Path, keys: dict, fid: str) -> list[str]:
    """Move the decoded tables into the hive dataset."""
    hive = f"vehicle={keys['vehicle']}/date={keys['date']}"
    moved = []
    for src in sorted((part / "decoded").glob("*.parquet")):
        dest = dataset / src.stem / hive / f"{fid}.parquet"
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(src, dest)
        moved.append(src.stem)
    return moved


def aligned_file(out: Path, member: dict) -> Path:
    return (Path(out) / "dataset" / "aligned" / f"vehicle={partition_value(member['vehicle'])}"
            / f"date={member['date']}" / f"{member['id']}.parquet")


def _worker() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return None


def _mark_attempt(out: Path, path: str) -> None:
    folder = out / "attempts" / path_key(path)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{os.getpid()}-{time.time_ns()}").write_text(str(path))


def attempts(out: Path, path: str | Path) -> int:
    folder = Path(out) / "attempts" / path_key(path)
    return len(list(folder.iterdir())) if folder.is_dir() else 0


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


# ---- the reduce step: one vehicle or one series ----------------------------------------------
def select_aligned(members: list[dict], max_rows: int) -> list[dict]:
    """The members whose aligned samples a group's sample-fitting stages read: all of them
    when they hold at most ``max_rows`` rows, else every k-th in time order (spread over
    the whole period, k as small as the budget allows)."""
    usable = sorted((m for m in members if m.get("rows")), key=lambda m: m["start_ns"])
    total = sum(m["rows"] for m in usable)
    if total <= max_rows:
        return usable
    step = -(-total // max_rows)
    chosen = usable[::step]
    while sum(m["rows"] for m in chosen) > max_rows and len(chosen) > 1:
        step += 1
        chosen = usable[::step]
    return chosen


def merge_aligned_docs(docs: list[dict], inputs: list[str], same_lag: bool = False) -> dict:
    """One aligned.json for a group from its files': the identification of the file with
    the most rows (sources, reference torque, EC1), counts summed; the fuel-signal delay
    of a vehicle (``same_lag``) the one fit over all its files that they were aligned
    with, of a series the sample-weighted mean of its files' (align.FuelLag)."""
    docs = [d for d in docs if d]
    if not docs:
        return {}
    base = max(docs, key=lambda d: d["counts"]["rows"])
    ident = json.loads(json.dumps(base["identified"]))
    lags = [d["identified"]["fuel_lag"] for d in docs
            if (d["identified"].get("fuel_lag") or {}).get("delay_s") is not None]
    if lags and same_lag:
        ident["fuel_lag"] = lags[0]
    elif lags:
        w = [max(lag.get("samples") or 1, 1) for lag in lags]
        mean = {k: round(sum(wi * lag[k] for wi, lag in zip(w, lags)) / sum(w), 4)
                for k in ("delay_s", "dead_time_s", "time_constant_s", "correlation")}
        ident["fuel_lag"] = {**mean, "samples": sum(w), "files": len(lags),
                             "method": lags[0]["method"] + f"; sample-weighted mean of {len(lags)}"
                                       " files' fits",
                             "per_file_delay_s": [lag["delay_s"] for lag in lags]}
    spans = [d["identified"]["time_span_s"] for d in docs]
    ident["time_span_s"] = [min(s[0] for s in spans), max(s[1] for s in spans)]
    refs = sorted({(d["identified"]["reference_torque_nm"] or {}).get("value") for d in docs}
                  - {None})
    not_identified = {i["what"]: i for d in docs for i in d.get("not_identified", [])}
    if len(refs) > 1:
        not_identified["one reference torque"] = {
            "what": "one reference torque", "why": f"files disagree: {refs} N m"}
    counts = {"rows": 0, "files": len(docs), "spikes_rejected": {}, "null_rows": {},
              "frames_used": {}}
    for d in docs:
        c = d["counts"]
        counts["rows"] += c["rows"]
        for key in ("spikes_rejected", "null_rows", "frames_used"):
            for k, v in (c.get(key) or {}).items():
                counts[key][k] = counts[key].get(k, 0) + v
    statuses = {d["status"] for d in docs}
    status = "ok" if statuses == {"ok"} else ("partial" if statuses & {"ok", "partial"}
                                              else "not_identified")
    return {"stage": "align", "version": base.get("version", 1), "inputs": inputs,
            "settings": base.get("settings", {}), "status": status, "identified": ident,
            "not_identified": list(not_identified.values()), "counts": counts,
            "plots": [], "elapsed_s": round(sum(d.get("elapsed_s") or 0 for d in docs), 3)}


def merge_decode_summaries(summaries: list[dict], inputs: list[str]) -> dict:
    """decoded/summary.json of a group: frames and counts summed, claims of every file."""
    out = {"frames": 0, "counts": {}, "messages": {}, "address_claims": [], "files": len(summaries),
           "seconds": 0.0, "input": {"path": inputs[0] if len(inputs) == 1 else f"{len(inputs)} files",
                                     "files": inputs}}
    seen = set()
    for s in summaries:
        out["frames"] += s.get("frames", 0)
        out["seconds"] = round(out["seconds"] + (s.get("seconds") or 0.0), 3)
        for k, v in (s.get("counts") or {}).items():
            out["counts"][k] = out["counts"].get(k, 0) + v
        for name, m in (s.get("messages") or {}).items():
            acc = out["messages"].setdefault(name, {})
            for k, v in m.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    acc[k] = acc.get(k, 0) + v
        for c in s.get("address_claims") or []:
            key = (c.get("bus"), c.get("source_address"), c.get("name_hex"))
            if key not in seen:
                seen.add(key)
                out["address_claims"].append(c)
    return out


def settings_hash(settings, stages) -> str:
    """The settings ``stages`` read (identification.run.settings_of), hashed: a change of
    another section of pipeline.toml does not redo a file or a group."""
    from identification.run import settings_of

    used = {s: settings_of(settings, s) for s in stages}
    used["fleet"] = {"max_aligned_rows": settings.get("fleet.max_aligned_rows")}
    text = json.dumps(used, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def group_stages(settings) -> list[str]:
    """The reduce step's stages: [identification] stages after the map step's, less
    ``[fleet] skip_stages``."""
    stages = list(settings.get("identification.stages"))
    skip = list(settings.get("fleet.skip_stages"))
    unknown = sorted(set(skip) - set(stages))
    if unknown:
        raise BusmapError(f"{settings.path}: [fleet] skip_stages: {', '.join(unknown)} "
                          f"not in [identification] stages")
    return [s for s in stages if s not in FILE_STAGES and s not in skip]


def group_signature(members: list[dict], config: str) -> str:
    from acquisition.settings import Settings

    settings = Settings.load(config)
    stages = group_stages(settings)
    h = hashlib.sha256()
    for key in sorted(f"{m['id']}:{m.get('settings_key')}" for m in members):
        h.update(key.encode())
    h.update(settings_hash(settings, ["points", *stages]).encode())
    return h.hexdigest()[:16]


def process_group(kind: str, name: str, members: list[dict], out: str, config: str) -> dict:
    """Merge a vehicle's or a series' files and run the remaining stages into its folder
    (``OUT/<vehicle>`` or ``OUT/series/<name>``), a ``busmap run`` folder."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    started = time.perf_counter()
    out_p = Path(out)
    folder = out_p / (partition_value(name) if kind == "vehicle" else
                      Path("series") / partition_value(name))
    signature = group_signature(members, config)
    stamp = _read_json(folder / GROUP_STAMP)
    if stamp and stamp.get("signature") == signature:
        return {**stamp, "reused": True}
    from acquisition.settings import Settings

    settings = Settings.load(config)
    max_rows = int(settings.get("fleet.max_aligned_rows"))
    stages = group_stages(settings)
    if folder.exists():
        shutil.rmtree(folder)
    (folder / "logs").mkdir(parents=True)
    binned = [m for m in members if (out_p / m["part"] / "points" / "points.json").is_file()]
    # a vehicle reads all its samples, as busmap run on its files does; a series a share
    chosen = (sorted((m for m in members if m.get("rows")), key=lambda m: m["start_ns"])
              if kind == "vehicle" else select_aligned(members, max_rows))
    log = _group_inputs(out_p, folder, members, binned, chosen, settings, kind)
    from identification.run import STAGES, Stage, _write_log, run_stage

    parser = _stage_parser()
    if binned:
        merge = Stage("points", lambda rec, o: [
            "points", "--merge", *[str(out_p / m["part"] / "points") for m in binned],
            "-o", str(o / "points"), "--quiet"], (), "points/points.json")
        log["stages"].append(run_stage(parser, merge, folder, folder, config))
        _write_samples(out_p, folder, chosen)
    else:
        log["stages"].append({"stage": "points", "status": "skipped",
                              "error": "no file of the group has points"})
    for stage in stages:
        lacking = [n for n in STAGES[stage].needs if not (folder / n).exists()]
        if lacking:
            entry = {"stage": stage, "status": "skipped",
                     "error": f"needs {', '.join(lacking)}, which an earlier stage did not write"}
        else:
            if stage == "report":
                _write_log(folder, log, time.perf_counter() - started)
            entry = run_stage(parser, STAGES[stage], folder, folder, config)
        log["stages"].append(entry)
        _write_log(folder, log, time.perf_counter() - started)
    result = {"kind": kind, "name": name, "folder": str(folder.relative_to(out_p)),
              "signature": signature, "files": len(members), "files_binned": len(binned),
              "aligned_files_used": len(chosen),
              "aligned_rows_used": sum(m["rows"] for m in chosen),
              "aligned_rows_total": sum(m.get("rows", 0) for m in members),
              "stages": {e["stage"]: e["status"] for e in log["stages"]},
              "errors": {e["stage"]: e["error"] for e in log["stages"] if e.get("error")},
              "elapsed_s": round(time.perf_counter() - started, 3), "worker": _worker()}
    (folder / GROUP_STAMP).write_text(json.dumps(result, indent=1) + "\n")
    return result


def _group_inputs(out: Path, folder: Path, members, binned, chosen, settings, kind) -> dict:
    """decoded/summary.json, aligned.parquet and aligned.json of the group; the run log
    with the map step's stages summed over its files. The aligned rows are the files'
    owned rows in time order, their map and friction torques made again from the friction
    curve of all of them (align.with_friction_curve), as align makes them on the whole."""
    import polars as pl

    from identification.align import with_friction_curve

    inputs = [m["path"] for m in members]
    summaries = [_read_json(out / m["part"] / "decoded" / "summary.json") or {} for m in members]
    (folder / "decoded").mkdir()
    (folder / "decoded" / "summary.json").write_text(
        json.dumps(merge_decode_summaries(summaries, inputs), indent=1) + "\n")
    files = [aligned_file(out, m) for m in chosen]
    if files:
        table = pl.concat([pl.read_parquet(f) for f in files], how="vertical_relaxed")
        if kind == "vehicle":  # a series' buses overlap in time: each bus's rows together
            table = table.sort("time_s", maintain_order=True)
        table, friction = with_friction_curve(table, settings.section("identification.align"))
        table.write_parquet(folder / "aligned.parquet")
        rel = [os.path.relpath(f, folder) for f in files]
        docs = [_read_json(out / m["part"] / "aligned.json") for m in members if m.get("rows")]
        doc = merge_aligned_docs(docs, rel, same_lag=kind == "vehicle")
        if doc:
            doc["identified"]["friction"] = friction
            (folder / "aligned.json").write_text(json.dumps(doc, indent=1) + "\n")
    log = {"recording": f"{len(members)} files (busmap fleet)", "dem": None, "config": None,
           "files": inputs, "stages": []}
    for name in ("decode", "align"):
        st = [m["stages"].get(name, {}) for m in members]
        ok = [s for s in st if s.get("status") in ("ok", "partial")]
        log["stages"].append({"stage": name, "status": "ok" if ok else "error",
                              "elapsed_s": round(sum(s.get("elapsed_s", 0) for s in st), 3),
                              "files": len(st), "files_ok": len(ok)})
    return log


def _write_samples(out: Path, folder: Path, chosen: list[dict]) -> None:
    """points/samples.parquet (plots, checks) from the same files as aligned.parquet."""
    import polars as pl

    files = [out / m["part"] / "points" / "samples.parquet" for m in chosen]
    files = [f for f in files if f.is_file()]
    if files:
        (pl.concat([pl.scan_parquet(f) for f in files], how="vertical_relaxed")
         .sink_parquet(folder / "points" / "samples.parquet"))


# ---- series ----------------------------------------------------------------------------------
def read_series(root: Path, out: Path, filename: str) -> tuple[dict[str, str], str | None]:
    """vehicle → series from ``[series] name = ["vehicle", ...]`` in DIR's or OUT's
    ``filename`` (a bus's frames do not tell its model reliably: J1939-81 NAME fields say
    its ECUs' maker and function, not the bus series)."""
    import tomllib

    for folder in (root, out):
        path = Path(folder) / filename
        if not path.is_file():
            continue
        try:
            doc = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise InputError(f"not a readable fleet file: {err}", path=path) from None
        series = doc.get("series", {})
        if not isinstance(series, dict):
            raise InputError("[series] must be a table of name = [vehicles]", path=path)
        mapping = {}
        for name, vehicles in series.items():
            if not isinstance(vehicles, list) or not all(isinstance(v, str) for v in vehicles):
                raise InputError(f"[series] {name}: a list of vehicle ids, not {vehicles!r}",
                                 path=path)
            for v in vehicles:
                if v in mapping:
                    raise InputError(f"vehicle {v} is in series {mapping[v]} and {name}",
                                     path=path)
                mapping[v] = name
        return mapping, str(path)
    return {}, None


# ---- the run ---------------------------------------------------------------------------------
def load_manifest(out: Path) -> dict:
    doc = _read_json(out / MANIFEST)
    if doc is None or doc.get("version") != VERSION:
        return {"version": VERSION, "files": {}}
    return doc


def _drop_removed(out: Path, old: dict, new: dict) -> list[str]:
    """Files gone from DIR since the last run: their parts and dataset files are removed,
    so that the dataset holds exactly the manifest's files."""
    kept = {r.get("id") for r in new["files"].values()}
    gone = [rel for rel, r in old["files"].items() if rel not in new["files"]]
    for rel in gone:
        fid = old["files"][rel].get("id")
        if not fid or fid in kept:
            continue
        for f in (out / "dataset").glob(f"*/vehicle=*/date=*/{fid}.parquet"):
            f.unlink()
        shutil.rmtree(out / "parts" / fid, ignore_errors=True)
    return gone


def _known_file(old: dict | None) -> dict | None:
    """What a scan may reuse of a file's manifest entry: its SHA-256 with the size and
    mtime it was hashed at."""
    if not old or not old.get("sha256"):
        return None
    return {k: old.get(k) for k in ("size", "mtime_ns", "sha256")}


def _drop_renamed(out: Path, old: dict, members) -> dict[str, dict]:
    """Files now named another vehicle than in the last run (a ``--vehicle-from`` given
    or changed, a folder renamed): their dataset files under the old vehicle removed, so
    that phase 1 writes them under the new one. {rel: {"from": old, "to": new}}."""
    renamed = {}
    for r in members:
        before = old["files"].get(r["rel"]) or {}
        if not before.get("id") or before.get("vehicle") in (None, r["vehicle"]):
            continue
        hive = f"vehicle={partition_value(before['vehicle'])}/date={before.get('date')}"
        for table in [*(before.get("tables") or []), "aligned"]:
            (out / "dataset" / table / hive / f"{before['id']}.parquet").unlink(missing_ok=True)
        renamed[r["rel"]] = {"from": before["vehicle"], "to": r["vehicle"]}
    return renamed


def _still_prepared(old: dict | None, neighbours: dict, file_settings: str) -> bool:
    """A file's phase 1 can be kept: same map-step settings, a part on disk, and on each
    side the neighbour whose edge it read unchanged — or, where it read none, no neighbour
    now within its halo."""
    prep = (old or {}).get("prepared")
    if not prep or prep.get("file_settings") != file_settings:
        return False
    for side, nb in neighbours.items():
        edge = prep["edges"].get(side) or {"sha": None, "frames": 0}
        if edge["frames"]:
            if nb is None or nb["sha256"] != edge["sha"]:
                return False
        elif nb is not None and nb["gap_s"] <= prep["halo_s"]:
            return False
    return True


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _chains(members: list[dict]) -> dict[str, dict]:
    """Per file of one vehicle (time order) its neighbours before and after, with the
    silence between them (``gap_s``)."""
    order = sorted(members, key=lambda m: (m["start_ns"], m["id"]))
    out = {}
    for i, m in enumerate(order):
        prev = order[i - 1] if i else None
        nxt = order[i + 1] if i + 1 < len(order) else None
        out[m["rel"]] = {
            "before": None if prev is None else {**prev, "gap_s": (m["start_ns"] - prev["end_ns"]) / 1e9},
            "after": None if nxt is None else {**nxt, "gap_s": (nxt["start_ns"] - m["end_ns"]) / 1e9}}
    return out


def _count_wire(wire: dict, label: str, args, results) -> None:
    """What crosses the network for tasks of ``label``: their pickled arguments (client →
    scheduler → worker) and results (worker → client), bytes; Dask's own messages apart."""
    import pickle

    w = wire.setdefault(label, {"tasks": 0, "args_bytes": 0, "result_bytes": 0})
    w["tasks"] += len(results)
    w["args_bytes"] += sum(len(pickle.dumps(a)) for a in args)
    w["result_bytes"] += sum(len(pickle.dumps(r)) for r in results)


def _map(client, fn, items, progress, label, out: Path, cfg, wire: dict, **kw) -> list:
    """``fn`` over ``items`` (tuples of positional arguments) as Dask tasks; progress lines
    '<label> k/n frames/s'; results in the order of ``items``."""
    from distributed import as_completed

    if not items:
        return []
    started = time.perf_counter()
    futures = [client.submit(fn, *args, **kw, retries=int(cfg["retries"]), pure=False,
                             key=f"busmap-{label}-{_key(args[0].get('rel'), i)}-{time.time_ns()}")
               for i, args in enumerate(items)]
    index = {fut.key: i for i, fut in enumerate(futures)}
    results = [None] * len(items)
    frames = 0
    for k, fut in enumerate(as_completed(futures), start=1):
        i = index[fut.key]
        res = fut.result()
        results[i] = res
        frames += res.get("frames", 0) if not res.get("reused") else 0
        rate = frames / max(time.perf_counter() - started, 1e-9)
        rel = items[i][0].get("rel")
        progress(f"fleet: {label} {k}/{len(items)}  {rate:,.0f} frames/s  {rel}: "
                 f"{res['status']}" + (f" ({res.get('reason')})" if res.get("reason") else ""))
    _count_wire(wire, label, items, results)
    return results


def run_fleet(root: str | Path, out: str | Path, client, settings, *, groups: bool = True,
              progress=print, vehicle_from: str | None = None) -> dict:
    """Process every recording under ``root`` on the Dask ``client`` into ``out``: scan,
    phase 1 per file (decode with the neighbours' edges, fuel-lag inputs), one fuel-lag fit
    per vehicle, phase 2 per file (align with it, points), then the groups.
    ``vehicle_from``: a regex on a file's path naming its vehicle (default ``[fleet]
    vehicle_from``; :mod:`identification.vehicle_id`)."""
    from identification.vehicle_id import SOURCES, compile_vehicle_from, link, place_names

    started = time.perf_counter()
    root, out = Path(root), Path(out)
    cfg = settings.section("fleet")
    config = str(Path(settings.path).resolve())
    out.mkdir(parents=True, exist_ok=True)
    files = find_recordings(root, cfg["pattern"])
    if not files:
        raise InputError(f"no recording matching {cfg['pattern']}", path=root)
    manifest = load_manifest(out)
    file_settings = settings_hash(settings, FILE_STAGES)
    group_stages(settings)  # a bad skip_stages fails before any work
    dashboard = getattr(client, "dashboard_link", None)
    workers = len(client.scheduler_info().get("workers", {}))
    t_map = time.perf_counter()
    wire: dict = {}

    # scan: size, mtime, sha, vehicle, time span; kept for a file (a failed one too) whose
    # size and mtime hold and that was named the way files are named now
    pattern = compile_vehicle_from(cfg["vehicle_from"] if vehicle_from is None else vehicle_from)
    identify = {k: cfg[k] for k in ("identify_window_s", "engine_address", "vin_min_chars")}
    identify["transport"] = dict(settings.section("decode.transport"))
    naming = _key(pattern.pattern if pattern else None, identify)
    entries, to_scan = {}, []
    for f in files:
        rel = str(f.relative_to(root))
        old = manifest["files"].get(rel)
        st = f.stat()
        if old and old.get("size") == st.st_size and old.get("mtime_ns") == st.st_mtime_ns \
                and old.get("naming") == naming:
            entries[rel] = dict(old)
        else:
            to_scan.append(f)
    scan_args = [(str(f.resolve()), place_names(root, f, pattern), identify,
                  _known_file(manifest["files"].get(str(f.relative_to(root)))))
                 for f in to_scan]
    scans = client.gather(client.map(scan_file, *zip(*scan_args), pure=False,
                                     retries=int(cfg["retries"]))) if to_scan else []
    _count_wire(wire, "scan", scan_args, scans)
    for f, res in zip(to_scan, scans):
        rel = str(f.relative_to(root))
        # the same bytes scanned again (touched, or named anew): what was made of them holds
        old = manifest["files"].get(rel) or {}
        same = res["status"] != "failed" and old.get("sha256") == res.get("sha256")
        entries[rel] = {**(old if same else {}), **res, "naming": naming}
    for rel, r in entries.items():
        r["rel"], r["path"], r["path_abs"] = rel, rel, str((root / rel).resolve())
    # every run, on the files' own naming: a new file may name its place-mates
    link([r for r in entries.values() if r["status"] != "failed"])

    by_id, duplicates = {}, []
    for rel, r in sorted(entries.items()):
        if r["status"] == "failed":
            continue
        if r["id"] in by_id:
            duplicates.append({"file": rel, "same_as": by_id[r["id"]]["rel"]})
        else:
            by_id[r["id"]] = r
    vehicles: dict[str, list] = {}
    for r in by_id.values():
        vehicles.setdefault(r["vehicle"], []).append(r)
    chains = {}
    for members in vehicles.values():
        chains.update(_chains(members))
    renamed = _drop_renamed(out, manifest, by_id.values())

    # phase 1: decode with the neighbours' edges (only files new or whose neighbours changed)
    todo = [r for r in by_id.values()
            if r["rel"] in renamed or not _still_prepared(manifest["files"].get(r["rel"]),
                                                          chains[r["rel"]], file_settings)]
    new_files = [r for r in todo if r["rel"] in {str(f.relative_to(root)) for f in to_scan}]
    for r in todo:  # attempts of this run only
        shutil.rmtree(out / "attempts" / path_key(r["path_abs"]), ignore_errors=True)
    progress(f"fleet: {len(files)} files, {len(todo)} to decode ({len(new_files)} new or "
             f"changed, {len(todo) - len(new_files)} for a new neighbour), "
             f"{len(files) - len(to_scan)} unchanged; {workers} workers; dashboard {dashboard}")
    items = []
    for r in todo:
        nb = chains[r["rel"]]
        key = _key(file_settings, r["vehicle"], r["sha256"],
                   *[(nb[s] or {}).get("sha256") for s in nb])
        items.append((r, nb["before"], nb["after"], str(out.resolve()), config, key))
    for (r, *_), res in zip(items, _map(client, prepare_file, items, progress, "files", out, cfg, wire)):
        res["attempts"] = attempts(out, r["path_abs"])
        if res["status"] == "failed":
            r.update(status="failed", reason=res.get("reason"), stages=res.get("stages"))
            continue
        nb = chains[r["rel"]]
        r["prepared"] = {"key": res["key"], "file_settings": file_settings,
                         "halo_s": res["halo_s"], "own_s": res["own_s"],
                         "edges": {s: {"sha": (nb[s] or {}).get("sha256"),
                                       "frames": res["halo_frames"].get(s, 0)} for s in nb}}
        r.update(part=res["part"], frames=res["frames"], notes=res["notes"], tables=res["tables"],
                 stages=res["stages"], attempts=res["attempts"], worker=res.get("worker"),
                 status="prepared")
    for r in by_id.values():
        if r["status"] != "failed" and "prepared" in r:
            r.update({k: r["prepared"][k] for k in ("own_s", "halo_s")})

    # one fuel-signal delay per vehicle, fitted to all its files' inputs
    lags_old = manifest.get("vehicles", {})
    lags, fits = {}, []
    for v, members in sorted(vehicles.items()):
        ready = [m for m in members if m["status"] != "failed"]
        vkey = _key(sorted(m["prepared"]["key"] for m in ready))
        if (lags_old.get(v) or {}).get("key") == vkey:
            lags[v] = lags_old[v]
        else:
            fits.append((v, ready, vkey))
    futs = [client.submit(fit_vehicle_lag, v, ready, str(out.resolve()), config, pure=False,
                          retries=int(cfg["retries"])) for v, ready, _ in fits]
    lag_results = client.gather(futs)
    _count_wire(wire, "fuel_lag", [(v, ready) for v, ready, _ in fits], lag_results)
    for (v, _, vkey), res in zip(fits, lag_results):
        lags[v] = {"key": vkey, "fuel_lag": res["fuel_lag"], "files": res["files"]}
        lag = res["fuel_lag"]["delay_s"]
        progress(f"fleet: fuel-signal delay of {v}: "
                 + (f"{lag:.4f} s over {res['files']} files" if lag is not None else "none")
                 + " (its files' points are made again with it)")

    # phase 2: align with the vehicle's delay, points of the owned samples
    items = []
    for v, members in sorted(vehicles.items()):
        for m in members:
            if m["status"] == "failed":
                continue
            key = _key(m["prepared"]["key"], lags[v]["fuel_lag"],
                       settings_hash(settings, ["points"]))
            old = manifest["files"].get(m["rel"]) or {}
            if (old.get("settings_key") == key and old.get("status") in ("ok", "partial")
                    and (out / m["part"] / "result.json").is_file()):
                m.update(settings_key=key, status=old["status"], rows=old.get("rows", 0),
                         reason=old.get("reason"), stages=old.get("stages"))
            else:
                items.append((m, lags[v]["fuel_lag"], str(out.resolve()), config, key))
    frames = sum(m.get("frames", 0) for m in todo if m["status"] != "failed")
    for (m, *_), res in zip(items, _map(client, finish_file, items, progress, "points", out, cfg, wire)):
        m.update(status=res["status"], reason=res.get("reason"), rows=res.get("rows", 0),
                 stages=res.get("stages", m.get("stages")), settings_key=res.get("settings_key"))
    map_s = time.perf_counter() - t_map
    keep = ("path", "size", "mtime_ns", "sha256", "id", "vehicle", "vehicle_source",
            "vehicle_via", "vehicle_own", "vehicle_place", "vehicle_ids", "vehicle_note",
            "naming", "date", "status", "reason",
            "part", "frames", "rows", "start_ns", "end_ns", "stages", "notes", "prepared",
            "settings_key", "own_s", "halo_s", "tables")
    for rel, r in entries.items():  # a duplicate has its original's outcome
        if r["status"] != "failed" and by_id[r["id"]] is not r:
            r.update({k: by_id[r["id"]].get(k) for k in keep if k not in ("path", "size", "mtime_ns")})
    new_manifest = {"version": VERSION, "root": str(root), "file_settings": file_settings,
                    "files": {rel: {**{k: r.get(k) for k in keep}, "path": rel}
                              for rel, r in entries.items()},
                    "vehicles": lags}
    removed = _drop_removed(out, manifest, new_manifest)
    _write_json_atomic(out / MANIFEST, new_manifest)

    mapping, series_file = read_series(root, out, cfg["series_file"])
    good = {v: [m for m in ms if m["status"] != "failed"] for v, ms in vehicles.items()}
    good = {v: ms for v, ms in good.items() if ms}
    series: dict[str, list] = {}
    for v, members in good.items():
        if v in mapping:
            series.setdefault(mapping[v], []).extend(members)
    group_results = []
    t_reduce = time.perf_counter()
    if groups:
        from distributed import as_completed

        jobs = [("vehicle", v, m) for v, m in sorted(good.items())]
        jobs += [("series", s, m) for s, m in sorted(series.items())]
        strip = lambda ms: [{k: m.get(k) for k in keep} for m in ms]
        gfut = [client.submit(process_group, kind, name, strip(members), str(out.resolve()),
                              config, retries=int(cfg["retries"]), pure=False)
                for kind, name, members in jobs]
        for k, fut in enumerate(as_completed(gfut), start=1):
            g = fut.result()
            group_results.append(g)
            bad = {s: st for s, st in g["stages"].items() if st not in ("ok", "partial")}
            progress(f"fleet: groups {k}/{len(jobs)}  {g['kind']} {g['name']}: "
                     + ("unchanged" if g.get("reused") else
                        f"{g['files']} files, {g['elapsed_s']:.1f} s")
                     + (f"  not ok: {bad}" if bad else ""))
        _count_wire(wire, "groups", [(kind, name, strip(ms)) for kind, name, ms in jobs],
                    group_results)
    results = new_manifest["files"]
    touched = {r["rel"] for r in todo} | {str(f.relative_to(root)) for f in to_scan}
    processed = [r for r in entries.values() if r["rel"] in touched]
    report = {
        "version": VERSION, "root": str(root), "dashboard": dashboard, "workers": workers,
        "files": {"total": len(files), "processed": len(processed),
                  "unchanged": len(files) - len(processed),
                  "ok": sum(r["status"] == "ok" for r in results.values()),
                  "partial": sum(r["status"] == "partial" for r in results.values()),
                  "failed": sum(r["status"] == "failed" for r in results.values())},
        "steps": {"scanned": len(to_scan), "decoded": len(todo),
                  "decoded_for_a_new_neighbour": len(todo) - len(new_files),
                  "points_made": len(items)},
        "failed": [{"file": rel, "reason": r.get("reason")} for rel, r in results.items()
                   if r["status"] == "failed"],
        "partial": [{"file": rel, "reason": r.get("reason")} for rel, r in results.items()
                    if r["status"] == "partial"],
        "notes": [{"file": rel, "note": n} for rel, r in results.items()
                  for n in [*(r.get("notes") or []), r.get("vehicle_note")] if n],
        "retried": [{"file": r["rel"], "attempts": r["attempts"], "worker": r.get("worker")}
                    for r in todo if r.get("attempts", 1) > 1],
        "duplicates": duplicates, "removed": removed,
        "vehicles": {v: len(m) for v, m in sorted(vehicles.items())},
        # which source named the files (identification/vehicle_id.py SOURCES), and each
        # file whose metadata named none (imported logs) with what its frames said
        "vehicle_sources": {s: n for s in SOURCES if (n := sum(
            r.get("vehicle_source") == s for r in results.values()))},
        "vehicle_named_by": [{"file": rel, "vehicle": r.get("vehicle"),
                              "from": r.get("vehicle_source"),
                              **({"via": r["vehicle_via"]} if r.get("vehicle_via") else {}),
                              **{k: v for k, v in (r.get("vehicle_ids") or {}).items()
                                 if k in ("vin", "engine_name") and v}}
                             for rel, r in sorted(results.items())
                             if r.get("vehicle_source") not in (None, "metadata")],
        "renamed": [{"file": rel, **change} for rel, change in sorted(renamed.items())],
        "fuel_lag": {v: lags[v]["fuel_lag"]["delay_s"] for v in sorted(lags)},
        "fuel_lag_refitted": [v for v, _, _ in fits],
        "series": {s: sorted({m["vehicle"] for m in ms}) for s, ms in sorted(series.items())},
        "series_file": series_file,
        "vehicles_without_series": sorted(set(vehicles) - set(mapping)),
        "groups": sorted(group_results, key=lambda g: (g["kind"], g["name"])),
        "throughput": {"frames": frames, "map_s": round(map_s, 3),
                       "frames_per_s": round(frames / map_s, 1) if todo and map_s > 0 else None,
                       "reduce_s": round(time.perf_counter() - t_reduce, 3),
                       "task_bytes": wire},
        "elapsed_s": round(time.perf_counter() - started, 3),
    }
    (out / REPORT).write_text(json.dumps(report, indent=1) + "\n")
    return report


def make_client(settings, scheduler: str | None = None, workers: int | None = None):
    """A Dask client: on ``scheduler`` (an address), else on a LocalCluster of ``workers``
    processes (``[fleet] workers``), one thread each. Returns (client, cluster or None)."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="30s"), None
        except (OSError, TimeoutError) as err:
            raise BusmapError(f"--scheduler {scheduler}: cannot connect ({err})") from None
    cfg = settings.section("fleet")
    n = int(workers if workers is not None else cfg["workers"])
    if n < 1:
        raise BusmapError(f"--workers must be at least 1, not {n}")
    cluster = LocalCluster(n_workers=n, processes=True,
                           threads_per_worker=int(cfg["threads_per_worker"]),
                           memory_limit=cfg["memory_limit"],
                           dashboard_address=cfg["dashboard_address"])
    return Client(cluster), cluster
