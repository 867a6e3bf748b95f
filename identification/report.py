"""``busmap report OUT``: every stage's result in one self-contained HTML page and one JSON.

Reads the JSON each stage wrote (docs/identification.md, "Every stage's JSON": ``status``,
``identified``, ``not_identified``, ``counts``, ``plots``, ``elapsed_s``), the run log of
``busmap run`` (``OUT/run_log.json``, when there is one) and the maps, and writes

* ``OUT/run.json`` — every figure of the report: per stage its status, results, counts and
  time; everything that could not be identified, and why; the report's own plots;
* ``OUT/report.html`` — one file with no external reference (PNGs embedded as base64):
  first what could not be identified and why, then the time per stage, the key figures,
  the plots (BSFC contour with the measured points and hull, full-load and motoring
  curves, converter curves, outliers, cross-validation residuals, gear-ratio clusters) and
  a section per stage with its figures and counts.
"""
from __future__ import annotations

import base64
import html
import json
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from acquisition.errors import BusmapError, InputError

STAGE = "report"
VERSION = 1

#: Where each stage's JSON lives in the run folder (docs/identification.md).
STAGE_FILES = {
    "decode": "decoded/summary.json", "align": "aligned.json", "points": "points/points.json",
    "outliers": "outliers/outliers.json", "torque": "torque/torque.json",
    "fuelmap": "fuelmap/fuelmap.json", "driveline": "driveline/driveline.json",
    "converter": "converter/converter.json", "maps": "maps/maps.json",
    "road": "road/road.json", "roadload": "roadload/roadload.json",
    "fuelmodel": "fuelmodel/fuelmodel.json",
}
RUN_LOG = "run_log.json"
PLOT_DIR = "report"


# ---- the stage JSON contract --------------------------------------------------------------------
def read_stage_json(path: str | Path) -> dict | None:
    """A stage's JSON, or None when the file does not exist; unreadable JSON is an
    :class:`InputError` naming the file."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read: {exc}", path=path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON: {exc.msg}", path=path, line=exc.lineno) from None
    if not isinstance(data, dict):
        raise InputError("a stage's JSON must be an object", path=path)
    return data


def stage_document(stage: str, inputs: list[str], settings: dict, status: str,
                   identified: dict, not_identified: list[dict], counts: dict,
                   plots: list[dict], elapsed_s: float) -> dict:
    """A stage's JSON in the common form of docs/identification.md."""
    if status not in ("ok", "partial", "not_identified"):
        raise ValueError(f"status {status!r}")
    return {"stage": stage, "version": VERSION, "inputs": list(inputs),
            "settings": settings, "status": status, "identified": identified,
            "not_identified": not_identified, "counts": counts, "plots": plots,
            "elapsed_s": round(float(elapsed_s), 3)}


def _decode_document(summary: dict) -> dict:
    """decoded/summary.json in the common form (decode predates the contract); a recording
    cut off says what of its cut part was saved and what was lost."""
    messages = summary.get("messages") or {}
    cut_off = (summary.get("input") or {}).get("cut_off") or {}
    counts = {"messages": len(messages), **(summary.get("counts") or {}),
              **{f"anomalies.{cls}": entry["events"] for cls, entry in
                 ((summary.get("anomalies") or {}).get("classes") or {}).items()}}
    if cut_off:
        counts.update(cut_off_files=len(cut_off),
                      frames_salvaged=sum(c.get("frames_salvaged") or 0 for c in cut_off.values()),
                      frames_known_lost=sum(c.get("frames_lost") or 0 for c in cut_off.values()))
    return {"stage": "decode", "status": "ok", "inputs": [summary.get("input", {}).get("path")],
            "identified": {k: v for k, v in summary.items()
                           if isinstance(v, (int, float, str)) and not isinstance(v, bool)},
            "not_identified": [{"what": f"the frames after the cut of {name}", "why": c.get("lost")}
                               for name, c in cut_off.items()],
            "plots": [], "counts": counts,
            "anomalies": anomaly_rows(summary.get("anomalies")),
            "elapsed_s": summary.get("seconds")}


