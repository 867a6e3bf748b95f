"""The hybrid study: generic DP against brute force, grid convergence, the physics checks
(motor off = conventional fuel, bank energy balance, limits), the paper's trends on a
city drive, ECMS against the DP bound, and `busmap study hybrid`."""
from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from acquisition.cli import main
from acquisition.errors import InputError
from acquisition.settings import Settings
from simulation import dp
from simulation import hybrid_study as hs
from simulation.bus import default_bus
from simulation.cycles import sort_cycle
from simulation.hybrid import RAD_S_PER_RPM, UltracapBank, conventional_drive, load_motor
from simulation.vehicle import simulate

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "pipeline.toml"


@pytest.fixture(scope="session")
def setup():
    """The shipped settings with small grids, the city bus on SORT 1 twice (~5 min)."""
    settings = Settings.load(CONFIG)
    section = settings.get("simulation.study.hybrid")
    st = dataclasses.replace(hs.StudySettings.from_section(section), soc_points=101,
                             controls=21, workers=1)
    bus = default_bus()
    cycle = sort_cycle(1).repeat(2)
    drive, summary = conventional_drive(bus, cycle, st.dt_s)
    motor = load_motor(settings.resolve(section["motor"]))
    return {"st": st, "bus": bus, "cycle": cycle, "drive": drive, "summary": summary,
            "motor": motor}


@pytest.fixture(scope="session")
def best(setup):
    """One design (reductor 3, motsize 1, 3 modules, 300 A): tables, bank, DP and trace."""
    s = setup
    tables = hs.design_tables(s["drive"], s["bus"], s["motor"], s["st"], 3.0, 1.0)
    bank = s["st"].bank(3, 300.0)
    sol = hs.solve_dp(tables, bank, s["st"])
    tr = hs.trace(tables, bank, s["st"].dt_s, sol.controls, s["drive"].time_s,
                  s["st"].soc_initial)
    return {"tables": tables, "bank": bank, "sol": sol, "trace": tr}


@pytest.fixture(scope="session")
def trends(setup):
    """A small sweep on the city drive: saving (%) by (motsize, modules, current limit)."""
    s = setup
    out = {}
    for motsize in (0.4, 0.6, 1.0):
        tables = hs.design_tables(s["drive"], s["bus"], s["motor"], s["st"], 3.0, motsize)
        for modules in (2, 4, 6):
            for limit in (300.0, math.inf):
                sol = hs.solve_dp(tables, s["st"].bank(modules, limit), s["st"])
                out[motsize, modules, limit] = 100 * (
                    1 - sol.stage_costs.sum() / s["drive"].fuel_total_g)
    return out


# ---- the generic DP -------------------------------------------------------------------------
def _integrator(costs, grid):
    """x_next = x + u (u ∈ {-1, 0, 1}), stage cost costs[k, u] + 0.3 x²: transitions land on
    the grid's nodes, so DP with interpolation must equal enumeration exactly."""
    u = np.array([-1.0, 0.0, 1.0])

    def model(k, x):
        x_next = x + u[None, :]
        cost = costs[k][None, :] + 0.3 * x ** 2 + 0.0 * u[None, :]
        outside = (x_next < grid[0]) | (x_next > grid[-1])
        return x_next, np.where(outside, np.inf, cost)
    return model


def test_dp_equals_brute_force_on_a_small_problem():
    rng = np.random.default_rng(3)
    grid = np.arange(0.0, 5.0)
    for _ in range(5):
        costs = rng.uniform(0, 4, size=(6, 3))
        model = _integrator(costs, grid)
        final = lambda x: 2.5 * np.abs(np.asarray(x) - 2.0)  # noqa: E731
        sol = dp.solve(model, grid, 6, final, 1.0)
        cost, controls = dp.brute_force(model, 6, 1.0, final, 3)
        assert sol.cost == pytest.approx(cost, abs=1e-12)
        # the optimum may be tied; the DP's sequence must cost the same when replayed
        x, replay = 1.0, 0.0
        for k, c in enumerate(sol.controls):
            xn, g = model(k, np.array([[x]]))
            replay += g[0, c]
            x = xn[0, c]
        assert replay + final(np.array([x]))[0] == pytest.approx(cost, abs=1e-12)


def test_dp_interpolation_is_inf_outside_the_grid():
    grid = np.linspace(0.0, 1.0, 11)
    values = np.arange(11.0)
    got = dp.interp_uniform(np.array([-0.1, 0.0, 0.55, 1.0, 1.2, np.nan]), grid, values)
    assert got[1:4] == pytest.approx([0.0, 5.5, 10.0])
    assert np.isinf(got[0]) and np.isinf(got[4]) and np.isinf(got[5])


