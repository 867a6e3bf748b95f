"""The hybrid study: the best possible fuel of an ultracapacitor parallel hybrid built on an
identified bus, by dynamic programming, over the seed paper's design sweep; and an
implementable controller (ECMS) against that bound.

Kitanović et al., "Dynamic Programming Study of a Hybrid Electric Powertrain System for a
Transit Bus" (§2.4–3): a 175 kW motor/generator between converter and gearbox through a
reduction gear `reductor`, ultracapacitor modules in series (`accusize`, Table 2) with a
current limit `accucurrent`, the motor's torque scaled by `motsize`; DP over the bank's SOC
with the engine/motor torque split (traction) and generator/friction-brake split (braking)
as the control; Table 3's sweep 3 × 4 × 5 × 3 = 180 runs; savings of 24–37 % over the
recorded conventional bus (Figures 9–14).

Here the conventional bus is any bus busmap has identified (a bus TOML), driven backward on
the cycle (:func:`simulation.hybrid.conventional_drive`); the hybrid model is
:mod:`simulation.hybrid`, the DP :mod:`simulation.dp`:

* state: SOC on a uniform grid [soc_min, soc_max]; stage cost: engine fuel, g; infeasible
  (motor torque, bank current, SOC range, engine full load): +inf;
* final cost φ(x) = penalty · max(0, soc_initial − x): a charge-sustaining constraint made
  soft (a hard +inf would poison the interpolation next to it); the penalty is far above
  what a unit of SOC can save, so the optimum ends at the initial SOC within the grid's
  resolution (the run reports its final SOC);
* ECMS (Paganelli et al. 2002; Sciarretta & Guzzella, IEEE Control Systems 2007): at each
  step the control minimising fuel + s · (energy drawn from the store), with the
  equivalence factor s (g/J) tuned by bracketing so that the final SOC equals the initial.
  DP cannot give an implementable controller (the paper's §2.5); ECMS can, and its fuel
  against the DP bound says how much of the potential a causal controller reaches.
"""
from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import polars as pl

from acquisition.errors import BusmapError
from simulation import dp
from simulation.hybrid import (ControlTables, ConventionalDrive, MotorGenerator, UltracapBank,
                               control_tables, conventional_drive)

#: The paper's range of DP savings over its design sweep (§3.1), %.
PAPER_SAVING_RANGE_PCT = (24.0, 37.0)


@dataclass(frozen=True)
class StudySettings:
    """``[simulation.study.hybrid]`` of pipeline.toml (see the comments there)."""

    dt_s: float
    module_capacitance_f: float
    module_esr_ohm: float
    module_voltage_v: float
    soc_min: float
    soc_max: float
    soc_initial: float
    soc_points: int
    controls: int
    min_traction_share: float
    final_soc_penalty_g: float
    reductor: tuple[float, ...]
    motsize: tuple[float, ...]
    accusize: tuple[int, ...]
    accucurrent_a: tuple[float, ...]
    ecms_max_equivalence_g_per_j: float
    ecms_candidates: int
    ecms_rounds: int
    ecms_soc_tolerance: float
    ecms_soc_feedback: float
    workers: int
    figure_reductor: float
    figure_motsize: float

    @classmethod
    def from_section(cls, section: dict) -> "StudySettings":
        """From the settings section; an unlimited current is written 0 there (TOML has no
        inf)."""
        try:
            values = {k: section[k] for k in cls.__dataclass_fields__}
        except KeyError as exc:
            raise BusmapError(f"[simulation.study.hybrid] in pipeline.toml: missing {exc}") from None
        for key in ("reductor", "motsize", "accusize", "accucurrent_a"):
            values[key] = tuple(values[key])
        values["accucurrent_a"] = tuple(math.inf if a <= 0 else float(a)
                                        for a in values["accucurrent_a"])
        values["accusize"] = tuple(int(n) for n in values["accusize"])
        s = cls(**values)
        if not 0 < s.soc_min < s.soc_initial <= s.soc_max <= 1:
            raise BusmapError("[simulation.study.hybrid]: need 0 < soc_min < soc_initial "
                              "<= soc_max <= 1")
        if s.soc_points < 3 or s.controls < 3:
            raise BusmapError("[simulation.study.hybrid]: soc_points and controls must be >= 3")
        return s

    def bank(self, modules: int, current_limit_a: float) -> UltracapBank:
        return UltracapBank.series(modules, self.module_capacitance_f, self.module_esr_ohm,
                                   self.module_voltage_v, current_limit_a, self.soc_min,
                                   self.soc_max)

    @property
    def traction_controls(self) -> np.ndarray:
        return np.linspace(self.min_traction_share, 1.0, self.controls)

    @property
    def braking_controls(self) -> np.ndarray:
        return np.linspace(0.0, 1.0, self.controls)

    @property
    def soc_grid(self) -> np.ndarray:
        return np.linspace(self.soc_min, self.soc_max, self.soc_points)


