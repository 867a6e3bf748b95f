"""Effects given as data: a load on the engine described by a physical *form* and its numbers.

A bus file may list effects in an ``[[effects]]`` array; each is an :class:`Effect`::

    [[effects]]
    name = "engine_reported_auxiliaries"    # a label, nothing switches on it
    form = "cycle_channel"                  # one of FORMS
    parameters = { channel = "parasitic_power_w", speed_rpm = [600.0, 2300.0],
                   power_w = [2500.0, 6000.0] }
    uncertainty = { power_w = 300.0 }       # optional, free form (kept for reports)
    source = "identified: EEC3 SPN 2978 x EC1 SPN 544 x EEC1 SPN 190"
    known_to_engine = true                  # in SPN 514 nominal friction, or not

An effect's power (W, at the crankshaft) loads the engine like an auxiliary: the bus model
(:mod:`simulation.vehicle`) adds P/ω to the auxiliary torque, and to what the engine
controller reports (SAE J1939-71 SPN 514 / 2978) when ``known_to_engine``.

Forms are functions over arrays, ``power_w(engine_speed_rpm, channels, **parameters)``
where ``channels`` maps a drive cycle's measured channels (:attr:`Cycle.channels
<simulation.cycles.Cycle.channels>`) to arrays aligned with the engine speed. The
registry is open: :func:`register_form` adds one (the gap workflow adds fan, A/C, air
compressor, grade and mass forms this way). Nothing is done by an effect's *name*.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable

import numpy as np

from acquisition.errors import BusmapError, InputError
from simulation.auxiliaries import ENGINE_RUNNING_RPM, RAD_S_PER_RPM


@dataclass(frozen=True)
class Form:
    """A physical form: its parameters (required and optional, by name), its power function
    and a check of its parameters (raises ValueError)."""

    name: str
    required: tuple[str, ...]
    optional: tuple[str, ...]
    power_w: Callable[..., np.ndarray]
    check: Callable[[dict], None] | None = None
    doc: str = ""
    #: ``prepare(channels, **parameters) -> channels``: derived channels computed once over
    #: the whole trace (a state such as a reservoir's), before the power is evaluated.
    prepare: Callable[..., dict] | None = None
    #: ``stepper(channels, **parameters) -> f(i, n)``: the same power on floats, for the
    #: per-step loop of a simulation (optional; without it ``power_w`` is called per step).
    stepper: Callable[..., Callable[[int, float], float]] | None = None


#: The form registry, by name (see :func:`register_form`).
FORMS: dict[str, Form] = {}


def register_form(name: str, power_w: Callable[..., np.ndarray], *, required=(), optional=(),
                  check: Callable[[dict], None] | None = None,
                  prepare: Callable[..., dict] | None = None,
                  stepper: Callable[..., Callable[[int, float], float]] | None = None) -> Form:
    """Add a form to :data:`FORMS` (a name already there is replaced) and return it."""
    form = Form(name, tuple(required), tuple(optional), power_w, check,
                (power_w.__doc__ or "").strip().splitlines()[0] if power_w.__doc__ else "",
                prepare, stepper)
    FORMS[name] = form
    return form


def _running(engine_speed_rpm) -> np.ndarray:
    return np.asarray(engine_speed_rpm, float) > ENGINE_RUNNING_RPM


def _table_of(speed_rpm, values, label: str) -> tuple[np.ndarray, np.ndarray]:
    if np.ndim(speed_rpm) == 1 and np.ndim(values) == 1:
        # A per-step loop asks for the same table at every step: check it once.
        return _checked_table(tuple(map(float, speed_rpm)), tuple(map(float, values)), label)
    return _check_table_values(speed_rpm, values, label)


@lru_cache(maxsize=256)
def _checked_table(speed_rpm: tuple, values: tuple, label: str) -> tuple[np.ndarray, np.ndarray]:
    x, y = _check_table_values(speed_rpm, values, label)
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


def _check_table_values(speed_rpm, values, label: str) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(speed_rpm, float)
    y = np.asarray(values, float)
    if x.ndim != 1 or x.shape != y.shape or x.size < 1:
        raise ValueError(f"speed_rpm and {label} need the same length (at least 1)")
    if np.any(np.diff(x) <= 0):
        raise ValueError("speed_rpm must increase strictly")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError(f"speed_rpm and {label} must be finite numbers")
    return x, y


# ---- the forms ------------------------------------------------------------------------------
def torque_table_power_w(engine_speed_rpm, channels=None, *, speed_rpm, torque_nm) -> np.ndarray:
    """Extra engine torque tabulated over engine speed: P = T(n) · ω, W.

    T(n) is linear between the table's points and held beyond them (as VECTO holds its
    maps); 0 while the engine stands (n ≤ ENGINE_RUNNING_RPM). Units: rpm, N m, W.
    """
    x, y = _table_of(speed_rpm, torque_nm, "torque_nm")
    n = np.asarray(engine_speed_rpm, float)
    return np.where(_running(n), np.interp(n, x, y) * n * RAD_S_PER_RPM, 0.0)


def constant_power_w(engine_speed_rpm, channels=None, *, power_w) -> np.ndarray:
    """A constant mechanical power while the engine runs (e.g. an electrical load through
    an alternator of known efficiency), W."""
    return np.where(_running(engine_speed_rpm), float(power_w), 0.0)


def speed_power_law_w(engine_speed_rpm, channels=None, *, p0_w, n0_rpm, k) -> np.ndarray:
    """A power law in engine speed, P = p0 (n / n0)^k, W (k = 3: a fan driven at a fixed
    ratio, by the fan affinity laws, Bleier, *Fan Handbook*, 1998; k = 1: a fixed-
    displacement pump at constant pressure); 0 while the engine stands."""
    n = np.asarray(engine_speed_rpm, float)
    return np.where(_running(n), float(p0_w) * (np.maximum(n, 0.0) / float(n0_rpm)) ** float(k),
                    0.0)


def cycle_channel_power_w(engine_speed_rpm, channels=None, *, channel, speed_rpm=None,
                          power_w=None) -> np.ndarray:
    """The power is a measured channel of the drive cycle (e.g. ``parasitic_power_w``: the
    auxiliaries the engine controller reports, EEC3 SPN 2978 × EC1 SPN 544 × ω, SAE
    J1939-71), W; where the cycle lacks the channel (or a sample is not available, NaN) it
    falls back to the table ``power_w`` over ``speed_rpm`` (linear, held at the ends).
    0 while the engine stands."""
    n = np.asarray(engine_speed_rpm, float)
    measured = None if channels is None else channels.get(channel)
    fallback = None
    if speed_rpm is not None and power_w is not None:
        x, y = _table_of(speed_rpm, power_w, "power_w")
        fallback = np.interp(n, x, y)
    if measured is None:
        if fallback is None:
            raise BusmapError(f"the cycle has no channel {channel!r} and the effect gives no "
                              "fallback table (speed_rpm, power_w)")
        power = fallback
    else:
        measured = np.broadcast_to(np.asarray(measured, float), n.shape)
        bad = ~np.isfinite(measured)
        if bad.any() and fallback is None:
            raise BusmapError(f"channel {channel!r} has {int(bad.sum())} sample(s) not available "
                              "and the effect gives no fallback table (speed_rpm, power_w)")
        power = np.where(bad, fallback if fallback is not None else 0.0, measured)
    return np.where(_running(n), power, 0.0)


def _check_table(keys: tuple[str, str]):
    def check(p: dict) -> None:
        if (keys[0] in p) != (keys[1] in p):
            raise ValueError(f"give both {keys[0]} and {keys[1]}, or neither")
        if keys[0] in p:
            _table_of(p[keys[0]], p[keys[1]], keys[1])
    return check


def _check_law(p: dict) -> None:
    if not float(p["n0_rpm"]) > 0:
        raise ValueError("n0_rpm must be > 0")


register_form("torque_table", torque_table_power_w, required=("speed_rpm", "torque_nm"),
              check=_check_table(("speed_rpm", "torque_nm")))
register_form("constant_power", constant_power_w, required=("power_w",))
register_form("speed_power_law", speed_power_law_w, required=("p0_w", "n0_rpm", "k"),
              check=_check_law)
def cycle_channel_stepper(channels, *, channel, speed_rpm=None, power_w=None
                          ) -> Callable[[int, float], float]:
    """:func:`cycle_channel_power_w` at step i and engine speed n on floats (every identified
    bus has this effect, and the per-step loop calls it ~10⁴ times a drive)."""
    measured = None if channels is None else channels.get(channel)
    table = (_table_of(speed_rpm, power_w, "power_w")
             if speed_rpm is not None and power_w is not None else None)
    if measured is None and table is None:
        raise BusmapError(f"the cycle has no channel {channel!r} and the effect gives no "
                          "fallback table (speed_rpm, power_w)")

    def step(i: int, n: float) -> float:
        if not n > ENGINE_RUNNING_RPM:
            return 0.0
        value = float(measured[i]) if measured is not None else math.nan
        if math.isfinite(value):
            return value
        if table is None:
            raise BusmapError(f"channel {channel!r} has 1 sample(s) not available and the "
                              "effect gives no fallback table (speed_rpm, power_w)")
        return float(np.interp(n, *table))
    return step


register_form("cycle_channel", cycle_channel_power_w, required=("channel",),
              optional=("speed_rpm", "power_w"), check=_check_table(("speed_rpm", "power_w")),
              stepper=cycle_channel_stepper)


# ---- per-step paths: the simulation's loop asks for one step at a time ---------------------
def _over_cycle(power_w: Callable[..., np.ndarray], channels: dict, params: dict,
                engine_speed_rpm: float) -> list[float]:
    """A form's power over every step of the cycle at one engine speed (W, a list for fast
    indexing; one value when the cycle gives no channels)."""
    size = len(next(iter(channels.values()))) if channels else 1
    return np.asarray(power_w(np.full(size, float(engine_speed_rpm)), channels or None,
                              **params), float).ravel().tolist()


def _scaled_stepper(values: list[float], scale: Callable[[float], float]
                    ) -> Callable[[int, float], float]:
    """``f(i, n) = values[i] · scale(n)`` while the engine runs, 0 when it stands."""
    one = len(values) == 1

    def step(i: int, n: float) -> float:
        if not n > ENGINE_RUNNING_RPM:
            return 0.0
        return values[0 if one else i] * scale(n)
    return step


_N_RUNNING = ENGINE_RUNNING_RPM + 1.0


def running_only_stepper(power_w: Callable[..., np.ndarray]):
    """A stepper for a form whose power depends on the engine speed only through the engine
    running (road_force, gated_power): the whole cycle is evaluated once, a step indexes it."""
    def make(channels, **params) -> Callable[[int, float], float]:
        return _scaled_stepper(_over_cycle(power_w, channels, params, _N_RUNNING),
                               lambda n: 1.0)
    return make


# ---- forms the gap workflow fits (identification/gap_effects.py) ---------------------------
G_M_PER_S2 = 9.80665


def _channel(channels, name: str, like: np.ndarray) -> np.ndarray:
    """A cycle channel broadcast to ``like``'s shape; a missing channel is an error."""
    if channels is None or name not in channels:
        raise BusmapError(f"the cycle has no channel {name!r} (the effect needs it)")
    return np.broadcast_to(np.asarray(channels[name], float), np.shape(like))


