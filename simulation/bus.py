"""Everything that defines a bus for the simulator, read from one TOML file.

A bus file names its engine and converter *map files* (VECTO ``.vmap``/``.vfld``/``.vtcc``
or busmap CSV/JSON, paths relative to the TOML file), so that maps identified by busmap or
made by any other tool drive the same model, and gives the rest as plain numbers: road
load (mass, f, k, w, Cd, A, rotating-mass factor e), tyre, gearbox and shift schedule,
auxiliaries, ambient air, fuel.  Every table of the TOML maps one-to-one onto a parameter
dataclass of the module that uses it (:mod:`simulation.roadload`, :mod:`simulation.gearbox`,
:mod:`simulation.auxiliaries`); a key the dataclass does not know is an
:class:`~acquisition.errors.InputError` naming the file and the key.

Besides those a bus file may hold:

* ``[[effects]]`` — loads on the engine given as data (:mod:`simulation.effects`): a name
  (a label), a physical form, its parameters, uncertainty, source and whether the engine
  controller knows of it (SPN 514);
* ``[provenance]`` — where each value came from (strings; kept for reports, not used by the
  model);
* ``[synth]`` — what the synthetic bus sends differently from pipeline.toml ``[synth]``
  (source addresses, message periods, axle load shares, EC1 reference torque, the basis of
  EC1's torque-curve points and fields sent as given; see
  :data:`simulation.synth.BUS_SYNTH_KEYS`);
* ``[truth_engine]`` — the parameters of the truth engine its maps were made from
  (:class:`simulation.truth_engine.TruthEngineParameters`).

``simulation/buses/city12.toml`` is busmap's 12 m diesel city bus: the truth engine of
:mod:`simulation.truth_engine` and :func:`simulation.converter.typical_city_bus_converter`,
written as VECTO files into ``simulation/buses/city12/`` by :func:`write_city12_maps`;
``simulation/buses/artic18.toml`` an 18 m articulated bus, different in every figure
(:func:`write_artic18_maps`).
"""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from acquisition.errors import InputError
from simulation import ambient
from simulation.auxiliaries import (AirConParameters, AirSystemParameters, CoolantParameters,
                                    FanParameters, SteeringPumpParameters)
from simulation.converter import TorqueConverter
from simulation.effects import Effect, effects_from_toml
from simulation.engine import DIESEL_DENSITY_KG_PER_M3, Engine
from simulation.gearbox import GearboxParameters, ShiftSchedule
from simulation.maps import FuelMap, FullLoadCurve, ConverterCurve, read_map
from simulation.roadload import RoadLoadParameters
from simulation.tyres import etrto_dynamic_radius_m, tyre_diameter_m

BUSES_DIR = Path(__file__).resolve().parent / "buses"
#: The bus shipped with busmap.
CITY12_TOML = BUSES_DIR / "city12.toml"
#: The second truth bus: an 18 m articulated city bus.
ARTIC18_TOML = BUSES_DIR / "artic18.toml"

#: Auxiliaries the model knows, by effect name.
AUXILIARIES = ("alternator", "fan", "aircon", "air_compressor", "steering")
#: Every effect ``simulate(effects=...)`` can switch: the auxiliaries and the ambient
#: correction of the full-load torque (Yılmazlar & Taymaz 2024, Eq. 1–2).
EFFECTS = frozenset(AUXILIARIES + ("ambient",))
#: Lower heating value of EN 590 diesel, J/g (42.8 MJ/kg; the truth engine's figure).
DIESEL_LHV_J_PER_G = 42800.0


@dataclass(frozen=True)
class IdleGovernorParameters:
    """Gains of the engine's PI idle governor (see :class:`simulation.engine.IdleGovernor`):
    kp N m/rpm, ki N m/(rpm s), output limit N m (indicated torque it may add)."""

    kp_nm_per_rpm: float = 2.0
    ki_nm_per_rpm_s: float = 4.0
    max_torque_nm: float = 600.0


