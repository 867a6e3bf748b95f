"""``busmap maps OUT``: the identified engine, converter and bus as files other tools read.

Reads the stage results of a run folder (docs/identification.md): ``fuelmap/grid.parquet`` +
``fuelmap.json``, ``torque/torque.json``, ``converter/converter.json``,
``driveline/driveline.json``, ``aligned.json`` (and ``aligned.parquet`` for the ambient air
and the engine-known auxiliary torque) and writes

* ``maps/engine.vmap``, ``maps/engine.vfld``, ``maps/converter.vtcc`` by VECTO's rules
  (VECTO user manual, file formats ``.vmap``/``.vfld``/``.vtcc``; VECTO's
  ``FuelConsumptionMapReader``, ``FullLoadCurveReader``, ``TorqueConverterDataReader``):
  one header line, comma separator, units in brackets; the fuel map is a scattered point
  set (VECTO triangulates it, Delaunay) that must cover the engine's whole range from the
  motoring curve (0 g/h, fuel cut) to the full-load curve at every speed of the full-load
  curve; the full-load curve is sorted by speed without repeats, motoring torque negative,
  column 4 the PT1 time constant; the converter table has exactly three columns, at least
  two rows, ν increasing from 0 to at least 1 (VECTO itself appends the overrun drag rows
  above ν = 1 when the table stops there), MP1000 the pump torque in N m at 1000 rpm;
* CSV grids (speed rows × torque columns): ``fuel_map.csv``, ``bsfc_map.csv``,
  ``kriging_std.csv``, ``count.csv``, ``extrapolated.csv``;
* ``maps.json``: the hull of the measured points, counts per cell, the cross-validated
  error, which points of each file are extrapolated or were added to meet VECTO's rules;
* ``lookup.mat``: NaN-free 2-D lookup tables (breakpoints + table) for Simulink's
  "2-D Lookup Table" and Amesim's table blocks (names in :data:`MAT_README`);
* ``OUT/bus.toml``: a bus file ``busmap simulate --bus`` reads (format of
  ``simulation/buses/city12.toml``), whose ``[provenance]`` says for every value whether it
  was identified (and from what) or assumed (which key of ``[identification.assumed]``).
"""
from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from acquisition.errors import InputError
from identification.report import read_stage_json, stage_document
from simulation.maps import (ConverterCurve, FuelMap, FullLoadCurve, read_vtcc, write_vfld,
                             write_vmap, write_vtcc)

STAGE = "maps"
INPUTS = ("fuelmap/grid.parquet", "fuelmap/fuelmap.json", "torque/torque.json",
          "converter/converter.json", "driveline/driveline.json", "aligned.json",
          "aligned.parquet")

MAT_README = (
    "busmap lookup tables (all SI-like units in the names). 2-D tables: rows = first "
    "breakpoint vector, columns = second. fuel_g_per_h(speed, torque) over "
    "fuel_speed_rpm x fuel_torque_nm: fuel mass flow of the bare engine (auxiliaries "
    "excluded); torque above full load reads the full-load value, below motoring 0 g/h "
    "(fuel cut). kriging_std_g_per_h and count: the model's error and the samples behind "
    "each cell; extrapolated: 1 where no measurement supports the value. 1-D: "
    "full_load_torque_nm and motoring_torque_nm over full_load_speed_rpm; "
    "converter_torque_ratio and converter_mp1000_nm (pump torque at 1000 rpm, N m) over "
    "converter_speed_ratio.")


# ---- VECTO files from the stage results -------------------------------------------------------
def _value(item: Any) -> float | None:
    """A number from ``x`` or ``{"value": x, ...}`` (stages give both forms)."""
    if isinstance(item, dict):
        item = next((item[k] for k in ("value", "median", "value_rpm", "value_m", "value_kg")
                     if k in item), None)
    if isinstance(item, (int, float)) and not isinstance(item, bool) and math.isfinite(item):
        return float(item)
    return None


def full_load_curve(torque_identified: dict, pt1_s: float) -> FullLoadCurve:
    """The ``.vfld`` curve from torque.json ``identified``: full-load and motoring torque
    (N m, motoring ≤ 0 as VECTO signs it) on the union of both speed axes (linear
    interpolation, end values held), PT1 constant ``pt1_s`` (VECTO ``.vfld`` column 4)."""
    full, motoring = torque_identified["full_load"], torque_identified["motoring"]
    fs, ft = np.asarray(full["speed_rpm"], float), np.asarray(full["torque_nm"], float)
    ms, mt = np.asarray(motoring["speed_rpm"], float), np.asarray(motoring["torque_nm"], float)
    speed = np.unique(np.concatenate([fs, ms]))
    order_f, order_m = np.argsort(fs), np.argsort(ms)
    full_nm = np.maximum(np.interp(speed, fs[order_f], ft[order_f]), 0.0)
    motoring_nm = np.minimum(np.interp(speed, ms[order_m], mt[order_m]), 0.0)
    return FullLoadCurve(speed, full_nm, motoring_nm, np.full(speed.size, float(pt1_s)))


