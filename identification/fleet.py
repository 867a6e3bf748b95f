"""``busmap fleet DIR -o OUT``: the identification stages over a whole fleet, on Dask.

Map step, one Dask task per recording (:func:`process_file`, a pure function of the file's
path): decode → align → points exactly as ``busmap run`` runs them (through the same stage
commands, :func:`identification.run.run_stage`), into ``OUT/parts/<id>/`` (``id`` = the
first 16 hex digits of the file's SHA-256, so that a renamed or copied file is the same
part). The decoded tables and the aligned table then move into a hive-partitioned parquet
dataset, ``OUT/dataset/<table>/vehicle=<v>/date=<YYYY-MM-DD>/<id>.parquet``, that polars,
DuckDB or Spark read without busmap. Only a small summary (frames, statuses, fuel lag,
where the part is) travels back to the scheduler.

Reduce step, one Dask task per vehicle and per series (:func:`process_group`): the per-bin
sufficient statistics of the group's files are summed (:func:`identification.points.
merge_points`, exact), the aligned samples the torque, driveline and converter stages fit
on are read back from the dataset on shared storage (what a real cluster has; at most
``[fleet] max_aligned_rows`` of them, files spread evenly over the group's time, counted),
and the remaining stages run through the same commands as ``busmap run``, so that
``OUT/<vehicle>/`` and ``OUT/series/<name>/`` are run folders (docs/identification.md).

Why those stages read samples and are not reduced to statistics of their own: their fits
(gear-ratio clusters, full-load envelopes, converter ν bins) belong to their modules; the
aligned table is 10 Hz whatever the bus's frame rate (≈ 5 MB an hour, a tenth of a real
bus's MCAP), so reading a bounded share of it per group costs less than one file's decode.

Incremental: ``OUT/manifest.json`` holds every file's path, size, mtime, SHA-256 and where
its part is; a file whose size and mtime are unchanged is not read again, and a group whose
members and settings are unchanged is not merged again. Bad files (corrupt, truncated, no
vehicle in the metadata) are reported in ``OUT/fleet.json`` with their name and reason.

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


def process_file(path: str, out: str, config: str, settings_key: str = "") -> dict:
    """Decode, align and bin one recording into ``OUT/parts/<id>`` and the dataset.

    Returns the small summary the scheduler keeps: ``status`` (``ok``, ``partial``: some
    stage could not run, ``failed``: nothing usable, with ``reason``), ``vehicle``,
    ``date``, ``frames``, ``sha256``, ``id``, the stage statuses, the fuel-signal delay,
    ``notes`` (e.g. a truncated file), the worker and process that did it."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    started = time.perf_counter()
    out_p = Path(out)
    result = {"path": str(path), "status": "failed", "pid": os.getpid(), "worker": _worker()}
    _mark_attempt(out_p, path)
    try:
        st = os.stat(path)
        result.update(size=st.st_size, mtime_ns=st.st_mtime_ns)
        result.update(_process(Path(path), out_p, config, settings_key))
    except BusmapError as exc:
        result["reason"] = str(exc)
    except OSError:
        raise  # storage: Dask retries the task
    except Exception as exc:  # noqa: BLE001 - an unreadable file must not stop the fleet
        result["reason"] = f"{path}: unreadable: {type(exc).__name__}: {exc}"
    result["elapsed_s"] = round(time.perf_counter() - started, 3)
    return result


def _process(path: Path, out: Path, config: str, settings_key: str) -> dict:
    from acquisition.mcap_format import read_metadata, sha256_file, summarize
    from identification.run import STAGES, run_stage

    sha = sha256_file(path)
    fid = sha[:16]
    part = out / "parts" / fid
    done = part / "result.json"
    old = _read_json(done)
    if old and old.get("settings_key") == settings_key:  # same content elsewhere, or a retry
        return {**old, "reused": True}
    vehicle = vehicle_of(read_metadata(path))
    if vehicle is None:
        raise InputError("no vehicle in the recording's metadata (busmap.recording vehicle)",
                         path=path)
    info = summarize(path)
    if not info["frames"]:
        raise InputError("no CAN frames" + (f" ({info['lost'].get(str(path))})"
                                            if info["truncated"] else ""), path=path)
    notes = []  # decode's own notes say what a cut-off file lost
    date = utc_date(info["start_ns"])
    if part.exists():
        shutil.rmtree(part)
    (part / "logs").mkdir(parents=True)
    parser = _stage_parser()
    stages = {}
    for name in FILE_STAGES:
        entry = run_stage(parser, STAGES[name], path, part, config)
        stages[name] = {k: entry[k] for k in ("status", "elapsed_s", "error") if k in entry}
        if entry["status"] in ("error", "missing_output"):
            break
    decode = stages["decode"]
    if decode["status"] != "ok":
        raise InputError(f"not decodable: {decode.get('error', decode['status'])}", path=path)
    summary = json.loads((part / "decoded" / "summary.json").read_text())
    notes += summary.get("input", {}).get("notes", [])
    keys = {"vehicle": partition_value(vehicle), "date": date}
    tables = _to_dataset(part, out / "dataset", keys, fid)
    aligned = _read_json(part / "aligned.json")
    ok = all(s["status"] in ("ok", "partial") for s in stages.values()) and len(stages) == 3
    result = {"status": "ok" if ok else "partial", "id": fid, "sha256": sha,
              "settings_key": settings_key,
              "vehicle": vehicle, "date": date, "frames": int(summary["frames"]),
              "start_ns": info["start_ns"], "end_ns": info["end_ns"], "stages": stages,
              "notes": notes, "tables": tables, "part": f"parts/{fid}",
              "rows": ((aligned or {}).get("counts") or {}).get("rows", 0),
              "fuel_lag": ((aligned or {}).get("identified") or {}).get("fuel_lag")}
    if not ok:
        bad = [f"{n}: {s.get('error', s['status'])}" for n, s in stages.items()
               if s["status"] not in ("ok", "partial")]
        result["reason"] = f"{path}: " + "; ".join(bad)
    tmp = done.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    os.replace(tmp, done)  # the part exists whole or not at all
    return result