@dataclass(frozen=True)
class AmbientConditions:
    """Ambient air: temperature °C, total pressure kPa, relative humidity 0..1."""

    temperature_degc: float = 20.0
    pressure_kpa: float = 101.325
    relative_humidity: float = 0.5

    @property
    def temperature_k(self) -> float:
        return float(ambient.celsius_to_kelvin(self.temperature_degc))

    @property
    def dry_pressure_kpa(self) -> float:
        """Dry-air pressure p − φ e_s(T), kPa (what ISO 1585's factor takes)."""
        return float(ambient.dry_air_pressure_kpa(self.pressure_kpa, self.temperature_k,
                                                  self.relative_humidity))

    @property
    def air_density_kg_per_m3(self) -> float:
        """ρ = p/(R T), kg/m³ (dry air, :func:`simulation.ambient.air_density_kg_per_m3`)."""
        return float(ambient.air_density_kg_per_m3(self.pressure_kpa, self.temperature_k))


@dataclass(frozen=True)
class AuxiliaryParameters:
    """All engine-driven auxiliaries, and which of them the engine controller knows of.

    alternator_electrical_load_w, alternator_efficiency : electrical load W and η;
    steering_extra_pressure_pa : circuit pressure above standby from steering, Pa;
    initial_coolant_degc : coolant temperature at the start, °C;
    known : auxiliaries whose torque the engine controller accounts for (SAE J1939-71
        SPN 514 "nominal friction" includes them); the others show in SPN 513 only;
    enabled : auxiliaries and effects on by default (``simulate(effects=None)``).
    """

    alternator_electrical_load_w: float = 1500.0
    alternator_efficiency: float = 0.6
    fan: FanParameters = FanParameters()
    coolant: CoolantParameters = CoolantParameters()
    aircon: AirConParameters = AirConParameters()
    air_system: AirSystemParameters = AirSystemParameters()
    steering: SteeringPumpParameters = SteeringPumpParameters()
    steering_extra_pressure_pa: float = 0.0
    initial_coolant_degc: float = 85.0
    known: frozenset[str] = frozenset({"alternator", "steering", "air_compressor"})
    enabled: frozenset[str] = EFFECTS


