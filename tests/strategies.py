"""Hypothesis strategies for degenerate input to every identification stage (issue 19):

- :func:`aligned_cases` — aligned tables (aligned.parquet + aligned.json) with the real
  column set and realistic ranges, and the shapes real logs take: constant columns, NaN
  runs, all-null columns, missing optional columns, one row, a 10-second log, one gear, a
  table frozen at one value (zero variance), duplicated timestamps, time running back (a
  series' table: each bus's drive after the other, busmap fleet), collinear
  channels (singular designs), no reference torque, no EC1;
- :func:`frame_streams` — J1939 frame streams (ids, data, timestamps) for an MCAP recording:
  a window of a recorded drive or none of it, only diagnostic traffic (DM1, requests, address
  claims), messages sent as 0xFF (J1939-71 §5.1.5: not available), random payloads, frames
  out of order and repeated.

Both start from a *base* drawn on by the strategy: a slice of a real recording's aligned
table or frames (a cached ``busmap synth`` drive, tests/runcache.py), or none of it (every
channel drawn in its range), so that the shapes are those of a bus but no stage can lean on
the synthetic bus's own values. The derived columns are made from the drawn raw channels
by align's own functions (``derive``, the friction curve, the pitch correction), as align
makes them.

``STAGE_EXAMPLES``: examples per stage test under the Hypothesis profile in use
(tests/conftest.py: ``ci`` in ``make test``, ``nightly`` in ``make test-nightly``).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
import polars as pl
from hypothesis import strategies as st

from acquisition.frames import FLAG_EXTENDED, FrameBatch
from acquisition.j1939 import (PGN_ADDRESS_CLAIMED, PGN_REQUEST, PGN_TP_CM, PGN_TP_DT, make_ids,
                              split_ids)
from identification import align as A

#: Examples per stage: at least 200 in `make test`, ten times that in the nightly run.
STAGE_EXAMPLES = {"ci": 200, "nightly": 2000}[os.environ.get("HYPOTHESIS_PROFILE", "ci")]

#: The raw channels of aligned.parquet (align's CHANNELS; LFE as g/h, the pitch as sent, the
#: VW mass) with realistic ranges: the SPN's range where a city bus uses all of it, else
#: what a city bus shows (J1939-71; a 12-18 m bus).
RANGES = {
    "engine_speed_rpm": (0.0, 2600.0), "actual_torque_pct": (-125.0, 125.0),
    "engine_torque_mode": (0, 15), "friction_torque_pct": (-5.0, 40.0),
    "parasitic_loss_pct": (0.0, 15.0), "fuel_rate_g_per_h": (0.0, 80000.0),
    "input_shaft_speed_rpm": (0.0, 2600.0), "output_shaft_speed_rpm": (0.0, 3500.0),
    "lockup_engaged": (0, 1), "shift_in_process": (0, 1), "driveline_engaged": (0, 1),
    "current_gear": (-1, 6), "selected_gear": (-1, 6), "vehicle_speed_m_per_s": (0.0, 25.0),
    "brake_switch": (0, 1), "accelerator_pedal_pct": (0.0, 100.0),
    "brake_pedal_pct": (0.0, 100.0), "coolant_temp_degc": (-20.0, 110.0),
    "ambient_air_temp_degc": (-25.0, 45.0), "barometric_pressure_kpa": (70.0, 105.0),
    "fan_speed_rpm": (0.0, 3000.0), "fan_drive_state": (0, 15),
    "air_supply_pressure_kpa": (500.0, 1300.0), "latitude_deg": (-60.0, 70.0),
    "longitude_deg": (-180.0, 180.0), "altitude_m": (-50.0, 2500.0),
    "pitch_deg": (-10.0, 10.0), "navigation_speed_m_per_s": (0.0, 25.0),
    "vehicle_mass_kg": (8000.0, 30000.0),
}
STATES = {c for c, (lo, _) in RANGES.items() if isinstance(lo, int)}

#: Columns a stage must do without: older aligned tables, other tools' tables.
OPTIONAL = ("engine_known_auxiliary_torque_nm", "engine_net_torque_nm", "fan_speed_rpm",
            "fan_drive_state", "air_supply_pressure_kpa", "vehicle_mass_kg", "pitch_raw_deg",
            "navigation_speed_m_per_s", "ambient_air_temp_degc", "barometric_pressure_kpa",
            "altitude_m", "latitude_deg", "longitude_deg", "pitch_deg", "coolant_temp_degc",
            "engine_torque_mode", "selected_gear", "brake_pedal_pct")

COLUMN_SHAPES = ("constant", "zero", "nan_run", "all_nan", "random", "step")
TABLE_SHAPES = ("frozen", "one_gear", "duplicate_times", "series", "collinear",
                "standstill", "no_reference_torque", "no_ec1", "no_fuel_lag")


@dataclass
class AlignedCase:
    """An aligned table and its aligned.json, and what the strategy did to them."""

    table: pl.DataFrame
    meta: dict  # aligned.json
    shapes: dict

    def write(self, out) -> None:
        self.table.write_parquet(out / "aligned.parquet")
        (out / "aligned.json").write_text(json.dumps(self.meta, default=_plain) + "\n")

    def __repr__(self) -> str:  # what Hypothesis prints for a failing example
        return f"AlignedCase(rows={self.table.height}, shapes={self.shapes})"


def _plain(value):
    return value.item() if hasattr(value, "item") else str(value)


def base_channels(table: pl.DataFrame) -> dict[str, np.ndarray]:
    """The raw channels of an aligned table (what :data:`RANGES` names), float, NaN for null."""
    source = {"pitch_deg": "pitch_raw_deg"}
    return {c: table[source.get(c, c)].cast(pl.Float64).fill_null(np.nan).to_numpy().copy()
            for c in ("time_s", *RANGES)}


def _walk(rng: np.random.Generator, n: int, lo: float, hi: float, state: bool) -> np.ndarray:
    """A random walk held in [lo, hi] (a state channel: integer steps that hold a while)."""
    if state:
        hold = np.maximum(1, rng.integers(1, 200, size=n))
        values = rng.integers(lo, hi + 1, size=n)
        return np.repeat(values, hold)[:n].astype(float)
    steps = rng.normal(0.0, (hi - lo) / 50.0, size=n)
    return np.clip(lo + (hi - lo) * rng.random() + np.cumsum(steps), lo, hi)


@st.composite
def _column_shape(draw, n: int):
    shape = draw(st.sampled_from(COLUMN_SHAPES))
    lo = draw(st.integers(0, max(n - 1, 0)))
    hi = draw(st.integers(lo + 1, n))
    return shape, lo, hi, draw(st.floats(0.0, 1.0))


def _apply_column(x: np.ndarray, col: str, shape: tuple, rng) -> np.ndarray:
    kind, lo, hi, u = shape
    a, b = RANGES[col]
    value = a + (b - a) * u
    if col in STATES:
        value = float(round(value))
    x = x.copy()
    if kind == "constant":
        x[:] = value
    elif kind == "zero":
        x[:] = 0.0
    elif kind == "nan_run":
        x[lo:hi] = np.nan
    elif kind == "all_nan":
        x[:] = np.nan
    elif kind == "random":
        x[:] = _walk(rng, len(x), a, b, col in STATES)
    elif kind == "step":
        x[lo:] = value
    return x


@st.composite
def aligned_cases(draw, base: pl.DataFrame, base_meta: dict, assumed: dict, align_cfg: dict):
    """An :class:`AlignedCase`: a slice of ``base`` (an aligned table) or a drawn table,
    with some of its columns and the table as a whole put into degenerate shapes."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    # one row, a few, a 10-second log, up to a minute (the cost of an example grows with it)
    n = draw(st.one_of(st.just(1), st.integers(2, 30), st.just(100), st.integers(30, 600)))
    recorded = draw(st.booleans()) or draw(st.booleans())  # 3 of 4 from the recorded drive
    dt = align_cfg["dt_s"]
    if recorded:
        n = min(n, base.height)
        start = draw(st.integers(0, base.height - n))
        cols = base_channels(base.slice(start, n))
    else:
        t0 = 1.7e9 + draw(st.integers(0, 10**7)) * dt
        cols = {"time_s": t0 + dt * np.arange(n)}
        cols.update({c: _walk(rng, n, lo, hi, c in STATES) for c, (lo, hi) in RANGES.items()})
    shapes = {"recorded": recorded, "rows": n}
    corrupt = draw(st.lists(st.sampled_from(sorted(RANGES)), unique=True, max_size=8))
    for c in corrupt:
        shape = draw(_column_shape(n))
        cols[c] = _apply_column(cols[c], c, shape, rng)
        shapes[c] = shape[0]
    table_shapes = draw(st.lists(st.sampled_from(TABLE_SHAPES), unique=True, max_size=3))
    shapes["table"] = table_shapes
    _apply_table(cols, table_shapes, draw)
    meta = _meta(base_meta, table_shapes, draw)
    ref = meta["identified"]["reference_torque_nm"]["value"]
    table = _aligned_table(cols, ref, align_cfg, assumed, meta)
    if "duplicate_times" in table_shapes and table.height > 1:
        table = pl.concat([table, table.slice(0, max(1, table.height // 3))]).sort("time_s")
    if "series" in table_shapes and table.height > 2:
        table = _series_table(table, draw)
    dropped = draw(st.lists(st.sampled_from(OPTIONAL), unique=True, max_size=4))
    shapes["dropped"] = dropped
    return AlignedCase(table.drop(dropped), meta, shapes)


def _series_table(table: pl.DataFrame, draw) -> pl.DataFrame:
    """The table cut in two or three drives laid over one another in time, one after the
    other, as busmap fleet writes a series' aligned table (each bus's rows together)."""
    cuts = sorted(draw(st.lists(st.integers(1, table.height - 1), unique=True, min_size=1,
                                max_size=2)))
    pieces = [table.slice(a, b - a) for a, b in zip([0, *cuts], [*cuts, table.height])]
    t0 = table["time_s"][0]
    shifted = [p.with_columns(pl.col("time_s") - (p["time_s"][0] - t0)
                              + draw(st.sampled_from([0.0, 0.05, 3.0]))) for p in pieces]
    return pl.concat(shifted)


def _apply_table(cols: dict, shapes: list[str], draw) -> None:
    """Whole-table shapes on the raw channels (in place)."""
    if "frozen" in shapes:  # zero variance: every channel held at its first finite value
        for c, x in cols.items():
            if c != "time_s":
                finite = x[np.isfinite(x)]
                x[:] = finite[0] if finite.size else np.nan
    if "one_gear" in shapes:
        gear = float(draw(st.integers(1, 6)))
        cols["current_gear"][:] = gear
        cols["selected_gear"][:] = gear
    if "collinear" in shapes:  # a singular design: every speed one multiple of another
        cols["input_shaft_speed_rpm"] = cols["engine_speed_rpm"].copy()
        cols["output_shaft_speed_rpm"] = cols["engine_speed_rpm"] / 2.0
        cols["vehicle_speed_m_per_s"] = cols["engine_speed_rpm"] / 200.0
        cols["fuel_rate_g_per_h"] = 10.0 * cols["engine_speed_rpm"]
        cols["pitch_deg"] = np.zeros_like(cols["pitch_deg"])
    if "standstill" in shapes:
        for c in ("vehicle_speed_m_per_s", "output_shaft_speed_rpm", "navigation_speed_m_per_s"):
            cols[c][:] = 0.0


def _meta(base_meta: dict, shapes: list[str], draw) -> dict:
    """aligned.json: the base's, less what the shapes take away."""
    ident = json.loads(json.dumps(base_meta["identified"]))
    if "no_reference_torque" in shapes:
        ident["reference_torque_nm"] = {"value": None, "source": None}
    if "no_ec1" in shapes or "no_reference_torque" in shapes:
        ident["ec1"] = None
        ident["engine_inertia_kg_m2"] = None
    if "no_fuel_lag" in shapes:
        ident["fuel_lag"] = {k: None for k in ident["fuel_lag"]}
    return {"stage": "align", "version": 1, "inputs": [], "settings": {},
            "status": "partial" if shapes else "ok", "identified": ident,
            "not_identified": [], "counts": base_meta.get("counts", {}), "plots": [],
            "elapsed_s": 0.0}


def _aligned_table(cols: dict, ref_nm, cfg: dict, assumed: dict, meta: dict) -> pl.DataFrame:
    """aligned.parquet from raw channels, as :func:`identification.align.align` makes it."""
    raw = dict(cols)
    fuel = raw.pop("fuel_rate_g_per_h")
    mass = raw.pop("vehicle_mass_kg")
    friction_cfg = cfg["friction"]
    friction = A.FrictionCurve(friction_cfg["degree"], friction_cfg["min_samples"])
    if ref_nm:
        friction.fit(A.friction_bins(raw["engine_speed_rpm"],
                                     A.reported_friction_nm(raw, ref_nm), friction_cfg["bin_rpm"]))
    raw.update(A.derive(raw, ref_nm, cfg, assumed, friction))
    share = A.correct_pitch(raw, cfg["pitch_acceleration"])
    raw.update(fuel_rate_raw_g_per_h=fuel, fuel_rate_g_per_h=fuel, vehicle_mass_kg=mass)
    meta["identified"].update(friction=friction.summary(), pitch_acceleration_share=share,
                              time_span_s=[float(np.nanmin(cols["time_s"])),
                                           float(np.nanmax(cols["time_s"]))])
    return A._to_frame(raw)


# ---- (b) frame streams -----------------------------------------------------------------------
PGN_DM1 = 65226  # J1939-73 active diagnostic trouble codes
PGN_DM2 = 65227  # previously active DTCs


@dataclass
class FrameCase:
    batch: FrameBatch
    shapes: dict

    def __repr__(self) -> str:
        return f"FrameCase(frames={len(self.batch)}, shapes={self.shapes})"


def _pgns(ids: np.ndarray) -> np.ndarray:
    return np.asarray(split_ids(ids).pgn, np.int64)


def diagnostic_frames(rng, t0_ns: int, seconds: float, sources: list[int]) -> FrameBatch:
    """Only diagnostic and network-management traffic (J1939-73 DM1/DM2 once a second per
    ECU, J1939-81 address claims, J1939-21 requests, DM1 with two DTCs over a BAM): a bus
    whose logger heard no signal message."""
    rows = []
    for k in range(max(1, int(seconds))):
        t = t0_ns + k * 1_000_000_000
        for j, sa in enumerate(sources):
            dtc = rng.integers(0, 256, 4)
            rows.append((t + j * 1_000_000, int(make_ids(6, PGN_DM1, sa)),
                         [0x00, 0xFF, *dtc, 0xFF, 0xFF]))
            rows.append((t + j * 1_000_000 + 300_000, int(make_ids(6, PGN_DM2, sa)), [0xFF] * 8))
        if k % 5 == 0:
            rows.append((t + 500_000_000, int(make_ids(6, PGN_REQUEST, 0xF9, 0x00)),
                         [0xEE, 0xEE, 0x00, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF]))
            for sa in sources:
                rows.append((t + 510_000_000 + sa, int(make_ids(6, PGN_ADDRESS_CLAIMED, sa)),
                             list(rng.integers(0, 256, 8))))
            bam = int(make_ids(7, PGN_TP_CM, sources[0]))
            rows.append((t + 600_000_000, bam, [0x20, 14, 0, 2, 0xFF, 0xCA, 0xFE, 0x00]))
            for seq in (1, 2):
                rows.append((t + 600_000_000 + seq * 50_000_000, int(make_ids(7, PGN_TP_DT, sources[0])),
                             [seq, *rng.integers(0, 256, 7)]))
    rows.sort(key=lambda r: r[0])
    n = len(rows)
    return FrameBatch(np.array([r[0] for r in rows], np.int64),
                      np.array([r[1] for r in rows], np.uint32), np.full(n, FLAG_EXTENDED, np.uint8),
                      np.full(n, 8, np.uint8), np.array([r[2] for r in rows], np.uint8),
                      np.zeros(n, np.int16), ["can0"])


@st.composite
def frame_streams(draw, base: FrameBatch):
    """A :class:`FrameCase`: a window of ``base`` (a recorded bus) or only diagnostics,
    with messages dropped, sent as 0xFF or as random bytes, frames repeated, out of order."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    t = base.timestamp_ns
    seconds = draw(st.sampled_from([0.05, 1.0, 10.0, 30.0]))
    start = t[0] + int(draw(st.floats(0.0, 1.0)) * max(0, t[-1] - t[0] - seconds * 1e9))
    window = (t >= start) & (t < start + int(seconds * 1e9))
    shapes = {"seconds": seconds}
    pgns = _pgns(base.arbitration_id)
    known = sorted(set(pgns[window].tolist()))
    keep = draw(st.sampled_from(["all", "some", "none"]))
    shapes["keep"] = keep
    if keep == "some":
        kept = draw(st.lists(st.sampled_from(known), unique=True, min_size=1)) if known else []
        window &= np.isin(pgns, kept)
        shapes["kept"] = kept
    elif keep == "none":
        window[:] = False
    batch = base.take(window)
    batch = FrameBatch(batch.timestamp_ns.copy(), batch.arbitration_id.copy(), batch.flags.copy(),
                       batch.length.copy(), batch.data.copy(), batch.bus.copy(), list(batch.buses))
    p = _pgns(batch.arbitration_id)
    if known:
        ff = draw(st.lists(st.sampled_from(known), unique=True, max_size=4))
        batch.data[np.isin(p, ff)] = 0xFF  # every signal "not available"
        noise = draw(st.lists(st.sampled_from(known), unique=True, max_size=2))
        hit = np.isin(p, noise)
        batch.data[hit] = rng.integers(0, 256, (int(hit.sum()), batch.width), dtype=np.uint8)
        shapes.update(ff=ff, random=noise)
    if keep == "none" or draw(st.booleans()):
        sources = draw(st.lists(st.integers(0, 0xFD), unique=True, min_size=1, max_size=4))
        diag = diagnostic_frames(rng, int(start), seconds, sources)
        batch = _merge(batch, diag)
        shapes["diagnostics"] = len(diag)
    if len(batch) > 1:
        batch = _disorder(batch, draw, rng, shapes)
    return FrameCase(batch, shapes)


def _merge(a: FrameBatch, b: FrameBatch) -> FrameBatch:
    width = max(a.width, b.width)
    a, b = a.with_width(width), b.with_width(width)
    order = np.argsort(np.r_[a.timestamp_ns, b.timestamp_ns], kind="stable")
    cat = lambda x, y: np.concatenate([x, y])[order]
    return FrameBatch(cat(a.timestamp_ns, b.timestamp_ns), cat(a.arbitration_id, b.arbitration_id),
                      cat(a.flags, b.flags), cat(a.length, b.length), cat(a.data, b.data),
                      cat(a.bus, b.bus), list(a.buses))


def _disorder(batch: FrameBatch, draw, rng, shapes: dict) -> FrameBatch:
    """Frames repeated exactly (a logger writing a block twice), at one time with other data,
    out of time order (a logger's clock stepped back)."""
    n = len(batch)
    kinds = draw(st.lists(st.sampled_from(["repeat", "same_time", "backwards"]), unique=True,
                          max_size=3))
    shapes["disorder"] = kinds
    ts = batch.timestamp_ns.copy()
    index = np.arange(n)
    if "repeat" in kinds:
        lo = int(rng.integers(0, n))
        index = np.r_[index, np.arange(lo, min(n, lo + 50))]
    if "backwards" in kinds:
        lo = int(rng.integers(0, n))
        ts[lo:] -= int(draw(st.sampled_from([1_000_000, 500_000_000, 5_000_000_000])))
    out = FrameBatch(ts[index], batch.arbitration_id[index], batch.flags[index],
                     batch.length[index], batch.data[index].copy(), batch.bus[index], list(batch.buses))
    if "same_time" in kinds:
        k = rng.integers(1, n, size=min(20, n - 1))
        out.timestamp_ns[k] = out.timestamp_ns[k - 1]
    return out