def _fan_on_default(channels, default_engaged_share, engage_channel, speed_channel) -> bool:
    """Whether the fan runs on its fitted default share: it has one and the cycle lacks a
    channel the fan reads (a SORT cycle)."""
    have = lambda c: c is None or (channels is not None and c in channels)  # noqa: E731
    return default_engaged_share is not None and not (have(engage_channel)
                                                      and have(speed_channel))


def fan_cubic_power_w(engine_speed_rpm, channels=None, *, power_w, n0_rpm, engage_channel=None,
                      on_above=0.5, speed_channel=None, default_engaged_share=None,
                      default_speed_ratio=None) -> np.ndarray:
    """A cooling fan by the fan affinity law P = P0 (n / n0)³ (Bleier, *Fan Handbook*, 1998),
    n the engine speed (a fan driven at a fixed ratio) or the measured fan speed
    (``speed_channel``, e.g. FD SPN 1639 ``fan_speed_rpm``; then ``n0_rpm`` is a fan speed),
    engaged where the channel ``engage_channel`` is at or above ``on_above`` (FD SPN 977
    ``fan_drive_state`` ≥ 1, or the coolant temperature ET1 SPN 110 above a switch point);
    always engaged without one. On a cycle without those channels (a SORT cycle),
    ``default_engaged_share`` × P0 (r n / n0)³ with r = ``default_speed_ratio`` (fan / engine
    speed while engaged, on the drive it was fitted to; 1 without it). W."""
    n = np.asarray(engine_speed_rpm, float)
    if _fan_on_default(channels, default_engaged_share, engage_channel, speed_channel):
        ratio = 1.0 if default_speed_ratio is None else float(default_speed_ratio)
        power = float(power_w) * (ratio * np.maximum(n, 0.0) / float(n0_rpm)) ** 3
        return np.where(_running(n), float(default_engaged_share) * power, 0.0)
    speed = n if speed_channel is None else np.nan_to_num(_channel(channels, speed_channel, n))
    on = np.ones(n.shape, bool) if engage_channel is None else \
        np.nan_to_num(_channel(channels, engage_channel, n), nan=-np.inf) >= float(on_above)
    power = float(power_w) * (np.maximum(speed, 0.0) / float(n0_rpm)) ** 3
    return np.where(_running(n) & on, power, 0.0)