def anomaly_rows(anomalies: dict | None) -> list[tuple]:
    """decode's attack and anomaly intervals as report rows: class, from, to (s from the
    first frame), source address(es), events, what (identification/anomalies.py)."""
    if not anomalies:
        return []
    t0 = anomalies.get("first_frame_s", 0.0)
    rows = []
    for cls, entry in anomalies["classes"].items():
        for item in entry["intervals"]:
            sources = item.get("source_address") or ", ".join(item.get("source_addresses", {}))
            if item.get("distinct_source_addresses", 0) > len(item.get("source_addresses", {})):
                sources += f" ... ({item['distinct_source_addresses']} addresses)"
            rows.append((cls, round(item["start_s"] - t0, 1), round(item["end_s"] - t0, 1),
                         sources, item["events"], entry["what"]))
        if entry.get("intervals_not_listed"):
            rows.append((cls, None, None, "", None,
                         f"{entry['intervals_not_listed']} more intervals (counted in events)"))
    return rows


def _decoded_input(out: Path) -> str | None:
    """The recording decode read (decoded/summary.json), for a run folder made stage by
    stage (``make maps``), which has no run log."""
    summary = read_stage_json(out / "decoded" / "summary.json") or {}
    path = (summary.get("input") or {}).get("path")
    return str(path) if path else None


def collect(out: str | Path, stages: list[str]) -> dict:
    """run.json's content: every stage's document (or why there is none), the run log."""
    out = Path(out)
    log = read_stage_json(out / RUN_LOG) or {}
    logged = {s["stage"]: s for s in log.get("stages", []) if isinstance(s, dict)}
    result: dict[str, Any] = {"version": VERSION, "run_folder": out.resolve().name,
                              "recording": log.get("recording") or _decoded_input(out),
                              "dem": log.get("dem"),
                              "config": log.get("config"), "stages": {},
                              "not_identified": []}
    for stage in stages:
        if stage == STAGE:
            continue
        rel = STAGE_FILES.get(stage)
        doc = read_stage_json(out / rel) if rel else None
        entry = logged.get(stage, {})
        if doc is not None and stage == "decode":
            doc = _decode_document(doc)
        if doc is None:
            why = entry.get("error") or (f"{rel} was not written" if rel else "unknown stage")
            doc = {"stage": stage, "status": "not_run" if not entry.get("error") else "error",
                   "identified": {}, "not_identified": [{"what": f"everything of {stage}",
                                                         "why": why}],
                   "counts": {}, "plots": [], "elapsed_s": entry.get("elapsed_s")}
        elif entry.get("elapsed_s") is not None:
            doc = dict(doc, wall_s=entry["elapsed_s"])
        result["stages"][stage] = doc
        for item in doc.get("not_identified") or []:
            if isinstance(item, dict):
                result["not_identified"].append({"stage": stage, "what": item.get("what"),
                                                 "why": item.get("why")})
    return result


