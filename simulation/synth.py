"""The synthetic bus: a simulated drive turned into the J1939 frames a logger would record.

:func:`synthesize` takes the result of :func:`simulation.vehicle.simulate` (one row per
0.1 s step) and the route it was driven on, and for every message of the bus

1. lays out its send times at its J1939 rate with a random phase and scheduler jitter;
2. takes the physical values at those times from the simulation (``np.interp``; states
   such as the gear are held, not interpolated);
3. adds what a real bus adds: sensor noise (``[synth.sensor_noise]``), the lag and averaging of
   the fuel-rate signal, GPS error (a Gauss–Markov walk plus white noise, in metres), and
   rare outliers and "not available" values on chosen signals, all counted;
4. encodes them with :mod:`simulation.j1939_encode`, which quantises to the SPN
   resolution exactly as cantools would.

What the engine controller reports follows SAE J1939-71: actual engine torque (SPN 513)
is the *indicated* torque in % of the reference torque (SPN 544, sent in EC1); nominal
friction (SPN 514) is the engine's own friction plus the auxiliaries the controller knows
of. An auxiliary it does not know (the fan, the A/C: ``[auxiliaries] known`` of the bus)
therefore shows in SPN 513 and not in SPN 514 — the gap identification has to explain.

Besides the periodic traffic the bus carries Address Claimed (J1939-81) from every ECU at
the start, EC1 every 5 s as a BAM (J1939-21 §5.10.3), traffic busmap's DBC does not know
(a proprietary PGN, DM1), and a node that sends only "not available".

What differs from bus to bus comes from the bus file's ``[synth]`` table over pipeline.toml's
``[synth]`` (:func:`bus_config`): source addresses, message periods (``periods_s``), axle
load shares, EC1's reference torque and the basis of its torque-curve points (``ec1_basis``,
:func:`ec1_values`; ``ec1_override`` sends chosen EC1 fields as given, impossible ones too).
The sensors and conventions of :data:`SENSOR_SYNTH_KEYS` too: SPN 4154 sent or not, the
LFE lag, averaging and step, the GPS error, per-signal noise, a VDS pitch that also reads
a/g (an accelerometer's, :func:`pitch_reading_deg`), and what the ECUs never send (``omit``,
e.g. SPN 2978). ``omit`` (``busmap synth --omit``) leaves whole messages out, or single
signals (sent as "not available"); all of it is in truth.json. :mod:`simulation.random_bus`
draws all of these for a random truth bus.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from acquisition.frames import FLAG_EXTENDED, FrameBatch
from acquisition.j1939 import (PGN_ADDRESS_CLAIMED, PGN_TP_CM, PGN_TP_DT,
                               PGN_VEHICLE_IDENTIFICATION, make_ids)
from acquisition.transport import bam_packets
from simulation.auxiliaries import fan_speed_rpm
from simulation.j1939_encode import DatabaseEncoder, MessageEncoder
from simulation.route import Route

REPO = Path(__file__).resolve().parents[1]
DBC_PATH = REPO / "dbc" / "j1939.dbc"

#: (message, sender key in [synth]) in the order they are laid out; their periods are
#: ``[synth.periods_s]`` (J1939-71's rates), a bus file's ``[synth.periods_s]`` overrides.
SCHEDULE = (
    ("EEC1", "engine_sa"), ("ETC1", "transmission_sa"), ("EEC2", "engine_sa"),
    ("LFE", "engine_sa"), ("CCVS", "cab_sa"), ("ETC2", "transmission_sa"),
    ("EBC1", "brakes_sa"), ("EEC3", "engine_sa"), ("AMB", "engine_sa"), ("ET1", "engine_sa"),
    ("FD", "engine_sa"), ("VW", "body_sa"), ("VP", "navigation_sa"), ("VDS", "navigation_sa"),
    ("AIR1", "brakes_sa"),
)
#: Messages ``omit`` may leave out: the periodic ones and EC1 (its BAM).
OMITTABLE = tuple(m for m, _ in SCHEDULE) + ("EC1",)
#: J1939-81 NAME function of each sender (industry group 0, global functions 0–127 and a
#: proprietary one ≥ 128 for the unknown node); busmap's assumption of a plausible bus.
NAME_FUNCTIONS = {"engine_sa": 0, "transmission_sa": 3, "brakes_sa": 9, "cab_sa": 23,
                  "navigation_sa": 28, "body_sa": 47, "unrelated_sa": 130, "silent_sa": 0}
#: EC1 (PGN 65251) is 39 bytes, sent as a BAM in 6 TP.DT packets (J1939-21 §5.10.3).
EC1_PGN = 65251
TP_CM_BAM = 32
#: A proprietary-B PGN (J1939-21 §5.4.6; 0xFF00–0xFFFF) that busmap's DBC does not know.
PROPRIETARY_PGN = 0xFF12
UNRELATED_PERIOD_S = 0.5
#: DM1, active diagnostic trouble codes (J1939-73 §5.7.1), once a second from the engine:
#: lamps off and "no DTC" (SPN 0, FMI 0, count 0), unused bytes 0xFF. Not in busmap's DBC.
DM1_PGN, DM1_PERIOD_S = 65226, 1.0
DM1_NO_FAULT = bytes([0x00, 0xFF, 0x00, 0x00, 0x00, 0x00, 0xFF, 0xFF])
SILENT_MESSAGE, SILENT_PERIOD_S = "ET1", 1.0
#: Earliest time of the periodic traffic (after the address claims), s.
FIRST_FRAME_S = 0.3
#: J1939 SPN 976/977 fan drive state: 0 fan off, 1 "engine system – general" (on for cooling).
FAN_OFF, FAN_ON_COOLING = 0, 1
#: A shift counts as "in process" (SPN 574) this long after the gear changed, s.
SHIFT_DURATION_S = 0.6
#: The bus file's ``[synth]`` numbers (≥ 0) over pipeline.toml's of the same name: the LFE
#: fuel-rate lag, averaging window and the ECU's own step (``fuel_rate_step_l_per_h``, 0:
#: none), the GPS error, and ``pitch_accel_factor`` (VDS pitch = grade angle + this × a/g:
#: an accelerometer's pitch, :func:`pitch_reading_deg`).
SENSOR_NUMBERS = ("fuel_lag_s", "fuel_average_s", "fuel_rate_step_l_per_h", "gps_sigma_m",
                  "gps_correlation_s", "gps_white_m", "gps_altitude_factor",
                  "gps_speed_sigma_km_per_h", "pitch_accel_factor")
#: Sensors and ECU conventions a bus file's ``[synth]`` may set: :data:`SENSOR_NUMBERS`,
#: ``high_resolution_torque`` (EEC1 SPN 4154 sent), ``omit`` (messages or MESSAGE.signal
#: its ECUs never send, e.g. EEC3 SPN 2978 ``EEC3.est_parasitic_loss_pct``: joined to
#: ``busmap synth --omit``) and ``sensor_noise`` {MESSAGE.signal: σ} over
#: ``[synth.sensor_noise]``.
SENSOR_SYNTH_KEYS = (*SENSOR_NUMBERS, "high_resolution_torque", "omit", "sensor_noise")
#: What a bus file's ``[synth]`` table may set (over pipeline.toml ``[synth]``):
#: the source addresses, ``periods_s`` {message: s}, ``axle_load_shares`` (one per axle,
#: front to back), ``reference_torque_nm`` (EC1 SPN 544; default the full-load maximum),
#: ``ec1_basis`` (:data:`EC1_BASES`: what EC1's percent-torque points count, default
#: "brake") and ``ec1_override`` {EC1 field: value} (:func:`ec1_values`: sent as given, to
#: put an impossible EC1 on the bus for tests).
#: Besides, the sensors and ECU conventions of :data:`SENSOR_SYNTH_KEYS`.
BUS_SYNTH_KEYS = (*NAME_FUNCTIONS, "periods_s", "axle_load_shares", "reference_torque_nm",
                  "ec1_basis", "ec1_override", *SENSOR_SYNTH_KEYS)
#: EC1 torque-curve bases (:func:`ec1_values`): "brake", the bare engine's full load (what
#: many ECUs send, and busmap's buses by default); "indicated", full load + friction, as
#: J1939-71 defines EC1 ("the speed dependent available indicated torque", like SPN 513).
EC1_BASES = ("brake", "indicated")
#: The EC1 fields :func:`ec1_values` fills (DBC signal names of PGN 65251), which
#: ``ec1_override`` may set.
EC1_FIELDS = ("idle_speed_rpm", "idle_torque_pct", "point2_speed_rpm", "point2_torque_pct",
              "point3_speed_rpm", "point3_torque_pct", "point4_speed_rpm", "point4_torque_pct",
              "point5_speed_rpm", "point5_torque_pct", "point6_speed_rpm",
              "endspeed_governor_gain", "reference_engine_torque_nm",
              "engine_moment_of_inertia_kgm2", "default_torque_limit_nm")


def bus_synth_overrides(table: dict, path=None) -> dict:
    """A bus file's ``[synth]`` table, checked: known keys, addresses 0–253, periods > 0 of
    known messages, axle shares summing to 1; an :class:`InputError` names the file."""
    from acquisition.errors import InputError

    unknown = sorted(set(table) - set(BUS_SYNTH_KEYS))
    if unknown:
        raise InputError(f"[synth] has unknown key(s) {', '.join(unknown)}; known: "
                         f"{', '.join(BUS_SYNTH_KEYS)}", path=path)
    for key in NAME_FUNCTIONS:
        if key in table and not (isinstance(table[key], int) and 0 <= table[key] <= 253):
            raise InputError(f"[synth] {key} = {table[key]!r}: a source address is 0-253",
                             path=path)
    periods = table.get("periods_s", {})
    if not isinstance(periods, dict):
        raise InputError("[synth] periods_s must be a table {message = seconds}", path=path)
    messages = [m for m, _ in SCHEDULE]
    for msg, period in periods.items():
        if msg not in messages:
            raise InputError(f"[synth.periods_s] unknown message {msg!r}; known: "
                             f"{', '.join(messages)}", path=path)
        if not (isinstance(period, (int, float)) and period > 0):
            raise InputError(f"[synth.periods_s] {msg} = {period!r}: a period is > 0 s", path=path)
    shares = table.get("axle_load_shares")
    if shares is not None and (not shares or abs(sum(shares) - 1.0) > 1e-6
                               or min(shares) <= 0):
        raise InputError(f"[synth] axle_load_shares {shares!r}: positive shares summing to 1",
                         path=path)
    ref = table.get("reference_torque_nm")
    if ref is not None and not (isinstance(ref, (int, float)) and ref > 0):
        raise InputError(f"[synth] reference_torque_nm = {ref!r}: must be > 0 N m", path=path)
    basis = table.get("ec1_basis")
    if basis is not None and basis not in EC1_BASES:
        raise InputError(f"[synth] ec1_basis = {basis!r}: one of {', '.join(EC1_BASES)}",
                         path=path)
    over = table.get("ec1_override", {})
    if not isinstance(over, dict):
        raise InputError("[synth] ec1_override must be a table {EC1 field = value}", path=path)
    for key, value in over.items():
        if key not in EC1_FIELDS:
            raise InputError(f"[synth.ec1_override] unknown EC1 field {key!r}; known: "
                             f"{', '.join(EC1_FIELDS)}", path=path)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"[synth.ec1_override] {key} = {value!r}: must be a number",
                             path=path)
    _check_sensor_overrides(table, path)
    return dict(table)


def _check_sensor_overrides(table: dict, path=None) -> None:
    """:data:`SENSOR_SYNTH_KEYS` of a bus file's ``[synth]``, checked (InputError)."""
    from acquisition.errors import BusmapError, InputError

    for key in SENSOR_NUMBERS:
        value = table.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                  or value < 0):
            raise InputError(f"[synth] {key} = {value!r}: must be a number >= 0", path=path)
    hires = table.get("high_resolution_torque")
    if hires is not None and not isinstance(hires, bool):
        raise InputError(f"[synth] high_resolution_torque = {hires!r}: true or false", path=path)
    noise = table.get("sensor_noise", {})
    if not isinstance(noise, dict) or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0 for v in noise.values()):
        raise InputError("[synth] sensor_noise must be a table {\"MESSAGE.signal\" = sigma >= 0}",
                         path=path)
    omit = table.get("omit", [])
    if not isinstance(omit, list):
        raise InputError(f"[synth] omit = {omit!r}: a list of messages or MESSAGE.signal",
                         path=path)
    try:
        parse_omit(omit)
        if any("." not in key for key in noise):
            raise BusmapError("[synth.sensor_noise] keys are MESSAGE.signal")
        parse_omit(list(noise))
    except BusmapError as exc:
        raise InputError(str(exc).replace("--omit: ", "[synth] "), path=path) from None