def _to_dataset(part: Path, dataset: Path, keys: dict, fid: str) -> list[str]:
    """Move the decoded tables and the aligned table into the hive dataset."""
    hive = f"vehicle={keys['vehicle']}/date={keys['date']}"
    moved = []
    sources = sorted((part / "decoded").glob("*.parquet"))
    if (part / "aligned.parquet").is_file():
        sources.append(part / "aligned.parquet")
    for src in sources:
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


def merge_aligned_docs(docs: list[dict], inputs: list[str]) -> dict:
    """One aligned.json for a group from its files': the identification of the file with
    the most rows (sources, reference torque, EC1), counts summed, the fuel-signal delay
    the sample-weighted mean of the files' FOPDT fits (align.FuelLag), per file listed."""
    docs = [d for d in docs if d]
    if not docs:
        return {}
    base = max(docs, key=lambda d: d["counts"]["rows"])
    ident = json.loads(json.dumps(base["identified"]))
    lags = [d["identified"]["fuel_lag"] for d in docs
            if (d["identified"].get("fuel_lag") or {}).get("delay_s") is not None]
    if lags:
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
    for fid in sorted(m["id"] for m in members):
        h.update(fid.encode())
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
    chosen = select_aligned(members, max_rows)
    log = _group_inputs(out_p, folder, members, binned, chosen)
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


def _group_inputs(out: Path, folder: Path, members, binned, chosen) -> dict:
    """decoded/summary.json, aligned.parquet and aligned.json of the group; the run log
    with the map step's stages summed over its files."""
    import polars as pl

    inputs = [m["path"] for m in members]
    summaries = [_read_json(out / m["part"] / "decoded" / "summary.json") or {} for m in members]
    (folder / "decoded").mkdir()
    (folder / "decoded" / "summary.json").write_text(
        json.dumps(merge_decode_summaries(summaries, inputs), indent=1) + "\n")
    files = [aligned_file(out, m) for m in chosen]
    if files:
        (pl.concat([pl.scan_parquet(f) for f in files], how="vertical_relaxed")
         .sort("time_s").sink_parquet(folder / "aligned.parquet"))
        rel = [os.path.relpath(f, folder) for f in files]
        docs = [_read_json(out / m["part"] / "aligned.json") for m in members if m.get("rows")]
        doc = merge_aligned_docs(docs, rel)
        if doc:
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


def plan(files: list[Path], root: Path, manifest: dict, out: Path,
         file_settings: str) -> tuple[list, dict]:
    """Which files must be (re)processed and which results can be reused: unchanged size
    and mtime, the map step's settings unchanged, and a part on disk."""
    todo, reuse = [], {}
    for f in files:
        rel = str(f.relative_to(root))
        old = manifest["files"].get(rel)
        st = f.stat()
        if (old and old.get("size") == st.st_size and old.get("mtime_ns") == st.st_mtime_ns
                and manifest.get("file_settings") == file_settings
                and (old.get("status") == "failed"
                     or (out / old.get("part", "-") / "result.json").is_file())):
            reuse[rel] = old
        else:
            todo.append(f)
    return todo, reuse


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