# ---- plots the report draws itself ------------------------------------------------------------
def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_bsfc(out: Path, path: Path, dpi: int) -> str | None:
    """BSFC contour of the fuel map (maps/lookup.mat) with the full-load curve, the steady
    bins (outliers/clean.parquet, rejected ones crossed) and the measured hull."""
    from scipy.io import loadmat

    mat_file = out / "maps" / "lookup.mat"
    if not mat_file.is_file():
        return None
    mat = loadmat(mat_file)
    speed, torque = mat["fuel_speed_rpm"].ravel(), mat["fuel_torque_nm"].ravel()
    fuel = mat["fuel_g_per_h"]
    power_kw = speed[:, None] * torque[None, :] * 2 * math.pi / 60 / 1e3
    top = np.interp(speed, mat["full_load_speed_rpm"].ravel(), mat["full_load_torque_nm"].ravel())
    ok = (power_kw > 5.0) & (torque[None, :] <= top[:, None])
    bsfc = np.where(ok, fuel / np.where(ok, power_kw, 1.0), np.nan)
    plt = _figure()
    fig, ax = plt.subplots(figsize=(8, 5.5))
    finite = bsfc[np.isfinite(bsfc)]
    if finite.size:
        levels = np.unique(np.percentile(finite, np.linspace(0, 90, 12)).round())
        cs = ax.contour(speed, torque, bsfc.T, levels=levels, cmap="viridis")
        ax.clabel(cs, fmt="%.0f", fontsize=7)
    ax.plot(mat["full_load_speed_rpm"].ravel(), mat["full_load_torque_nm"].ravel(), "k-",
            label="full load")
    ax.plot(mat["full_load_speed_rpm"].ravel(), mat["motoring_torque_nm"].ravel(), "k--",
            label="motoring")
    clean = out / "outliers" / "clean.parquet"
    if clean.is_file():
        import polars as pl

        bins = pl.read_parquet(clean)
        if {"engine_speed_rpm", "torque_nm"} <= set(bins.columns):
            rejected = (bins["rejected"].fill_null(False).to_numpy().astype(bool)
                        if "rejected" in bins.columns else np.zeros(bins.height, bool))
            s, t = bins["engine_speed_rpm"].to_numpy(), bins["torque_nm"].to_numpy()
            ax.plot(s[~rejected], t[~rejected], ".", color="tab:blue", ms=3,
                    label="steady bins used")
            if rejected.any():
                ax.plot(s[rejected], t[rejected], "x", color="tab:red", ms=4, label="rejected")
    fm = read_stage_json(out / "fuelmap" / "fuelmap.json") or {}
    hull = (fm.get("identified") or {}).get("hull")
    if _is_polygon(hull):
        h = np.asarray(hull, float)
        h = np.vstack([h, h[:1]])
        ax.plot(h[:, 0], h[:, 1], "-", color="tab:orange", lw=1.5, label="measured hull")
    ax.set(xlabel="engine speed [rpm]", ylabel="torque [N m] (bare engine)",
           title="BSFC [g/kWh] of the identified fuel map")
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path, dpi)


def _is_polygon(hull) -> bool:
    try:
        h = np.asarray(hull, float)
    except (TypeError, ValueError):
        return False
    return h.ndim == 2 and h.shape[1] == 2 and h.shape[0] >= 3


def plot_full_load(out: Path, path: Path, dpi: int) -> str | None:
    """Full-load and motoring curves of maps/engine.vfld, with the EC1 check points."""
    from simulation.maps import read_vfld

    file = out / "maps" / "engine.vfld"
    if not file.is_file():
        return None
    curve = read_vfld(file)
    plt = _figure()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(curve.speed_rpm, curve.full_load_torque_nm, "-o", ms=3, label="full load")
    ax.plot(curve.speed_rpm, curve.motoring_torque_nm, "-o", ms=3, label="motoring")
    torque = read_stage_json(out / "torque" / "torque.json") or {}
    checks = ((torque.get("identified") or {}).get("full_load") or {}).get("ec1_check") or []
    pts = [(c.get("speed_rpm"), c.get("ec1_nm")) for c in checks if isinstance(c, dict)]
    pts = [p for p in pts if all(isinstance(v, (int, float)) for v in p)]
    if pts:
        ax.plot(*zip(*pts), "k^", label="EC1 torque-curve points")
    ax.axhline(0, color="grey", lw=0.5)
    ax.set(xlabel="engine speed [rpm]", ylabel="torque [N m]",
           title="Full-load and motoring curves (engine.vfld)")
    ax.legend(fontsize=8)
    return _save(fig, path, dpi)