def fuel_map_points(grid: pl.DataFrame, curve: FullLoadCurve, margin_nm: float
                    ) -> tuple[FuelMap, np.ndarray, dict]:
    """The ``.vmap`` points from fuelmap/grid.parquet, completed to VECTO's coverage rule.

    VECTO needs the map to reach from the motoring curve to the full-load curve at every
    speed.  Where a speed column of the grid stops more than ``margin_nm`` short of full
    load, a point at full load is added with the fuel extrapolated along the column's top
    two points (Willans line: at fixed speed fuel rate is close to linear in torque,
    Guzzella & Sciarretta, *Vehicle Propulsion Systems*, 3rd ed., §3.2); where it stops
    above the motoring curve, a point on it at 0 g/h is added (fuel cut, VECTO's
    convention).  Speeds of the full-load curve outside the grid's speed range get a column
    copied from the nearest grid column, rescaled to that speed's torque range.

    Returns the map (sorted by speed, then torque), a bool array "extrapolated" per point
    and the counts of what was added, dropped or clipped.
    """
    need = {"engine_speed_rpm", "torque_nm", "fuel_rate_g_per_h"}
    if missing := sorted(need - set(grid.columns)):
        raise InputError(f"grid.parquet lacks column(s) {', '.join(missing)}")
    flag = (grid["extrapolated"].fill_null(True) if "extrapolated" in grid.columns
            else pl.Series([False] * grid.height))
    table = grid.select("engine_speed_rpm", "torque_nm", "fuel_rate_g_per_h").with_columns(
        flag.alias("extrapolated"))
    counts = {"grid_cells": table.height}
    table = table.drop_nulls().filter(pl.col("fuel_rate_g_per_h").is_finite())
    counts["grid_cells_without_fuel"] = counts["grid_cells"] - table.height
    counts["fuel_clipped_to_zero"] = int((table["fuel_rate_g_per_h"] < 0).sum())
    n = table["engine_speed_rpm"].to_numpy().astype(float)
    t = table["torque_nm"].to_numpy().astype(float)
    f = np.maximum(table["fuel_rate_g_per_h"].to_numpy().astype(float), 0.0)
    x = table["extrapolated"].to_numpy().astype(bool)
    columns = {s: np.flatnonzero(n == s) for s in np.unique(n)}
    points = [(n, t, f, x)]
    added = {"full_load": 0, "motoring": 0, "speed_columns": 0}
    for speed in _missing_speeds(np.unique(n), curve.speed_rpm):
        nearest = min(columns, key=lambda s: abs(s - speed))
        idx = columns[nearest]
        new_t = _rescale_torque(t[idx], nearest, speed, curve)
        points.append((np.full(idx.size, speed), new_t, f[idx], np.ones(idx.size, bool)))
        columns[speed] = None
        added["speed_columns"] += 1
    speeds_all = np.concatenate([p[0] for p in points])
    torques_all = np.concatenate([p[1] for p in points])
    fuel_all = np.concatenate([p[2] for p in points])
    for speed in np.unique(speeds_all):
        idx = np.flatnonzero(speeds_all == speed)
        top, bottom = _curve_at(curve, speed)
        order = idx[np.argsort(torques_all[idx])]
        if torques_all[order[-1]] < top - margin_nm:
            fuel = _willans(torques_all[order[-2:]], fuel_all[order[-2:]], top)
            points.append((np.array([speed]), np.array([top]), np.array([fuel]), np.array([True])))
            added["full_load"] += 1
        if torques_all[order[0]] > bottom + margin_nm:
            points.append((np.array([speed]), np.array([bottom]), np.array([0.0]),
                           np.array([True])))
            added["motoring"] += 1
    n, t, f, x = (np.concatenate([p[k] for p in points]) for k in range(4))
    order = np.lexsort((t, n))
    n, t, f, x = n[order], t[order], f[order], x[order]
    keep = np.ones(n.size, bool)
    keep[1:] = (np.diff(n) != 0) | (np.diff(t) != 0)
    counts["duplicate_points_dropped"] = int((~keep).sum())
    counts["points_added"] = added
    counts["vmap_points"] = int(keep.sum())
    counts["vmap_points_extrapolated"] = int(x[keep].sum())
    return FuelMap(n[keep], t[keep], f[keep]), x[keep], counts


def _missing_speeds(grid_speeds: np.ndarray, curve_speeds: np.ndarray) -> list[float]:
    lo, hi = grid_speeds.min(), grid_speeds.max()
    out = [float(curve_speeds.min())] if curve_speeds.min() < lo - 1.0 else []
    return out + ([float(curve_speeds.max())] if curve_speeds.max() > hi + 1.0 else [])


def _curve_at(curve: FullLoadCurve, speed: float) -> tuple[float, float]:
    return (float(np.interp(speed, curve.speed_rpm, curve.full_load_torque_nm)),
            float(np.interp(speed, curve.speed_rpm, curve.motoring_torque_nm)))


def _rescale_torque(torque: np.ndarray, source_rpm: float, target_rpm: float,
                    curve: FullLoadCurve) -> np.ndarray:
    """Torques of one speed column moved to another speed's motoring … full-load span."""
    top0, bottom0 = _curve_at(curve, source_rpm)
    top1, bottom1 = _curve_at(curve, target_rpm)
    share = (torque - bottom0) / ((top0 - bottom0) or 1.0)
    return bottom1 + share * (top1 - bottom1)


def _willans(torque: np.ndarray, fuel: np.ndarray, at_nm: float) -> float:
    if torque.size < 2 or torque[1] == torque[0]:
        return float(fuel[-1])
    slope = (fuel[1] - fuel[0]) / (torque[1] - torque[0])
    return float(max(fuel[1] + max(slope, 0.0) * (at_nm - torque[1]), 0.0))