def aircon_cycling_power_w(engine_speed_rpm, channels=None, *, power_w, full_power_rpm,
                           duty_ambient_degc, duty, period_s=0.0, phase_s=0.0,
                           ambient_channel="ambient_temp_degc", time_channel="time_s"
                           ) -> np.ndarray:
    """An A/C compressor whose clutch cycles: engaged for the first ``duty`` share of every
    ``period_s`` (from ``phase_s``), the duty rising with the ambient temperature (table
    ``duty`` over ``duty_ambient_degc``, AMB SPN 171; linear, held at the ends); power when
    engaged ∝ compressor speed up to ``full_power_rpm`` (Yılmazlar & Taymaz 2024, §2.4).
    ``period_s = 0`` (or a cycle without a time channel): the mean power duty × P; a cycle
    without the ambient channel: the table's median temperature. W."""
    n = np.asarray(engine_speed_rpm, float)
    x, y = _table_of(duty_ambient_degc, duty, "duty")
    if channels is not None and ambient_channel in channels:
        amb = _channel(channels, ambient_channel, n)
    else:  # a cycle without AMB: the table's own temperature (the drive it was fitted on)
        amb = np.full(n.shape, float(np.median(x)))
    d = np.clip(np.interp(np.nan_to_num(amb, nan=float(np.median(x))), x, y), 0.0, 1.0)
    if float(period_s) > 0 and channels is not None and time_channel in channels:
        t = _channel(channels, time_channel, n)
        share = (np.mod(t - float(phase_s), float(period_s)) / float(period_s) < d).astype(float)
    else:
        share = d
    power = float(power_w) * np.clip(n / float(full_power_rpm), 0.0, 1.0) * share
    return np.where(_running(n), power, 0.0)