def plot_converter(out: Path, path: Path, dpi: int) -> str | None:
    """μ(ν), MP1000(ν) and η = μν of maps/converter.vtcc, with the measured points."""
    from simulation.maps import read_vtcc

    file = out / "maps" / "converter.vtcc"
    if not file.is_file():
        return None
    curve = read_vtcc(file)
    plt = _figure()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    a1.plot(curve.speed_ratio, curve.torque_ratio, "-o", ms=3, label="μ torque ratio")
    a1.plot(curve.speed_ratio, curve.torque_ratio * curve.speed_ratio, "--", label="η = μν")
    a2.plot(curve.speed_ratio, curve.mp1000_nm, "-o", ms=3, color="tab:green")
    points = out / "converter" / "points.parquet"
    if points.is_file():
        import polars as pl

        p = pl.read_parquet(points)
        cols = set(p.columns)
        if {"speed_ratio", "mp1000_nm"} <= cols:
            sample = p.sample(min(p.height, 3000), seed=0) if p.height else p
            a2.plot(sample["speed_ratio"], sample["mp1000_nm"], ",", color="grey", alpha=0.5)
        if {"speed_ratio", "torque_ratio"} <= cols:
            sample = p.sample(min(p.height, 3000), seed=0) if p.height else p
            a1.plot(sample["speed_ratio"], sample["torque_ratio"], ",", color="grey", alpha=0.5)
    a1.set(xlabel="speed ratio ν", ylabel="-", title="Torque ratio and efficiency")
    a1.legend(fontsize=8)
    a2.set(xlabel="speed ratio ν", ylabel="MP1000 [N m]", title="Capacity (pump torque at 1000 rpm)")
    return _save(fig, path, dpi)


def plot_outliers(out: Path, path: Path, dpi: int) -> str | None:
    """Fuel rate of the steady bins over torque, accepted vs rejected (by reason)."""
    import polars as pl

    file = out / "outliers" / "clean.parquet"
    if not file.is_file():
        return None
    bins = pl.read_parquet(file)
    if not {"torque_nm", "fuel_rate_g_per_h"} <= set(bins.columns):
        return None
    plt = _figure()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    reason = (bins["reason"].cast(pl.Utf8).fill_null("used") if "reason" in bins.columns
              else pl.Series(["used"] * bins.height))
    for name in sorted(set(reason.to_list())):
        sel = (reason == name).to_numpy()
        ax.plot(bins["torque_nm"].to_numpy()[sel], bins["fuel_rate_g_per_h"].to_numpy()[sel],
                "." if name == "used" else "x", ms=3, label=f"{name} ({int(sel.sum())})")
    ax.set(xlabel="torque [N m]", ylabel="median fuel rate [g/h]",
           title="Steady bins: used and rejected")
    ax.legend(fontsize=8)
    return _save(fig, path, dpi)


def plot_cv(out: Path, path: Path, dpi: int) -> str | None:
    """Histogram of the cross-validation residuals of the fuel map (fuelmap/cv.parquet)."""
    import polars as pl

    file = out / "fuelmap" / "cv.parquet"
    if not file.is_file():
        return None
    cv = pl.read_parquet(file)
    column = next((c for c in cv.columns if "pct" in c and ("resid" in c or "err" in c)),
                  next((c for c in cv.columns if "resid" in c or "err" in c), None))
    if column is None:
        return None
    values = cv[column].cast(pl.Float64).drop_nulls().drop_nans().to_numpy()
    if values.size == 0:
        return None
    plt = _figure()
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(values, bins=40, color="tab:purple", histtype="stepfilled")
    ax.axvline(0, color="k", lw=0.5)
    ax.set(xlabel=column, ylabel="bins", title=f"Fuel map cross-validation: {column} "
           f"(median |x| {np.median(np.abs(values)):.3g})")
    return _save(fig, path, dpi)