def run_fleet(root: str | Path, out: str | Path, client, settings, *, groups: bool = True,
              progress=print) -> dict:
    """Process every recording under ``root`` on the Dask ``client`` into ``out``."""
    from distributed import as_completed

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
    todo, reused = plan(files, root, manifest, out, file_settings)
    for f in todo:  # attempts of this run only
        shutil.rmtree(out / "attempts" / path_key(f), ignore_errors=True)
    dashboard = getattr(client, "dashboard_link", None)
    workers = len(client.scheduler_info().get("workers", {}))
    progress(f"fleet: {len(files)} files, {len(todo)} to process, {len(reused)} unchanged; "
             f"{workers} workers; dashboard {dashboard}")
    results = {str(f.relative_to(root)): None for f in files}
    results.update(reused)
    frames = 0
    t_map = time.perf_counter()
    futures = client.map(process_file, [str(f.resolve()) for f in todo], out=str(out.resolve()),
                         config=config, settings_key=file_settings,
                         retries=int(cfg["retries"]), pure=False,
                         key=[f"busmap-file-{path_key(f)}-{time.time_ns()}" for f in todo])
    index = {fut.key: f for fut, f in zip(futures, todo)}
    for k, fut in enumerate(as_completed(futures), start=1):
        f = index[fut.key]
        res = fut.result()
        res["attempts"] = attempts(out, f.resolve())
        results[str(f.relative_to(root))] = res
        frames += res.get("frames", 0) if not res.get("reused") else 0
        rate = frames / max(time.perf_counter() - t_map, 1e-9)
        progress(f"fleet: files {k}/{len(todo)}  {rate:,.0f} frames/s  {f.name}: "
                 f"{res['status']}" + (f" ({res.get('reason')})" if res.get("reason") else ""))
    map_s = time.perf_counter() - t_map
    manifest = {"version": VERSION, "root": str(root), "file_settings": file_settings, "files": {
        rel: {k: r.get(k) for k in ("path", "size", "mtime_ns", "sha256", "id", "vehicle", "date",
                                    "status", "reason", "part", "frames", "rows", "start_ns",
                                    "stages", "notes")}
        for rel, r in results.items()}}
    for rel, r in manifest["files"].items():
        r["path"] = rel
    removed = _drop_removed(out, load_manifest(out), manifest)
    tmp = out / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    os.replace(tmp, out / MANIFEST)

    good = {rel: r for rel, r in manifest["files"].items() if r["status"] != "failed"}
    by_id, duplicates = {}, []
    for rel, r in good.items():
        if r["id"] in by_id:
            duplicates.append({"file": rel, "same_as": by_id[r["id"]]["path"]})
        else:
            by_id[r["id"]] = r
    mapping, series_file = read_series(root, out, cfg["series_file"])
    vehicles: dict[str, list] = {}
    for r in by_id.values():
        vehicles.setdefault(r["vehicle"], []).append(r)
    series: dict[str, list] = {}
    for v, members in vehicles.items():
        if v in mapping:
            series.setdefault(mapping[v], []).extend(members)
    group_results = []
    t_reduce = time.perf_counter()
    if groups:
        jobs = [("vehicle", v, m) for v, m in sorted(vehicles.items())]
        jobs += [("series", s, m) for s, m in sorted(series.items())]
        gfut = [client.submit(process_group, kind, name, members, str(out.resolve()), config,
                              retries=int(cfg["retries"]), pure=False)
                for kind, name, members in jobs]
        for k, fut in enumerate(as_completed(gfut), start=1):
            g = fut.result()
            group_results.append(g)
            bad = {s: st for s, st in g["stages"].items() if st not in ("ok", "partial")}
            progress(f"fleet: groups {k}/{len(jobs)}  {g['kind']} {g['name']}: "
                     + ("unchanged" if g.get("reused") else
                        f"{g['files']} files, {g['elapsed_s']:.1f} s")
                     + (f"  not ok: {bad}" if bad else ""))
    processed = [results[str(f.relative_to(root))] for f in todo]
    report = {
        "version": VERSION, "root": str(root), "dashboard": dashboard, "workers": workers,
        "files": {"total": len(files), "processed": len(todo), "unchanged": len(reused),
                  "ok": sum(r["status"] == "ok" for r in results.values()),
                  "partial": sum(r["status"] == "partial" for r in results.values()),
                  "failed": sum(r["status"] == "failed" for r in results.values())},
        "failed": [{"file": rel, "reason": r.get("reason")} for rel, r in results.items()
                   if r["status"] == "failed"],
        "partial": [{"file": rel, "reason": r.get("reason")} for rel, r in results.items()
                    if r["status"] == "partial"],
        "notes": [{"file": rel, "note": n} for rel, r in results.items()
                  for n in r.get("notes") or []],
        "retried": [{"file": str(Path(r["path"]).relative_to(root.resolve()))
                     if Path(r["path"]).is_absolute() else r["path"],
                     "attempts": r["attempts"], "worker": r.get("worker")}
                    for r in processed if r.get("attempts", 1) > 1],
        "duplicates": duplicates, "removed": removed,
        "vehicles": {v: len(m) for v, m in sorted(vehicles.items())},
        "series": {s: sorted({m["vehicle"] for m in ms}) for s, ms in sorted(series.items())},
        "series_file": series_file,
        "vehicles_without_series": sorted(set(vehicles) - set(mapping)),
        "groups": sorted(group_results, key=lambda g: (g["kind"], g["name"])),
        "throughput": {"frames": frames, "map_s": round(map_s, 3),
                       "frames_per_s": round(frames / map_s, 1) if todo and map_s > 0 else None,
                       "reduce_s": round(time.perf_counter() - t_reduce, 3)},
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