def bus_config(cfg: dict, bus) -> dict:
    """pipeline.toml's ``[synth]`` (``cfg``) with the bus file's ``[synth]`` over it (the
    ``periods_s`` table merged message by message, ``sensor_noise`` into ``noise_sigma``
    signal by signal)."""
    over = dict(getattr(bus, "synth", {}) or {})
    merged = {**cfg, **over}
    merged["periods_s"] = {**cfg["periods_s"], **over.get("periods_s", {})}
    merged["noise_sigma"] = {**cfg.get("noise_sigma", {}), **over.get("sensor_noise", {})}
    return merged


@functools.lru_cache(maxsize=1)
def _omittable_signals() -> dict[str, frozenset[str]]:
    """The DBC signals of the :data:`OMITTABLE` messages, read once per process: every
    bus file loaded checks its ``omit`` against them."""
    return {m: frozenset(enc.signals) for m, enc in DatabaseEncoder(DBC_PATH).messages.items()
            if m in OMITTABLE}


def parse_omit(text, known_signals: dict[str, set[str]] | None = None) -> set[str]:
    """``'VW,EC1,VDS.pitch_deg'`` -> {'VW', 'EC1', 'VDS.pitch_deg'}: whole messages (of
    :data:`OMITTABLE`) or ``MESSAGE.signal`` (a DBC signal of one of them); a list is taken
    as it is. Raises :class:`BusmapError` naming what is unknown."""
    from acquisition.errors import BusmapError

    if text is None:
        return set()
    items = ({str(x).strip() for x in text} if isinstance(text, (list, tuple, set))
             else {x.strip() for x in str(text).split(",") if x.strip()})
    if not items:  # nothing to check against the DBC (loading it is 0.13 s)
        return items
    if known_signals is None:
        known_signals = _omittable_signals()
    bad = []
    for item in items:
        msg, _, sig = item.partition(".")
        if msg not in OMITTABLE or (sig and sig not in known_signals.get(msg, set())):
            bad.append(item)
    if bad:
        raise BusmapError(f"--omit: unknown message or signal {', '.join(sorted(bad))}; messages: "
                          f"{', '.join(OMITTABLE)} (or MESSAGE.signal with a DBC signal name)")
    return items


def fuel_signal_delay_s(lag_s: float, average_s: float, step_s: float = 0.01) -> float:
    """Mean delay of the LFE fuel-rate signal behind the true fuel rate, s: the group delay
    at zero frequency of the two filters of :func:`fuel_rate_signal` on its ``step_s``
    grid — the first-order lag y[k] = a y[k−1] + (1 − a) x[k], a = exp(−dt/τ), delays by
    a·dt/(1 − a) (≈ τ − dt/2), the causal moving average over W = round(w/dt) samples by
    (W − 1)·dt/2 (≈ w/2). Total ≈ τ + w/2 (Oppenheim & Schafer, *Discrete-Time Signal
    Processing*, 3rd ed., §5.1.2: group delay)."""
    lag = 0.0
    if lag_s > 0:
        a = math.exp(-step_s / lag_s)
        lag = a * step_s / (1.0 - a)
    window = max(1, int(round(average_s / step_s)))
    return lag + (window - 1) * step_s / 2.0

@dataclass
class Synthesis:
    """The frames and what was put into them.

    ``frames`` are time-ordered; ``truth[msg]`` holds the frame times (``time_s``) and the
    true physical value of each signal at those times *before* noise and faults (for the
    fuel rate: after the signal's lag and averaging, which is part of the signal);
    ``faults[msg.signal] = {"outlier": frame indices, "not_available": frame indices}``
    (indices into that message's frames from its main sender).
    """

    frames: FrameBatch
    truth: dict = field(default_factory=dict)
    faults: dict = field(default_factory=dict)
    frames_per_message: dict = field(default_factory=dict)
    silent_frames: int = 0
    ec1: dict = field(default_factory=dict)
    reference_torque_nm: float = 0.0
    attacks: list = field(default_factory=list)  # simulation.attacks.inject's truth entries


class _Frames:
    """Collects frames message by message; :meth:`batch` sorts them by time."""

    def __init__(self, start_ns: int, resolution_ns: int) -> None:
        self.start_ns, self.resolution_ns = int(start_ns), int(resolution_ns)
        self.ts, self.ids, self.data = [], [], []

    def quantise(self, times_s: np.ndarray) -> np.ndarray:
        """Times rounded to the logger's resolution, s from the start."""
        ticks = np.rint(np.asarray(times_s) * 1e9 / self.resolution_ns)
        return ticks * self.resolution_ns / 1e9

    def add(self, times_s, pgn: int, sa: int, payloads: np.ndarray, priority: int = 6) -> None:
        n = len(times_s)
        self.ts.append(self.start_ns + np.rint(np.asarray(times_s) * 1e9).astype(np.int64))
        self.ids.append(make_ids(np.full(n, priority), np.full(n, pgn), np.full(n, sa)))
        self.data.append(np.asarray(payloads, np.uint8).reshape(n, 8))

    def batch(self) -> FrameBatch:
        ts = np.concatenate(self.ts)
        order = np.argsort(ts, kind="stable")
        n = len(ts)
        return FrameBatch(ts[order], np.concatenate(self.ids)[order],
                          np.full(n, FLAG_EXTENDED, np.uint8), np.full(n, 8, np.uint8),
                          np.concatenate(self.data)[order], np.zeros(n, np.int16), ["can0"])


#: Columns of a simulation row that act over its whole step (the torques, the driver's
#: commands, the fuel they burn): their instant is the step's midpoint.
OVER_THE_STEP = ("engine_indicated_torque_nm", "engine_friction_torque_nm",
                 "aux_known_torque_nm", "pedal", "brake", "fuel_rate_l_per_h")


