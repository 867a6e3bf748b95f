"""A family of random truth buses: ``busmap synth --random-bus SEED``.

:func:`draw_bus` draws one 10.5–18.75 m diesel city bus from the ranges of pipeline.toml
``[synth.random_bus]`` (each with its source there): size, mass and passengers, road load
(f, k, w, Cd, A, rotating masses), tyre, engine (a
:class:`~simulation.truth_engine.TruthEngineParameters`: displacement, full-load shape,
friction, efficiency), a 4–6 speed automatic with its efficiencies and axle, the torque
converter (:func:`simulation.converter.parametric_converter`), the shift schedule, the
auxiliaries' sizes, and the ECUs' conventions and sensors — which of SPN 2978 and SPN 4154
are sent, what SPN 514 counts, EC1's basis and reference torque, message rates, source
addresses, VDS pitch noise and accelerometer pitch, the LFE lag, averaging and step, GPS
error — as the bus file's ``[synth]`` table (:data:`simulation.synth.BUS_SYNTH_KEYS`).
The same seed gives the same bus.

A drawn value with a counterpart in ``[identification.assumed]`` (the class means of the
ranges, :func:`class_means`) is redrawn while it lies within ``assumed_margin`` of it —
derived ones too (mass, Cd·A, every gear ratio against every assumed ratio, the converter's
μ(ν) by RMSE) — so that no random bus is what identification assumes.

:func:`write_bus` puts the bus file (``bus.toml``) and its VECTO truth maps (engine.vmap,
engine.vfld, converter.vtcc) into a folder; :func:`write_generic_converter` writes
``[identification.assumed]``'s converter, the class-mean one
(``simulation/buses/generic/converter.vtcc``).
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Callable

import numpy as np

from acquisition.errors import BusmapError, InputError

SECTION = "synth.random_bus"
#: Mixed into the seed so that the bus's stream is not the drive's (``busmap synth --seed``).
RNG_TAG = 0xB05
BUSES_DIR = Path(__file__).resolve().parent / "buses"
#: ``[identification.assumed] converter``: the class-mean converter, made by code.
GENERIC_CONVERTER = BUSES_DIR / "generic" / "converter.vtcc"
#: Auxiliaries the ECU may count in SPN 514 (simulation.bus.AUXILIARIES).
AUXILIARY_NAMES = ("alternator", "fan", "aircon", "air_compressor", "steering")
#: Source-address keys of the bus file's [synth], in drawing order (synth.NAME_FUNCTIONS).
ADDRESS_KEYS = ("engine_sa", "transmission_sa", "brakes_sa", "cab_sa", "navigation_sa",
                "body_sa", "unrelated_sa", "silent_sa")
#: Messages whose period is drawn (VDS follows each VP, so it takes VP's).
PERIOD_MESSAGES = ("EEC1", "ETC1", "EEC2", "LFE", "CCVS", "ETC2", "EBC1", "EEC3", "AMB", "ET1",
                   "FD", "VW", "VP", "AIR1")
#: SPN 2978's signal, sent as "not available" when the ECU does not send it.
SPN2978_SIGNAL = "EEC3.est_parasitic_loss_pct"
GRAVITY_M_PER_S2 = 9.80665


# ---- drawing ------------------------------------------------------------------------------
def far(value: float, assumed: float, margin: float) -> bool:
    """True if ``value`` differs from ``assumed`` by at least ``margin`` of it (relative)."""
    if assumed == 0:
        return value != 0
    return abs(value - assumed) >= margin * abs(assumed)


class Draws:
    """Draws from ``[synth.random_bus]`` (``ranges``); every draw is kept in :attr:`values`
    under its label, redraws (values that were too near an assumed one) in :attr:`redraws`."""

    def __init__(self, ranges: dict, rng: np.random.Generator, path=None) -> None:
        self.ranges, self.rng, self.path = ranges, rng, path
        self.values: dict[str, Any] = {}
        self.redraws: dict[str, int] = {}

    def _error(self, message: str) -> InputError:
        return InputError(f"[{SECTION}] {message}", path=self.path)

    def setting(self, key: str):
        """A fixed setting of the section."""
        if key not in self.ranges:
            raise self._error(f"needs '{key}'")
        return self.ranges[key]

    def number(self, key: str) -> float:
        value = self.setting(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self._error(f"{key} = {value!r}: must be a number")
        return float(value)

    @property
    def margin(self) -> float:
        return self.number("assumed_margin")

    def span(self, key: str) -> tuple[float, float]:
        """The range [lo, hi] of ``key``, checked."""
        value = self.setting(key)
        if not (isinstance(value, list) and len(value) == 2
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
                and value[0] <= value[1]):
            raise self._error(f"{key} = {value!r}: must be a range [lo, hi] with lo <= hi")
        return float(value[0]), float(value[1])

    def uniform(self, key: str, digits: int | None = None, label: str | None = None) -> float:
        """A uniform draw from the range ``key``, rounded to ``digits`` (kept inside it)."""
        lo, hi = self.span(key)
        x = float(self.rng.uniform(lo, hi))
        if digits is not None:
            x = min(max(float(round(x, digits)), lo), hi)
        self.values[label or key] = x
        return x

    def choice(self, key: str, exclude=(), label: str | None = None):
        """One of the list ``key`` (not one of ``exclude``)."""
        options = self.setting(key)
        if not isinstance(options, list) or not options:
            raise self._error(f"{key} = {options!r}: must be a non-empty list")
        left = [x for x in options if x not in exclude]
        if not left:
            raise self._error(f"{key}: every choice is taken ({options!r}); add more")
        value = left[int(self.rng.integers(len(left)))]
        self.values[label or key] = value
        return value

    def chance(self, key: str, label: str | None = None) -> bool:
        """Yes with the probability ``key``."""
        p = self.number(key)
        if not 0.0 <= p <= 1.0:
            raise self._error(f"{key} = {p!r}: a probability is 0-1")
        yes = bool(self.rng.uniform() < p)
        self.values[label or key] = yes
        return yes

    def until(self, what: str, draw: Callable[[], Any], ok: Callable[[Any], bool],
              why: str = "stayed within assumed_margin of [identification.assumed]"):
        """``draw()`` again (at most ``max_redraws`` times) while ``ok`` refuses its value:
        too near the assumption, or (``why``) outside a bound."""
        tries = int(self.number("max_redraws"))
        for attempt in range(max(tries, 1)):
            value = draw()
            if ok(value):
                if attempt:
                    self.redraws[what] = self.redraws.get(what, 0) + attempt
                return value
        raise self._error(f"{what} {why} in {tries} draws; widen its range or move the "
                          "value it must avoid")

    def outside(self, key: str, assumed: float, digits: int | None = None,
                label: str | None = None) -> float:
        """A uniform draw of ``key`` at least ``assumed_margin`` away from ``assumed``."""
        return self.until(label or key, lambda: self.uniform(key, digits, label),
                          lambda x: far(x, assumed, self.margin))


def _seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise BusmapError(f"--random-bus SEED must be a whole number 0 or more, not {seed!r}")
    return int(seed)


def tyre_radius_m(size: str) -> float:
    """ETRTO dynamic radius of a tyre size like ``'275/70 R22.5'``, m (simulation.bus)."""
    from simulation.bus import _wheel_radius

    return _wheel_radius({"size": size}, Path("pipeline.toml"))


def gear_ratios(count: int, first: float, spread: float, progression: float) -> list[float]:
    """Ratios of a ``count``-speed box, first to top gear: ln ratio falls from ln ``first``
    by ln ``spread`` (first/top) as (k/(count − 1))^``progression`` (below 1: the low gears
    spaced widest, as in real boxes)."""
    u = (np.arange(count) / (count - 1)) ** progression
    return [round(float(x), 3) for x in np.exp(math.log(first) - math.log(spread) * u)]


def mu_rmse(curve, reference, samples: int = 201) -> float:
    """RMSE of μ(ν) between two converter curves over 0 ≤ ν ≤ 1 (``samples`` points), -."""
    nu = np.linspace(0.0, 1.0, samples)
    a = np.interp(nu, curve.speed_ratio, curve.torque_ratio)
    b = np.interp(nu, reference.speed_ratio, reference.torque_ratio)
    return float(np.sqrt(np.mean((a - b) ** 2)))


def mean_mu(curve, samples: int = 201) -> float:
    """Mean μ(ν) over 0 ≤ ν ≤ 1, -."""
    nu = np.linspace(0.0, 1.0, samples)
    return float(np.mean(np.interp(nu, curve.speed_ratio, curve.torque_ratio)))


def assumed_targets(settings) -> dict:
    """The ``[identification.assumed]`` values a random bus must not be near: road load,
    mass, inertia, idle, losses (1 − η), gear and axle ratios, tyre radius, converter."""
    from simulation.maps import read_vtcc

    a = settings.section("identification.assumed")
    try:
        converter = read_vtcc(settings.resolve(a["converter"]))
        targets = {"mass_kg": a["mass_kg"], "rolling_resistance_f": a["rolling_resistance_f"],
                   "k_s_per_m": a["k_s_per_m"], "w_s2_per_m2": a["w_s2_per_m2"], "cd": a["cd"],
                   "frontal_area_m2": a["frontal_area_m2"],
                   "cd_a_m2": a["cd"] * a["frontal_area_m2"],
                   "rotating_mass_factor": a["rotating_mass_factor"],
                   "gear_loss": 1.0 - a["gear_efficiency"],
                   "axle_loss": 1.0 - a["axle_efficiency"],
                   "engine_inertia_kg_m2": a["engine_inertia_kg_m2"],
                   "idle_speed_rpm": a["idle_speed_rpm"], "gear_ratios": list(a["gear_ratios"]),
                   "axle_ratio": a["axle_ratio"], "tyre_radius_m": tyre_radius_m(a["tyre_size"])}
    except KeyError as exc:
        raise BusmapError(f"{settings.path}: [identification.assumed] needs "
                          f"{exc.args[0]}") from None
    targets["converter"] = converter
    targets["converter_mp1000_nm"] = float(converter.mp1000_nm[0])
    return targets


def _size_and_mass(d: Draws, target: dict) -> dict:
    """Length, axles and their load shares, kerb mass, passengers and the driving mass, kg."""
    length = d.uniform("length_m", 2)
    axles = 2 if length <= d.number("three_axles_above_m") else 3
    driver, per_passenger = d.number("driver_mass_kg"), d.number("passenger_mass_kg")

    def draw():
        kerb = round(length * d.uniform("kerb_mass_kg_per_m", 1), -1)
        capacity = int(round(length * d.uniform("passenger_capacity_per_m", 2)))
        passengers = int(round(capacity * d.uniform("load_factor", 3)))
        return {"kerb_mass_kg": kerb, "passenger_capacity": capacity, "passengers": passengers,
                "mass_kg": kerb + driver + passengers * per_passenger}

    mass = d.until("mass_kg", draw, lambda m: far(m["mass_kg"], target["mass_kg"], d.margin))
    if axles == 2:
        front = d.uniform("two_axle_front_share", 3)
        shares = [front, round(1.0 - front, 3)]
    else:
        front = d.uniform("three_axle_front_share", 3)
        middle = round((1.0 - front) * d.uniform("three_axle_middle_share_of_rest", 3), 3)
        shares = [front, middle, round(1.0 - front - middle, 3)]
    return {"length_m": length, "axles": axles, "axle_load_shares": shares, **mass}


def _road_load(d: Draws, target: dict) -> dict:
    """f, k (s/m), w (s²/m²), Cd, A (m²) with Cd·A also away from the assumed one, e."""
    m = d.margin
    f = d.outside("rolling_resistance_f", target["rolling_resistance_f"], 5)
    k = d.outside("k_s_per_m", target["k_s_per_m"], 7)
    w = d.outside("w_s2_per_m2", target["w_s2_per_m2"], 9)
    def aero():
        return (d.outside("cd", target["cd"], 3),
                d.outside("frontal_area_m2", target["frontal_area_m2"], 2))

    cd, area = d.until("cd_a_m2", aero, lambda ca: far(ca[0] * ca[1], target["cd_a_m2"], m))
    e = d.outside("rotating_mass_factor", target["rotating_mass_factor"], 3)
    return {"f": f, "k_s_per_m": k, "w_s2_per_m2": w, "cd": cd, "frontal_area_m2": area,
            "rotating_mass_factor": e}


def _tyre(d: Draws, target: dict) -> str:
    return d.until("tyre", lambda: d.choice("tyre_choices"),
                   lambda size: far(tyre_radius_m(size), target["tyre_radius_m"], d.margin))


def _full_load_shape(d: Draws, idle: float, torque_nm: float) -> tuple[list, list]:
    """The boost-limited rise from idle to the plateau: 4 points (rpm, N m)."""
    start = d.uniform("plateau_start_rpm", -1)
    share0 = d.uniform("idle_torque_share", 3)
    exponent = d.uniform("ramp_exponent", 3)
    x = np.array([0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0])
    rpm = [round(float(v)) * 1.0 for v in idle + (start - idle) * x]
    nm = [round(float(v)) * 1.0 for v in torque_nm * (share0 + (1.0 - share0) * x ** exponent)]
    return rpm, nm


def _engine(d: Draws, target: dict, size: dict) -> dict:
    """The [truth_engine] table (simulation.truth_engine.TruthEngineParameters' fields)."""
    lo, hi = d.span("rated_power_kw")
    power_kw = d.until("rated_power_kw", lambda: round(size["kerb_mass_kg"] / 1000.0 * d.uniform(
        "specific_power_kw_per_t")), lambda p: lo <= p <= hi,
        why="(kerb mass x specific_power_kw_per_t) stayed outside rated_power_kw")
    torque = round(power_kw * d.uniform("torque_per_power_nm_per_kw"), -1)
    displacement_l = round(4.0 * math.pi * torque / (d.uniform("bmep_bar") * 1e5) * 1e3, 1)
    rated = d.uniform("rated_speed_rpm", -1)
    idle = d.outside("idle_speed_rpm", target["idle_speed_rpm"], -1)
    ramp_rpm, ramp_nm = _full_load_shape(d, idle, torque)
    return {"displacement_m3": round(displacement_l * 1e-3, 5), "rated_power_w": power_kw * 1e3,
            "rated_speed_rpm": rated,
            "max_torque_nm": torque, "idle_speed_rpm": idle,
            "cutoff_speed_rpm": rated + d.uniform("governor_droop_rpm", -1),
            "inertia_kg_m2": d.outside("engine_inertia_kg_m2", target["engine_inertia_kg_m2"], 2),
            "lhv_j_per_g": 42800.0, "ramp_rpm": ramp_rpm, "ramp_nm": ramp_nm,
            "fmep_bar": [d.uniform("fmep_a_bar", 3), d.uniform("fmep_b_bar", 3),
                         d.uniform("fmep_c_bar", 3)],
            "eta_peak": d.uniform("eta_peak", 4), "eta_speed_coef": d.uniform("eta_speed_coef", 4),
            "eta_speed_opt": d.uniform("eta_speed_opt", 3),
            "eta_load_coef": d.uniform("eta_load_coef", 4),
            "eta_load_opt": d.uniform("eta_load_opt", 3),
            "indicated_ref_nm": round(torque * d.uniform("indicated_ref_share", 3)),
            "map_step_rpm": 50.0}


def _gearbox(d: Draws, target: dict, mass_kg: float) -> dict:
    """Gear count and ratios (each ≥ margin from every assumed ratio), each gear's and the
    axle's efficiency (their losses away from the assumed ones), the axle ratio."""
    assumed = target["gear_ratios"]

    def draw():
        count = int(d.choice("gear_count_choices"))
        spread = d.uniform("ratio_spread", 3) + d.number("ratio_spread_per_gear") * (count - 4)
        return gear_ratios(count, d.uniform("first_gear_ratio", 3), spread,
                           d.uniform("ratio_progression", 3))

    ratios = d.until("gear_ratios", draw,
                     lambda rs: all(far(r, a, d.margin) for r in rs for a in assumed))
    losses = [d.outside("gear_loss", target["gear_loss"], 4, label=f"gear_loss[{k}]")
              for k in range(len(ratios))]
    axle_loss = d.outside("axle_loss", target["axle_loss"], 4)
    return {"ratios": ratios, "efficiencies": [round(1.0 - x, 4) for x in losses],
            "axle_ratio": d.outside("axle_ratio", target["axle_ratio"], 2),
            "axle_efficiency": round(1.0 - axle_loss, 4), "neutral_at_stop": True,
            "max_brake_force_n": round(mass_kg * d.uniform("brake_deceleration_m_per_s2", 2), -2)}


def _converter(d: Draws, target: dict, max_torque_nm: float) -> dict:
    """The converter's shape (simulation.converter.parametric_converter's arguments), its μ
    RMSE against the assumed converter ≥ converter_mu_rmse_margin × that one's mean μ (1 %
    beyond it, so that no rounding brings it back) and its stall capacity ≥ margin away; one
    solution per torque (:meth:`~simulation.converter.TorqueConverter.check_monotone`)."""
    from simulation.converter import TorqueConverter, parametric_converter

    reference = target["converter"]
    need = d.number("converter_mu_rmse_margin") * mean_mu(reference) * 1.01

    def draw():
        stall = d.uniform("stall_speed_rpm", -1)
        return {"stall_torque_ratio": d.uniform("stall_torque_ratio", 3),
                "coupling_speed_ratio": d.uniform("coupling_speed_ratio", 3),
                "torque_ratio_exponent": d.uniform("torque_ratio_exponent", 3),
                "overrun_torque_ratio": d.uniform("overrun_torque_ratio", 3),
                "stall_mp1000_nm": round(max_torque_nm / (stall / 1000.0) ** 2),
                "capacity_exponent_a": d.uniform("capacity_exponent_a", 2),
                "capacity_exponent_b": d.uniform("capacity_exponent_b", 3),
                "overrun_capacity": d.uniform("overrun_capacity", 3),
                "overrun_growth": d.uniform("overrun_growth", 3)}

    def ok(shape):
        curve = parametric_converter(**shape)
        return (mu_rmse(curve, reference) >= need and TorqueConverter(curve).check_monotone()
                and far(shape["stall_mp1000_nm"], target["converter_mp1000_nm"], d.margin))

    return d.until("converter", draw, ok)


def _shift(d: Draws) -> dict:
    on = d.uniform("lockup_on_rpm", -1)
    keys = ("upshift_speed_rpm", "light_load_upshift_drop_rpm", "downshift_speed_rpm",
            "downshift_rise_rpm", "hysteresis_rpm")
    out = {k: d.uniform(k, -1) for k in keys}
    out.update({"min_time_in_gear_s": d.uniform("min_time_in_gear_s", 1),
                "load_knee_low": d.uniform("load_knee_low", 2),
                "load_knee_high": d.uniform("load_knee_high", 2), "lockup_min_gear": 2,
                "lockup_on_rpm": on,
                "lockup_off_rpm": on - d.uniform("lockup_hysteresis_rpm", -1)})
    return out


def _auxiliaries(d: Draws, size: dict, engine: dict) -> dict:
    """The [auxiliaries] table: sizes drawn, what SPN 514 counts (``known``)."""
    known = [name for name in AUXILIARY_NAMES
             if d.chance("known_probability", label=f"known_probability[{name}]")]
    power_kw = engine["rated_power_w"] / 1e3
    return {
        "alternator_electrical_load_w": d.uniform("alternator_electrical_load_w", -1),
        "alternator_efficiency": d.uniform("alternator_efficiency", 3),
        "steering_extra_pressure_pa": 0.0,
        "initial_coolant_degc": d.uniform("initial_coolant_degc", 1),
        "known": known,
        "enabled": [*AUXILIARY_NAMES, "ambient"],
        "fan": {"rated_power_w": d.uniform("fan_rated_power_w", -2),
                "rated_fan_speed_rpm": d.uniform("fan_rated_speed_rpm", -1),
                "drive_ratio": d.uniform("fan_drive_ratio", 2)},
        # heat capacity of engine and coolant ~40 kJ/K per litre (city12 39, artic18 43)
        "coolant": {"heat_capacity_j_per_k": round(engine["displacement_m3"] * 4e7, -3),
                    "radiator_ua_max_w_per_k": round(power_kw * d.uniform(
                        "radiator_ua_w_per_k_per_kw"), -1)},
        "aircon": {"max_power_w": round(size["length_m"] * d.uniform("aircon_power_w_per_m"), -2)},
        "air_system": {"displacement_m3": round(d.uniform("air_compressor_displacement_m3"), 6)},
        "steering": {"displacement_m3": round(d.uniform("steering_pump_displacement_m3"), 7)},
    }


def _addresses(d: Draws) -> dict:
    """Distinct source addresses, each from its function's plausible ones."""
    used: list[int] = []
    for key in ADDRESS_KEYS:
        used.append(int(d.choice(f"{key}_choices", exclude=used)))
    return dict(zip(ADDRESS_KEYS, used))


def _conventions(d: Draws, size: dict, engine: dict) -> dict:
    """The bus file's [synth]: what the ECUs send and how (simulation.synth.BUS_SYNTH_KEYS)."""
    periods = {m: float(d.choice(f"periods_s_{m}_choices")) for m in PERIOD_MESSAGES}
    periods["VDS"] = periods["VP"]
    spn2978 = d.chance("spn2978_probability")
    accelerometer = d.chance("accelerometer_pitch_probability")
    return {
        **_addresses(d), "periods_s": periods,
        "axle_load_shares": size["axle_load_shares"],
        "reference_torque_nm": round(engine["max_torque_nm"]
                                     * d.uniform("reference_torque_share", 3)),
        "ec1_basis": str(d.choice("ec1_basis_choices")),
        "high_resolution_torque": d.chance("spn4154_probability"),
        "omit": [] if spn2978 else [SPN2978_SIGNAL],
        "sensor_noise": {"VDS.pitch_deg": d.uniform("pitch_sigma_deg", 3)},
        "pitch_accel_factor": d.uniform("pitch_accel_factor", 3) if accelerometer else 0.0,
        "fuel_lag_s": d.uniform("fuel_lag_s", 2), "fuel_average_s": d.uniform("fuel_average_s", 2),
        "fuel_rate_step_l_per_h": float(d.choice("fuel_rate_step_l_per_h_choices")),
        "gps_sigma_m": d.uniform("gps_sigma_m", 2),
        "gps_correlation_s": d.uniform("gps_correlation_s", 0),
        "gps_white_m": d.uniform("gps_white_m", 2),
        "gps_altitude_factor": d.uniform("gps_altitude_factor", 2),
        "gps_speed_sigma_km_per_h": d.uniform("gps_speed_sigma_km_per_h", 2),
    }


def _check_engine(engine: dict, d: Draws) -> None:
    """An :class:`InputError` if the ranges drew an impossible engine: the torque plateau
    must start before it ends (rated power / (max torque ω) meets it) and end by rated
    speed; idle < rated < cut-off speed."""
    from simulation.truth_engine import from_table

    corner_rpm = engine["rated_power_w"] / engine["max_torque_nm"] * 30.0 / math.pi
    try:
        from_table(engine)
        if not engine["ramp_rpm"][-1] <= corner_rpm <= engine["rated_speed_rpm"]:
            raise ValueError(f"the torque plateau (start {engine['ramp_rpm'][-1]:g} rpm, end "
                             f"{corner_rpm:.0f} rpm) must start before it ends and end by "
                             f"rated speed {engine['rated_speed_rpm']:g} rpm "
                             "(plateau_start_rpm, torque_per_power_nm_per_kw, rated_speed_rpm)")
    except (KeyError, ValueError) as exc:
        raise d._error(f"the ranges give an impossible engine: {exc.args[0]}") from None


def _idle_governor(d: Draws, torque_nm: float) -> dict:
    return {"kp_nm_per_rpm": d.uniform("idle_governor_kp_nm_per_rpm", 1),
            "ki_nm_per_rpm_s": d.uniform("idle_governor_ki_nm_per_rpm_s", 1),
            "max_torque_nm": round(torque_nm * d.uniform("idle_governor_torque_share", 3), -1)}


def draw_bus(seed: int, settings=None) -> dict:
    """One random truth bus from ``[synth.random_bus]`` (``settings``: a
    :class:`~acquisition.settings.Settings`, default the nearest pipeline.toml).

    Returns ``{"seed", "name", "class": {length m, axles, kerb mass kg, passengers, ...},
    "converter_shape": {parametric_converter's arguments}, "draws": {label: every drawn
    value}, "redraws": {what: count}, "bus": {the bus file's tables}}``; deterministic in
    ``seed``. Raises :class:`BusmapError` for a bad seed or setting.
    """
    from acquisition.settings import Settings

    seed = _seed(seed)
    settings = settings if settings is not None else Settings.load()
    d = Draws(settings.section(SECTION), np.random.default_rng([seed, RNG_TAG]), settings.path)
    target = assumed_targets(settings)
    size = _size_and_mass(d, target)
    road = _road_load(d, target)
    tyre = _tyre(d, target)
    engine = _engine(d, target, size)
    gearbox = _gearbox(d, target, size["mass_kg"])
    converter = _converter(d, target, engine["max_torque_nm"])
    _check_engine(engine, d)
    brake_force = gearbox.pop("max_brake_force_n")
    name = f"random{seed}"
    bus = {
        "name": name,
        "vehicle": {"mass_kg": size["mass_kg"], **road},
        "tyre": {"size": tyre},
        "engine": {"fuel_map": "engine.vmap", "full_load": "engine.vfld",
                   "idle_speed_rpm": engine["idle_speed_rpm"],
                   "inertia_kg_m2": engine["inertia_kg_m2"],
                   "idle_governor": _idle_governor(d, engine["max_torque_nm"])},
        "converter": {"file": "converter.vtcc"},
        "gearbox": gearbox,
        "shift": _shift(d),
        "brakes": {"max_brake_force_n": brake_force},
        "ambient": {"temperature_degc": d.uniform("ambient_temperature_degc", 1),
                    "pressure_kpa": d.uniform("ambient_pressure_kpa", 2),
                    "relative_humidity": d.uniform("relative_humidity", 2)},
        "auxiliaries": _auxiliaries(d, size, engine),
        "synth": _conventions(d, size, engine),
        "truth_engine": engine,
        "provenance": {"bus": f"drawn: busmap synth --random-bus {seed} "
                              "(pipeline.toml [synth.random_bus])",
                       "converter": "drawn: simulation.converter.parametric_converter"},
    }
    return {"seed": seed, "name": name, "class": size, "converter_shape": converter,
            "draws": d.values, "redraws": d.redraws, "bus": bus}


# ---- the class means ([identification.assumed]) ---------------------------------------------
def _mid(ranges: dict, key: str) -> float:
    lo, hi = ranges[key]
    return (float(lo) + float(hi)) / 2.0


def class_means(ranges: dict) -> dict:
    """The class means of ``[synth.random_bus]`` behind ``[identification.assumed]``: the
    midpoints of the uniform ranges; the mass E[L](E[kerb/m] + E[capacity/m] E[load] m_p)
    + driver (the draws are independent); Cd·A = E[Cd] E[A]; efficiencies 1 − E[loss]; the
    ratios of the class-mean gearbox (the mean gear count, first/top ratio and progression
    at their midpoints, its spread ratio_spread's midpoint + ratio_spread_per_gear per gear
    above 4); the mean radius of the tyre choices; the converter's shape at its
    midpoints, its stall capacity E[T_max] E[1/n_stall²] (1/(lo·hi) for a uniform n; E[T_max]
    from the midpoints, the rated-power bounds aside)."""
    mid = lambda key: _mid(ranges, key)  # noqa: E731
    length = mid("length_m")
    passengers = mid("passenger_capacity_per_m") * mid("load_factor")
    mass = float(ranges["driver_mass_kg"]) + length * (
        mid("kerb_mass_kg_per_m") + passengers * float(ranges["passenger_mass_kg"]))
    torque = (length * mid("kerb_mass_kg_per_m") / 1000.0 * mid("specific_power_kw_per_t")
              * mid("torque_per_power_nm_per_kw"))
    lo, hi = ranges["stall_speed_rpm"]
    shape = {k: round(mid(k), 6) for k in ("stall_torque_ratio", "coupling_speed_ratio",
                                 "torque_ratio_exponent", "overrun_torque_ratio",
                                 "capacity_exponent_a", "capacity_exponent_b",
                                 "overrun_capacity", "overrun_growth")}
    shape["stall_mp1000_nm"] = float(round(torque / (lo / 1000.0 * hi / 1000.0)))
    count = int(round(float(np.mean(ranges["gear_count_choices"]))))
    return {
        "mass_kg": mass, "rolling_resistance_f": mid("rolling_resistance_f"),
        "k_s_per_m": mid("k_s_per_m"), "w_s2_per_m2": mid("w_s2_per_m2"), "cd": mid("cd"),
        "frontal_area_m2": mid("frontal_area_m2"), "cd_a_m2": mid("cd") * mid("frontal_area_m2"),
        "rotating_mass_factor": mid("rotating_mass_factor"),
        "gear_efficiency": 1.0 - mid("gear_loss"), "axle_efficiency": 1.0 - mid("axle_loss"),
        "engine_inertia_kg_m2": mid("engine_inertia_kg_m2"),
        "idle_speed_rpm": mid("idle_speed_rpm"), "axle_ratio": mid("axle_ratio"),
        "gear_ratios": [round(r, 2) for r in gear_ratios(
            count, mid("first_gear_ratio"),
            mid("ratio_spread") + float(ranges["ratio_spread_per_gear"]) * (count - 4),
            mid("ratio_progression"))],
        "tyre_radius_m": float(np.mean([tyre_radius_m(s) for s in ranges["tyre_choices"]])),
        "converter_shape": shape,
    }


def generic_converter(ranges: dict):
    """The class-mean converter (``[identification.assumed] converter``)."""
    from simulation.converter import parametric_converter

    return parametric_converter(**class_means(ranges)["converter_shape"])


def write_generic_converter(path: str | Path = GENERIC_CONVERTER, settings=None) -> Path:
    """Write :func:`generic_converter` of the shipped pipeline.toml (or ``settings``) as a
    VECTO ``.vtcc``."""
    from acquisition.settings import SHIPPED, Settings
    from simulation.maps import write_vtcc

    settings = settings if settings is not None else Settings.load(SHIPPED)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    shape = class_means(settings.section(SECTION))["converter_shape"]
    write_vtcc(generic_converter(settings.section(SECTION)), path,
               "busmap generic city-bus torque converter: the class means of pipeline.toml "
               "[synth.random_bus]\n(simulation/random_bus.py write_generic_converter; "
               "not a supplier's data)\n" + json.dumps(shape))
    return path


# ---- the files ------------------------------------------------------------------------------
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.match(key) else json.dumps(key)


def toml_text(tables: dict, header: str = "") -> str:
    """A TOML document from nested dicts (sub-dicts as ``[a.b]`` tables)."""
    out = [f"# {line}".rstrip() for line in header.splitlines()]

    def table(name: str, values: dict) -> None:
        plain = [(k, v) for k, v in values.items() if not isinstance(v, dict)]
        if name:
            out.extend(["", f"[{name}]"])
        out.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in plain)
        for k, v in values.items():
            if isinstance(v, dict):
                table(f"{name}.{_toml_key(k)}" if name else _toml_key(k), v)

    table("", tables)
    return "\n".join(out) + "\n"