def test_hybrid_dp_close_to_brute_force_on_a_few_steps(setup):
    """On the real model (off-grid transitions) a fine grid brings DP within 0.1 % of
    enumerating every control sequence of a few braking-then-traction steps."""
    s = setup
    tables = hs.design_tables(s["drive"], s["bus"], s["motor"],
                              dataclasses.replace(s["st"], controls=5), 3.0, 1.0)
    # a window with braking followed by traction
    k0 = int(np.flatnonzero(tables.braking[:-6] & tables.traction[5:-1])[0])
    window = slice(k0, k0 + 6)
    sub = dataclasses.replace(tables, **{f.name: getattr(tables, f.name)[window]
                                         for f in dataclasses.fields(tables)})
    prob = hs.HybridProblem(sub, s["st"].bank(2, math.inf), s["st"].dt_s)
    final = prob.final_cost(0.6, 1e4)
    sol = dp.solve(prob.model, np.linspace(0.5, 1.0, 2001), prob.steps, final, 0.6)
    cost, _ = dp.brute_force(prob.model, prob.steps, 0.6, final, 5)
    assert sol.cost == pytest.approx(cost, rel=1e-3)
    assert sol.cost >= cost - 1e-9  # enumeration is the true optimum


def test_grid_refinement_converges(setup, best):
    s = setup
    coarse = best["sol"].stage_costs.sum()
    fine = hs.solve_dp(best["tables"], best["bank"], s["st"],
                       soc_points=2 * s["st"].soc_points - 1).stage_costs.sum()
    assert abs(fine / coarse - 1) < 0.005


# ---- physics --------------------------------------------------------------------------------
def test_motor_off_is_the_conventional_fuel(setup):
    s = setup
    _, conv = simulate(s["bus"], s["cycle"], mode="backward", dt_s=s["st"].dt_s)
    tables = hs.design_tables(s["drive"], s["bus"], s["motor"], s["st"], 3.0, 0.0)
    sol = hs.solve_dp(tables, s["st"].bank(4, math.inf), s["st"])
    assert sol.stage_costs.sum() == pytest.approx(conv.fuel_g, rel=0.005)
    assert np.all(np.abs(sol.states - s["st"].soc_initial) < 1e-12)


def test_motor_on_with_no_usable_energy_is_the_conventional_fuel(setup):
    """A bank pinned at one SOC (soc_min = soc_max) can neither give nor take energy."""
    s = setup
    st = dataclasses.replace(s["st"], soc_min=0.75, soc_max=0.75 + 1e-6)
    tables = hs.design_tables(s["drive"], s["bus"], s["motor"], st, 3.0, 1.0)
    sol = hs.solve_dp(tables, st.bank(4, math.inf), dataclasses.replace(st, soc_points=3))
    assert sol.stage_costs.sum() == pytest.approx(s["drive"].fuel_total_g, rel=0.005)


def test_table2_usable_energy():
    for n in range(1, 7):
        bank = UltracapBank.series(n, 63.0, 0.018, 125.0, math.inf, 0.5, 1.0)
        assert bank.usable_energy_j == pytest.approx(0.37e6 * n, rel=0.01)
        assert bank.esr_ohm == pytest.approx(0.018 * n)


def test_bank_energy_balances_with_its_losses(setup, best):
    s = setup
    tr, bank = best["trace"], best["bank"]
    e = hs.energy_balance(tr, bank, s["st"].dt_s)
    assert e["regenerated_j"] > 1e6  # the design does use the bank
    # stored-energy change = -(terminal energy + ESR loss), within 1 % of what passed
    assert abs(e["residual_j"]) <= 0.01 * e["through_terminals_j"]
    # motor + inverter losses from the efficiency map, computed independently
    n = tr["motor_speed_rpm"].to_numpy()
    t = tr["motor_torque_nm"].to_numpy()
    motor = s["motor"].scaled(1.0)
    eta = motor.efficiency_at(n, t)
    p_abs = np.abs(t) * np.maximum(n, motor.eff_speed_rpm[0]) * RAD_S_PER_RPM
    loss = np.where(t > 0, p_abs * (1 / eta - 1), p_abs * (1 - eta))
    electrical = e["motor_mechanical_j"] + loss.sum() * s["st"].dt_s
    assert e["terminal_j"] == pytest.approx(electrical, rel=0.01, abs=0.01 * e["through_terminals_j"])


def test_no_step_beyond_the_limits(setup, best):
    s = setup
    tr, bank = best["trace"], best["bank"]
    motor = s["motor"].scaled(1.0)
    n, t = tr["motor_speed_rpm"].to_numpy(), tr["motor_torque_nm"].to_numpy()
    assert tr["feasible"].all()
    assert np.all(t <= motor.max_motoring_torque_nm(n) + 1e-9)
    assert np.all(-t <= motor.max_generating_torque_nm(n) + 1e-9)
    assert np.abs(tr["bank_current_a"].to_numpy()).max() <= 300.0 + 1e-9
    soc = np.r_[tr["soc_start"].to_numpy(), tr["soc_end"].to_numpy()]
    assert soc.min() >= bank.soc_min - 1e-9 and soc.max() <= bank.soc_max + 1e-9
    assert tr["soc_end"][-1] >= s["st"].soc_initial - 0.01