@dataclass(frozen=True)
class BusParameters:
    """One bus: road load, tyre, driveline, engine and converter (from map files),
    auxiliaries, ambient air and fuel.

    engine : :class:`simulation.engine.Engine` (fuel map, full-load/motoring curve, idle,
        inertia); converter : :class:`simulation.converter.TorqueConverter`;
    wheel_radius_m : dynamic rolling radius, m; max_brake_force_n : service brake force at
        full brake, N; neutral_at_stop : the gearbox selects neutral while the bus stands
        with the pedal released (a fuel-saving feature of city-bus automatics);
    lhv_j_per_g, fuel_density_kg_per_m3 : fuel lower heating value and density;
    effects : loads given as data (:class:`simulation.effects.Effect`), on by default;
    provenance : where each value came from (``[provenance]``, for reports);
    synth : the synthetic bus's overrides of pipeline.toml ``[synth]`` (``[synth]``);
    truth_engine : the :class:`~simulation.truth_engine.TruthEngineParameters` its maps
        were made from (``[truth_engine]``), or None;
    source : the TOML file it came from, and the map files (for reports).
    """

    name: str
    road: RoadLoadParameters
    wheel_radius_m: float
    gearbox: GearboxParameters
    shift: ShiftSchedule
    engine: Engine
    converter: TorqueConverter
    auxiliaries: AuxiliaryParameters = AuxiliaryParameters()
    ambient: AmbientConditions = AmbientConditions()
    idle_governor: IdleGovernorParameters = IdleGovernorParameters()
    max_brake_force_n: float = 90000.0
    neutral_at_stop: bool = True
    lhv_j_per_g: float = DIESEL_LHV_J_PER_G
    fuel_density_kg_per_m3: float = DIESEL_DENSITY_KG_PER_M3
    effects: tuple[Effect, ...] = ()
    provenance: dict[str, str] = field(default_factory=dict, compare=False)
    synth: dict[str, Any] = field(default_factory=dict, compare=False)
    truth_engine: Any = None
    source: dict[str, str] = field(default_factory=dict, compare=False)

    def replace(self, **changes) -> "BusParameters":
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def with_upshift_speed(self, upshift_speed_rpm: float) -> "BusParameters":
        """The same bus with another full-pedal upshift speed (the shift-speed study)."""
        return self.replace(shift=dataclasses.replace(self.shift,
                                                      upshift_speed_rpm=float(upshift_speed_rpm)))

    @property
    def effect_names(self) -> frozenset[str]:
        """Names of the bus's data effects (``[[effects]]``)."""
        return frozenset(e.name for e in self.effects)

    def with_known(self, known: str | set[str] | frozenset[str]) -> "BusParameters":
        """The same bus with other auxiliaries known to the engine controller (SPN 514):
        ``"all"`` (every auxiliary and data effect: the controller hides nothing),
        ``"none"``, or a set of auxiliary and effect names."""
        every = frozenset(AUXILIARIES) | self.effect_names
        names = every if known == "all" else frozenset() if known == "none" else frozenset(known)
        bad = sorted(names - every)
        if bad:
            raise InputError(f"unknown auxiliary or effect(s) {', '.join(bad)}; known: "
                             f"{', '.join(sorted(every))}")
        aux = dataclasses.replace(self.auxiliaries, known=names & frozenset(AUXILIARIES))
        effects = tuple(dataclasses.replace(e, known_to_engine=e.name in names)
                        for e in self.effects)
        return self.replace(auxiliaries=aux, effects=effects)

    def with_mass(self, mass_kg: float) -> "BusParameters":
        """The same bus at another mass, kg."""
        return self.replace(road=dataclasses.replace(self.road, mass_kg=float(mass_kg)))