AIR_LOADED_CHANNEL = "air_compressor_loaded"


def deadband(x: np.ndarray, width: float) -> np.ndarray:
    """A backlash (play) of ``width``: the output follows the input only once it has moved
    more than ``width`` away, so sensor noise on a held pedal makes no rises."""
    if width <= 0:
        return np.asarray(x, float)
    out = np.empty(len(x))
    level = float(x[0]) if len(x) else 0.0
    for i, v in enumerate(np.asarray(x, float).tolist()):
        if v > level + width:
            level = v - width
        elif v < level - width:
            level = v + width
        out[i] = level
    return out


def air_governor_loaded(time_s, engine_speed_rpm, brake_pedal_pct, *, use_bar_per_application,
                        leak_bar_per_s, refill_bar_per_rev, band_bar, pedal_deadband_pct=0.0
                        ) -> np.ndarray:
    """1 where an air compressor's governor has it loaded, from the brake use (Bosch,
    *Automotive Handbook*, 9th ed., compressed-air brakes): every rise of the brake pedal
    (EBC1 SPN 521, %) draws ``use_bar_per_application`` × rise/100 from the reservoir, doors
    and leaks ``leak_bar_per_s``; loaded, the compressor refills ``refill_bar_per_rev`` per
    engine revolution; it loads when the deficit reaches ``band_bar`` (cut-out − cut-in) and
    unloads when it is made up (hysteresis). The pedal passes a ``pedal_deadband_pct`` play
    first (its sensor noise is no brake application). Stepped along the trace (a state)."""
    t = np.asarray(time_s, float)
    n = np.nan_to_num(np.asarray(engine_speed_rpm, float))
    b = deadband(np.nan_to_num(np.asarray(brake_pedal_pct, float)), float(pedal_deadband_pct)) / 100.0
    dt = np.diff(t, prepend=t[0])
    rise = np.maximum(np.diff(b, prepend=b[0]), 0.0)
    draw = (rise * float(use_bar_per_application) + float(leak_bar_per_s) * dt).tolist()
    fill = (float(refill_bar_per_rev) * n / 60.0 * dt).tolist()
    band = float(band_bar)
    loaded = np.zeros(t.size)
    deficit, on = 0.0, False
    for i in range(t.size):
        if deficit >= band:
            on = True
        elif deficit <= 0.0:
            on = False
        deficit = max(deficit + draw[i] - (fill[i] if on else 0.0), 0.0)
        loaded[i] = on
    return loaded


