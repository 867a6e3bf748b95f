"""Generic deterministic dynamic programming over one state on a grid.

After Sundström & Guzzella, "A generic dynamic programming Matlab function" (IEEE CCA
2009), the routine the seed paper (Kitanović et al., §2.5) used: the problem is a model
function evaluated on (states × controls) per stage, the cost-to-go is stored on a state
grid and read between its nodes by linear interpolation, Bellman's recursion (the paper's
Eq. 2)::

    J*_k(x) = min_u { g_k(x, u) + J*_{k+1}(f_k(x, u)) },   J*_N(x) = φ(x),

runs backwards from the final cost φ, and the forward pass then simulates the model from
x₀, choosing at each stage the control that minimises the same expression at the actual
(off-grid) state.  Infeasible (state, control) pairs have cost +inf; a next state outside
the grid is infeasible.

The model: ``model(k, x) -> (x_next, cost)`` with ``x`` of shape (S, 1) and both results of
shape (S, K) for the K controls of stage k (K may differ between stages; the forward pass
returns control indices into stage k's controls).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

Model = Callable[[int, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass
class DPSolution:
    """Backward pass: ``cost_to_go`` (N+1 × S) on ``state_grid``; forward pass: ``states``
    (N+1), ``controls`` (N, indices), ``stage_costs`` (N) and ``cost`` (their sum plus the
    final cost)."""

    state_grid: np.ndarray
    cost_to_go: np.ndarray
    states: np.ndarray | None = None
    controls: np.ndarray | None = None
    stage_costs: np.ndarray | None = None
    cost: float | None = None


def interp_uniform(x: np.ndarray, grid: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` on the uniform ``grid`` at ``x`` (any shape); +inf
    outside the grid or where x is not finite (faster than np.interp: no search)."""
    x0, dx, n = grid[0], grid[1] - grid[0], len(grid)
    pos = (x - x0) / dx
    tol = 1e-9
    inside = np.isfinite(pos) & (pos >= -tol) & (pos <= n - 1 + tol)
    pos = np.clip(np.where(inside, pos, 0.0), 0.0, n - 1)
    i = np.minimum(pos.astype(np.int64), n - 2)
    f = pos - i
    out = values[i] * (1.0 - f) + values[i + 1] * f
    # inf·0 would be nan at an exact node next to an infeasible one
    out = np.where(f == 0.0, values[i], np.where(f == 1.0, values[i + 1], out))
    return np.where(inside, out, np.inf)


def backward(model: Model, state_grid: np.ndarray, steps: int,
             final_cost: np.ndarray) -> DPSolution:
    """Bellman's recursion from ``final_cost`` (on ``state_grid``, uniform) over ``steps``
    stages; the cost-to-go of every stage."""
    grid = np.asarray(state_grid, float)
    if len(grid) < 2 or not np.allclose(np.diff(grid), grid[1] - grid[0]):
        raise ValueError("state_grid must be uniform with at least 2 nodes")
    j = np.empty((steps + 1, len(grid)))
    j[steps] = final_cost
    x = grid[:, None]
    for k in range(steps - 1, -1, -1):
        x_next, cost = model(k, x)
        total = cost + interp_uniform(x_next, grid, j[k + 1])
        j[k] = np.min(total, axis=1)
    return DPSolution(grid, j)


def forward(model: Model, solution: DPSolution, x0: float,
            final_cost: Callable[[np.ndarray], np.ndarray]) -> DPSolution:
    """Simulate from ``x0`` with the controls that minimise stage cost + interpolated
    cost-to-go at the actual state; fills ``solution``'s trajectory and returns it."""
    steps = solution.cost_to_go.shape[0] - 1
    states = np.empty(steps + 1)
    controls = np.empty(steps, np.int64)
    costs = np.empty(steps)
    x = float(x0)
    states[0] = x
    grid = solution.state_grid
    for k in range(steps):
        x_next, cost = model(k, np.array([[x]]))
        total = cost[0] + interp_uniform(x_next[0], grid, solution.cost_to_go[k + 1])
        best = int(np.argmin(total))
        if not np.isfinite(total[best]):
            raise ValueError(f"no feasible control at stage {k} from state {x:g}")
        controls[k], costs[k] = best, cost[0, best]
        x = float(x_next[0, best])
        states[k + 1] = x
    solution.states, solution.controls, solution.stage_costs = states, controls, costs
    solution.cost = float(costs.sum() + final_cost(np.array([x]))[0])
    return solution


def solve(model: Model, state_grid: np.ndarray, steps: int,
          final_cost: Callable[[np.ndarray], np.ndarray], x0: float) -> DPSolution:
    """Backward recursion then the forward pass (:func:`backward`, :func:`forward`)."""
    grid = np.asarray(state_grid, float)
    sol = backward(model, grid, steps, final_cost(grid))
    return forward(model, sol, x0, final_cost)


def brute_force(model: Model, steps: int, x0: float,
                final_cost: Callable[[np.ndarray], np.ndarray], controls: int
                ) -> tuple[float, np.ndarray]:
    """The optimum by enumerating all ``controls ** steps`` sequences (tiny problems only,
    for testing :func:`solve`): (cost, control indices)."""
    x = np.array([[float(x0)]])
    total = np.zeros((1, 1))
    paths = np.zeros((1, 0), np.int64)
    for k in range(steps):
        x_next, cost = model(k, x.reshape(-1, 1))
        total = (total.reshape(-1, 1) + cost).ravel()
        paths = np.concatenate([np.repeat(paths, controls, axis=0),
                                np.tile(np.arange(controls), len(x.ravel()))[:, None]], axis=1)
        x = x_next.ravel()
    total = total + final_cost(x)
    total = np.where(np.isfinite(x), total, np.inf)
    best = int(np.argmin(total))
    return float(total[best]), paths[best]