def plot_gears(out: Path, path: Path, dpi: int) -> str | None:
    """Histogram of ETC1 input/output shaft speed ratio with the identified gear ratios."""
    import polars as pl

    file = out / "aligned.parquet"
    if not file.is_file():
        return None
    if "gearbox_ratio" not in pl.read_parquet_schema(file):
        return None
    ratio = pl.read_parquet(file, columns=["gearbox_ratio"])
    values = ratio["gearbox_ratio"].cast(pl.Float64).drop_nulls().drop_nans().to_numpy()
    values = values[(values > 0.2) & (values < 10)]
    if values.size == 0:
        return None
    plt = _figure()
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(values, bins=400, color="tab:grey", histtype="stepfilled")  # one polygon, not 400 bars
    drive = read_stage_json(out / "driveline" / "driveline.json") or {}
    for row in (drive.get("identified") or {}).get("gear_ratios") or []:
        if isinstance(row, dict) and isinstance(row.get("ratio"), (int, float)):
            ax.axvline(row["ratio"], color="tab:red", lw=1)
            ax.text(row["ratio"], ax.get_ylim()[1] * 0.9, f" {row.get('gear')}", color="tab:red")
    ax.set(xlabel="input / output shaft speed (ETC1 SPN 161 / 191)", ylabel="samples",
           title="Gear-ratio clusters (red: identified gears)")
    return _save(fig, path, dpi)


def _save(fig, path: Path, dpi: int) -> str:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return str(path)


REPORT_PLOTS: list[tuple[str, str, Callable]] = [
    ("bsfc.png", "BSFC contour with measured points and hull", plot_bsfc),
    ("full_load.png", "Full-load and motoring curves", plot_full_load),
    ("converter.png", "Torque-converter curves", plot_converter),
    ("outliers.png", "Outliers", plot_outliers),
    ("cv.png", "Cross-validation residuals", plot_cv),
    ("gears.png", "Gear-ratio clusters", plot_gears),
]


def draw_plots(out: Path, dpi: int) -> tuple[list[dict], list[dict]]:
    """The report's own plots; a plot whose inputs are missing or unreadable is skipped and
    said so (never a traceback)."""
    drawn, skipped = [], []
    for name, title, fn in REPORT_PLOTS:
        rel = f"{PLOT_DIR}/{name}"
        try:
            file = fn(out, out / rel, dpi)
        except (BusmapError, OSError, ValueError, KeyError, TypeError) as exc:
            skipped.append({"plot": title, "why": f"{type(exc).__name__}: {exc}"})
            continue
        if file is None:
            skipped.append({"plot": title, "why": "its inputs are not in the run folder"})
        else:
            drawn.append({"file": rel, "title": title})
    return drawn, skipped


# ---- HTML ---------------------------------------------------------------------------------------
def _esc(value: Any) -> str:
    return html.escape(str(value))


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        if len(value) > 12:
            return _esc(f"[{len(value)} values: {', '.join(_fmt(v) for v in value[:4])}, …]")
        return _esc("[" + ", ".join(_fmt(v) for v in value) + "]")
    if isinstance(value, dict):
        return _esc(json.dumps(value, default=str)[:300])
    return _esc(value)


def flatten(data: Any, prefix: str = "", depth: int = 3) -> list[tuple[str, Any]]:
    """(dotted key, value) rows of a nested result, lists of dicts shortened."""
    rows: list[tuple[str, Any]] = []
    if isinstance(data, dict) and depth > 0:
        for key, value in data.items():
            rows += flatten(value, f"{prefix}.{key}" if prefix else str(key), depth - 1)
    else:
        rows.append((prefix, data))
    return rows


