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

from dataclasses import dataclass, field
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


#: The form registry, by name (see :func:`register_form`).
FORMS: dict[str, Form] = {}


def register_form(name: str, power_w: Callable[..., np.ndarray], *, required=(), optional=(),
                  check: Callable[[dict], None] | None = None) -> Form:
    """Add a form to :data:`FORMS` (a name already there is replaced) and return it."""
    form = Form(name, tuple(required), tuple(optional), power_w, check,
                (power_w.__doc__ or "").strip().splitlines()[0] if power_w.__doc__ else "")
    FORMS[name] = form
    return form


def _running(engine_speed_rpm) -> np.ndarray:
    return np.asarray(engine_speed_rpm, float) > ENGINE_RUNNING_RPM


def _table_of(speed_rpm, values, label: str) -> tuple[np.ndarray, np.ndarray]:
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
register_form("cycle_channel", cycle_channel_power_w, required=("channel",),
              optional=("speed_rpm", "power_w"), check=_check_table(("speed_rpm", "power_w")))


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
        return FORMS[self.form].power_w(engine_speed_rpm, channels, **self.parameters)

    def stepper(self, channels: dict | None = None) -> Callable[[int, float], float]:
        """``f(i, n)``: the power at step ``i`` of a cycle whose channels are given (arrays
        of the cycle's length) and engine speed ``n`` rpm, W (for a per-step loop)."""
        form = FORMS[self.form]
        params = self.parameters
        chans = {k: np.asarray(v, float) for k, v in (channels or {}).items()}
        # Fail now (before a long run) if the form cannot be evaluated on this cycle.
        form.power_w(np.full(1, 1000.0), {k: v[:1] for k, v in chans.items()}, **params)

        def step(i: int, n: float) -> float:
            here = {k: v[i:i + 1] for k, v in chans.items()}
            return float(form.power_w(np.full(1, n), here, **params)[0])
        return step

    def to_dict(self) -> dict:
        """The effect as its TOML table (JSON-ready)."""
        out = {"name": self.name, "form": self.form, "parameters": dict(self.parameters),
               "source": self.source, "known_to_engine": self.known_to_engine}
        if self.uncertainty is not None:
            out["uncertainty"] = self.uncertainty
        return out


EFFECT_KEYS = ("name", "form", "parameters", "uncertainty", "source", "known_to_engine")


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