# ---- TOML -----------------------------------------------------------------------------------
def _build(cls, table: dict[str, Any], path: Path, where: str):
    """A parameter dataclass from a TOML table whose keys are its field names."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise InputError(f"[{where}] has unknown key(s) {', '.join(unknown)}; "
                         f"known: {', '.join(sorted(names))}", path=path)
    values = {}
    for key, value in table.items():
        values[key] = tuple(value) if isinstance(value, list) else value
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise InputError(f"[{where}]: {exc}", path=path) from None


def _table(data: dict, key: str, path: Path) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise InputError(f"'{key}' must be a table", path=path)
    return value


def _map_file(folder: Path, table: dict, key: str, path: Path, where: str) -> Path:
    if key not in table:
        raise InputError(f"[{where}] needs '{key}' (a map file path)", path=path)
    file = Path(table[key])
    file = file if file.is_absolute() else folder / file
    if not file.is_file():
        raise InputError(f"[{where}] {key} = {table[key]!r}: no such file {file}", path=path)
    return file


def _read_map(file: Path, kind: type, path: Path, where: str):
    obj = read_map(file)
    if not isinstance(obj, kind):
        raise InputError(f"[{where}] {file.name} holds a {type(obj).__name__}, "
                         f"not a {kind.__name__}", path=path)
    return obj


def _wheel_radius(table: dict, path: Path) -> float:
    if "dynamic_radius_m" in table:
        return float(table["dynamic_radius_m"])
    try:
        width, rest = str(table["size"]).split("/")
        aspect, rim = rest.upper().replace(" ", "").split("R")
        return etrto_dynamic_radius_m(tyre_diameter_m(float(width), float(aspect), float(rim)))
    except (KeyError, ValueError):
        raise InputError("[tyre] needs dynamic_radius_m or a size like '275/70 R22.5'",
                         path=path) from None


def _effect_set(values, path: Path, where: str) -> frozenset[str]:
    names = frozenset(values)
    bad = sorted(names - EFFECTS)
    if bad:
        raise InputError(f"[{where}] unknown effect(s) {', '.join(bad)}; known: "
                         f"{', '.join(sorted(EFFECTS))}", path=path)
    return names


def _auxiliaries(table: dict, path: Path) -> AuxiliaryParameters:
    sub = {"fan": FanParameters, "coolant": CoolantParameters, "aircon": AirConParameters,
           "air_system": AirSystemParameters, "steering": SteeringPumpParameters}
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key in sub:
            values[key] = _build(sub[key], value, path, f"auxiliaries.{key}")
        elif key in ("known", "enabled"):
            values[key] = _effect_set(value, path, f"auxiliaries] {key}")
        else:
            values[key] = value
    return _build(AuxiliaryParameters, values, path, "auxiliaries")


#: The tables (and keys) a bus file may have at its top level.
TOP_LEVEL_KEYS = ("name", "vehicle", "tyre", "engine", "converter", "gearbox", "shift",
                  "brakes", "fuel", "ambient", "auxiliaries", "effects", "provenance", "synth",
                  "truth_engine")


def _provenance(data: dict, path: Path) -> dict[str, str]:
    table = _table(data, "provenance", path)
    bad = sorted(k for k, v in table.items() if not isinstance(v, str))
    if bad:
        raise InputError(f"[provenance] values must be strings: {', '.join(bad)}", path=path)
    return dict(table)


def _truth_engine(data: dict, path: Path):
    if "truth_engine" not in data:
        return None
    from simulation.truth_engine import from_table

    try:
        return from_table(_table(data, "truth_engine", path))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"[truth_engine] {exc.args[0] if exc.args else exc}", path=path) from None


def load_bus(path: str | Path) -> BusParameters:
    """Read a bus TOML file (see ``simulation/buses/city12.toml`` for every key)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"cannot read the bus file: {exc.strerror or exc}", path=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", path=path) from None
    unknown = sorted(set(data) - set(TOP_LEVEL_KEYS))
    if unknown:
        raise InputError(f"unknown key(s) {', '.join(unknown)}; known: "
                         f"{', '.join(TOP_LEVEL_KEYS)}", path=path)
    folder = path.parent
    eng = dict(_table(data, "engine", path))
    fuel_file = _map_file(folder, eng, "fuel_map", path, "engine")
    full_file = _map_file(folder, eng, "full_load", path, "engine")
    conv = _table(data, "converter", path)
    conv_file = _map_file(folder, conv, "file", path, "converter")
    try:
        cp, ct = ambient.ISO1585_TURBOCHARGED
        engine = Engine(_read_map(fuel_file, FuelMap, path, "engine"),
                        _read_map(full_file, FullLoadCurve, path, "engine"),
                        float(eng["idle_speed_rpm"]), float(eng["inertia_kg_m2"]),
                        ambient_exponents=(float(eng.get("ambient_cp", cp)),
                                           float(eng.get("ambient_ct", ct))))
        converter = TorqueConverter(_read_map(conv_file, ConverterCurve, path, "converter"))
    except KeyError as exc:
        raise InputError(f"[engine] needs {exc.args[0]}", path=path) from None
    except ValueError as exc:
        raise InputError(str(exc), path=path) from None
    gear = dict(_table(data, "gearbox", path))
    neutral_at_stop = bool(gear.pop("neutral_at_stop", True))
    fuel = _table(data, "fuel", path)
    brakes = _table(data, "brakes", path)
    from simulation.synth import bus_synth_overrides

    return BusParameters(
        name=str(data.get("name", path.stem)),
        road=_build(RoadLoadParameters, _table(data, "vehicle", path), path, "vehicle"),
        wheel_radius_m=_wheel_radius(_table(data, "tyre", path), path),
        gearbox=_build(GearboxParameters, gear, path, "gearbox"),
        shift=_build(ShiftSchedule, _table(data, "shift", path), path, "shift"),
        engine=engine, converter=converter,
        auxiliaries=_auxiliaries(_table(data, "auxiliaries", path), path),
        ambient=_build(AmbientConditions, _table(data, "ambient", path), path, "ambient"),
        idle_governor=_build(IdleGovernorParameters, _table(eng, "idle_governor", path), path,
                             "engine.idle_governor"),
        max_brake_force_n=float(brakes.get("max_brake_force_n", 90000.0)),
        neutral_at_stop=neutral_at_stop,
        lhv_j_per_g=float(fuel.get("lhv_j_per_g", DIESEL_LHV_J_PER_G)),
        fuel_density_kg_per_m3=float(fuel.get("density_kg_per_m3", DIESEL_DENSITY_KG_PER_M3)),
        effects=effects_from_toml(data.get("effects", []), path, reserved=tuple(sorted(EFFECTS))),
        provenance=_provenance(data, path),
        synth=bus_synth_overrides(_table(data, "synth", path), path),
        truth_engine=_truth_engine(data, path),
        source={"bus": str(path), "fuel_map": str(fuel_file), "full_load": str(full_file),
                "converter": str(conv_file)},
    )