def _table(rows: list[tuple], header: tuple[str, ...]) -> str:
    head = "".join(f"<th>{_esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def embedded_png(out: Path, rel: str, title: str) -> str:
    """A figure whose PNG ``out/rel`` is in the page itself (base64), so the page holds no
    external reference and can be mailed on its own."""
    file = out / rel
    if not file.is_file() or file.suffix.lower() != ".png":
        return f"<p class='miss'>plot {_esc(rel)} listed but not found</p>"
    data = base64.b64encode(file.read_bytes()).decode("ascii")
    return (f"<figure><img alt='{_esc(title)}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{_esc(title)}</figcaption></figure>")


CSS = """body{font-family:sans-serif;margin:2em;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:.5em 0 1em;font-size:90%}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#f0f0f0}.ok{color:#070}.partial{color:#a60}.not_identified,.error,.not_run{color:#b00}
.missing{background:#fff3f3;border:1px solid #e99;padding:.5em 1em}
figure{display:inline-block;margin:.5em}img{max-width:100%}figcaption{font-size:85%;color:#555}
.miss{color:#b00}"""


def render_html(out: Path, run: dict, title: str) -> str:
    """The report page (self-contained)."""
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{_esc(title)}</title>"
             f"<style>{CSS}</style></head><body><h1>{_esc(title)}</h1>",
             f"<p>run folder <b>{_esc(run['run_folder'])}</b>, recording "
             f"<b>{_esc(run.get('recording') or '?')}</b></p>"]
    missing = run["not_identified"]
    parts.append("<div class='missing'><h2>What could not be identified, and why</h2>")
    parts.append(_table([(m["stage"], m["what"], m["why"]) for m in missing],
                        ("stage", "what", "why")) if missing else
                 "<p>Everything the pipeline identifies was identified.</p>")
    parts.append("</div><h2>Stages</h2>")
    # The wall time (the stage's command, imports included) is known only to busmap run's
    # log; a folder made stage by stage has the stages' own times alone.
    walls = any(d.get("wall_s") is not None for d in run["stages"].values())
    heads = ("stage", "status", "stage time s") + (("wall time s",) if walls else ())
    rows = [(name, f"<span class='{_esc(d.get('status'))}'>{_esc(d.get('status'))}</span>",
             d.get("elapsed_s"), d.get("wall_s")) for name, d in run["stages"].items()]
    head = "".join(f"<th>{h}</th>" for h in heads)
    body = "".join(f"<tr><td>{_esc(r[0])}</td><td>{r[1]}</td><td>{_fmt(r[2])}</td>"
                   + (f"<td>{_fmt(r[3])}</td>" if walls else "") + "</tr>" for r in rows)
    parts.append(f"<table><tr>{head}</tr>{body}</table>")
    total = sum(float(d.get("wall_s") or d.get("elapsed_s") or 0) for d in run["stages"].values())
    parts.append(f"<p>total {total:.1f} s</p><h2>Plots</h2>")
    parts += [embedded_png(out, p["file"], p["title"]) for p in run["report"]["plots"]]
    if run["report"]["skipped_plots"]:
        parts.append(_table([(s["plot"], s["why"]) for s in run["report"]["skipped_plots"]],
                            ("plot not drawn", "why")))
    for name, doc in run["stages"].items():
        parts.append(f"<h2>{_esc(name)} <span class='{_esc(doc.get('status'))}'>"
                     f"({_esc(doc.get('status'))})</span></h2>")
        ident = flatten(doc.get("identified") or {})
        if ident:
            parts.append(_table(ident, ("identified", "value")))
        counts = flatten(doc.get("counts") or {})
        if counts:
            parts.append(_table(counts, ("count", "value")))
        if doc.get("anomalies"):
            parts.append(_table(doc["anomalies"], ("attack or anomaly", "from s", "to s",
                                                   "source address", "events", "what")))
        for plot in doc.get("plots") or []:
            if isinstance(plot, dict) and plot.get("file"):
                parts.append(embedded_png(out, plot["file"], plot.get("title", plot["file"])))
    parts.append("</body></html>")
    return "\n".join(parts)


def build_report(out: str | Path, settings) -> dict:
    """Write OUT/run.json and OUT/report.html; return run.json's content."""
    start = time.perf_counter()
    out = Path(out)
    if not out.is_dir():
        raise InputError("not a run folder", path=out)
    cfg = settings.section("identification.report")
    stages = list(settings.get("identification.stages"))
    run = collect(out, stages)
    plots, skipped = draw_plots(out, int(cfg["dpi"]))
    run["report"] = {"plots": plots, "skipped_plots": skipped, "settings": cfg}
    page = render_html(out, run, str(cfg["title"]))
    (out / "report.html").write_text(page, encoding="utf-8")
    run["report"]["elapsed_s"] = round(time.perf_counter() - start, 3)
    (out / "run.json").write_text(json.dumps(run, indent=1, default=str) + "\n",
                                  encoding="utf-8")
    return run