def write_bus(drawn: dict, folder: str | Path) -> Path:
    """The drawn bus as files in ``folder``: bus.toml and its truth maps engine.vmap,
    engine.vfld (from its [truth_engine]) and converter.vtcc; returns bus.toml's path."""
    from simulation.bus import write_truth_maps
    from simulation.converter import parametric_converter
    from simulation.truth_engine import from_table

    folder = Path(folder)
    try:
        engine = from_table(drawn["bus"]["truth_engine"])
        curve = parametric_converter(**drawn["converter_shape"])
    except (KeyError, TypeError, ValueError) as exc:
        raise BusmapError(f"not a drawn bus: {exc}") from None
    write_truth_maps(folder, engine, curve,
                     f"busmap random bus {drawn['seed']}: {{}} (drawn from pipeline.toml "
                     "[synth.random_bus])")
    path = folder / "bus.toml"
    path.write_text(toml_text(drawn["bus"], (
        f"busmap random truth bus {drawn['seed']}: drawn by `busmap synth --random-bus "
        f"{drawn['seed']}` from pipeline.toml [synth.random_bus]\n(simulation/random_bus.py); "
        "truth.json holds the whole draw. Map paths are relative to this file.")),
        encoding="utf-8")
    return path


def summary(drawn: dict) -> str:
    """The drawn bus in a few lines (what ``busmap synth --random-bus`` prints)."""
    b, c, s = drawn["bus"], drawn["class"], drawn["converter_shape"]
    v, g, e, sy = b["vehicle"], b["gearbox"], b["truth_engine"], b["synth"]
    sent = lambda yes: "sent" if yes else "not sent"  # noqa: E731
    return "\n".join([
        f"random bus {drawn['seed']}: {c['length_m']:.2f} m, {c['axles']} axles, "
        f"{v['mass_kg']:.0f} kg ({c['kerb_mass_kg']:.0f} kerb + {c['passengers']} of "
        f"{c['passenger_capacity']} passengers); f {v['f']:.5f}, k {v['k_s_per_m']:.2e} s/m, "
        f"w {v['w_s2_per_m2']:.2e} s2/m2, Cd {v['cd']:.3f} x A {v['frontal_area_m2']:.2f} m2, "
        f"e {v['rotating_mass_factor']:.3f}, tyre {b['tyre']['size']}",
        f"  engine {e['displacement_m3'] * 1e3:.1f} l {e['rated_power_w'] / 1e3:.0f} kW at "
        f"{e['rated_speed_rpm']:.0f} rpm, {e['max_torque_nm']:.0f} N m, idle "
        f"{e['idle_speed_rpm']:.0f} rpm, {e['inertia_kg_m2']:.2f} kg m2; {len(g['ratios'])}-speed "
        f"{g['ratios'][0]:.2f}..{g['ratios'][-1]:.2f}, axle {g['axle_ratio']:.2f}; converter "
        f"mu0 {s['stall_torque_ratio']:.2f}, coupling {s['coupling_speed_ratio']:.3f}, "
        f"MP1000(0) {s['stall_mp1000_nm']:.0f} N m",
        f"  ECU: SPN 2978 {sent(not sy['omit'])}, SPN 4154 {sent(sy['high_resolution_torque'])}, "
        f"EC1 {sy['ec1_basis']} basis, SPN 544 {sy['reference_torque_nm']} N m, SPN 514 counts "
        f"{', '.join(b['auxiliaries']['known']) or 'nothing'}; engine SA 0x{sy['engine_sa']:02X}, "
        f"EEC1 {sy['periods_s']['EEC1'] * 1e3:.0f} ms; pitch sigma "
        f"{sy['sensor_noise']['VDS.pitch_deg']:.2f} deg"
        + (f" + {sy['pitch_accel_factor']:.2f} a/g" if sy["pitch_accel_factor"] else "")
        + f", LFE lag {sy['fuel_lag_s']:.2f} s step {sy['fuel_rate_step_l_per_h']:g} L/h, "
        f"GPS {sy['gps_sigma_m']:.1f} m"])


if __name__ == "__main__":
    print(write_generic_converter())