def converter_curve(converter_identified: dict, stall_fit_bins: int = 0,
                    overrun_torque_ratio: float | None = None
                    ) -> tuple[ConverterCurve, np.ndarray, dict]:
    """The ``.vtcc`` table from converter.json ``identified``, completed to VECTO's rule
    (ν from 0 to at least 1).  A missing ν = 0 row takes MP1000 of the first row and μ of
    the straight line through the ``stall_fit_bins`` lowest rows, where that falls towards
    the coupling point: below the coupling point a Trilok converter's torque ratio falls
    nearly linearly from its stall value (VDI 2153; Naunheimer et al., *Automotive
    Transmissions*, 2nd ed., §7.4, Fig. 7.29), so holding the lowest measured μ down to
    stall would understate the torque multiplied at every pull-away (without such a line,
    or with ``stall_fit_bins`` < 2, the first row's μ is held).  A table ending below ν = 1
    gets the coupling point ν = 1, μ = 1, MP1000 = 0 (no slip, no hydrodynamic torque).
    Overrun rows (ν > 1, ``identified["overrun"]``: MP1000 < 0, the wheels dragging the
    engine) follow it, with ``overrun_torque_ratio`` as μ (their μ is not read; without it
    they are left out). Returns the curve, "extrapolated" per row and counts."""
    nu = np.asarray(converter_identified["speed_ratio"], float)
    mu = np.asarray(converter_identified["torque_ratio"], float)
    mp = np.asarray(converter_identified["mp1000_nm"], float)
    good = np.isfinite(nu) & np.isfinite(mu) & np.isfinite(mp) & (mu > 0) & (nu >= 0)
    counts = {"rows": int(nu.size), "rows_dropped_not_finite_or_mu_le_0": int((~good).sum())}
    nu, mu, mp = nu[good], mu[good], mp[good]
    order = np.argsort(nu)
    nu, mu, mp = nu[order], mu[order], mp[order]
    keep = np.ones(nu.size, bool)
    keep[1:] = np.diff(nu) > 0
    nu, mu, mp = nu[keep], mu[keep], mp[keep]
    if nu.size == 0:
        raise InputError("converter.json has no usable row (finite ν ≥ 0, μ > 0)")
    extra = np.zeros(nu.size, bool)
    if nu[0] > 0:
        mu_stall = mu[0]
        k = min(stall_fit_bins, nu.size)
        if k >= 2:
            slope, at_zero = np.polyfit(nu[:k], mu[:k], 1)
            if slope < 0 and at_zero > mu[0]:
                mu_stall = float(at_zero)
                counts["stall_torque_ratio_from_line_through_rows"] = int(k)
        nu, mu, mp = np.r_[0.0, nu], np.r_[mu_stall, mu], np.r_[mp[0], mp]
        extra = np.r_[True, extra]
    if nu[-1] < 1.0:
        nu, mu, mp = np.r_[nu, 1.0], np.r_[mu, 1.0], np.r_[mp, 0.0]
        extra = np.r_[extra, True]
    over = converter_identified.get("overrun") or {}
    o_nu, o_mp = (np.asarray(over.get(k) or [], float) for k in ("speed_ratio", "mp1000_nm"))
    use = np.isfinite(o_nu) & np.isfinite(o_mp) & (o_nu > nu[-1]) & (o_mp < 0)
    if overrun_torque_ratio is not None and use.any():
        order = np.argsort(o_nu[use])
        nu = np.r_[nu, o_nu[use][order]]
        mu = np.r_[mu, np.full(int(use.sum()), float(overrun_torque_ratio))]
        mp = np.r_[mp, o_mp[use][order]]
        extra = np.r_[extra, np.zeros(int(use.sum()), bool)]
        counts["overrun_rows"] = int(use.sum())
    counts["rows_added"] = int(extra.sum())
    return ConverterCurve(nu, mu, mp), extra, counts


# ---- rectangular tables: CSV grids and lookup.mat -------------------------------------------
def lookup_tables(fuel_map: FuelMap, extrapolated: np.ndarray, curve: FullLoadCurve,
                  grid: pl.DataFrame, torque_points: int) -> dict[str, np.ndarray]:
    """NaN-free rectangular tables over the map's speeds × an even torque axis from the
    lowest motoring to the highest full-load torque.  Fuel linear in torque along each
    speed column of the map (the column's points are edges of the Delaunay triangulation
    VECTO and the simulator interpolate on, so both give the same values there), torque
    clamped to full load above it and 0 g/h (fuel cut) at or below motoring; kriging std,
    count and the extrapolated flag from the nearest grid cell (range-scaled axes)."""
    from scipy.spatial import cKDTree

    speeds = np.unique(fuel_map.speed_rpm)
    torques = np.linspace(curve.motoring_torque_nm.min(), curve.full_load_torque_nm.max(),
                          int(torque_points))
    sg, tg = np.meshgrid(speeds, torques, indexing="ij")
    top = np.interp(sg, curve.speed_rpm, curve.full_load_torque_nm)
    bottom = np.interp(sg, curve.speed_rpm, curve.motoring_torque_nm)
    fuel = np.empty(sg.shape)
    for i, speed in enumerate(speeds):
        col = fuel_map.speed_rpm == speed
        t, f = fuel_map.torque_nm[col], fuel_map.fuel_g_per_h[col]
        order = np.argsort(t)
        fuel[i] = np.interp(np.clip(tg[i], bottom[i], top[i]), t[order], f[order])
    fuel = np.where(tg <= bottom, 0.0, np.maximum(fuel, 0.0))
    scale = np.array([np.ptp(speeds) or 1.0, np.ptp(torques) or 1.0])
    query = np.column_stack([sg.ravel(), tg.ravel()]) / scale
    _, nearest_cell = cKDTree(np.column_stack([grid["engine_speed_rpm"].to_numpy(),
                                               grid["torque_nm"].to_numpy()]) / scale).query(query)
    _, nearest_point = cKDTree(np.column_stack([fuel_map.speed_rpm, fuel_map.torque_nm])
                               / scale).query(query)

    def nearest(column: str, fill: float) -> np.ndarray:
        if column not in grid.columns:
            return np.full(sg.shape, fill)
        values = grid[column].cast(pl.Float64).fill_null(fill).to_numpy()
        return values[nearest_cell].reshape(sg.shape)

    point_flag = extrapolated[nearest_point].reshape(sg.shape)
    outside = (tg > top) | (tg < bottom)
    flag = (nearest("extrapolated", 1.0) > 0.5) | point_flag | outside
    power_kw = sg * tg * 2 * np.pi / 60 / 1e3
    with np.errstate(divide="ignore", invalid="ignore"):
        bsfc = np.where(power_kw > 0, fuel / power_kw, np.nan)
    return {"speed_rpm": speeds, "torque_nm": torques, "fuel_g_per_h": fuel,
            "kriging_std_g_per_h": nearest("kriging_std_g_per_h", 0.0),
            "count": np.where(outside, 0, nearest("count", 0.0)),
            "extrapolated": flag.astype(np.uint8),
            "outside_envelope": outside, "bsfc_g_per_kwh": bsfc,
            "full_load_torque_nm": top[:, 0], "motoring_torque_nm": bottom[:, 0]}