def sample_times_s(sim, mode: str) -> dict[str, np.ndarray]:
    """The instant each simulation column's row value belongs to, s (``mode`` as
    :func:`simulation.vehicle.simulate`'s; the backward mode's rows are all at t_i).

    The forward mode steps the vehicle explicitly: row i holds the speed at the step's
    start, and what acts over [t_i, t_i+1] — torques, commands, fuel — belongs to its
    midpoint, as does the engine's operating point with the converter open (implicit
    midpoint rule; locked, the engine turns with the turbine at the start speed). A real
    bus's signals are one continuous motion sampled at the send instants, so each value is
    placed at its own instant. Sampling every column at t_i instead put the torque half a
    step off the acceleration it causes (J·ω̈·Δt/2, m·ȧ·Δt/2), a bias no recording has."""
    t = sim["time_s"].to_numpy().astype(float)
    if mode != "forward":
        return {}
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2] if len(t) > 1 else 0.1))
    times = {c: t + dt / 2.0 for c in OVER_THE_STEP if c in sim.columns}
    if "lockup" in sim.columns:
        # np.interp needs non-decreasing instants: a locked row after an open one may share
        # an instant with it, never cross.
        open_ = 1.0 - sim["lockup"].to_numpy().astype(float)
        for c in ("engine_speed_rpm", "turbine_speed_rpm"):
            times[c] = t + dt / 2.0 * open_
    return times


class _Sampler:
    """Simulation columns at arbitrary times: linear for quantities (each at its own instant,
    :func:`sample_times_s`), held for states."""

    def __init__(self, sim, extra: dict[str, np.ndarray] | None = None,
                 mode: str = "forward") -> None:
        self.t = sim["time_s"].to_numpy()
        self.cols = {c: sim[c].to_numpy() for c in sim.columns}
        self.cols.update(extra or {})
        self.times = sample_times_s(sim, mode)

    def lin(self, name: str, times: np.ndarray) -> np.ndarray:
        return np.interp(times, self.times.get(name, self.t), self.cols[name].astype(float))

    def hold(self, name: str, times: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(self.t, times, side="right") - 1, 0, len(self.t) - 1)
        return self.cols[name][k]


# ---- the engine's own data (EC1) -----------------------------------------------------------
def reference_torque_nm(bus) -> float:
    """SPN 544 engine reference torque: the bus file's ``[synth] reference_torque_nm`` if it
    sets one (an engine's reference torque need not be its maximum), else the engine's
    maximum torque, rounded to 1 N m."""
    given = (getattr(bus, "synth", {}) or {}).get("reference_torque_nm")
    if given is not None:
        return float(given)
    return float(round(float(np.max(bus.engine.full_load.full_load_torque_nm))))


def ec1_basis(bus) -> str:
    """What EC1's percent-torque points count (:data:`EC1_BASES`): the bus file's
    ``[synth] ec1_basis``, else "brake"."""
    return str((getattr(bus, "synth", {}) or {}).get("ec1_basis", "brake"))


def ec1_values(bus) -> dict[str, float]:
    """EC1 (J1939-71 PGN 65251) from the engine's full-load curve, physical units.

    Point 1 is low idle, point 2 high idle (the governor's cut-off), points 3–5 the
    start and end of the torque plateau and the rated (maximum power) speed, point 6 the
    speed where the endspeed governor takes over (rated), its gain the droop's slope in
    %/rpm. Fields the truth has no value for stay "not available".

    The percent torques (SPN 539–543, % of SPN 544) follow the bus file's ``[synth]
    ec1_basis`` (:func:`ec1_basis`): "brake" (default), the bare engine's full-load torque
    T_fl(n), 0 % at high idle; "indicated", as J1939-71 defines EC1 and SPN 513,
    T_fl(n) + T_f(n) with T_f = −(the truth's motoring curve), the bare engine's friction
    as SPN 514 − SPN 2978 counts it (:func:`message_values` EEC3: SPN 514 = T_f + the
    auxiliaries the controller knows of, SPN 2978 those auxiliaries alone), so that at high
    idle the point is T_f there, not 0. ``[synth] ec1_override`` {field: value} then
    replaces fields as given (e.g. ``point3_torque_pct = -10``: an impossible EC1).
    """
    fl = bus.engine.full_load
    n, t = fl.speed_rpm, fl.full_load_torque_nm
    ref = reference_torque_nm(bus)
    plateau = np.flatnonzero(t >= 0.995 * t.max())
    power = t * n
    rated = float(n[np.flatnonzero(power >= 0.999 * power.max())[-1]])  # end of the power plateau
    cutoff = float(n[np.flatnonzero(t > 0)[-1] + 1]) if t[-1] <= 0 else float(n[-1])
    indicated = ec1_basis(bus) == "indicated"
    if indicated:
        t = t - fl.motoring_torque_nm  # + friction (the motoring torque is negative)
    pct = lambda speed: float(np.interp(speed, n, t)) / ref * 100.0  # noqa: E731
    high_idle_pct = pct(cutoff) if indicated else 0.0
    gain = (pct(rated) - high_idle_pct) / max(cutoff - rated, 1.0)
    idle = bus.engine.idle_speed_rpm
    values = {"idle_speed_rpm": idle, "idle_torque_pct": pct(idle),
              "point2_speed_rpm": cutoff, "point2_torque_pct": high_idle_pct,
              "point3_speed_rpm": float(n[plateau[0]]), "point3_torque_pct": pct(n[plateau[0]]),
              "point4_speed_rpm": float(n[plateau[-1]]), "point4_torque_pct": pct(n[plateau[-1]]),
              "point5_speed_rpm": rated, "point5_torque_pct": pct(rated),
              "point6_speed_rpm": rated, "endspeed_governor_gain": gain,
              "reference_engine_torque_nm": ref,
              "engine_moment_of_inertia_kgm2": bus.engine.inertia_kg_m2,
              "default_torque_limit_nm": ref}
    over = (getattr(bus, "synth", {}) or {}).get("ec1_override") or {}
    values.update({k: float(v) for k, v in over.items()})
    return values