def air_loaded_from_pressure(time_s, pressure_kpa, *, window_s: float,
                             min_rise_kpa_per_s: float) -> np.ndarray:
    """1 where the air reservoir's pressure (AIR1 SPN 46, kPa) rises: only a loaded
    compressor raises it (brake applications, doors, suspension and leaks only draw air;
    Bosch, *Automotive Handbook*, 9th ed., compressed-air brakes). The rise is the
    least-squares slope over a centred ``window_s`` (the signal's 8 kPa resolution at 1 s
    averaged out) against ``min_rise_kpa_per_s``; samples without a pressure count as
    unloaded."""
    t = np.asarray(time_s, float)
    p = np.asarray(pressure_kpa, float)
    ok = np.isfinite(p)
    if ok.sum() < 2:
        return np.zeros(t.size)
    p = np.interp(t, t[ok], p[ok])
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    h = max(1, int(round(window_s / dt / 2)))
    k = np.arange(-h, h + 1, dtype=float)
    kernel = k[::-1] / (float(k @ k) * dt)  # least-squares slope of a centred window
    padded = np.pad(p, h, mode="edge")
    slope = np.convolve(padded, kernel, mode="valid")
    return (slope >= float(min_rise_kpa_per_s)).astype(float)


def _air_prepare(channels, *, use_bar_per_application=None, leak_bar_per_s=None,
                 refill_bar_per_rev=None, band_bar=None, pedal_deadband_pct=0.0,
                 brake_channel="brake_pedal_pct", speed_channel="engine_speed_rpm",
                 time_channel="time_s", pressure_channel=None, pressure_window_s=6.0,
                 min_rise_kpa_per_s=1.5, **_):
    if AIR_LOADED_CHANNEL in channels:
        return channels
    if pressure_channel is not None and pressure_channel in channels \
            and time_channel in channels:
        out = dict(channels)
        out[AIR_LOADED_CHANNEL] = air_loaded_from_pressure(
            channels[time_channel], channels[pressure_channel], window_s=pressure_window_s,
            min_rise_kpa_per_s=min_rise_kpa_per_s)
        return out
    governor = (use_bar_per_application, leak_bar_per_s, refill_bar_per_rev, band_bar)
    need = [c for c in (time_channel, speed_channel, brake_channel) if c not in channels]
    if (need or None in governor) and _.get("default_loaded_share") is not None:
        return channels  # a cycle without brake use: the share loaded on the fitted drive
    if None in governor:
        raise BusmapError(f"the cycle has no channel {pressure_channel!r} and the air "
                          "compressor effect no governor parameters (nor a default share)")
    if need:
        raise BusmapError(f"the cycle has no channel(s) {', '.join(need)} (the air compressor "
                          "effect needs them)")
    out = dict(channels)
    out[AIR_LOADED_CHANNEL] = air_governor_loaded(
        channels[time_channel], channels[speed_channel], channels[brake_channel],
        use_bar_per_application=use_bar_per_application, leak_bar_per_s=leak_bar_per_s,
        refill_bar_per_rev=refill_bar_per_rev, band_bar=band_bar,
        pedal_deadband_pct=pedal_deadband_pct)
    return out


def air_compressor_power_w(engine_speed_rpm, channels=None, *, loaded_power_w, ref_rpm,
                           unloaded_power_w=0.0, default_loaded_share=None, **_
                           ) -> np.ndarray:
    """An air compressor loaded where the reservoir pressure rises (``pressure_channel``,
    :func:`air_loaded_from_pressure`) or, without it, after brake use
    (:func:`air_governor_loaded`; its parameters are consumed by the form's prepare step):
    loaded ``loaded_power_w``, unloaded ``unloaded_power_w``, both at ``ref_rpm`` and ∝ engine
    speed (delivery ∝ speed at a fixed displacement). W."""
    n = np.asarray(engine_speed_rpm, float)
    if channels is not None and AIR_LOADED_CHANNEL in channels:
        loaded = _channel(channels, AIR_LOADED_CHANNEL, n)
    elif default_loaded_share is not None:
        loaded = np.full(n.shape, float(default_loaded_share))
    else:
        loaded = _channel(channels, AIR_LOADED_CHANNEL, n)
    power = (loaded * float(loaded_power_w) + (1.0 - loaded) * float(unloaded_power_w)) \
        * n / float(ref_rpm)
    return np.where(_running(n), power, 0.0)


PROFILE_GRADE_CHANNEL = "grade_from_profile"


def _road_prepare(channels, *, grade_distance_m=(), grade_profile=(),
                  speed_channel="vehicle_speed_m_per_s", time_channel="time_s", **_):
    """The grade of a profile over distance (``grade_profile`` at ``grade_distance_m`` from
    the drive's start) at each sample: distance = ∫ v dt of the speed channel."""
    if not len(grade_profile) or PROFILE_GRADE_CHANNEL in channels:
        return channels
    need = [c for c in (time_channel, speed_channel) if c not in channels]
    if need:
        raise BusmapError(f"the cycle has no channel(s) {', '.join(need)} (a grade profile "
                          "over distance needs them)")
    t = np.asarray(channels[time_channel], float)
    v = np.nan_to_num(np.asarray(channels[speed_channel], float))
    dist = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))))
    out = dict(channels)
    out[PROFILE_GRADE_CHANNEL] = np.interp(dist, np.asarray(grade_distance_m, float),
                                           np.asarray(grade_profile, float))
    return out