def default_bus() -> BusParameters:
    """The shipped 12 m city bus (``simulation/buses/city12.toml``)."""
    return load_bus(CITY12_TOML)


def write_truth_maps(folder: str | Path, engine_params, converter_curve, note: str
                     ) -> dict[str, Path]:
    """Write a truth engine's maps and a converter curve as VECTO files into ``folder``:
    engine.vmap, engine.vfld, converter.vtcc (``note`` formats each file's comment)."""
    from simulation import truth_engine
    from simulation.maps import write_vfld, write_vmap, write_vtcc

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = {"fuel_map": folder / "engine.vmap", "full_load": folder / "engine.vfld",
             "converter": folder / "converter.vtcc"}
    p = engine_params
    write_vmap(truth_engine.fuel_map(params=p), files["fuel_map"],
               note.format(f"{p.displacement_m3 * 1e3:.1f} l {p.rated_power_w / 1e3:.0f} kW diesel, "
                           "simulation/truth_engine.py"))
    write_vfld(truth_engine.full_load_curve(params=p), files["full_load"],
               note.format("full load and motoring, simulation/truth_engine.py"))
    write_vtcc(converter_curve, files["converter"],
               note.format("torque converter, simulation/converter.py"))
    return files


def write_city12_maps(folder: str | Path = BUSES_DIR / "city12") -> dict[str, Path]:
    """Write the city bus's truth maps as VECTO files: engine.vmap, engine.vfld, converter.vtcc.

    The engine is :data:`simulation.truth_engine.CITY12`, the converter
    :func:`simulation.converter.typical_city_bus_converter`'s (both busmap's assumptions).
    """
    from simulation.converter import typical_city_bus_converter
    from simulation.truth_engine import CITY12

    return write_truth_maps(folder, CITY12, typical_city_bus_converter(),
                            "busmap city12: {} (typical assumptions, not a manufacturer's data)")


def write_artic18_maps(folder: str | Path = BUSES_DIR / "artic18") -> dict[str, Path]:
    """Write the articulated bus's truth maps: :data:`simulation.truth_engine.ARTIC18` and
    :func:`simulation.converter.typical_artic_bus_converter` (busmap's assumptions)."""
    from simulation.converter import typical_artic_bus_converter
    from simulation.truth_engine import ARTIC18

    return write_truth_maps(folder, ARTIC18, typical_artic_bus_converter(),
                            "busmap artic18: {} (typical assumptions, not a manufacturer's data)")


if __name__ == "__main__":
    from simulation.random_bus import write_generic_converter

    for writer in (write_city12_maps, write_artic18_maps):
        for kind, file in writer().items():
            print(f"{kind}: {file}")
    print(f"generic converter ([identification.assumed]): {write_generic_converter()}")
