"""``OUT/gap_report.html``: residual over time before and after, cumulative fuel measured vs
simulated before and after, the regime table and the candidate ranking of every step
(matplotlib PNGs, Agg backend, in ``OUT/gap/`` and embedded in the page)."""
from __future__ import annotations

import html
from pathlib import Path

import numpy as np


def _plots(out: Path, drive, windows, measured_w, baseline, final) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gap_dir = out / "gap"
    t_min = windows.mean(drive.time_s) / 60.0
    dt = float(np.median(np.diff(t_min))) * 60.0
    files = []
    fig, ax = plt.subplots(figsize=(10, 3.6))
    ax.plot(t_min, baseline.residual / 1000, lw=0.6, color="tab:red", label="before")
    ax.plot(t_min, final.residual / 1000, lw=0.6, color="tab:blue", label="after")
    ax.axhline(0, color="k", lw=0.5)
    ax.set(xlabel="time (min)", ylabel="measured − simulated (kg/h)",
           title="Fuel-rate residual")
    ax.legend()
    fig.tight_layout()
    fig.savefig(gap_dir / "residual.png", dpi=110)
    plt.close(fig)
    files.append(("gap/residual.png", "Fuel-rate residual over time, before and after"))
    fig, ax = plt.subplots(figsize=(10, 3.6))
    ax.plot(t_min, np.cumsum(measured_w) * dt / 3600 / 1000, color="k", label="measured")
    ax.plot(t_min, np.cumsum(baseline.simulated) * dt / 3600 / 1000, color="tab:red",
            label="simulated before")
    ax.plot(t_min, np.cumsum(final.simulated) * dt / 3600 / 1000, color="tab:blue", ls="--",
            label="simulated after")
    ax.set(xlabel="time (min)", ylabel="cumulative fuel (kg)", title="Cumulative fuel")
    ax.legend()
    fig.tight_layout()
    fig.savefig(gap_dir / "cumulative.png", dpi=110)
    plt.close(fig)
    files.append(("gap/cumulative.png", "Cumulative fuel, measured vs simulated"))
    return files


def _ranking_plot(out: Path, rankings: list) -> list[tuple[str, str]]:
    """Held-out improvement of every candidate fitted, per step (accepted in green)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for k, ranking in enumerate(rankings, start=1):
        rows = [c for c in ranking if c["cv_improvement_pct"] is not None][::-1]
        if not rows:
            continue
        fig, ax = plt.subplots(figsize=(8, 0.3 * len(rows) + 1.2))
        ax.barh([c["effect"] for c in rows], [max(c["cv_improvement_pct"], -20) for c in rows],
                color=["tab:green" if c["accepted"] else "tab:gray" for c in rows])
        ax.set(xlabel="held-out SSE improvement (%)", title=f"Candidates, step {k}")
        fig.tight_layout()
        fig.savefig(out / "gap" / f"ranking_{k}.png", dpi=100)
        plt.close(fig)
        files.append((f"gap/ranking_{k}.png", f"Candidate ranking, step {k}"))
    return files


def _table(rows: list[dict], keys: list[str]) -> str:
    head = "".join(f"<th>{html.escape(k)}</th>" for k in keys)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(r.get(k)))}</td>" for k in keys)
                   + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}={_fmt(x)}" for k, x in v.items()
                         if not (isinstance(x, list) and len(x) > 6))
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v[:6]) + (", …" if len(v) > 6 else "") + "]"
    return "" if v is None else str(v)


def _standstill(still: dict | None) -> str:
    """A ranking row's standstill evidence in a cell: held-out %, t, supported or why not."""
    if not still:
        return ""
    if "cv_improvement_pct" not in still:
        return still.get("why", "")
    return (f"{still['cv_improvement_pct']:.1f} % (t {still['cv_t']:.1f}, {still['windows']} "
            f"windows){' supported' if still['supported'] else ''}")


def write_html(out: Path, report: dict, drive, windows, measured_w, baseline, final) -> Path:
    """gap_report.html, its plots embedded (it holds no external reference; the PNGs stay
    in ``OUT/gap/`` too)."""
    from identification.report import embedded_png

    plots = _plots(out, drive, windows, measured_w, baseline, final)
    m = lambda d: (f"RMSE {d['fuel_rate_rmse_g_per_h']:.0f} g/h, cumulative "  # noqa: E731
                   f"{d['cumulative_fuel_error_pct']:+.2f} %, R² {d['r2']:.4f}")
    parts = ["<!doctype html><meta charset='utf-8'><title>busmap gap</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}"
             "table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #ccc;"
             "padding:2px 5px}</style>",
             "<h1>Gap: simulation vs measurement</h1>",
             f"<p><b>{html.escape(report['verdict']['text'])}</b></p>",
             f"<p>Baseline: {m(report['baseline'])}<br>Final: {m(report['final'])}<br>"
             f"Grade: {html.escape(report['grade_source'])}</p>", "<h2>Steps</h2>"]
    rows = [{"step": s["step"], "effect": s["effect"], "parameters": s["parameters"],
             "held-out improvement %": s["evidence"]["cv_improvement_pct"],
             "t": s["evidence"]["cv_t"], "ΔBIC": s["evidence"]["delta_bic"],
             "RMSE after g/h": s["after"]["fuel_rate_rmse_g_per_h"],
             "cumulative after %": s["after"]["cumulative_fuel_error_pct"],
             "fits s": s["timings_s"]["candidate_fits"],
             "evidence used": s["evidence"].get("uses", "")} for s in report["steps"]]
    parts.append(_table(rows, list(rows[0]) if rows else ["step"]))
    for st in report["steps"]:
        if "refit" in st:
            r = st["refit"]
            parts.append(f"<p>After step {st['step']} the amplitudes of the effects added so far "
                         f"were re-fitted together ({'kept' if r['kept'] else 'not kept'}): "
                         f"{html.escape(_fmt(r['amplitudes']))}; RMSE "
                         f"{r['after']['fuel_rate_rmse_g_per_h']:.0f} g/h, cumulative "
                         f"{r['after']['cumulative_fuel_error_pct']:+.2f} %</p>")
    for file, title in plots:
        parts.append(f"<h3>{html.escape(title)}</h3>" + embedded_png(out, file, title))
    ranking_plots = dict(_ranking_plot(out, report["rankings"]))
    for k, ranking in enumerate(report["rankings"], start=1):
        parts.append(f"<h2>Candidate ranking, step {k}</h2>")
        rel = f"gap/ranking_{k}.png"
        if rel in ranking_plots:
            parts.append(embedded_png(out, rel, ranking_plots[rel]))
        rows = [{**c, "standstill": _standstill(c.get("standstill"))} for c in ranking]
        parts.append(_table(rows, ["effect", "accepted", "cv_improvement_pct", "cv_t",
                                   "delta_bic", "standstill", "why", "uses", "parameters"]))
    for key, title in (("regimes_before", "Residual by regime and band, before"),
                       ("regimes_after", "Residual by regime and band, after")):
        parts.append(f"<h2>{title}</h2>")
        parts.append(_table(report[key][:30], ["grouping", "group", "windows", "time_share_pct",
                                               "mean_residual_kg_per_h", "t",
                                               "share_of_error_pct", "significant"]))
    parts.append(f"<h2>Timings</h2><pre>{html.escape(str(report['timings_s']))}</pre>")
    path = out / "gap_report.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