def road_force_power_w(engine_speed_rpm, channels=None, *, efficiency, constant_n=0.0,
                       linear_n_s_per_m=0.0, quadratic_n_s2_per_m2=0.0, inertial_mass_kg=0.0,
                       grade_mass_kg=0.0, grade_channel="road_grade", grade_distance_m=(),
                       grade_profile=(), segment_start_s=(),
                       segment_mass_kg=(), rolling_f=0.0, rotating_mass_factor=0.0,
                       speed_channel="vehicle_speed_m_per_s",
                       acceleration_channel="acceleration_m_per_s2", time_channel="time_s"
                       ) -> np.ndarray:
    """A road load the bus model lacks, as crankshaft power: ΔF = c0 + c1 v + c2 v²
    + m_i a + m_g g sin(atan G) + Δm(t) (g (f cos θ + sin θ) + (1 + e) a), Δm(t) the extra
    mass of the stop-to-stop segment (passengers; segments start at ``segment_start_s``);
    P = ΔF v / η when it loads the engine, ΔF v η when it drives it (road-load equation of
    Yılmazlar & Taymaz 2024 Eq. 3). The mass terms (m_i a, Δm(...)) count only where they
    pull (a > 0, or the mass's resistance > 0): decelerating, the brakes take a heavier bus's
    extra force, not the engine. The grade G is a channel, or a profile over distance
    (``grade_profile`` at ``grade_distance_m``, e.g. from the altitude). W."""
    n = np.asarray(engine_speed_rpm, float)
    if len(grade_profile):
        grade_channel = PROFILE_GRADE_CHANNEL
    v = np.nan_to_num(_channel(channels, speed_channel, n))
    force = float(constant_n) + float(linear_n_s_per_m) * v + float(quadratic_n_s2_per_m2) * v * v
    a = None
    if float(inertial_mass_kg) or len(segment_mass_kg):
        a = np.nan_to_num(_channel(channels, acceleration_channel, n))
    traction = np.zeros(n.shape)  # mass terms: only where they pull (braking: the brakes)
    if float(inertial_mass_kg):
        traction = traction + float(inertial_mass_kg) * np.maximum(a, 0.0)
    theta = 0.0
    if float(grade_mass_kg) or len(segment_mass_kg):
        grade = channels.get(grade_channel) if channels is not None else None
        if grade is not None or float(grade_mass_kg):
            theta = np.arctan(np.nan_to_num(_channel(channels, grade_channel, n)))
        force = force + float(grade_mass_kg) * G_M_PER_S2 * np.sin(theta)
    if len(segment_mass_kg):
        starts = np.asarray(segment_start_s, float)
        dm = np.asarray(segment_mass_kg, float)
        t = _channel(channels, time_channel, n)
        k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, dm.size - 1)
        per_kg = (G_M_PER_S2 * (float(rolling_f) * np.cos(theta) + np.sin(theta))
                  + (1.0 + float(rotating_mass_factor)) * a)
        traction = traction + dm[k] * np.maximum(per_kg, 0.0)
    p = (force + traction) * v
    eta = float(efficiency)
    return np.where(_running(n), np.where(p > 0, p / eta, p * eta), 0.0)


def gated_power_w(engine_speed_rpm, channels=None, *, power_w, channel, low=-np.inf,
                  high=np.inf) -> np.ndarray:
    """A constant power while a channel is within [low, high] (an idle fuel offset: vehicle
    speed ≈ 0; a cold engine's extra friction: coolant below a temperature), W."""
    n = np.asarray(engine_speed_rpm, float)
    x = _channel(channels, channel, n)
    on = (x >= float(low)) & (x <= float(high))
    return np.where(_running(n) & on, float(power_w), 0.0)


def _check_segments(p: dict) -> None:
    starts, dm = p.get("segment_start_s", ()), p.get("segment_mass_kg", ())
    if len(starts) != len(dm):
        raise ValueError("segment_start_s and segment_mass_kg need the same length")
    if len(starts) and np.any(np.diff(np.asarray(starts, float)) <= 0):
        raise ValueError("segment_start_s must increase strictly")
    if not 0 < float(p["efficiency"]) <= 1:
        raise ValueError("efficiency must be in (0, 1]")
    d, g = p.get("grade_distance_m", ()), p.get("grade_profile", ())
    if len(d) != len(g) or (len(d) and np.any(np.diff(np.asarray(d, float)) <= 0)):
        raise ValueError("grade_distance_m (increasing) and grade_profile need the same length")