# ---- signal dynamics and noise -------------------------------------------------------------
def first_order_lag(x: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """y' = (x − y)/τ, exact for x held over each step, starting at y = x[0]."""
    from scipy.signal import lfilter

    if tau_s <= 0:
        return np.asarray(x, float).copy()
    a = math.exp(-dt_s / tau_s)
    y, _ = lfilter([1 - a], [1, -a], x, zi=[a * x[0]])
    return y


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` samples (causal; shorter at the start)."""
    if window <= 1:
        return np.asarray(x, float).copy()
    c = np.concatenate(([0.0], np.cumsum(x)))
    k = np.arange(1, len(x) + 1)
    lo = np.maximum(k - window, 0)
    return (c[k] - c[lo]) / (k - lo)


def fuel_rate_signal(time_s: np.ndarray, fuel_l_per_h: np.ndarray, lag_s: float,
                     average_s: float, step_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The ECU's fuel-rate signal (SPN 183): the true rate through a first-order lag and a
    moving average, on a ``step_s`` grid; returns (grid times s, L/h). Both filters have
    unit gain: over a drive that ends where it began (idle) the total fuel is unchanged;
    otherwise it differs by at most (lag + average/2) × the change of the rate."""
    grid = np.arange(time_s[0], time_s[-1] + step_s / 2, step_s)
    x = np.interp(grid, time_s, fuel_l_per_h)
    y = moving_average(first_order_lag(x, step_s, lag_s), max(1, int(round(average_s / step_s))))
    return grid, y


def gauss_markov(n: int, dt_s: float, sigma: float, tau_s: float, rng) -> np.ndarray:
    """A first-order Gauss–Markov sequence (stationary, std ``sigma``, correlation ``tau_s``)."""
    from scipy.signal import lfilter

    a = math.exp(-dt_s / tau_s)
    w = rng.normal(0.0, sigma * math.sqrt(1 - a * a), n)
    y, _ = lfilter([1.0], [1.0, -a], w, zi=[a * rng.normal(0.0, sigma)])
    return y


# ---- messages ------------------------------------------------------------------------------
def _pct(torque_nm, ref: float) -> np.ndarray:
    return np.asarray(torque_nm, float) / ref * 100.0


def message_values(name: str, t: np.ndarray, s: _Sampler, bus, route: Route, ctx: dict) -> dict:
    """True physical values (DBC signal names) of message ``name`` at times ``t``."""
    ref = ctx["reference_torque_nm"]
    n_eng = s.lin("engine_speed_rpm", t)
    v = s.lin("speed_m_per_s", t)
    if name == "EEC1":
        pct = _pct(s.lin("engine_indicated_torque_nm", t), ref)
        mode = np.where(s.lin("pedal", t) > 0, 1, 0)  # SPN 899: 1 pedal, 0 idle governor
        return {"raw:engine_torque_mode": mode, "driver_demand_torque_pct": pct,
                "actual_engine_torque_pct": pct, "engine_speed_rpm": n_eng,
                "raw:engine_starter_mode": np.zeros(len(t), np.uint64),
                "engine_demand_torque_pct": pct}
    if name == "EEC2":
        pedal = s.lin("pedal", t) * 100.0
        indicated = s.lin("engine_indicated_torque_nm", t)
        available = (np.interp(n_eng, bus.engine.full_load.speed_rpm,
                               bus.engine.full_load.full_load_torque_nm)
                     + s.lin("engine_friction_torque_nm", t))
        load = np.clip(indicated / np.maximum(available, 1.0) * 100.0, 0.0, 125.0)  # SPN 92
        return {"raw:accel_pedal_low_idle_switch": (pedal <= 0).astype(np.uint64),
                "raw:accel_pedal_kickdown_switch": np.zeros(len(t), np.uint64),
                "accelerator_pedal_pct": pedal, "engine_percent_load_pct": load}
    if name == "EEC3":
        friction = s.lin("engine_friction_torque_nm", t)
        known = s.lin("aux_known_torque_nm", t)
        return {"nominal_friction_torque_pct": _pct(friction + known, ref),
                "desired_operating_speed_rpm": np.full(len(t), bus.engine.idle_speed_rpm),
                "est_parasitic_loss_pct": _pct(known, ref)}
    if name == "ETC1":
        gear = s.hold("gear", t)
        turbine = s.lin("turbine_speed_rpm", t)
        shifting = gear != s.hold("gear", t - SHIFT_DURATION_S)
        slip = np.clip((1.0 - turbine / np.maximum(n_eng, 1.0)) * 100.0, 0.0, 100.0)  # SPN 522
        return {"raw:driveline_engaged": (gear > 0).astype(np.uint64),
                "raw:converter_lockup_engaged": s.hold("lockup", t).astype(np.uint64),
                "raw:shift_in_process": shifting.astype(np.uint64),
                "output_shaft_speed_rpm": s.lin("output_shaft_speed_rpm", t),
                "clutch_slip_pct": slip, "input_shaft_speed_rpm": turbine}
    if name == "ETC2":
        gear = s.hold("gear", t).astype(int)
        ratios = np.concatenate(([np.nan], bus.gearbox.ratios))  # neutral: no ratio (N/A)
        return {"selected_gear": gear.astype(float), "actual_gear_ratio": ratios[gear],
                "current_gear": gear.astype(float)}
    if name == "LFE":
        fuel = np.interp(t, *ctx["fuel_signal"])
        economy = np.where(fuel > 0.05, v * 3.6 / np.maximum(fuel, 1e-9), 125.0)  # SPN 184
        dist_km, fuel_l = s.lin("distance_m", t) / 1000.0, s.lin("fuel_used_l", t)
        average = np.where(fuel_l > 0.01, dist_km / np.maximum(fuel_l, 1e-9), np.nan)  # SPN 185
        return {"fuel_rate_l_per_h": fuel, "instant_fuel_economy_km_per_l": np.minimum(economy, 125.0),
                "avg_fuel_economy_km_per_l": np.minimum(average, 125.0),
                "throttle_position_pct": s.lin("pedal", t) * 100.0}
    if name == "CCVS":
        return {"raw:parking_brake_switch": np.zeros(len(t), np.uint64),
                "wheel_based_speed_km_per_h": v * 3.6,
                "raw:cruise_control_active": np.zeros(len(t), np.uint64),
                "raw:brake_switch": (s.lin("brake", t) > 0).astype(np.uint64)}
    if name == "EBC1":
        brake = s.lin("brake", t) * 100.0
        zero = np.zeros(len(t), np.uint64)
        return {"raw:asr_engine_control_active": zero, "raw:asr_brake_control_active": zero,
                "raw:abs_active": zero, "raw:ebs_brake_switch": (brake > 0).astype(np.uint64),
                "brake_pedal_position_pct": brake}
    if name == "AMB":
        ambient = s.lin("ambient_temp_degc", t)
        return {"barometric_pressure_kpa": s.lin("ambient_pressure_kpa", t),
                "ambient_air_temp_degc": ambient, "air_inlet_temp_degc": ambient}
    if name == "ET1":
        return {"coolant_temp_degc": s.lin("coolant_temp_degc", t)}
    if name == "FD":
        fan = bus.auxiliaries.fan
        engaged = s.hold("fan_engaged", t).astype(bool)
        speed = fan_speed_rpm(n_eng, engaged, fan)
        return {"fan_speed_pct": speed / fan.rated_fan_speed_rpm * 100.0,
                "raw:fan_drive_state": np.where(engaged, FAN_ON_COOLING, FAN_OFF).astype(np.uint64),
                "fan_speed_rpm": speed}
    if name == "AIR1":
        # The reservoir the compressor fills feeds both service-brake circuits (through the
        # four-circuit protection valve): one pressure, SPN 46 / 1087 / 1088.
        p = s.lin("air_reservoir_gauge_kpa", t)
        return {"pneumatic_supply_kpa": p, "brake_circuit1_air_kpa": p,
                "brake_circuit2_air_kpa": p}
    if name == "VP":
        return {"latitude_deg": ctx["gps"]["latitude_deg"], "longitude_deg": ctx["gps"]["longitude_deg"]}
    if name == "VDS":
        g = ctx["gps"]
        return {"compass_bearing_deg": g["heading_deg"], "navigation_speed_km_per_h": g["speed_km_per_h"],
                "pitch_deg": g["pitch_deg"], "altitude_m": g["altitude_m"]}
    raise KeyError(name)


def vw_values(t: np.ndarray, s: _Sampler, axle: int, share: float) -> dict:
    """VW (PGN 65258) of one axle: SPN 928 location (high nibble: axle number front to
    back, low nibble 0: the whole axle) and SPN 582 axle weight, kg."""
    return {"raw:axle_location": np.full(len(t), (axle + 1) << 4, np.uint64),
            "axle_weight_kg": s.lin("mass_kg", t) * share}


# ---- GPS -----------------------------------------------------------------------------------
def gps_track(t: np.ndarray, s: _Sampler, route: Route, cfg: dict, rng, noise: bool) -> dict:
    """What the GPS receiver reports at times ``t`` (5 Hz): position with a correlated
    horizontal error (Gauss–Markov, ``gps_sigma_m``/``gps_correlation_s``) plus white noise,
    altitude with ``gps_altitude_factor`` × that error, speed with white noise, heading held
    while the bus stands (a GPS has no heading without motion), pitch as the VDS sensor
    reads it (``pitch_accel_factor``: :func:`pitch_reading_deg`, also without noise). Also
    the true values."""
    where = route.at_distance(s.lin("distance_m", t))
    v = s.lin("speed_m_per_s", t)
    true = {"latitude_deg": where["latitude_deg"], "longitude_deg": where["longitude_deg"],
            "heading_deg": where["heading_deg"], "altitude_m": where["altitude_m"],
            "speed_km_per_h": v * 3.6, "pitch_deg": np.degrees(np.arctan(where["grade"]))}
    pitch = pitch_reading_deg(true["pitch_deg"], s.lin("acceleration_m_per_s2", t),
                              cfg["pitch_accel_factor"]) if cfg.get("pitch_accel_factor") else \
        true["pitch_deg"]
    if not noise:
        return {"true": true, **true, "pitch_deg": pitch}
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.2
    n = len(t)
    err = [gauss_markov(n, dt, cfg["gps_sigma_m"], cfg["gps_correlation_s"], rng)
           + rng.normal(0.0, cfg["gps_white_m"], n) for _ in range(3)]
    lat, lon = route.terrain.to_lat_lon(where["x_m"] + err[0], where["y_m"] + err[1])
    moving = v >= cfg["gps_heading_min_speed_m_per_s"]
    last = np.maximum.accumulate(np.where(moving, np.arange(n), 0))
    heading = np.mod(where["heading_deg"][last] + rng.normal(0.0, 0.5, n) * moving, 360.0)
    speed = np.maximum(v * 3.6 + rng.normal(0.0, cfg["gps_speed_sigma_km_per_h"], n), 0.0)
    return {"true": true, "latitude_deg": lat, "longitude_deg": lon, "heading_deg": heading,
            "altitude_m": where["altitude_m"] + cfg["gps_altitude_factor"] * err[2],
            "speed_km_per_h": speed, "pitch_deg": pitch}


def pitch_reading_deg(pitch_deg, acceleration_m_per_s2, factor: float) -> np.ndarray:
    """What a pitch sensor built on an accelerometer reads, degrees: the accelerometer
    measures the specific force g sin θ + a along the bus, so its inclination reads
    asin(sin θ + k·a/g) ≈ θ + k·a/g (rad), k = ``factor`` (1 a bare inclinometer, less when
    partly gyro-compensated, 0 a GNSS/gyro pitch that does not see the acceleration)."""
    s = np.sin(np.radians(pitch_deg)) + factor * np.asarray(acceleration_m_per_s2) / 9.80665
    return np.degrees(np.arcsin(np.clip(s, -1.0, 1.0)))


# ---- faults and noise ----------------------------------------------------------------------
def _add_noise(values: dict, name: str, cfg: dict, rng) -> dict:
    """Sensor noise of ``[synth.sensor_noise]`` on the physical values (states are left alone)."""
    out = dict(values)
    for key, sigma in cfg.get("noise_sigma", {}).items():
        msg, _, sig = key.partition(".")
        if msg == name and sig in out:
            x = np.asarray(out[sig], float)
            out[sig] = x + rng.normal(0.0, sigma, x.shape)
    return out


def _inject_faults(values: dict, name: str, enc: MessageEncoder, n: int, cfg: dict, rng,
                   faults: dict) -> dict:
    """Rare outliers and not-available values on the ``fault_signals`` of this message.

    An outlier is the value moved by ``outlier_scale`` of the signal's range (up if that
    stays in range, else down); a not-available value is all ones. Frames are drawn
    without overlap and recorded in ``faults``.
    """
    out = dict(values)
    for key in cfg["fault_signals"]:
        msg, _, sig_name = key.partition(".")
        if msg != name:
            continue
        sig = enc.signals[sig_name]
        n_out, n_na = rng.binomial(n, cfg["outlier_rate"]), rng.binomial(n, cfg["not_available_rate"])
        picked = rng.choice(n, size=min(n, n_out + n_na), replace=False)
        out_idx, na_idx = np.sort(picked[:n_out]), np.sort(picked[n_out:])
        x = np.array(np.broadcast_to(np.asarray(out[sig_name], float), (n,)))
        span = sig.valid_max_raw * sig.scale
        top = sig.offset + span
        jump = cfg["outlier_scale"] * span
        x[out_idx] = np.where(x[out_idx] + jump <= top, x[out_idx] + jump, x[out_idx] - jump)
        x[na_idx] = np.nan
        out[sig_name] = x
        faults[key] = {"outlier": out_idx, "not_available": na_idx}
    return out


def _schedule(period: float, end_s: float, jitter_s: float, rng, frames: _Frames) -> np.ndarray:
    """Send times of a periodic message: random phase, jitter, logger resolution."""
    phase = rng.uniform(0.0, period)
    t = np.arange(FIRST_FRAME_S + phase, end_s, period)
    t = np.sort(t + rng.normal(0.0, jitter_s, t.shape))
    return frames.quantise(t)


def _clean(values: dict) -> dict:
    """The true values by signal name (states given raw are their own physical value)."""
    return {k.removeprefix("raw:"): np.asarray(v) for k, v in values.items()}


# ---- the whole bus -------------------------------------------------------------------------
def synthesize(sim, bus, route: Route, cfg: dict, *, seed: int, noise: bool = True,
               dbc_path: Path = DBC_PATH) -> Synthesis:
    """Every frame of the drive ``sim`` (a :func:`simulation.vehicle.simulate` table) on
    ``route``; ``cfg`` is ``[synth]`` with ``noise_sigma`` = ``[synth.sensor_noise]``.

    ``noise=False`` switches off sensor and GPS noise (faults stay: they are listed in
    :attr:`Synthesis.faults`), so every other value decodes to the truth within half its
    resolution. ``cfg["omit"]`` (optional) names messages left out and ``MESSAGE.signal``s
    sent as "not available"; the random draws are the same as without it, so the rest of
    the recording is frame for frame the same.
    """
    rng = np.random.default_rng(seed)
    enc = DatabaseEncoder(dbc_path)
    frames = _Frames(cfg["start_ns"], cfg["timestamp_resolution_ns"])
    t_sim = sim["time_s"].to_numpy()
    s = _Sampler(sim, {"fuel_used_l": cumulative(t_sim, sim["fuel_rate_l_per_h"].to_numpy()) / 3600.0},
                 mode=cfg["mode"])
    end_s = float(t_sim[-1])
    ref = reference_torque_nm(bus)
    ctx = {"reference_torque_nm": ref,
           "fuel_signal": fuel_rate_signal(s.times.get("fuel_rate_l_per_h", t_sim),
                                           sim["fuel_rate_l_per_h"].to_numpy(),
                                           cfg["fuel_lag_s"], cfg["fuel_average_s"])}
    out = Synthesis(frames=None, reference_torque_nm=ref)  # type: ignore[arg-type]
    noise_cfg = cfg if noise else {**cfg, "noise_sigma": {}}
    jitter = cfg["jitter_s"]
    omit = set(cfg.get("omit", ()))
    for name, sender in SCHEDULE:
        period = cfg["periods_s"][name]
        if name == "VW":
            _add_vw(frames, enc["VW"], s, noise_cfg, rng, end_s, out, omit)
            continue
        t = _schedule(period, end_s, jitter, rng, frames)
        if name == "VP":  # VP and VDS come from one GPS fix
            ctx["gps"] = gps_track(t, s, route, cfg, rng, noise)
        elif name == "VDS":
            t = out.truth["VP"]["time_s"] + rng.uniform(0.001, 0.004)
            t = frames.quantise(t)
        values = message_values(name, t, s, bus, route, ctx)
        truth = _clean(values)
        if name in ("VP", "VDS"):  # the truth is the fix without the receiver's error
            truth = _clean(message_values(name, t, s, bus, route, {**ctx, "gps": ctx["gps"]["true"]}))
        values = _add_noise(values, name, noise_cfg, rng)
        if name == "LFE" and cfg.get("fuel_rate_step_l_per_h"):  # the ECU's own step
            step = float(cfg["fuel_rate_step_l_per_h"])
            values["fuel_rate_l_per_h"] = np.round(np.asarray(values["fuel_rate_l_per_h"]) / step) * step
        values = _inject_faults(values, name, enc[name], len(t), cfg, rng, out.faults)
        if name == "EEC1" and cfg["high_resolution_torque"]:
            values = split_high_resolution_torque(values)
        values = _omit_signals(values, name, omit)
        out.truth[name] = {"time_s": t, **truth}
        if name in omit:  # drawn as usual (the rest stays the same), never sent
            continue
        payload = enc[name].encode(values, len(t))
        frames.add(t, enc[name].plan.pgn, cfg[sender], payload,
                   priority=(enc[name].plan.frame_id >> 26) & 7)
        out.frames_per_message[name] = len(t)
    out.ec1 = _add_ec1_bam(frames, enc["EC1"], bus, cfg, end_s, send="EC1" not in omit)
    _add_address_claims(frames, cfg)
    _add_vehicle_identification(frames, cfg, end_s)
    out.silent_frames = _add_other_nodes(frames, enc, cfg, rng, end_s)
    if cfg.get("attacks"):  # busmap synth --attack: simulation/attacks.py
        from simulation.attacks import inject
        out.attacks = inject(frames, cfg["attacks"], cfg["attack_settings"], cfg, enc, end_s, seed)
    out.frames = frames.batch()
    return out


def split_high_resolution_torque(values: dict) -> dict:
    """EEC1 with the actual torque split as J1939-71 sends it: SPN 513 the whole percent
    (rounded down) and SPN 4154 "actual engine percent torque (fractional)" the rest in
    0.125 % steps (0 … 0.875), so that a receiver reads SPN 513 + SPN 4154. A value that is
    not available stays so in both."""
    out = dict(values)
    pct = np.asarray(out["actual_engine_torque_pct"], float)
    eighths = np.round(pct * 8.0)                 # the torque in 0.125 % steps
    whole = np.floor(eighths / 8.0)
    out["actual_engine_torque_pct"] = whole
    out["actual_torque_high_res_pct"] = (eighths - whole * 8.0) / 8.0
    return out


def _omit_signals(values: dict, name: str, omit: set[str]) -> dict:
    """The signals ``omit`` names (``MESSAGE.signal``) of this message set to "not
    available" (NaN: the encoder sends all ones, J1939-71 §5.1.2)."""
    out = dict(values)
    n = len(np.atleast_1d(next(iter(values.values())))) if values else 0
    for item in omit:
        msg, _, sig = item.partition(".")
        if msg == name and sig:
            out.pop(f"raw:{sig}", None)
            out[sig] = np.full(n, np.nan)
    return out


def _add_vw(frames: _Frames, enc: MessageEncoder, s: _Sampler, cfg: dict, rng, end_s: float,
            out: Synthesis, omit: set[str] = frozenset()) -> None:
    """One VW per axle per period (``periods_s.VW``), each axle on its own schedule."""
    truth = []
    for axle, share in enumerate(cfg["axle_load_shares"]):
        t = _schedule(cfg["periods_s"]["VW"], end_s, cfg["jitter_s"], rng, frames)
        values = vw_values(t, s, axle, share)
        truth.append((t, axle, _clean(values)["axle_weight_kg"]))
        values = _omit_signals(_add_noise(values, "VW", cfg, rng), "VW", omit)
        if "VW" in omit:
            continue
        frames.add(t, enc.plan.pgn, cfg["body_sa"], enc.encode(values, len(t)),
                   priority=(enc.plan.frame_id >> 26) & 7)
    t = np.concatenate([a for a, _, _ in truth])
    order = np.argsort(t, kind="stable")
    out.truth["VW"] = {"time_s": t[order],
                       "axle": np.concatenate([np.full(len(a), k) for a, k, _ in truth])[order],
                       "axle_weight_kg": np.concatenate([w for _, _, w in truth])[order]}
    if "VW" not in omit:
        out.frames_per_message["VW"] = len(t)


def _add_ec1_bam(frames: _Frames, enc: MessageEncoder, bus, cfg: dict, end_s: float,
                 send: bool = True) -> dict:
    """EC1 (39 bytes) every ``ec1_period_s`` as a BAM: TP.CM then TP.DT packets
    ``bam_packet_gap_s`` apart (J1939-21 §5.10.3; unused bytes of the last packet 0xFF).
    ``send=False``: the values only (EC1 omitted)."""
    values = ec1_values(bus)
    payload = enc.encode(values, 1)[0].tobytes()
    packets = -(-len(payload) // 7)
    cm = (bytes([TP_CM_BAM]) + len(payload).to_bytes(2, "little") + bytes([packets, 0xFF])
          + EC1_PGN.to_bytes(3, "little"))
    dts = np.frombuffer(b"".join(bytes([k + 1]) + payload[7 * k:7 * k + 7].ljust(7, b"\xff")
                                 for k in range(packets)), np.uint8).reshape(packets, 8)
    gap = cfg["bam_packet_gap_s"]
    starts = frames.quantise(np.arange(1.0, end_s - packets * gap - 0.01, cfg["ec1_period_s"]))
    if not send:
        starts = starts[:0]
    if len(starts):
        frames.add(starts, PGN_TP_CM, cfg["engine_sa"], np.tile(np.frombuffer(cm, np.uint8), (len(starts), 1)), 7)
        dt_times = frames.quantise((starts[:, None] + gap * (1 + np.arange(packets))[None, :]).ravel())
        frames.add(dt_times, PGN_TP_DT, cfg["engine_sa"], np.tile(dts, (len(starts), 1)), 7)
    return {"values": values, "payload_hex": payload.hex(), "broadcasts": int(len(starts))}


def ecu_name(sa: int, function: int, serial: int = 0) -> int:
    """A J1939-81 NAME: identity number (21 bits) from the address and the vehicle's
    ``serial`` (each ECU of a real bus has its own serial number, so no two buses share a
    NAME), a made-up manufacturer code (123), the function, industry group 0,
    arbitrary-address capable."""
    identity = (1000 + sa + 256 * serial) & 0x1FFFFF
    return identity | (123 << 21) | (function << 40) | (1 << 63)


def vehicle_serial(vehicle: str) -> int:
    """A stable number 0 … 8191 of a vehicle id (its ECUs' serial numbers, :func:`ecu_name`)."""
    import zlib

    return zlib.crc32(str(vehicle).encode()) % 8192


def bus_ecu_name(cfg: dict, key: str) -> int:
    """The NAME the ECU at ``cfg[key]`` (``engine_sa``, ...) of this bus claims: its
    function, its address and the vehicle's serial (:func:`ecu_name`)."""
    return ecu_name(cfg[key], NAME_FUNCTIONS[key], vehicle_serial(cfg.get("vehicle", "")))


def _add_address_claims(frames: _Frames, cfg: dict) -> None:
    """Address Claimed (J1939-81 §4.5.2) of every ECU in the first 250 ms."""
    seen: set[int] = set()
    for i, key in enumerate(NAME_FUNCTIONS):
        sa = cfg[key]
        if sa in seen:  # one claim per address
            continue
        seen.add(sa)
        name = bus_ecu_name(cfg, key)
        frames.add(frames.quantise(np.array([0.01 + 0.03 * i])), PGN_ADDRESS_CLAIMED, sa,
                   np.frombuffer(int(name).to_bytes(8, "little"), np.uint8)[None, :])


def _add_vehicle_identification(frames: _Frames, cfg: dict, end_s: float) -> int:
    """VI (PGN 65260, J1939-71 SPN 237: the VIN in ASCII, '*'-delimited) from the
    instrument cluster (``cab_sa``; the engine's BAMs carry EC1), at 0.5 s and every
    ``vi_period_s``, as a BAM when longer than 8 bytes (J1939-21 §5.10.3.5), else one
    frame padded with 0xFF; nothing when ``cfg["vin"]`` is empty. Returns the broadcasts."""
    vin = str(cfg.get("vin") or "")
    if not vin:
        return 0
    payload = vin.encode("ascii") + b"*"
    starts = frames.quantise(np.arange(0.5, end_s - 1.0, float(cfg["vi_period_s"])))
    sa = cfg["cab_sa"]
    if len(payload) <= 8:
        row = np.frombuffer(payload.ljust(8, b"\xff"), np.uint8)
        frames.add(starts, PGN_VEHICLE_IDENTIFICATION, sa, np.tile(row, (len(starts), 1)))
        return int(len(starts))
    rows = bam_packets(PGN_VEHICLE_IDENTIFICATION, payload)
    frames.add(starts, PGN_TP_CM, sa, np.tile(rows[0], (len(starts), 1)), 7)
    gaps = cfg["bam_packet_gap_s"] * np.arange(1, len(rows))
    frames.add(frames.quantise((starts[:, None] + gaps[None, :]).ravel()), PGN_TP_DT, sa,
               np.tile(rows[1:], (len(starts), 1)), 7)
    return int(len(starts))


def _add_other_nodes(frames: _Frames, enc: DatabaseEncoder, cfg: dict, rng, end_s: float) -> int:
    """Traffic busmap's DBC does not know (a proprietary PGN, DM1), and a node sending only
    "not available" (all 0xFF) in a message the DBC does know; returns that node's frames."""
    t = frames.quantise(np.arange(FIRST_FRAME_S + 0.0123, end_s, UNRELATED_PERIOD_S))
    frames.add(t, PROPRIETARY_PGN, cfg["unrelated_sa"], rng.integers(0, 256, (len(t), 8), dtype=np.uint8))
    t = frames.quantise(np.arange(FIRST_FRAME_S + 0.0789, end_s, DM1_PERIOD_S))
    frames.add(t, DM1_PGN, cfg["engine_sa"], np.tile(np.frombuffer(DM1_NO_FAULT, np.uint8), (len(t), 1)))
    t = frames.quantise(np.arange(FIRST_FRAME_S + 0.0456, end_s, SILENT_PERIOD_S))
    frames.add(t, enc[SILENT_MESSAGE].plan.pgn, cfg["silent_sa"], np.full((len(t), 8), 0xFF, np.uint8))
    return int(len(t))


# ---- the drive, the truth and the files ----------------------------------------------------
def make_route(cycle_arg: str, minutes: float | None, seed: int, route_cfg: dict) -> Route:
    """The route of ``--cycle``: ``route`` (the city route), ``sort1``–``sort3`` (repeated
    to fill ``minutes``) or a CSV trace (all of it, or its first ``minutes``)."""
    from simulation.cycles import read_cycle_csv, sort_cycle
    from simulation.route import city_route, straight_route

    if cycle_arg == "route":
        return city_route(float(minutes) * 60.0, seed, route_cfg)
    if cycle_arg in ("sort1", "sort2", "sort3"):
        base = sort_cycle(int(cycle_arg[-1]))
        times = max(1, math.ceil(float(minutes) * 60.0 / base.duration_s)) if minutes else 1
        return straight_route(base.repeat(times), route_cfg)
    cycle = read_cycle_csv(cycle_arg, dt_s=0.1)
    if minutes:
        keep = cycle.time_s <= cycle.time_s[0] + float(minutes) * 60.0
        from simulation.cycles import Cycle
        cycle = Cycle(cycle.time_s[keep], cycle.speed_m_per_s[keep], cycle.grade[keep],
                      cycle.stop[keep], cycle.name)
    return straight_route(cycle, route_cfg)


def passenger_load(cycle, max_passengers: int, kg_per_passenger: float, seed: int):
    """Passengers per stop-to-stop segment: a random walk of the load (boarding and
    alighting at every stop, ±max/4 per stop, within 0..max, starting half full); the mass
    over the cycle's samples (kg, changing only while the bus stands) and the segments.
    None when ``max_passengers`` is 0 (the bus's mass stays the bus file's)."""
    if max_passengers <= 0:
        return None
    rng = np.random.default_rng([seed, 0x9A55])
    stop = cycle.stop
    # A new segment begins at each departure (a stop sample followed by a moving one).
    starts = np.flatnonzero(stop[:-1] & ~stop[1:]) + 1
    load = max_passengers // 2
    counts = [load]
    for _ in starts:
        load = int(np.clip(load + rng.normal(0.0, max_passengers / 4.0), 0, max_passengers))
        counts.append(load)
    k = np.searchsorted(starts, np.arange(len(cycle)), side="right")
    mass = np.asarray(counts, float)[k] * kg_per_passenger
    return {"mass_kg": mass, "segment_count": counts,
            "segment_start_s": [0.0] + cycle.time_s[starts].tolist()}


def simulate_on_route(simulate_fn, bus, route: Route, *, mode: str, effects, seed: int,
                      tolerance: float, max_runs: int):
    """Simulate so that the grade the bus felt is the road's grade *where it was*.

    A cycle gives grade over time at the trace's planned position, but a forward-simulated
    driver falls behind or ahead of the trace (tens of metres over 20 minutes), and the
    road under the bus is then somewhere else. So: simulate, take the road grade at the
    simulated distance of each step as the cycle's new grade, and repeat until the largest
    difference is below ``tolerance`` (rise/run) — a fixed point, reached in 2–4 runs.
    Returns (table, summary, cycle driven, runs, remaining difference).
    """
    from simulation.cycles import Cycle

    cycle = route.cycle
    for run in range(1, max_runs + 1):
        sim, summary = simulate_fn(bus, cycle, mode=mode, effects=effects, seed=seed)
        t = sim["time_s"].to_numpy()
        road = route.at_distance(sim["distance_m"].to_numpy())["grade"]
        mismatch = float(np.abs(sim["grade"].to_numpy() - road).max())
        if mismatch <= tolerance or run == max_runs:
            return sim, summary, cycle, run, mismatch
        cycle = Cycle(t, np.interp(t, cycle.time_s, cycle.speed_m_per_s), road,
                      np.interp(t, cycle.time_s, cycle.stop.astype(float)) > 0.5, cycle.name,
                      channels={k: np.interp(t, cycle.time_s, v)
                                for k, v in cycle.channels.items()})
    raise AssertionError("unreachable")


def cumulative(time_s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Trapezoidal ∫ values dt from the first sample to each sample."""
    v = np.asarray(values, float)
    return np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(time_s))))


def integral(time_s: np.ndarray, values: np.ndarray) -> float:
    """Trapezoidal ∫ values dt."""
    return float(cumulative(time_s, values)[-1])


def totals(sim) -> dict:
    """Total fuel (g, l), distance, duration and l/100 km of a simulation table."""
    t = sim["time_s"].to_numpy()
    fuel_g = integral(t, sim["fuel_rate_g_per_h"].to_numpy()) / 3600.0
    fuel_l = integral(t, sim["fuel_rate_l_per_h"].to_numpy()) / 3600.0
    distance = float(sim["distance_m"][-1] - sim["distance_m"][0])
    duration = float(t[-1] - t[0])
    return {"fuel_g": fuel_g, "fuel_l": fuel_l, "distance_m": distance, "duration_s": duration,
            "fuel_l_per_100km": fuel_l / distance * 1e5 if distance > 0 else None,
            "mean_speed_km_per_h": distance / duration * 3.6 if duration > 0 else None}


#: Power column of each auxiliary in the simulation table.
AUX_POWER_COLUMNS = {"alternator": "alternator_power_w", "fan": "fan_power_w",
                     "aircon": "aircon_power_w", "air_compressor": "air_compressor_power_w",
                     "steering": "steering_power_w"}


def effect_consumption(sim, effects: set[str], rerun=None) -> dict:
    """What each effect consumed: crankshaft energy (kWh, from its power column) and fuel
    (l and g: the drive's fuel minus the same drive without that effect, when ``rerun``
    (effects -> sim table) is given)."""
    t = sim["time_s"].to_numpy()
    base = totals(sim)
    out = {}
    for effect in sorted(effects):
        entry: dict = {}
        column = AUX_POWER_COLUMNS.get(effect, f"{effect}_power_w")
        if column in sim.columns:
            entry["energy_kwh"] = integral(t, sim[column].to_numpy()) / 3.6e6
        if rerun is not None:
            without = totals(rerun(set(effects) - {effect}))
            entry["fuel_l"] = base["fuel_l"] - without["fuel_l"]
            entry["fuel_g"] = base["fuel_g"] - without["fuel_g"]
        out[effect] = entry
    return out


def _plain(obj):
    """JSON-ready: dataclasses, numpy scalars/arrays, sets and paths."""
    import dataclasses

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if not f.name.startswith("_")}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = sorted(obj) if isinstance(obj, (set, frozenset)) else obj
        return [_plain(v) for v in items]
    if isinstance(obj, np.ndarray):
        return [_plain(v) for v in obj.tolist()]
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    return repr(obj)


def portable_path(file, out_dir: Path) -> str:
    """A path for truth.json that holds no machine path: relative to ``out_dir`` when the
    file lies in it, or when both lie in busmap's repository
    (``../../simulation/buses/city12.toml``); else the file name."""
    import os

    file, out = Path(file).resolve(), Path(out_dir).resolve()
    if file.is_relative_to(out):  # written with the recording (busmap synth --random-bus)
        return file.relative_to(out).as_posix()
    if file.is_relative_to(REPO) and out.is_relative_to(REPO):
        return Path(os.path.relpath(file, out)).as_posix()
    return file.name


def build_truth(*, bus, route: Route, sim, summary, synthesis: Synthesis, cfg: dict,
                seed: int, cycle_arg: str, minutes, mode: str, effects: set[str],
                consumption: dict, tile_file: str, noise: bool,
                altitude_tolerance_m: float, out_dir: Path | None = None,
                known_arg: str | None = None) -> dict:
    """truth.json: every true value behind the recording (paths relative to ``out_dir``)."""
    from simulation.maps import to_json_dict

    road, gb = bus.road, bus.gearbox
    shares = list(cfg["axle_load_shares"])
    known = set(bus.auxiliaries.known) | {e.name for e in bus.effects if e.known_to_engine}
    delay = fuel_signal_delay_s(cfg["fuel_lag_s"], cfg["fuel_average_s"])
    sources = ({k: portable_path(v, out_dir) for k, v in bus.source.items()}
               if out_dir is not None else {k: Path(v).name for k, v in bus.source.items()})
    where = route.at_distance(sim["distance_m"].to_numpy())
    faults = {k: {"outlier": int(len(v["outlier"])), "not_available": int(len(v["not_available"]))}
              for k, v in synthesis.faults.items()}
    return _plain({
        "source": "busmap synth", "seed": seed, "cycle": cycle_arg, "cycle_name": route.cycle.name,
        "minutes": minutes, "mode": mode, "noise": noise,
        "bus": {"name": bus.name, **sources},
        "fuel_signal_delay_s": delay,
        "vehicle": {"mass_kg": road.mass_kg, "f": road.f, "k_s_per_m": road.k_s_per_m,
                    "w_s2_per_m2": road.w_s2_per_m2, "cd": road.cd,
                    "frontal_area_m2": road.frontal_area_m2,
                    "cd_a_m2": road.cd * road.frontal_area_m2,
                    "rotating_mass_factor": road.rotating_mass_factor,
                    "wheel_radius_m": bus.wheel_radius_m, "gear_ratios": gb.ratios,
                    "gear_efficiencies": gb.efficiencies, "axle_ratio": gb.axle_ratio,
                    "axle_efficiency": gb.axle_efficiency, "axle_load_shares": shares,
                    "axle_weights_kg": [road.mass_kg * x for x in shares],
                    "max_brake_force_n": bus.max_brake_force_n,
                    "neutral_at_stop": bus.neutral_at_stop},
        "engine": {"reference_torque_nm": synthesis.reference_torque_nm,
                   "reference_torque_source": ("bus file [synth] reference_torque_nm"
                                               if bus.synth.get("reference_torque_nm") is not None
                                               else "full-load maximum"),
                   "max_torque_nm": float(np.max(bus.engine.full_load.full_load_torque_nm)),
                   "truth_engine": bus.truth_engine,
                   "idle_speed_rpm": bus.engine.idle_speed_rpm,
                   "inertia_kg_m2": bus.engine.inertia_kg_m2,
                   "ambient_exponents": bus.engine.ambient_exponents,
                   "ec1": synthesis.ec1["values"], "ec1_payload_hex": synthesis.ec1["payload_hex"],
                   "ec1_basis": ec1_basis(bus),
                   "ec1_override": dict(bus.synth.get("ec1_override") or {}),
                   "known_auxiliaries": sorted(known),
                   "known_argument": known_arg,
                   "lhv_j_per_g": bus.lhv_j_per_g,
                   "fuel_density_kg_per_m3": bus.fuel_density_kg_per_m3},
        "maps": {"fuel_map": to_json_dict(bus.engine.fuel_map),
                 "full_load": to_json_dict(bus.engine.full_load),
                 "converter": to_json_dict(bus.converter.curve),
                 "files": {"fuel_map": "truth.vmap", "full_load": "truth.vfld",
                           "converter": "truth.vtcc"}},
        "shift": bus.shift, "auxiliaries": bus.auxiliaries, "ambient": bus.ambient,
        "idle_governor": bus.idle_governor,
        "data_effects": [e.to_dict() for e in bus.effects],
        "effects": {name: {**entry, "known_to_engine": name in known}
                    for name, entry in consumption.items()},
        "active_effects": sorted(effects),
        "totals": totals(sim),
        "summary": summary,
        "route": {"name": route.cycle.name, "origin_lat_deg": route.terrain.origin_lat_deg,
                  "origin_lon_deg": route.terrain.origin_lon_deg, "tile": tile_file,
                  "srtm_arcsec": cfg["srtm_arcsec"], "hills": route.terrain.waves,
                  "base_altitude_m": route.terrain.base_m,
                  "altitude_tolerance_m": altitude_tolerance_m,
                  "path_length_m": float(route.distance_m[-1]),
                  "altitude_min_m": float(where["altitude_m"].min()),
                  "altitude_max_m": float(where["altitude_m"].max()),
                  "max_abs_grade": float(np.abs(sim["grade"].to_numpy()).max()),
                  "trace": "truth_trace.parquet"},
        "injected": {"faults": faults, "silent_node": {
                         "source_address": cfg["silent_sa"], "message": SILENT_MESSAGE,
                         "frames": synthesis.silent_frames},
                     "attacks": {"epoch_ns": cfg["start_ns"], "classes": synthesis.attacks},
                     "unknown_pgns": [{"pgn": PROPRIETARY_PGN, "source_address": cfg["unrelated_sa"]},
                                      {"pgn": DM1_PGN, "source_address": cfg["engine_sa"]}],
                     "noise_sigma": cfg.get("noise_sigma", {}) if noise else {},
                     "jitter_s": cfg["jitter_s"], "fuel_lag_s": cfg["fuel_lag_s"],
                     "fuel_average_s": cfg["fuel_average_s"],
                     "fuel_signal_delay_s": delay,
                     "fuel_rate_step_l_per_h": cfg.get("fuel_rate_step_l_per_h", 0.0),
                     "pitch_accel_factor": cfg.get("pitch_accel_factor", 0.0),
                     "high_resolution_torque": cfg["high_resolution_torque"],
                     "omitted": {"messages": sorted(x for x in cfg.get("omit", ()) if "." not in x),
                                 "signals": sorted(x for x in cfg.get("omit", ()) if "." in x)},
                     "gps": {k: cfg[k] for k in ("gps_sigma_m", "gps_correlation_s", "gps_white_m",
                                                 "gps_altitude_factor", "gps_speed_sigma_km_per_h")}
                     if noise else {}},
        "frames": {"total": len(synthesis.frames), "per_message": synthesis.frames_per_message,
                   "ec1_broadcasts": synthesis.ec1["broadcasts"]},
        "source_addresses": {k: cfg[k] for k in NAME_FUNCTIONS},
        "periods_s": dict(cfg["periods_s"]),
        "senders": {name: sender for name, sender in SCHEDULE},
    })


#: Columns of truth_trace.parquet kept in float64; the rest are float32 (7 digits are
#: far below any signal's resolution, and the shipped sample stays small).
TRACE_FLOAT64 = ("time_s", "distance_m", "latitude_deg", "longitude_deg")


def truth_trace(sim, route: Route):
    """The simulation table with the route's true position, altitude and heading."""
    import polars as pl

    where = route.at_distance(sim["distance_m"].to_numpy())
    narrow = [pl.col(c).cast(pl.Float32) for c, dtype in sim.schema.items()
              if dtype == pl.Float64 and c not in TRACE_FLOAT64]
    return sim.with_columns(*narrow).with_columns(
        pl.Series("latitude_deg", where["latitude_deg"]), pl.Series("longitude_deg", where["longitude_deg"]),
        pl.Series("altitude_m", where["altitude_m"], pl.Float32),
        pl.Series("heading_deg", where["heading_deg"], pl.Float32),
        pl.Series("road_grade", where["grade"], pl.Float32))


def write_tile(out_dir: Path, route: Route, arcsec: int, zipped: bool) -> Path:
    """The SRTM tile under the route's start, sampled from its terrain."""
    from acquisition.srtm import tile_from_function, write_hgt

    lat0 = math.floor(route.terrain.origin_lat_deg)
    lon0 = math.floor(route.terrain.origin_lon_deg)
    where = route.at_distance(route.distance_m)
    if (np.floor(where["latitude_deg"]).min() != lat0 or np.floor(where["latitude_deg"]).max() != lat0
            or np.floor(where["longitude_deg"]).min() != lon0 or np.floor(where["longitude_deg"]).max() != lon0):
        from acquisition.errors import BusmapError
        raise BusmapError("the route leaves its SRTM tile; start it nearer the tile's middle "
                          "([synth.route] origin_lat_deg/origin_lon_deg) or drive less")
    tile = tile_from_function(lat0, lon0, route.terrain.elevation_at, arcsec=arcsec)
    return write_hgt(out_dir, tile, zipped=zipped)


def synth_config(settings) -> dict:
    """``[synth]`` with ``noise_sigma`` (``[synth.sensor_noise]``) and ``route`` (``[synth.route]``)."""
    cfg = {k: v for k, v in settings.section("synth").items() if not isinstance(v, dict)}
    cfg["noise_sigma"] = dict(settings.section("synth.sensor_noise"))
    cfg["route"] = dict(settings.section("synth.route"))
    cfg["periods_s"] = dict(settings.section("synth.periods_s"))
    attacks = settings.section("synth.attacks")
    cfg["attacks"] = attacks["classes"]
    cfg["attack_settings"] = {k: dict(v) for k, v in attacks.items() if isinstance(v, dict)}
    return cfg


def generate(out_dir: Path, *, bus, cfg: dict, cycle_arg: str, minutes, seed: int,
             effects: set[str] | None, simulate_fn, noise: bool | None = None,
             write_log: bool | None = None, effect_runs: bool = True, log=print,
             omit=None, known: str | set[str] | None = None,
             extra_truth: dict | None = None) -> dict:
    """Drive the bus, put it on the bus, write everything into ``out_dir``; returns the truth.

    ``simulate_fn(bus, cycle, mode=, effects=, seed=) -> (table, summary)`` is
    :func:`simulation.vehicle.simulate` (tests may pass a stand-in). ``effects=None`` means
    the bus file's enabled effects. ``cfg`` is pipeline.toml's ``[synth]``; the bus file's
    ``[synth]`` goes over it (:func:`bus_config`). ``omit``: messages and ``MESSAGE.signal``s
    left out (:func:`parse_omit`); ``known``: what the engine controller knows of
    (:meth:`~simulation.bus.BusParameters.with_known`: ``"all"``, ``"none"``, names; None:
    the bus file's); the bus file's ``[synth] omit`` (what its ECUs never send) is added.
    ``extra_truth``: more top-level entries of truth.json (``random_bus``: the whole draw).
    """
    import json
    import time

    from acquisition.formats import write_frames
    from simulation.maps import write_vfld, write_vmap, write_vtcc

    t0 = time.perf_counter()
    cfg = {**bus_config(cfg, bus),
           "omit": sorted(parse_omit(omit) | parse_omit((bus.synth or {}).get("omit")))}
    known_arg = None if known is None else (known if isinstance(known, str)
                                            else ",".join(sorted(known)))
    if known is not None:
        bus = bus.with_known(known)
    noise = cfg["noise"] if noise is None else noise
    write_log = cfg["write_log"] if write_log is None else write_log
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    route = make_route(cycle_arg, minutes, seed, cfg["route"])
    passengers = passenger_load(route.cycle, int(cfg["passengers_max"]),
                                float(cfg["passenger_mass_kg"]), seed)
    if passengers is not None:
        from dataclasses import replace as _replace
        from simulation.vehicle import PASSENGER_MASS_CHANNEL
        route = _replace(route, cycle=_replace(route.cycle, channels={
            **route.cycle.channels, PASSENGER_MASS_CHANNEL: passengers["mass_kg"]}))
    active = (set(bus.auxiliaries.enabled) | bus.effect_names if effects is None
              else set(effects))
    mode = cfg["mode"]
    log(f"simulating {route.cycle.name}: {route.cycle.duration_s / 60:.1f} min, "
        f"{route.cycle.distance_m / 1000:.2f} km, effects {', '.join(sorted(active)) or 'none'}")
    sim, summary, driven, runs, mismatch = simulate_on_route(
        simulate_fn, bus, route, mode=mode, effects=active, seed=seed,
        tolerance=cfg["grade_tolerance"], max_runs=cfg["grade_max_runs"])
    log(f"grade at the simulated position after {runs} run(s): within {mismatch:.1e}")

    def rerun(subset):  # the same drive without one effect (on the grade found above)
        return simulate_fn(bus, driven, mode=mode, effects=subset, seed=seed)[0]

    consumption = effect_consumption(sim, active, rerun if effect_runs else None)
    log(f"putting it on the bus ({time.perf_counter() - t0:.1f} s)")
    synthesis = synthesize(sim, bus, route, cfg, seed=seed, noise=noise)
    meta = {"vehicle": cfg["vehicle"], "source": "busmap synth", "seed": str(seed),
            "cycle": route.cycle.name, "bus": bus.name}
    write_frames(out_dir / "recording.mcap", [synthesis.frames], metadata=meta)
    if write_log:
        write_frames(out_dir / "recording.log", [synthesis.frames])
    tile = write_tile(out_dir, route, cfg["srtm_arcsec"], cfg["srtm_zip"])
    write_vmap(bus.engine.fuel_map, out_dir / "truth.vmap", "busmap synth truth: fuel map")
    write_vfld(bus.engine.full_load, out_dir / "truth.vfld", "busmap synth truth: full load and motoring")
    write_vtcc(bus.converter.curve, out_dir / "truth.vtcc", "busmap synth truth: torque converter")
    truth_trace(sim, route).write_parquet(out_dir / "truth_trace.parquet", compression="zstd",
                                            compression_level=19)
    truth = build_truth(bus=bus, route=route, sim=sim, summary=summary, synthesis=synthesis,
                        cfg=cfg, seed=seed, cycle_arg=cycle_arg, minutes=minutes, mode=mode,
                        effects=active, consumption=consumption, tile_file=tile.name,
                        noise=noise, altitude_tolerance_m=cfg["altitude_tolerance_m"],
                        out_dir=out_dir, known_arg=known_arg)
    truth["route"].update({"grade_runs": runs, "grade_mismatch_max": mismatch})
    if passengers is not None:
        truth["passengers"] = {"max": int(cfg["passengers_max"]),
                               "mass_per_passenger_kg": float(cfg["passenger_mass_kg"]),
                               "segment_start_s": passengers["segment_start_s"],
                               "segment_count": passengers["segment_count"],
                               "mean_mass_kg": float(np.mean(passengers["mass_kg"]))}
    truth.update(_plain(extra_truth or {}))
    (out_dir / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    log(f"{len(synthesis.frames):,} frames, {truth['totals']['fuel_l']:.2f} l over "
        f"{truth['totals']['distance_m'] / 1000:.2f} km -> {out_dir} "
        f"({time.perf_counter() - t0:.1f} s)")
    return truth