# ---- the paper's trends ---------------------------------------------------------------------
def test_saving_rises_with_accusize_with_diminishing_returns(trends):
    for motsize in (0.4, 0.6, 1.0):
        for limit in (300.0, math.inf):
            s2, s4, s6 = (trends[motsize, n, limit] for n in (2, 4, 6))
            assert s2 < s4 + 0.05 and s4 < s6 + 0.05
            assert s6 - s4 < s4 - s2 + 0.05


def test_saving_rises_with_motsize_with_diminishing_returns(trends):
    """The largest bank: 0.4 -> 0.6 gains, and the next steps gain less (the paper: < 1 %
    from 0.8 to 1.0; here the scaled efficiency map even costs a little at part load)."""
    s04, s06, s10 = (trends[m, 6, math.inf] for m in (0.4, 0.6, 1.0))
    assert s06 > s04
    assert s10 - s06 < s06 - s04


def test_current_limit_matters_less_with_more_modules(trends):
    for motsize in (0.4, 0.6, 1.0):
        effect = {n: trends[motsize, n, math.inf] - trends[motsize, n, 300.0] for n in (2, 4, 6)}
        assert effect[2] > 0.1
        assert effect[6] < effect[2]
        assert effect[6] >= -0.05  # a looser limit never costs


def test_savings_are_substantial_on_a_city_drive(trends):
    assert all(10.0 < v < 50.0 for v in trends.values())


# ---- ECMS -----------------------------------------------------------------------------------
def test_ecms_holds_the_charge_and_is_above_the_dp_bound(setup, best):
    s = setup
    e = hs.tune_ecms(best["tables"], best["bank"], s["st"])
    # a causal controller cannot see the last stop's regeneration coming: it ends at or
    # above the initial SOC, and even with that surplus valued at its factor it is no
    # better than the DP bound (within the DP's grid error, test_grid_refinement_converges)
    assert e["final_soc"] >= s["st"].soc_initial - s["st"].ecms_soc_tolerance
    dp_fuel = best["sol"].stage_costs.sum()
    assert e["fuel_g"] >= dp_fuel * (1 - 0.005)
    assert e["soc_corrected_fuel_g"] >= dp_fuel * (1 - 0.005)
    assert e["fuel_g"] < s["drive"].fuel_total_g  # and it does save fuel


# ---- files and command line -----------------------------------------------------------------
def test_bad_motor_file(tmp_path):
    bad = tmp_path / "m.toml"
    bad.write_text((REPO / "simulation/buses/pmsm175.toml").read_text().replace(
        "speed_rpm = [250.0,", "speed_rpm = [2500.0,"))
    with pytest.raises(InputError, match="strictly increasing"):
        load_motor(bad)
    with pytest.raises(InputError, match="no such motor file"):
        load_motor(tmp_path / "absent.toml")


def _small_config(tmp_path: Path) -> Path:
    text = CONFIG.read_text()
    head, _, rest = text.partition("[simulation.study.hybrid]")
    section, sep, tail = rest.partition("\n[simulation.recording]")
    swaps = {"minutes": "3.0", "soc_points": "21", "controls": "11", "reductor": "[3.0]",
             "motsize": "[0.6, 1.0]", "accusize": "[2, 4]", "accucurrent_a": "[300.0, 0.0]",
             "workers": "2", "figure_motsize": "1.0",
             "motor": json.dumps(str(REPO / "simulation/buses/pmsm175.toml"))}
    for key, value in swaps.items():
        section = re.sub(rf"^{key} = [^#\n]*", f"{key} = {value} ", section, count=1,
                         flags=re.M)
    path = tmp_path / "pipeline.toml"
    path.write_text(head + "[simulation.study.hybrid]" + section + sep + tail)
    return path


def test_study_hybrid_command(tmp_path, capsys):
    config = _small_config(tmp_path)
    out = tmp_path / "hybrid"
    bus = REPO / "simulation/buses/city12.toml"
    assert main(["--config", str(config), "study", "hybrid", "--bus", str(bus), "-o", str(out)]) == 0
    sweep = pl.read_csv(out / "sweep.csv")
    assert sweep.height == 8
    assert {"reductor", "motsize", "accusize", "accucurrent", "fuel_g", "saving_pct",
            "final_soc", "time_s", "ecms_fuel_g"} <= set(sweep.columns)
    result = json.loads((out / "hybrid.json").read_text())
    assert result["saving_range_pct"]["paper"] == [24.0, 37.0]
    assert result["dp_vs_ecms"]["ecms_fuel_g"] >= result["dp_vs_ecms"]["dp_fuel_g"] * 0.98
    assert result["grid"]["soc_points"] == 21
    for name in ("fig09_11_motsize", "fig12_14_reductor", "current_limit", "soc", "split"):
        assert (out / f"{name}.png").stat().st_size > 1000
    assert "best design" in capsys.readouterr().out
    # a cycle that does not exist: one line, exit status 2
    assert main(["--config", str(config), "study", "hybrid", "--cycle",
                 str(tmp_path / "absent.csv"), "-o", str(out)]) == 2