def fan_cubic_stepper(channels, **params) -> Callable[[int, float], float]:
    """:func:`fan_cubic_power_w` per step: the engaged share (and the fan speed, when measured)
    from the cycle once; driven by the engine, the power scales with n³."""
    speed_channel = params.get("speed_channel")
    if speed_channel is not None and not _fan_on_default(
            channels, params.get("default_engaged_share"), params.get("engage_channel"),
            speed_channel):
        return running_only_stepper(fan_cubic_power_w)(channels, **params)
    n_ref = max(float(params["n0_rpm"]), _N_RUNNING)
    return _scaled_stepper(_over_cycle(fan_cubic_power_w, channels, params, n_ref),
                           lambda n: (max(n, 0.0) / n_ref) ** 3)


def aircon_cycling_stepper(channels, **params) -> Callable[[int, float], float]:
    """:func:`aircon_cycling_power_w` per step: the clutch's engaged share from the cycle once,
    times the compressor-speed factor min(n / full_power_rpm, 1)."""
    full = float(params["full_power_rpm"])
    n_ref = max(full, _N_RUNNING)
    return _scaled_stepper(_over_cycle(aircon_cycling_power_w, channels, params, n_ref),
                           lambda n: min(max(n / full, 0.0), 1.0))


def air_compressor_stepper(channels, **params) -> Callable[[int, float], float]:
    """:func:`air_compressor_power_w` per step (on the prepared channels): the loaded share
    from the cycle once, times n / ref_rpm."""
    n_ref = max(float(params["ref_rpm"]), _N_RUNNING)
    return _scaled_stepper(_over_cycle(air_compressor_power_w, channels, params, n_ref),
                           lambda n: n / n_ref)


register_form("fan_cubic", fan_cubic_power_w, required=("power_w", "n0_rpm"),
              optional=("engage_channel", "on_above", "speed_channel", "default_engaged_share",
                        "default_speed_ratio"),
              check=_check_law, stepper=fan_cubic_stepper)
register_form("aircon_cycling", aircon_cycling_power_w,
              required=("power_w", "full_power_rpm", "duty_ambient_degc", "duty"),
              optional=("period_s", "phase_s", "ambient_channel", "time_channel"),
              check=_check_table(("duty_ambient_degc", "duty")),
              stepper=aircon_cycling_stepper)
register_form("air_compressor_governor", air_compressor_power_w,
              required=("loaded_power_w", "ref_rpm"),
              optional=("use_bar_per_application", "leak_bar_per_s", "refill_bar_per_rev",
                        "band_bar", "unloaded_power_w", "pedal_deadband_pct",
                        "default_loaded_share", "brake_channel", "speed_channel",
                        "time_channel", "pressure_channel", "pressure_window_s",
                        "min_rise_kpa_per_s"),
              prepare=_air_prepare, stepper=air_compressor_stepper)
register_form("gated_power", gated_power_w, required=("power_w", "channel"),
              optional=("low", "high"), stepper=running_only_stepper(gated_power_w))
register_form("road_force", road_force_power_w, required=("efficiency",),
              optional=("constant_n", "linear_n_s_per_m", "quadratic_n_s2_per_m2",
                        "inertial_mass_kg", "grade_mass_kg", "grade_channel", "grade_distance_m",
                        "grade_profile", "segment_start_s", "segment_mass_kg", "rolling_f",
                        "rotating_mass_factor", "speed_channel", "acceleration_channel",
                        "time_channel"), check=_check_segments, prepare=_road_prepare,
              stepper=running_only_stepper(road_force_power_w))