def write_grid_csv(path: Path, speeds: np.ndarray, torques: np.ndarray, table: np.ndarray,
                   what: str, blank: np.ndarray | None = None) -> None:
    """A speed-rows × torque-columns CSV: corner cell names the axes and the quantity;
    cells in ``blank`` (outside motoring … full load, or undefined) are left empty."""
    from simulation.maps import format_number

    lines = [f"# {what}", ",".join(["engine speed [rpm] \\ torque [Nm]"]
                                   + [format_number(round(v, 6)) for v in torques])]
    for i, speed in enumerate(speeds):
        cells = []
        for j in range(torques.size):
            v = table[i, j]
            empty = (blank is not None and blank[i, j]) or not np.isfinite(v)
            cells.append("" if empty else format_number(round(float(v), 6)))
        lines.append(",".join([format_number(speed)] + cells))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_lookup_mat(path: Path, tables: dict, curve: FullLoadCurve,
                     converter: ConverterCurve | None) -> list[str]:
    """``lookup.mat`` (MATLAB 5 format, :func:`scipy.io.savemat`): breakpoints as row
    vectors, tables with rows over the first breakpoint; no NaN anywhere."""
    from scipy.io import savemat

    data = {"README": MAT_README,
            "fuel_speed_rpm": tables["speed_rpm"][None, :],
            "fuel_torque_nm": tables["torque_nm"][None, :],
            "fuel_g_per_h": tables["fuel_g_per_h"],
            "kriging_std_g_per_h": tables["kriging_std_g_per_h"],
            "count": tables["count"].astype(float),
            "extrapolated": tables["extrapolated"].astype(float),
            "full_load_speed_rpm": curve.speed_rpm[None, :],
            "full_load_torque_nm": curve.full_load_torque_nm[None, :],
            "motoring_torque_nm": curve.motoring_torque_nm[None, :]}
    if converter is not None:
        data.update(converter_speed_ratio=converter.speed_ratio[None, :],
                    converter_torque_ratio=converter.torque_ratio[None, :],
                    converter_mp1000_nm=converter.mp1000_nm[None, :])
    for key, value in data.items():
        if isinstance(value, np.ndarray) and not np.all(np.isfinite(value)):
            raise ValueError(f"lookup table {key} has non-finite values")  # a bug, not input
    savemat(path, data, do_compression=True)
    return sorted(data)