# ---- one design -----------------------------------------------------------------------------
class HybridProblem:
    """One design's DP problem: the bank's SOC as state, the control tables' columns as
    controls (``model(k, soc)`` as :mod:`simulation.dp` wants it)."""

    def __init__(self, tables: ControlTables, bank: UltracapBank, dt_s: float) -> None:
        self.tables, self.bank, self.dt_s = tables, bank, dt_s
        # what the engine or motor cannot do is infeasible whatever the bank's state
        self._fuel = np.where(tables.feasible, tables.fuel_g, np.inf)

    @property
    def steps(self) -> int:
        return self.tables.fuel_g.shape[0]

    def model(self, k: int, soc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        soc_next, _, ok = self.bank.step(soc, self.tables.electrical_power_w[k][None, :],
                                         self.dt_s)
        return soc_next, np.where(ok, self._fuel[k][None, :], np.inf)

    def final_cost(self, soc_initial: float, penalty_g: float):
        return lambda x: penalty_g * np.maximum(0.0, soc_initial - np.asarray(x, float))


def solve_dp(tables: ControlTables, bank: UltracapBank, st: StudySettings,
             soc_points: int | None = None) -> dp.DPSolution:
    """The DP bound of one design (backward recursion then forward pass)."""
    prob = HybridProblem(tables, bank, st.dt_s)
    grid = np.linspace(st.soc_min, st.soc_max, soc_points or st.soc_points)
    return dp.solve(prob.model, grid, prob.steps,
                    prob.final_cost(st.soc_initial, st.final_soc_penalty_g), st.soc_initial)


def trace(tables: ControlTables, bank: UltracapBank, dt_s: float, controls: np.ndarray,
          time_s: np.ndarray, soc_initial: float) -> pl.DataFrame:
    """The hybrid's step-by-step run for the control indices ``controls`` (re-simulated from
    ``soc_initial``): motor, bank, engine fuel, brake shares."""
    rows = np.arange(len(controls))
    p = tables.electrical_power_w[rows, controls]
    soc = np.empty(len(controls) + 1)
    cur = np.empty(len(controls))
    ok = np.empty(len(controls), bool)
    soc[0] = soc_initial
    for k in range(len(controls)):
        s, i, f = bank.step(soc[k], p[k], dt_s)
        soc[k + 1], cur[k], ok[k] = float(s), float(i), bool(f)
    return pl.DataFrame({
        "time_s": time_s, "control": controls,
        "gearbox_torque_nm": tables.gearbox_torque_nm[rows, controls],
        "motor_speed_rpm": tables.motor_speed_rpm[rows, controls],
        "motor_torque_nm": tables.motor_torque_nm[rows, controls],
        "motor_limit_nm": tables.motor_limit_nm[rows, controls],
        "electrical_power_w": p, "bank_current_a": cur, "soc_start": soc[:-1],
        "soc_end": soc[1:], "feasible": ok & tables.feasible[rows, controls],
        "fuel_g": tables.fuel_g[rows, controls], "traction": tables.traction,
        "braking": tables.braking})


def energy_balance(tr: pl.DataFrame, bank: UltracapBank, dt_s: float) -> dict:
    """The bank's and motor's energies over a run, J: terminal energy (> 0 out of the
    bank), ESR loss, change of stored energy, motor+inverter losses; the residual
    terminal + ESR + ΔE_stored (0 when the books close) relative to the energy through
    the terminals."""
    p = tr["electrical_power_w"].to_numpy()
    i = tr["bank_current_a"].to_numpy()
    p_mech = (tr["motor_torque_nm"].to_numpy() * tr["motor_speed_rpm"].to_numpy()
              * 2 * math.pi / 60)
    terminal = float(np.sum(p) * dt_s)
    esr = float(np.sum(bank.esr_ohm * i * i) * dt_s)
    stored = float(bank.stored_energy_j(tr["soc_end"][-1]) - bank.stored_energy_j(tr["soc_start"][0]))
    through = float(np.sum(np.abs(p)) * dt_s)
    motor_loss = float(np.sum(np.abs(p - p_mech)) * dt_s)
    return {"terminal_j": terminal, "esr_loss_j": esr, "stored_change_j": stored,
            "motor_loss_j": motor_loss, "motor_mechanical_j": float(np.sum(p_mech) * dt_s),
            "through_terminals_j": through, "regenerated_j": float(-np.sum(p[p < 0]) * dt_s),
            "residual_j": terminal + esr + stored,
            "residual_relative": (terminal + esr + stored) / through if through else 0.0}


# ---- ECMS -----------------------------------------------------------------------------------
def ecms_run(tables: ControlTables, bank: UltracapBank, dt_s: float, s_g_per_j: np.ndarray,
             soc_initial: float, soc_feedback: float = 0.0
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECMS forward runs for several equivalence factors at once (one row each): at every
    step the feasible control minimising fuel + s(x) · (stored energy drawn), g, with
    s(x) = s · (1 + soc_feedback · (soc_initial − x) / (soc_max − soc_min)) (the SOC
    feedback of adaptive ECMS, Onori, Serrao & Rizzoni, "Hybrid Electric Vehicles: Energy
    Management Strategies", 2016, §5.4: energy is dearer the emptier the bank).  Returns
    (fuel g, final SOC, controls: runs × steps)."""
    s0 = np.asarray(s_g_per_j, float)[:, None]
    span = bank.soc_max - bank.soc_min
    soc = np.full((len(s0), 1), float(soc_initial))
    steps = tables.fuel_g.shape[0]
    chosen = np.empty((len(s0), steps), np.int64)
    fuel = np.zeros(len(s0))
    rows = np.arange(len(s0))
    e_now = bank.stored_energy_j
    for k in range(steps):
        soc_next, _, ok = bank.step(soc, tables.electrical_power_w[k][None, :], dt_s)
        ok &= tables.feasible[k][None, :]
        s = s0 * (1.0 + soc_feedback * (soc_initial - soc) / span)
        cost = tables.fuel_g[k][None, :] + s * (e_now(soc) - e_now(soc_next))
        best = np.argmin(np.where(ok, cost, np.inf), axis=1)
        chosen[:, k] = best
        fuel += tables.fuel_g[k][best]
        soc = soc_next[rows, best][:, None]
    return fuel, soc[:, 0], chosen


def tune_ecms(tables: ControlTables, bank: UltracapBank, st: StudySettings) -> dict:
    """The equivalence factor that sustains the charge: the smallest s (of ``ecms_rounds``
    rounds of ``ecms_candidates`` values, each round searching the bracket the previous
    found) whose final SOC is at least the initial less ``ecms_soc_tolerance``; its fuel."""
    lo, hi = 0.0, st.ecms_max_equivalence_g_per_j
    best = None
    for _ in range(st.ecms_rounds):
        cand = np.linspace(lo, hi, st.ecms_candidates)
        fuel, soc_end, controls = ecms_run(tables, bank, st.dt_s, cand, st.soc_initial,
                                           st.ecms_soc_feedback)
        good = np.flatnonzero(soc_end >= st.soc_initial - st.ecms_soc_tolerance)
        if not good.size:
            break
        j = int(good[0])
        # the charge left above the initial, valued at the factor (Sciarretta & Guzzella)
        surplus_j = float(bank.stored_energy_j(soc_end[j]) - bank.stored_energy_j(st.soc_initial))
        best = {"equivalence_g_per_j": float(cand[j]), "fuel_g": float(fuel[j]),
                "final_soc": float(soc_end[j]), "controls": controls[j],
                "soc_corrected_fuel_g": float(fuel[j]) - float(cand[j]) * surplus_j}
        if j == 0:
            break
        lo, hi = float(cand[j - 1]), float(cand[j])
    if best is None:
        raise BusmapError("ECMS: no equivalence factor up to ecms_max_equivalence_g_per_j "
                          "sustains the charge")
    return best


# ---- the sweep ------------------------------------------------------------------------------
def design_tables(drive: ConventionalDrive, bus, motor: MotorGenerator, st: StudySettings,
                  reductor: float, motsize: float) -> ControlTables:
    return control_tables(drive, bus, motor.scaled(motsize), reductor, st.traction_controls,
                          st.braking_controls)


def _run_group(args) -> list[dict]:
    """The runs of one (reductor, motsize): every accusize × accucurrent (a worker task)."""
    tables, st, conv_fuel, reductor, motsize, ecms = args
    rows = []
    for modules in st.accusize:
        for limit in st.accucurrent_a:
            t0 = time.perf_counter()
            bank = st.bank(modules, limit)
            sol = solve_dp(tables, bank, st)
            fuel = float(sol.stage_costs.sum())
            row = {"reductor": reductor, "motsize": motsize, "accusize": modules,
                   "accucurrent_a": limit,
                   "accucurrent": "unlimited" if math.isinf(limit) else f"{limit:g}",
                   "fuel_g": fuel, "saving_pct": 100.0 * (1.0 - fuel / conv_fuel),
                   "final_soc": float(sol.states[-1]),
                   "dp_time_s": time.perf_counter() - t0}
            if ecms:
                t1 = time.perf_counter()
                e = tune_ecms(tables, bank, st)
                row.update({"ecms_fuel_g": e["fuel_g"],
                            "ecms_saving_pct": 100.0 * (1.0 - e["fuel_g"] / conv_fuel),
                            "ecms_final_soc": e["final_soc"],
                            "ecms_soc_corrected_fuel_g": e["soc_corrected_fuel_g"],
                            "ecms_equivalence_g_per_j": e["equivalence_g_per_j"],
                            "ecms_time_s": time.perf_counter() - t1})
            row["time_s"] = time.perf_counter() - t0
            rows.append(row)
    return rows


def sweep(drive: ConventionalDrive, bus, motor: MotorGenerator, st: StudySettings, *,
          ecms: bool = True, progress=None) -> pl.DataFrame:
    """Table 3's sweep: one row per design (sweep.csv's columns), DP (and ECMS) in parallel
    over ``st.workers`` processes (0: every core), one task per (reductor, motsize)."""
    conv = drive.fuel_total_g
    tasks = [(design_tables(drive, bus, motor, st, r, m), st, conv, r, m, ecms)
             for r in st.reductor for m in st.motsize]
    workers = st.workers or os.cpu_count() or 1
    rows = []
    if workers == 1:
        for task in tasks:
            rows.extend(_run_group(task))
            if progress:
                progress(f"reductor {task[3]:g}, motsize {task[4]:g}")
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for task, result in zip(tasks, pool.map(_run_group, tasks)):
                rows.extend(result)
                if progress:
                    progress(f"reductor {task[3]:g}, motsize {task[4]:g}")
    return pl.DataFrame(rows).sort(["reductor", "motsize", "accusize", "accucurrent_a"])


def study(bus, cycle, motor: MotorGenerator, st: StudySettings, *, progress=None) -> dict:
    """The whole study: the conventional drive, the sweep, the best design's DP and ECMS
    traces, the grid-refinement check; a result dict (hybrid.json) with the tables and
    traces under ``_frames`` (written as CSV by :func:`write_study`)."""
    t0 = time.perf_counter()
    drive, summary = conventional_drive(bus, cycle, st.dt_s)
    if progress:
        progress(f"conventional: {drive.fuel_total_g:.0f} g on {cycle.name}")
    t_sweep = time.perf_counter()
    table = sweep(drive, bus, motor, st, progress=progress)
    sweep_s = time.perf_counter() - t_sweep
    best = table.sort("saving_pct", descending=True).row(0, named=True)
    tables = design_tables(drive, bus, motor, st, best["reductor"], best["motsize"])
    bank = st.bank(best["accusize"], best["accucurrent_a"])
    sol = solve_dp(tables, bank, st)
    dp_trace = trace(tables, bank, st.dt_s, sol.controls, drive.time_s, st.soc_initial)
    e = tune_ecms(tables, bank, st)
    ecms_trace = trace(tables, bank, st.dt_s, e["controls"], drive.time_s, st.soc_initial)
    refined = solve_dp(tables, bank, st, soc_points=2 * st.soc_points - 1)
    fuel_n = float(sol.stage_costs.sum())
    fuel_2n = float(refined.stage_costs.sum())
    conv = drive.fuel_total_g
    result = {
        "bus": bus.name, "motor": motor.name, "cycle": drive.cycle,
        "duration_s": float(drive.time_s[-1] - drive.time_s[0]),
        "distance_m": drive.distance_m, "dt_s": st.dt_s,
        "conventional": {"fuel_g": conv, "fuel_l_per_100km": summary["fuel_l_per_100km"],
                         "service_brake_work_j": summary["service_brake_work_j"],
                         "notes": summary["notes"]},
        "best_design": {k: best[k] for k in ("reductor", "motsize", "accusize", "accucurrent",
                                             "fuel_g", "saving_pct", "final_soc")},
        "dp_vs_ecms": {"dp_fuel_g": fuel_n, "dp_saving_pct": 100 * (1 - fuel_n / conv),
                       "dp_final_soc": float(sol.states[-1]),
                       "ecms_fuel_g": e["fuel_g"], "ecms_saving_pct": 100 * (1 - e["fuel_g"] / conv),
                       "ecms_final_soc": e["final_soc"],
                       "ecms_soc_corrected_fuel_g": e["soc_corrected_fuel_g"],
                       "ecms_equivalence_g_per_j": e["equivalence_g_per_j"],
                       "ecms_above_dp_pct": 100 * (e["fuel_g"] / fuel_n - 1),
                       "sweep_mean_ecms_above_dp_pct": float(
                           (100 * (table["ecms_fuel_g"] / table["fuel_g"] - 1)).mean())},
        "grid": {"soc_points": st.soc_points, "controls": st.controls, "steps": drive.steps,
                 "refined_soc_points": 2 * st.soc_points - 1, "fuel_g": fuel_n,
                 "refined_fuel_g": fuel_2n,
                 "refinement_change_pct": 100 * abs(fuel_2n / fuel_n - 1)},
        "energy_balance_best": energy_balance(dp_trace, bank, st.dt_s),
        "bank_best": asdict(bank) | {"usable_energy_j": bank.usable_energy_j},
        "timing": {"sweep_s": sweep_s, "runs": table.height, "workers": st.workers or os.cpu_count(),
                   "mean_run_s": float(table["time_s"].mean()),
                   "mean_dp_run_s": float(table["dp_time_s"].mean()),
                   "total_s": time.perf_counter() - t0},
        "saving_range_pct": {"ours": [float(table["saving_pct"].min()),
                                      float(table["saving_pct"].max())],
                             "paper": list(PAPER_SAVING_RANGE_PCT)},
        "settings": {k: (list(v) if isinstance(v, tuple) else v)
                     for k, v in asdict(st).items()},
    }
    result["settings"]["accucurrent_a"] = [None if math.isinf(a) else a for a in st.accucurrent_a]
    result["_frames"] = {"sweep": table, "dp_trace": dp_trace, "ecms_trace": ecms_trace}
    result["_drive"] = drive
    return result


# ---- outputs --------------------------------------------------------------------------------
def write_study(result: dict, folder: str | Path) -> dict[str, Path]:
    """sweep.csv, trace_dp.csv, trace_ecms.csv, hybrid.json and the PNG figures in
    ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frames = result["_frames"]
    files = {"sweep": folder / "sweep.csv", "dp_trace": folder / "trace_dp.csv",
             "ecms_trace": folder / "trace_ecms.csv", "json": folder / "hybrid.json"}
    frames["sweep"].with_columns(
        pl.when(pl.col("accucurrent_a").is_infinite()).then(None)
        .otherwise(pl.col("accucurrent_a")).alias("accucurrent_a")).write_csv(files["sweep"])
    frames["dp_trace"].write_csv(files["dp_trace"])
    frames["ecms_trace"].write_csv(files["ecms_trace"])
    public = {k: v for k, v in result.items() if not k.startswith("_")}
    files["json"].write_text(json.dumps(public, indent=2, default=_json_default) + "\n")
    files.update(plot_study(result, folder))
    return files


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def plot_study(result: dict, folder: Path) -> dict[str, Path]:
    """Figures in the manner of the paper's 9–14 (saving over accusize, one line per motsize
    at the figure reductor / per reductor at the figure motsize, one panel per current
    limit, the paper's range shaded), the current-limit effect, the best design's SOC and
    torque split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = result["settings"]
    table = result["_frames"]["sweep"]
    limits = table["accucurrent"].unique(maintain_order=True).to_list()
    out = {}
    for name, fixed, fixed_value, line in (
            ("fig09_11_motsize", "reductor", st["figure_reductor"], "motsize"),
            ("fig12_14_reductor", "motsize", st["figure_motsize"], "reductor")):
        fig, axes = plt.subplots(1, len(limits), figsize=(4.2 * len(limits), 4), sharey=True,
                                 squeeze=False)
        sub = table.filter(pl.col(fixed) == fixed_value)
        for ax, lim in zip(axes[0], limits):
            for value in sub[line].unique().sort().to_list():
                rows = sub.filter((pl.col(line) == value) & (pl.col("accucurrent") == lim)
                                  ).sort("accusize")
                ax.plot(rows["accusize"], rows["saving_pct"], "o-", label=f"{line} {value:g}")
            ax.axhspan(*PAPER_SAVING_RANGE_PCT, color="0.85", zorder=0, label="paper's range")
            ax.set_title(f"max UC current {lim}" + (" A" if lim != "unlimited" else ""))
            ax.set_xlabel("accusize (UC modules in series)")
            ax.set_xticks(st["accusize"])
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("DP fuel saving vs conventional, %")
        axes[0][-1].legend(fontsize=8)
        fig.suptitle(f"{result['bus']} on {result['cycle']}: {fixed} = {fixed_value:g}")
        fig.tight_layout()
        out[name] = folder / f"{name}.png"
        fig.savefig(out[name], dpi=110)
        plt.close(fig)
    out["current_limit"] = _plot_current_limit(plt, table, st, result, folder)
    out["soc"] = _plot_soc(plt, result, folder)
    out["split"] = _plot_split(plt, result, folder)
    return out


def _plot_current_limit(plt, table, st, result, folder: Path) -> Path:
    sub = table.filter((pl.col("reductor") == st["figure_reductor"])
                       & (pl.col("motsize") == st["figure_motsize"]))
    fig, ax = plt.subplots(figsize=(6, 4))
    for lim in sub["accucurrent"].unique(maintain_order=True).to_list():
        rows = sub.filter(pl.col("accucurrent") == lim).sort("accusize")
        ax.plot(rows["accusize"], rows["saving_pct"], "o-", label=f"{lim}" + (
            " A" if lim != "unlimited" else ""))
    ax.set_xlabel("accusize (UC modules in series)")
    ax.set_xticks(st["accusize"])
    ax.set_ylabel("DP fuel saving, %")
    ax.set_title(f"Current limit effect (reductor {st['figure_reductor']:g}, "
                 f"motsize {st['figure_motsize']:g})")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = folder / "current_limit.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_soc(plt, result, folder: Path) -> Path:
    dpt, ect = result["_frames"]["dp_trace"], result["_frames"]["ecms_trace"]
    drive = result["_drive"]
    fig, (ax_v, ax_s) = plt.subplots(2, 1, sharex=True, figsize=(9, 5.5))
    ax_v.plot(drive.time_s, drive.speed_m_per_s * 3.6, color="k", lw=0.8)
    ax_v.set_ylabel("speed, km/h")
    b = result["best_design"]
    ax_v.set_title(f"Best design: reductor {b['reductor']:g}, motsize {b['motsize']:g}, "
                   f"accusize {b['accusize']}, current {b['accucurrent']}")
    t = np.r_[dpt["time_s"].to_numpy(), dpt["time_s"][-1] + result["dt_s"]]
    ax_s.plot(t, np.r_[dpt["soc_start"].to_numpy(), dpt["soc_end"][-1]] * 100, label="DP")
    ax_s.plot(t, np.r_[ect["soc_start"].to_numpy(), ect["soc_end"][-1]] * 100, label="ECMS",
              alpha=0.8)
    ax_s.set_ylabel("SOC (on voltage), %")
    ax_s.set_xlabel("time, s")
    ax_s.legend()
    for ax in (ax_v, ax_s):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = folder / "soc.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_split(plt, result, folder: Path) -> Path:
    dpt = result["_frames"]["dp_trace"]
    drive = result["_drive"]
    t = dpt["time_s"].to_numpy()
    t_gb = dpt["gearbox_torque_nm"].to_numpy()
    t_req = drive.turbine_torque_nm
    brake_gb = np.where(drive.turbine_speed_rpm > 0, drive.brake_power_at_gearbox_input_w
                        / np.maximum(drive.turbine_speed_rpm * 2 * math.pi / 60, 1e-9), 0.0)
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(t, np.where(drive.gear > 0, t_req, 0.0), color="0.5", lw=0.8,
            label="conventional turbine torque")
    ax.plot(t, np.where(drive.gear > 0, t_req, 0.0) - np.where(dpt["traction"], t_gb, 0.0),
            lw=0.8, label="engine share (DP)")
    ax.plot(t, t_gb, lw=0.8, label="motor/generator at gearbox input (DP)")
    ax.plot(t, -(brake_gb + t_gb * dpt["braking"].to_numpy()), lw=0.8,
            label="friction brake left (at gearbox input)")
    ax.set_xlabel("time, s")
    ax.set_ylabel("torque at gearbox input, N m")
    ax.set_title("Torque split of the best design (DP)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = folder / "split.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_table(result: dict) -> str:
    """A short text summary of the study."""
    c, b, d, g = (result[k] for k in ("conventional", "best_design", "dp_vs_ecms", "grid"))
    lo, hi = result["saving_range_pct"]["ours"]
    return "\n".join([
        f"{result['bus']} + {result['motor']} on {result['cycle']} "
        f"({result['duration_s']:.0f} s, {result['distance_m'] / 1000:.2f} km)",
        f"  conventional fuel      {c['fuel_g']:.0f} g ({c['fuel_l_per_100km']:.1f} l/100 km)",
        f"  DP saving over sweep   {lo:.1f} % .. {hi:.1f} % (paper: "
        f"{PAPER_SAVING_RANGE_PCT[0]:g} % .. {PAPER_SAVING_RANGE_PCT[1]:g} %)",
        f"  best design            reductor {b['reductor']:g}, motsize {b['motsize']:g}, "
        f"accusize {b['accusize']}, current {b['accucurrent']}: {b['saving_pct']:.1f} %",
        f"  ECMS on it             {d['ecms_saving_pct']:.1f} % ({d['ecms_above_dp_pct']:.2f} % "
        f"more fuel than DP; final SOC {d['ecms_final_soc']:.3f})",
        f"  grid                   {g['soc_points']} SOC x {g['controls']} controls x "
        f"{g['steps']} steps; {g['refined_soc_points']} SOC changes fuel by "
        f"{g['refinement_change_pct']:.3f} %",
        f"  sweep                  {result['timing']['runs']} runs in "
        f"{result['timing']['sweep_s']:.1f} s ({result['timing']['mean_run_s']:.2f} s per run "
        f"incl. ECMS, {result['timing']['workers']} workers)"])