# ---- an effect ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Effect:
    """One effect of a bus file's ``[[effects]]``: a label, a form of :data:`FORMS`, its
    parameters, an optional uncertainty, where it came from, and whether the engine
    controller counts it (SPN 514 / 2978)."""

    name: str
    form: str
    parameters: dict[str, Any] = field(default_factory=dict)
    uncertainty: Any = None
    source: str = ""
    known_to_engine: bool = False

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError("an effect needs a name")
        form = FORMS.get(self.form)
        if form is None:
            raise ValueError(f"effect {self.name!r}: unknown form {self.form!r}; known: "
                             f"{', '.join(sorted(FORMS))}")
        given = set(self.parameters)
        missing = sorted(set(form.required) - given)
        unknown = sorted(given - set(form.required) - set(form.optional))
        if missing or unknown:
            raise ValueError(f"effect {self.name!r} ({self.form}): "
                             + "; ".join(x for x in (
                                 f"needs {', '.join(missing)}" if missing else "",
                                 f"unknown parameter(s) {', '.join(unknown)}" if unknown else "")
                                 if x)
                             + f" (parameters: {', '.join(form.required + form.optional)})")
        if form.check is not None:
            try:
                form.check(self.parameters)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"effect {self.name!r} ({self.form}): {exc}") from None

    def power_w(self, engine_speed_rpm, channels: dict | None = None) -> np.ndarray:
        """Its power at the crankshaft, W, at engine speeds (rpm) and the cycle's channels."""
        form = FORMS[self.form]
        if form.prepare is not None:
            channels = form.prepare(dict(channels or {}), **self.parameters)
        return form.power_w(engine_speed_rpm, channels, **self.parameters)

    def stepper(self, channels: dict | None = None) -> Callable[[int, float], float]:
        """``f(i, n)``: the power at step ``i`` of a cycle whose channels are given (arrays
        of the cycle's length) and engine speed ``n`` rpm, W (for a per-step loop)."""
        form = FORMS[self.form]
        params = self.parameters
        chans = {k: np.asarray(v, float) for k, v in (channels or {}).items()}
        if form.prepare is not None:
            chans = {k: np.asarray(v, float) for k, v in form.prepare(chans, **params).items()}
        # Fail now (before a long run) if the form cannot be evaluated on this cycle.
        form.power_w(np.full(1, 1000.0), {k: v[:1] for k, v in chans.items()}, **params)
        if form.stepper is not None:
            return form.stepper(chans, **params)

        def step(i: int, n: float) -> float:
            return float(form.power_w(np.full(1, n), _Row(chans, i), **params)[0])
        return step

    def to_dict(self) -> dict:
        """The effect as its TOML table (JSON-ready)."""
        out = {"name": self.name, "form": self.form, "parameters": dict(self.parameters),
               "source": self.source, "known_to_engine": self.known_to_engine}
        if self.uncertainty is not None:
            out["uncertainty"] = self.uncertainty
        return out


EFFECT_KEYS = ("name", "form", "parameters", "uncertainty", "source", "known_to_engine")


class _Row(Mapping):
    """The channels at one step ``i`` (arrays of length 1), sliced only when a form reads
    one: a per-step loop over a cycle of many channels slices the one or two it needs."""

    __slots__ = ("_channels", "_i")

    def __init__(self, channels: dict, i: int) -> None:
        self._channels, self._i = channels, i

    def __getitem__(self, key):
        return self._channels[key][self._i:self._i + 1]

    def __iter__(self):
        return iter(self._channels)

    def __len__(self) -> int:
        return len(self._channels)


def effects_from_toml(entries, path=None, reserved: tuple[str, ...] = ()) -> tuple[Effect, ...]:
    """The ``[[effects]]`` array of a bus file as :class:`Effect` objects; a bad entry, an
    unknown key or a repeated (or ``reserved``) name is an :class:`InputError` naming the
    file and the entry."""
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise InputError("'effects' must be an array of tables ([[effects]])", path=path)
    out: list[Effect] = []
    for k, entry in enumerate(entries, start=1):
        where = f"[[effects]] #{k}"
        unknown = sorted(set(entry) - set(EFFECT_KEYS))
        if unknown:
            raise InputError(f"{where} has unknown key(s) {', '.join(unknown)}; known: "
                             f"{', '.join(EFFECT_KEYS)}", path=path)
        for key in ("name", "form"):
            if not isinstance(entry.get(key), str):
                raise InputError(f"{where} needs '{key}' (a string)", path=path)
        params = entry.get("parameters", {})
        if not isinstance(params, dict):
            raise InputError(f"{where} ({entry['name']}): 'parameters' must be a table", path=path)
        known = entry.get("known_to_engine", False)
        if not isinstance(known, bool):
            raise InputError(f"{where} ({entry['name']}): known_to_engine must be true or false",
                             path=path)
        try:
            effect = Effect(entry["name"], entry["form"], dict(params), entry.get("uncertainty"),
                            str(entry.get("source", "")), known)
        except ValueError as exc:
            raise InputError(f"{where}: {exc}", path=path) from None
        if effect.name in reserved or any(e.name == effect.name for e in out):
            raise InputError(f"{where}: the name {effect.name!r} is taken (effect names must "
                             f"differ from each other and from {', '.join(reserved)})", path=path)
        out.append(effect)
    return tuple(out)