# ---- bus.toml ------------------------------------------------------------------------------
class BusFile:
    """Values and their provenance, written as a TOML bus file (simulation/bus.py's keys)."""

    def __init__(self) -> None:
        self.tables: dict[str, dict[str, Any]] = {}
        self.provenance: dict[str, str] = {}
        self.effects: list[dict[str, Any]] = []

    def set(self, table: str, key: str, value: Any, provenance: str) -> None:
        self.tables.setdefault(table, {})[key] = value
        self.provenance[f"{table}.{key}" if table else key] = provenance

    def text(self, header: str) -> str:
        out = [f"# {line}" if line else "#" for line in header.splitlines()]
        top = self.tables.get("", {})
        out += [f"{k} = {_toml(v)}" for k, v in top.items()]
        for name, values in self.tables.items():
            if name:
                out += ["", f"[{name}]"] + [f"{k} = {_toml(v)}" for k, v in values.items()]
        for effect in self.effects:
            out += ["", "[[effects]]"]
            out += [f"{k} = {_toml(v)}" for k, v in effect.items() if not isinstance(v, dict)]
            for k, v in effect.items():
                if isinstance(v, dict):
                    out += [f"[effects.{k}]"] + [f"{a} = {_toml(b)}" for a, b in v.items()]
        out += ["", "[provenance]"]
        out += [f"{_toml(k)} = {_toml(v)}" for k, v in sorted(self.provenance.items())]
        return "\n".join(out) + "\n"


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(float(round(value, 9)))
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml(v.item() if hasattr(v, "item") else v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _assumed(key: str) -> str:
    return f"assumed: pipeline.toml [identification.assumed] {key}"


def _ambient_means(aligned: pl.DataFrame | None) -> dict[str, float]:
    """Mean ambient air temperature (AMB SPN 171) and barometric pressure (SPN 108)."""
    out = {}
    if aligned is None:
        return out
    for column in ("ambient_air_temp_degc", "barometric_pressure_kpa"):
        if column in aligned.columns:
            values = aligned[column].cast(pl.Float64).drop_nulls().drop_nans()
            if values.len():
                out[column] = float(values.mean())
    return out


def parasitic_torque_table(aligned: pl.DataFrame | None, step_rpm: float, min_samples: int
                           ) -> tuple[list[float], list[float]] | None:
    """Median engine-known auxiliary torque that the map axis does not hold (align's
    ``engine_known_auxiliary_torque_nm``: EEC3 SPN 2978 × reference torque, or without SPN
    2978 the known auxiliaries' deviation from their mean at each speed, which is inside the
    friction curve) per engine-speed bin of ``step_rpm``: the ``torque_table`` fallback of
    the auxiliary effect.  None when the ECU reports none."""
    from identification.align import known_auxiliary_column

    if aligned is None:
        return None
    column = known_auxiliary_column(aligned.columns)
    need = {"engine_speed_rpm", column}
    if not need <= set(aligned.columns):
        return None
    data = aligned.select(list(need)).drop_nulls().drop_nans().filter(
        pl.col("engine_speed_rpm") > 0)
    if data.is_empty() or float(data[column].abs().max()) == 0.0:
        return None
    table = (data.with_columns((pl.col("engine_speed_rpm") / step_rpm).round().alias("bin"))
             .group_by("bin").agg(pl.col("engine_speed_rpm").median().alias("speed"),
                                  pl.col(column).median().alias("torque"),
                                  pl.len().alias("n"))
             .filter(pl.col("n") >= min_samples).sort("speed"))
    if table.height == 0:
        return None
    return ([round(float(v), 3) for v in table["speed"]],
            [round(float(v), 3) for v in table["torque"]])


def _shift_value(shift: dict, lockup: dict, key: str) -> tuple[float | None, str]:
    """A ShiftSchedule field the driveline stage identified, with what it came from."""
    names = {
        "upshift_speed_rpm": [("shift", "upshift_speed_rpm"), ("shift", "upshift_full_load_rpm"),
                              ("shift", "upshift_turbine_rpm")],
        "downshift_speed_rpm": [("shift", "downshift_speed_rpm"),
                                ("shift", "downshift_light_load_rpm"),
                                ("shift", "downshift_turbine_rpm")],
        "lockup_on_rpm": [("lockup", "lockup_on_rpm"), ("lockup", "on_rpm"),
                          ("lockup", "on_turbine_rpm")],
        "lockup_off_rpm": [("lockup", "lockup_off_rpm"), ("lockup", "off_rpm"),
                           ("lockup", "off_turbine_rpm")],
        "lockup_min_gear": [("lockup", "lockup_min_gear"), ("lockup", "min_gear")],
    }.get(key, [("shift", key)])
    for table, name in names:
        value = _value((shift if table == "shift" else lockup).get(name))
        if value is not None:
            return value, f"identified: driveline.json {table}.{name} (ETC1/ETC2 shifts)"
    return None, ""


def bus_file(out: Path, docs: dict[str, dict | None], aligned: pl.DataFrame | None,
             converter_file: str, converter_source: str, assumed: dict, cfg: dict) -> BusFile:
    """The identified bus: every value identified where the stages could, else assumed."""
    from simulation.bus import _wheel_radius

    bus = BusFile()
    drive = (docs.get("driveline") or {}).get("identified") or {}
    align = (docs.get("aligned") or {}).get("identified") or {}
    bus.set("", "name", f"identified-{out.resolve().name}", "identified: the run folder's name")
    mass = _value(drive.get("mass_kg"))
    bus.set("vehicle", "mass_kg", mass if mass is not None else float(assumed["mass_kg"]),
            "identified: driveline.json mass_kg median (VW SPN 582 by SPN 928)"
            if mass is not None else _assumed("mass_kg"))
    for key, src in (("f", "rolling_resistance_f"), ("k_s_per_m", "k_s_per_m"),
                     ("w_s2_per_m2", "w_s2_per_m2"), ("cd", "cd"),
                     ("frontal_area_m2", "frontal_area_m2"),
                     ("rotating_mass_factor", "rotating_mass_factor")):
        bus.set("vehicle", key, float(assumed[src]), _assumed(src) + " (until the road-load "
                "stage identifies it)" if key in ("f", "k_s_per_m", "w_s2_per_m2", "cd") else
                _assumed(src))
    bus.set("tyre", "size", str(assumed["tyre_size"]), _assumed("tyre_size"))
    radius_m = _wheel_radius({"size": assumed["tyre_size"]}, Path("pipeline.toml"))
    bus.set("engine", "fuel_map", "maps/engine.vmap",
            "identified: fuelmap/grid.parquet (LFE SPN 183 over EEC1 SPN 190 × map torque "
            "(513 − 514 + 2978) × EC1 SPN 544), Kriging")
    bus.set("engine", "full_load", "maps/engine.vfld",
            "identified: torque/torque.json full_load and motoring (EEC1/EEC3, EC1)")
    idle, idle_src = _idle(align, drive, assumed)
    bus.set("engine", "idle_speed_rpm", idle, idle_src)
    inertia = _value(align.get("engine_inertia_kg_m2"))
    bus.set("engine", "inertia_kg_m2", inertia if inertia is not None else
            float(assumed["engine_inertia_kg_m2"]),
            "identified: aligned.json engine_inertia_kg_m2 (EC1 SPN 1794)"
            if inertia is not None else _assumed("engine_inertia_kg_m2"))
    for key, value in assumed["idle_governor"].items():
        bus.set("engine.idle_governor", key, float(value), _assumed(f"idle_governor.{key}"))
    bus.set("converter", "file", converter_file, converter_source)
    ratios, ratio_src = _gear_ratios(drive, assumed)
    bus.set("gearbox", "ratios", ratios, ratio_src)
    bus.set("gearbox", "efficiencies", [float(assumed["gear_efficiency"])] * len(ratios),
            _assumed("gear_efficiency") + " (each gear)")
    axle, axle_src = _axle_ratio(drive, radius_m, assumed)
    bus.set("gearbox", "axle_ratio", axle, axle_src)
    bus.set("gearbox", "axle_efficiency", float(assumed["axle_efficiency"]),
            _assumed("axle_efficiency"))
    _shift(bus, drive, assumed["shift"])
    bus.set("gearbox", "neutral_at_stop", bool(assumed["neutral_at_stop"]),
            _assumed("neutral_at_stop"))
    decel = float(assumed["max_brake_deceleration_m_per_s2"])
    bus.set("brakes", "max_brake_force_n", round(decel * bus.tables["vehicle"]["mass_kg"], 1),
            _assumed("max_brake_deceleration_m_per_s2") + " × vehicle.mass_kg")
    bus.set("fuel", "lhv_j_per_g", float(assumed["lhv_j_per_g"]), _assumed("lhv_j_per_g"))
    bus.set("fuel", "density_kg_per_m3", float(assumed["fuel_density_kg_per_m3"]),
            _assumed("fuel_density_kg_per_m3"))
    amb = _ambient_means(aligned)
    for key, column, fallback in (("temperature_degc", "ambient_air_temp_degc",
                                   "ambient_temperature_degc"),
                                  ("pressure_kpa", "barometric_pressure_kpa",
                                   "ambient_pressure_kpa")):
        if column in amb:
            bus.set("ambient", key, round(amb[column], 3),
                    f"identified: mean of aligned.parquet {column} (AMB SPN "
                    f"{171 if 'temp' in column else 108})")
        else:
            bus.set("ambient", key, float(assumed[fallback]), _assumed(fallback) + " (no AMB)")
    bus.set("ambient", "relative_humidity", float(assumed["relative_humidity"]),
            _assumed("relative_humidity"))
    why = ("identified: the fuel map is the bare engine's (auxiliaries excluded, map torque = "
           "(513 − 514 + 2978) × ref); the auxiliaries the engine knows come from the data "
           "([[effects]]), the others are in the recorded fuel but not modelled")
    bus.set("auxiliaries", "enabled", [], why)
    bus.set("auxiliaries", "known", [], why)
    table = parasitic_torque_table(aligned, float(cfg["parasitic_speed_step_rpm"]),
                                   int(cfg["parasitic_min_samples"]))
    if table is not None:
        speed, torque = table
        power = [round(t * s * 2 * math.pi / 60, 1) for s, t in zip(speed, torque)]
        source = ("identified: the auxiliaries the engine controller reports that the map "
                  "axis does not hold (EEC3 SPN 2978 × EC1 SPN 544 × EEC1 SPN 190; without SPN "
                  "2978 their deviation from the mean at each speed, which the friction curve "
                  "holds): the trace's recorded parasitic_power_w, else the median per "
                  "engine-speed bin of aligned.parquet engine_known_auxiliary_torque_nm")
        bus.effects.append({"name": "engine_reported_auxiliaries", "form": "cycle_channel",
                            "source": source, "known_to_engine": True,
                            "parameters": {"channel": "parasitic_power_w", "speed_rpm": speed,
                                           "power_w": power}})
        bus.provenance["effects.engine_reported_auxiliaries"] = source
    return bus


def _idle(align: dict, drive: dict, assumed: dict) -> tuple[float, str]:
    ec1 = align.get("ec1") or {}
    value = _value(ec1.get("idle_speed_rpm"))
    if value is not None:
        return value, "identified: EC1 SPN 188 (idle speed, torque-curve point 1)"
    value = _value(drive.get("idle_speed_rpm"))
    if value is not None:
        return value, "identified: driveline.json idle_speed_rpm (EEC1 at standstill)"
    return float(assumed["idle_speed_rpm"]), _assumed("idle_speed_rpm")


def _gear_ratios(drive: dict, assumed: dict) -> tuple[list[float], str]:
    rows = drive.get("gear_ratios") or []
    ratios = [(r.get("gear"), _value(r.get("ratio"))) for r in rows if isinstance(r, dict)]
    ratios = sorted((g, r) for g, r in ratios if isinstance(g, (int, float)) and r and g > 0)
    values = [round(r, 5) for _, r in ratios]
    if len(values) >= 1 and all(b < a for a, b in zip(values, values[1:])):
        return values, ("identified: driveline.json gear_ratios (ETC1 input / output shaft "
                        "speed, clustered per ETC2 gear)")
    return [float(v) for v in assumed["gear_ratios"]], _assumed("gear_ratios")


def _axle_ratio(drive: dict, radius_m: float, assumed: dict) -> tuple[float, str]:
    r_over_i = _value(drive.get("wheel_radius_over_axle_ratio_m"))
    if r_over_i:
        return round(radius_m / r_over_i, 5), (
            "identified: driveline.json wheel_radius_over_axle_ratio_m (CCVS SPN 84 / ETC1 "
            "SPN 191) with " + _assumed("tyre_size"))
    value = _value(drive.get("axle_ratio"))
    if value is not None:
        return value, "identified: driveline.json axle_ratio"
    return float(assumed["axle_ratio"]), _assumed("axle_ratio")


def _shift(bus: BusFile, drive: dict, fallback: dict) -> None:
    shift, lockup = drive.get("shift") or {}, drive.get("lockup") or {}
    values = {}
    for key, default in fallback.items():
        value, src = _shift_value(shift, lockup, key)
        if value is None:
            value, src = default, _assumed(f"shift.{key}")
        values[key] = (int(value) if isinstance(default, int) else float(value), src)
    if values["lockup_off_rpm"][0] >= values["lockup_on_rpm"][0]:
        values["lockup_off_rpm"] = (values["lockup_on_rpm"][0] - 1.0, values["lockup_off_rpm"][1]
                                    + " (held below lockup_on_rpm)")
    for key, (value, src) in values.items():
        bus.set("shift", key, value, src)



# ---- the stage ----------------------------------------------------------------------------------
def build_maps(out: str | Path, settings) -> dict:
    """Write OUT/maps/* and OUT/bus.toml from the stage results in ``out``; return the
    stage document (docs/identification.md) also written as OUT/maps/maps.json."""
    start = time.perf_counter()
    out = Path(out)
    cfg = settings.section("identification.maps")
    assumed = settings.section("identification.assumed")
    folder = out / "maps"
    folder.mkdir(parents=True, exist_ok=True)
    docs = {name: read_stage_json(out / rel) for name, rel in (
        ("fuelmap", "fuelmap/fuelmap.json"), ("torque", "torque/torque.json"),
        ("converter", "converter/converter.json"), ("driveline", "driveline/driveline.json"),
        ("aligned", "aligned.json"))}
    aligned = _read_parquet(out / "aligned.parquet")
    identified: dict[str, Any] = {"files": {}}
    missing: list[dict] = []
    counts: dict[str, Any] = {}
    curve = _curve(docs, float(assumed["pt1_s"]), missing)
    if curve is not None:
        write_vfld(curve, folder / "engine.vfld", "busmap: full load and motoring torque of the "
                   "bare engine (torque/torque.json); PT1 assumed")
        identified["files"]["vfld"] = "maps/engine.vfld"
        identified["full_load"] = _curve_flags(docs["torque"]["identified"], curve)
    grid = _read_parquet(out / "fuelmap" / "grid.parquet")
    fuel_map = None
    if grid is None or curve is None or grid.is_empty():
        why = _why(docs.get("fuelmap"), "fuel map", "no fuelmap/grid.parquet")
        if curve is None:
            why = "the fuel map needs the full-load and motoring curves, which are missing"
        missing.append({"what": "fuel map (engine.vmap, CSV grids, lookup.mat)", "why": why})
    else:
        fuel_map, extrapolated, counts["vmap"] = fuel_map_points(
            grid, curve, float(cfg["full_load_margin_nm"]))
        write_vmap(fuel_map, folder / "engine.vmap", "busmap: fuel map of the bare engine "
                   "(fuelmap/grid.parquet); extrapolated points listed in maps.json")
        identified["files"]["vmap"] = "maps/engine.vmap"
        identified["vmap_extrapolated_points"] = [
            [float(a), float(b)] for a, b in zip(fuel_map.speed_rpm[extrapolated],
                                                 fuel_map.torque_nm[extrapolated])]
    conv, conv_file, conv_src = _converter(out, docs, assumed, settings, missing, counts,
                                           identified, cfg)
    if fuel_map is not None:
        tables = lookup_tables(fuel_map, extrapolated, curve, grid, int(cfg["lookup_torque_points"]))
        identified["files"].update(_write_grids(folder, tables))
        write_lookup_mat(folder / "lookup.mat", tables, curve, conv)
        identified["files"]["mat"] = "maps/lookup.mat"
        identified["grid"] = {"speed_rpm": tables["speed_rpm"].tolist(),
                              "torque_nm": [round(v, 3) for v in tables["torque_nm"].tolist()],
                              "count": tables["count"].astype(int).tolist(),
                              "extrapolated": tables["extrapolated"].astype(int).tolist()}
    fm = (docs.get("fuelmap") or {}).get("identified") or {}
    for key in ("hull", "cv", "bsfc_min"):
        if key in fm:
            identified[key] = fm[key]
    if fuel_map is not None and curve is not None and conv_file is not None:
        bus = bus_file(out, docs, aligned, conv_file, conv_src, assumed, cfg)
        header = ("busmap: the bus identified from a recording (busmap maps).\n"
                  "Maps are relative to this file; [provenance] says where every value "
                  "comes from.")
        (out / "bus.toml").write_text(bus.text(header), encoding="utf-8")
        identified["files"]["bus"] = "bus.toml"
        identified["bus_assumed"] = sorted(k for k, v in bus.provenance.items()
                                           if v.startswith("assumed"))
        _check_bus(out / "bus.toml")
    else:
        missing.append({"what": "bus.toml", "why": "needs the fuel map, the full-load curve "
                        "and a converter: " + "; ".join(m["why"] for m in missing)})
    status = ("not_identified" if not identified["files"] else
              "partial" if missing else "ok")
    doc = stage_document(STAGE, [i for i in INPUTS if (out / i).exists()], cfg, status,
                         identified, missing, counts, [], time.perf_counter() - start)
    (folder / "maps.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return doc


def _read_parquet(path: Path) -> pl.DataFrame | None:
    if not path.is_file():
        return None
    try:
        return pl.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - any unreadable parquet is the same bad input
        raise InputError(f"not a readable parquet table: {exc}", path=path) from None


def _why(doc: dict | None, what: str, absent: str) -> str:
    if doc is None:
        return absent
    reasons = [m.get("why", "") for m in doc.get("not_identified") or []]
    return "; ".join(r for r in reasons if r) or f"{doc.get('stage', what)} status {doc.get('status')}"


def _curve(docs: dict, pt1_s: float, missing: list) -> FullLoadCurve | None:
    ident = (docs.get("torque") or {}).get("identified") or {}
    if not (isinstance(ident.get("full_load"), dict) and isinstance(ident.get("motoring"), dict)
            and ident["full_load"].get("speed_rpm") and ident["motoring"].get("speed_rpm")):
        missing.append({"what": "full-load and motoring curves (engine.vfld)",
                        "why": _why(docs.get("torque"), "torque", "no torque/torque.json")})
        return None
    return full_load_curve(ident, pt1_s)


def _curve_flags(ident: dict, curve: FullLoadCurve) -> dict:
    """Which .vfld speeds lie outside the measured (supported) range of each curve."""
    out = {}
    for name in ("full_load", "motoring"):
        lo, hi = (ident[name].get("supported_rpm") or [curve.speed_rpm.min(),
                                                       curve.speed_rpm.max()])[:2]
        out[f"{name}_extrapolated_rpm"] = [float(s) for s in curve.speed_rpm
                                           if s < lo or s > hi]
        out[f"{name}_source"] = ident[name].get("source")
    return out


def _converter(out, docs, assumed, settings, missing, counts, identified, cfg):
    """The converter file of bus.toml: identified (maps/converter.vtcc) or the assumed one
    copied beside it (so the run folder is self-contained)."""
    ident = (docs.get("converter") or {}).get("identified") or {}
    folder = out / "maps"
    if ident.get("speed_ratio"):
        source = ("identified: converter/converter.json (ETC1 SPN 161 / EEC1 SPN 190, engine "
                  "torque)")
        if ident.get("torque_ratio") is None:
            # MP1000 needs no turbine torque; μ does. Without it, the assumed converter's μ at
            # the measured speed ratios, and the file says so.
            assumed_curve = read_vtcc(settings.resolve(assumed["converter"]))
            ident = dict(ident, torque_ratio=np.interp(
                ident["speed_ratio"], assumed_curve.speed_ratio, assumed_curve.torque_ratio).tolist())
            missing.append({"what": "converter torque ratio μ(ν)", "why": _why(
                docs.get("converter"), "converter", "not identified") + "; μ is "
                + _assumed("converter") + ", MP1000 identified"})
            source = ("identified MP1000(ν) (converter/converter.json, ETC1 SPN 161 / EEC1 SPN "
                      "190, engine torque), torque ratio " + _assumed("converter"))
        overrun_mu = (float(assumed["converter_overrun_torque_ratio"]) if cfg["vtcc_overrun_rows"]
                      else None)
        curve, extra, counts["vtcc"] = converter_curve(ident, int(cfg["converter_stall_fit_bins"]),
                                                       overrun_mu)
        write_vtcc(curve, folder / "converter.vtcc", "busmap: torque converter "
                   "(converter/converter.json); rows added for VECTO's ν range in maps.json")
        identified["files"]["vtcc"] = "maps/converter.vtcc"
        identified["vtcc_extrapolated_speed_ratio"] = curve.speed_ratio[extra].tolist()
        return curve, "maps/converter.vtcc", source
    missing.append({"what": "torque converter (converter.vtcc)",
                    "why": _why(docs.get("converter"), "converter",
                                "no converter/converter.json")})
    source = settings.resolve(assumed["converter"])
    if not source.is_file():
        return None, None, ""
    shutil.copyfile(source, folder / "converter_assumed.vtcc")
    identified["converter_assumed"] = {"file": "maps/converter_assumed.vtcc",
                                       "from": _assumed("converter")}
    return (read_vtcc(folder / "converter_assumed.vtcc"), "maps/converter_assumed.vtcc",
            _assumed("converter") + " (copied into maps/)")


def _write_grids(folder: Path, tables: dict) -> dict[str, str]:
    speeds, torques, outside = tables["speed_rpm"], tables["torque_nm"], tables["outside_envelope"]
    files = {
        "fuel_map.csv": (tables["fuel_g_per_h"], "fuel rate g/h (bare engine)", outside),
        "bsfc_map.csv": (tables["bsfc_g_per_kwh"], "BSFC g/kWh (empty at P <= 0)", outside),
        "kriging_std.csv": (tables["kriging_std_g_per_h"], "Kriging standard deviation g/h",
                            outside),
        "count.csv": (tables["count"], "steady samples behind the nearest grid cell", None),
        "extrapolated.csv": (tables["extrapolated"], "1: no measurement supports the cell",
                             None)}
    for name, (table, what, blank) in files.items():
        write_grid_csv(folder / name, speeds, torques, table, what, blank)
    return {name.removesuffix(".csv"): f"maps/{name}" for name in files}


def _check_bus(path: Path) -> None:
    """bus.toml must load: a failure here is busmap's bug, said plainly."""
    from simulation.bus import load_bus

    load_bus(path)
