"""Tests of busmap's own J1939 database, ``dbc/j1939.dbc``.

The expected values in the tables below are written from the SPN definitions of
SAE J1939-71 (application layer), J1939-21 (TP.CM, TP.DT, Request) and J1939-81 (NAME),
with J1939's byte and bit numbering (both counted from 1), independently of the DBC, so a
byte-position or scaling mistake in the DBC makes a test fail.
"""
from __future__ import annotations

import functools
import logging
import math
import re
from fractions import Fraction
import warnings
from pathlib import Path

import cantools
import canmatrix.formats
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

DBC_PATH = Path(__file__).resolve().parents[1] / "dbc" / "j1939.dbc"

# message: (PGN, 29-bit identifier, length in bytes, GenMsgCycleTime in ms)
MESSAGES = {
    "EEC1": (61444, 0x0CF00400, 8, 20),
    "EEC2": (61443, 0x0CF00300, 8, 50),
    "EEC3": (65247, 0x18FEDF00, 8, 250),
    "EC1": (65251, 0x18FEE300, 39, 5000),
    "LFE": (65266, 0x18FEF200, 8, 100),
    "ETC1": (61442, 0x0CF00203, 8, 10),
    "ETC2": (61445, 0x18F00503, 8, 100),
    "CCVS": (65265, 0x18FEF100, 8, 100),
    "EBC1": (61441, 0x18F0010B, 8, 100),
    "AMB": (65269, 0x18FEF500, 8, 1000),
    "ET1": (65262, 0x18FEEE00, 8, 1000),
    "IC1": (65270, 0x18FEF600, 8, 500),
    "VW": (65258, 0x18FEEA00, 8, 1000),
    "FD": (65213, 0x18FEBD00, 8, 1000),
    "AIR1": (65198, 0x18FEAE0B, 8, 1000),
    "VP": (65267, 0x18FEF31C, 8, 200),
    "VDS": (65256, 0x18FEE81C, 8, 200),
    "TP_CM": (60416, 0x1CECFF00, 8, 0),
    "TP_DT": (60160, 0x1CEBFF00, 8, 0),
    "ADDRESS_CLAIMED": (60928, 0x18EEFF00, 8, 0),
    "REQUEST": (59904, 0x18EAFF00, 3, 0),
}

# (message, PGN, signal, SPN, J1939 start byte, start bit in that byte, length in bits,
#  scale, offset) - byte and bit counted from 1 as in J1939-71.
KEY_SIGNALS = [
    ("EEC1", 61444, "engine_torque_mode", 899, 1, 1, 4, 1, 0),
    ("EEC1", 61444, "actual_torque_high_res_pct", 4154, 1, 5, 4, 0.125, 0),
    ("EEC1", 61444, "driver_demand_torque_pct", 512, 2, 1, 8, 1, -125),
    ("EEC1", 61444, "actual_engine_torque_pct", 513, 3, 1, 8, 1, -125),
    ("EEC1", 61444, "engine_speed_rpm", 190, 4, 1, 16, 0.125, 0),
    ("EEC1", 61444, "torque_control_source_addr", 1483, 6, 1, 8, 1, 0),
    ("EEC1", 61444, "engine_starter_mode", 1675, 7, 1, 4, 1, 0),
    ("EEC1", 61444, "engine_demand_torque_pct", 2432, 8, 1, 8, 1, -125),
    ("EEC2", 61443, "accel_pedal_low_idle_switch", 558, 1, 1, 2, 1, 0),
    ("EEC2", 61443, "accel_pedal_kickdown_switch", 559, 1, 3, 2, 1, 0),
    ("EEC2", 61443, "accelerator_pedal_pct", 91, 2, 1, 8, 0.4, 0),
    ("EEC2", 61443, "engine_percent_load_pct", 92, 3, 1, 8, 1, 0),
    ("EEC3", 65247, "nominal_friction_torque_pct", 514, 1, 1, 8, 1, -125),
    ("EEC3", 65247, "desired_operating_speed_rpm", 515, 2, 1, 16, 0.125, 0),
    ("EEC3", 65247, "desired_speed_asymmetry_adj", 519, 4, 1, 8, 1, 0),
    ("EEC3", 65247, "est_parasitic_loss_pct", 2978, 5, 1, 8, 1, -125),
    ("EC1", 65251, "idle_speed_rpm", 188, 1, 1, 16, 0.125, 0),
    ("EC1", 65251, "idle_torque_pct", 539, 3, 1, 8, 1, -125),
    ("EC1", 65251, "point2_speed_rpm", 528, 4, 1, 16, 0.125, 0),
    ("EC1", 65251, "point2_torque_pct", 540, 6, 1, 8, 1, -125),
    ("EC1", 65251, "point3_speed_rpm", 529, 7, 1, 16, 0.125, 0),
    ("EC1", 65251, "point3_torque_pct", 541, 9, 1, 8, 1, -125),
    ("EC1", 65251, "point4_speed_rpm", 530, 10, 1, 16, 0.125, 0),
    ("EC1", 65251, "point4_torque_pct", 542, 12, 1, 8, 1, -125),
    ("EC1", 65251, "point5_speed_rpm", 531, 13, 1, 16, 0.125, 0),
    ("EC1", 65251, "point5_torque_pct", 543, 15, 1, 8, 1, -125),
    ("EC1", 65251, "point6_speed_rpm", 532, 16, 1, 16, 0.125, 0),
    ("EC1", 65251, "endspeed_governor_gain", 545, 18, 1, 16, 0.00078125, 0),
    ("EC1", 65251, "reference_engine_torque_nm", 544, 20, 1, 16, 1, 0),
    ("EC1", 65251, "max_override_speed_rpm", 533, 22, 1, 16, 0.125, 0),
    ("EC1", 65251, "max_override_time_s", 534, 24, 1, 8, 0.1, 0),
    ("EC1", 65251, "speed_ctrl_lower_limit_rpm", 535, 25, 1, 8, 10, 0),
    ("EC1", 65251, "speed_ctrl_upper_limit_rpm", 536, 26, 1, 8, 10, 0),
    ("EC1", 65251, "torque_ctrl_lower_limit_pct", 537, 27, 1, 8, 1, -125),
    ("EC1", 65251, "torque_ctrl_upper_limit_pct", 538, 28, 1, 8, 1, -125),
    ("EC1", 65251, "engine_moment_of_inertia_kgm2", 1794, 31, 1, 16, 0.004, 0),
    ("EC1", 65251, "default_torque_limit_nm", 1846, 33, 1, 16, 1, 0),
    ("LFE", 65266, "fuel_rate_l_per_h", 183, 1, 1, 16, 0.05, 0),
    ("LFE", 65266, "instant_fuel_economy_km_per_l", 184, 3, 1, 16, 1 / 512, 0),
    ("LFE", 65266, "avg_fuel_economy_km_per_l", 185, 5, 1, 16, 1 / 512, 0),
    ("LFE", 65266, "throttle_position_pct", 51, 7, 1, 8, 0.4, 0),
    ("ETC1", 61442, "driveline_engaged", 560, 1, 1, 2, 1, 0),
    ("ETC1", 61442, "converter_lockup_engaged", 573, 1, 3, 2, 1, 0),
    ("ETC1", 61442, "shift_in_process", 574, 1, 5, 2, 1, 0),
    ("ETC1", 61442, "output_shaft_speed_rpm", 191, 2, 1, 16, 0.125, 0),
    ("ETC1", 61442, "clutch_slip_pct", 522, 4, 1, 8, 0.4, 0),
    ("ETC1", 61442, "input_shaft_speed_rpm", 161, 6, 1, 16, 0.125, 0),
    ("ETC2", 61445, "selected_gear", 524, 1, 1, 8, 1, -125),
    ("ETC2", 61445, "actual_gear_ratio", 526, 2, 1, 16, 0.001, 0),
    ("ETC2", 61445, "current_gear", 523, 4, 1, 8, 1, -125),
    ("CCVS", 65265, "parking_brake_switch", 70, 1, 3, 2, 1, 0),
    ("CCVS", 65265, "wheel_based_speed_km_per_h", 84, 2, 1, 16, 1 / 256, 0),
    ("CCVS", 65265, "cruise_control_active", 595, 4, 1, 2, 1, 0),
    ("CCVS", 65265, "brake_switch", 597, 4, 5, 2, 1, 0),
    ("CCVS", 65265, "clutch_switch", 598, 4, 7, 2, 1, 0),
    ("EBC1", 61441, "brake_pedal_position_pct", 521, 2, 1, 8, 0.4, 0),
    ("AMB", 65269, "barometric_pressure_kpa", 108, 1, 1, 8, 0.5, 0),
    ("AMB", 65269, "ambient_air_temp_degc", 171, 4, 1, 16, 0.03125, -273),
    ("AMB", 65269, "air_inlet_temp_degc", 172, 6, 1, 8, 1, -40),
    ("ET1", 65262, "coolant_temp_degc", 110, 1, 1, 8, 1, -40),
    ("ET1", 65262, "fuel_temp_degc", 174, 2, 1, 8, 1, -40),
    ("ET1", 65262, "oil_temp_degc", 175, 3, 1, 16, 0.03125, -273),
    ("IC1", 65270, "boost_pressure_kpa", 102, 2, 1, 8, 2, 0),
    ("IC1", 65270, "intake_manifold_temp_degc", 105, 3, 1, 8, 1, -40),
    ("VW", 65258, "axle_location", 928, 1, 1, 8, 1, 0),
    ("VW", 65258, "axle_weight_kg", 582, 2, 1, 16, 0.5, 0),
    ("FD", 65213, "fan_speed_pct", 975, 1, 1, 8, 0.4, 0),
    ("FD", 65213, "fan_drive_state", 977, 2, 1, 4, 1, 0),
    ("AIR1", 65198, "pneumatic_supply_kpa", 46, 1, 1, 8, 8, 0),
    ("AIR1", 65198, "brake_circuit1_air_kpa", 1087, 3, 1, 8, 8, 0),
    ("AIR1", 65198, "brake_circuit2_air_kpa", 1088, 4, 1, 8, 8, 0),
    ("VP", 65267, "latitude_deg", 584, 1, 1, 32, 1e-7, -210),
    ("VP", 65267, "longitude_deg", 585, 5, 1, 32, 1e-7, -210),
    ("VDS", 65256, "compass_bearing_deg", 165, 1, 1, 16, 1 / 128, 0),
    ("VDS", 65256, "navigation_speed_km_per_h", 517, 3, 1, 16, 1 / 256, 0),
    ("VDS", 65256, "pitch_deg", 583, 5, 1, 16, 1 / 128, -200),
    ("VDS", 65256, "altitude_m", 580, 7, 1, 16, 0.125, -2500),
    ("TP_CM", 60416, "control_byte", 0, 1, 1, 8, 1, 0),
    ("TP_CM", 60416, "message_size_bytes", 0, 2, 1, 16, 1, 0),
    ("TP_CM", 60416, "total_packets", 0, 4, 1, 8, 1, 0),
    ("TP_CM", 60416, "max_packets_per_cts", 0, 5, 1, 8, 1, 0),
    ("TP_CM", 60416, "transported_pgn", 0, 6, 1, 24, 1, 0),
    ("TP_DT", 60160, "sequence_number", 0, 1, 1, 8, 1, 0),
    ("TP_DT", 60160, "packet_data", 0, 2, 1, 56, 1, 0),
    # J1939-81 NAME, transmitted least significant byte first
    ("ADDRESS_CLAIMED", 60928, "identity_number", 2837, 1, 1, 21, 1, 0),
    ("ADDRESS_CLAIMED", 60928, "manufacturer_code", 2838, 3, 6, 11, 1, 0),
    ("ADDRESS_CLAIMED", 60928, "ecu_instance", 2840, 5, 1, 3, 1, 0),
    ("ADDRESS_CLAIMED", 60928, "function_instance", 2839, 5, 4, 5, 1, 0),
    ("ADDRESS_CLAIMED", 60928, "function", 2841, 6, 1, 8, 1, 0),
    ("ADDRESS_CLAIMED", 60928, "reserved", 0, 7, 1, 1, 1, 0),
    ("ADDRESS_CLAIMED", 60928, "vehicle_system", 2842, 7, 2, 7, 1, 0),
    ("ADDRESS_CLAIMED", 60928, "vehicle_system_instance", 2843, 8, 1, 4, 1, 0),
    ("ADDRESS_CLAIMED", 60928, "industry_group", 2846, 8, 5, 3, 1, 0),
    ("ADDRESS_CLAIMED", 60928, "arbitrary_address_capable", 2844, 8, 8, 1, 1, 0),
    ("REQUEST", 59904, "requested_pgn", 2540, 1, 1, 24, 1, 0),
]

# Fields where 0xFE/0xFF are ordinary values (J1939-21 TP and Request, J1939-81 NAME,
# source addresses, identifiers): the decoder must not mask them.
NETWORK_MESSAGES = {"TP_CM", "TP_DT", "ADDRESS_CLAIMED", "REQUEST"}
NO_SPECIAL_VALUES_OUTSIDE_NETWORK = {
    ("EEC1", "torque_control_source_addr"),   # SPN 1483
    ("ETC1", "tx_control_source_addr"),       # SPN 1482
    ("VW", "axle_location"),                  # SPN 928, an identifier
}

# Dimensionless parameters that are neither states nor counts but carry no unit.
UNITLESS = {"selected_gear", "current_gear", "actual_gear_ratio", "desired_speed_asymmetry_adj"}

# unit -> name suffix (the project's naming rule: units in names)
UNIT_SUFFIX = {
    "%": "_pct", "rpm": "_rpm", "Nm": "_nm", "kPa": "_kpa", "degC": "_degc",
    "L/h": "_l_per_h", "km/L": "_km_per_l", "km/h": "_km_per_h", "deg": "_deg", "m": "_m",
    "kg": "_kg", "s": "_s", "kg m2": "_kgm2", "byte": "_bytes",
}
SUFFIX_EXEMPT = {"endspeed_governor_gain"}  # %/rpm; name fixed for later stages

# J1939-71: highest valid raw value by field length for parameters with special values.
J1939_RAW_MAX = {8: 250, 16: 0xFAFF, 32: 0xFAFFFFFF}


def j1939_pgn(frame_id: int) -> int:
    """PGN of a 29-bit identifier (SAE J1939-21): PDU1 (PF < 240) excludes the PS byte."""
    pf = (frame_id >> 16) & 0xFF
    ps = (frame_id >> 8) & 0xFF
    dp_edp = (frame_id >> 24) & 0x3
    return (dp_edp << 16) | (pf << 8) | (ps if pf >= 240 else 0)


@functools.cache
def load_db() -> cantools.database.can.Database:
    """The DBC loaded in cantools' default strict mode, any warning turned into an error."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return cantools.database.load_file(DBC_PATH)


def enum_attribute(db, owner, name: str) -> str:
    """An ENUM attribute of a message or signal as its text (cantools keeps the index)."""
    definition = db.dbc.attribute_definitions[name]
    attrs = owner.dbc.attributes if owner.dbc is not None else {}
    if name not in attrs:
        return definition.default_value
    return definition.choices[int(attrs[name].value)]


def special_values(db, signal) -> str:
    """The signal's J1939SpecialValues attribute ("Yes" unless set), SAE J1939-71 rule."""
    return enum_attribute(db, signal, "J1939SpecialValues")


def raw_range(signal) -> tuple[int, int]:
    """The signal's [minimum, maximum] as raw integers (exact for wide integer fields)."""
    raw = []
    for limit in (signal.minimum, signal.maximum):
        value = Fraction(limit) - Fraction(signal.offset)
        value /= Fraction(signal.scale)
        assert math.isclose(value, round(value), abs_tol=1e-6), signal.name
        raw.append(round(value))
    return raw[0], raw[1]


def all_signals():
    db = load_db()
    return [(m, s) for m in db.messages for s in m.signals]


# 1 ------------------------------------------------------------------------------------

def test_loads_strict_without_warnings_and_messages_match():
    db = load_db()
    assert {m.name for m in db.messages} == set(MESSAGES)
    for m in db.messages:
        pgn, frame_id, length, cycle_ms = MESSAGES[m.name]
        assert m.is_extended_frame, m.name
        assert m.frame_id == frame_id, m.name
        assert j1939_pgn(m.frame_id) == pgn, m.name
        assert m.length == length, m.name
        assert (m.cycle_time or 0) == cycle_ms, m.name  # cantools gives 0 as None
        assert enum_attribute(db, m, "VFrameFormat") == "J1939PG", m.name
        assert m.protocol == "j1939", m.name
        assert f"PGN {pgn}" in m.comment, m.name


def test_key_signals_match_j1939_positions():
    db = load_db()
    for msg, pgn, name, spn, byte, bit, length, scale, offset in KEY_SIGNALS:
        m = db.get_message_by_name(msg)
        assert j1939_pgn(m.frame_id) == pgn, msg
        s = m.get_signal_by_name(name)
        where = f"{msg}.{name}"
        assert s.spn == spn, where
        assert s.start == (byte - 1) * 8 + (bit - 1), where
        assert s.length == length, where
        assert math.isclose(s.scale, scale, rel_tol=1e-12), where
        assert s.offset == offset, where


def test_special_values_attribute():
    db = load_db()
    expected_no = {(m.name, s.name) for m, s in all_signals() if m.name in NETWORK_MESSAGES}
    expected_no |= NO_SPECIAL_VALUES_OUTSIDE_NETWORK
    actual_no = {(m.name, s.name) for m, s in all_signals() if special_values(db, s) == "No"}
    assert actual_no == expected_no
    definition = db.dbc.attribute_definitions["J1939SpecialValues"]
    assert definition.choices == ["Yes", "No"]
    assert definition.default_value == "Yes"


def test_hand_checked_eec1_frame_from_a_truck():
    eec1 = load_db().get_message_by_name("EEC1")
    decoded = eec1.decode(bytes.fromhex("21 9B 9B DD 2F 00 0F 9B"), decode_choices=False)
    assert decoded["engine_speed_rpm"] == 0x2FDD * 0.125 == 1531.625
    assert decoded["actual_engine_torque_pct"] == 30
    assert decoded["driver_demand_torque_pct"] == 30
    assert decoded["engine_demand_torque_pct"] == 30
    assert decoded["engine_torque_mode"] == 1      # accelerator pedal
    assert decoded["torque_control_source_addr"] == 0


# 2 ------------------------------------------------------------------------------------

def test_every_signal_has_spn_unit_comment_and_valid_range():
    for m, s in all_signals():
        where = f"{m.name}.{s.name}"
        assert s.spn is not None, where
        assert 0 <= s.spn <= 524287, where
        if s.spn == 0:  # only J1939-21 TP fields and the reserved NAME bit lack an SPN
            assert m.name in {"TP_CM", "TP_DT"} or s.name == "reserved", where
        assert s.comment and f"SPN {s.spn}" in s.comment, where
        assert s.byte_order == "little_endian", where
        assert not s.is_signed and not s.is_float, where
        assert s.minimum is not None and s.maximum is not None, where
        assert s.minimum <= s.maximum, where
        lo, hi = raw_range(s)
        assert 0 <= lo <= hi <= (1 << s.length) - 1, where
        if not s.unit:
            stateful = s.length <= 4 or special_values(load_db(), s) == "No"
            assert stateful or s.name in UNITLESS, where


def test_j1939_valid_ranges():
    db = load_db()
    for m, s in all_signals():
        where = f"{m.name}.{s.name}"
        lo, hi = raw_range(s)
        if special_values(db, s) == "No":
            assert (lo, hi) == (0, (1 << s.length) - 1), where
        elif s.length in J1939_RAW_MAX:
            assert (lo, hi) == (0, J1939_RAW_MAX[s.length]), where
        elif s.length == 2:
            assert (lo, hi) == (0, 1), where      # 10 error, 11 not available
        elif s.length == 4:
            assert lo == 0 and hi <= 14, where    # 1111 not available
        else:
            pytest.fail(f"{where}: no J1939 range rule for {s.length} bits")


def test_names_and_layout():
    name_rule = re.compile(r"^[a-z][a-z0-9]*(_[a-z0-9]+)*$")
    for m in load_db().messages:
        names = [s.name for s in m.signals]
        assert len(names) == len(set(names)), m.name
        used = 0
        for s in m.signals:
            where = f"{m.name}.{s.name}"
            assert name_rule.match(s.name) and len(s.name) <= 32, where
            if s.unit in UNIT_SUFFIX and s.name not in SUFFIX_EXEMPT:
                assert s.name.endswith(UNIT_SUFFIX[s.unit]), where
            bits = ((1 << s.length) - 1) << s.start
            assert bits & used == 0, f"{where} overlaps another signal"
            assert s.start + s.length <= 8 * m.length, f"{where} outside the message"
            used |= bits


# 3 ------------------------------------------------------------------------------------

def physical_value(signal):
    """Values in [minimum, maximum]: on the signal's resolution, and anywhere between."""
    lo, hi = raw_range(signal)
    on_grid = st.integers(lo, hi).map(lambda raw: raw * signal.scale + signal.offset)
    if signal.scale == 1 and signal.offset == 0:
        return on_grid
    between = st.floats(signal.minimum, signal.maximum, allow_nan=False)
    return st.one_of(on_grid, between)


@pytest.mark.parametrize("message_name", sorted(MESSAGES))
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_encode_decode_round_trip(message_name, data):
    message = load_db().get_message_by_name(message_name)
    values = {s.name: data.draw(physical_value(s), label=s.name) for s in message.signals}
    frame = message.encode(values)
    assert len(frame) == message.length
    decoded = message.decode(frame, decode_choices=False)
    for s in message.signals:
        tolerance = s.scale / 2 + 1e-9 * max(1.0, abs(values[s.name]))
        assert abs(decoded[s.name] - values[s.name]) <= tolerance, s.name


# 4 ------------------------------------------------------------------------------------

def test_canmatrix_agrees_with_cantools(caplog):
    with caplog.at_level(logging.WARNING):
        cm = canmatrix.formats.loadp_flat(str(DBC_PATH))
    assert [r.getMessage() for r in caplog.records if r.name.startswith("canmatrix")] == []
    db = load_db()
    assert {f.name for f in cm.frames} == {m.name for m in db.messages}
    special_default = cm.signal_defines["J1939SpecialValues"].defaultValue
    for m in db.messages:
        f = cm.frame_by_name(m.name)
        assert f.arbitration_id.extended and f.is_j1939, m.name
        assert f.arbitration_id.id == m.frame_id, m.name
        assert f.arbitration_id.pgn == j1939_pgn(m.frame_id), m.name
        assert f.size == m.length, m.name
        assert int(f.attributes["GenMsgCycleTime"]) == (m.cycle_time or 0), m.name
        assert f.attributes["VFrameFormat"] == "J1939PG", m.name
        assert {s.name for s in f.signals} == {s.name for s in m.signals}, m.name
        for s in m.signals:
            c = f.signal_by_name(s.name)
            where = f"{m.name}.{s.name}"
            assert c.get_startbit() == s.start, where
            assert c.size == s.length, where
            assert math.isclose(float(c.factor), s.scale, rel_tol=1e-12), where
            assert float(c.offset) == s.offset, where
            assert math.isclose(float(c.min), s.minimum, rel_tol=1e-12, abs_tol=1e-12), where
            assert math.isclose(float(c.max), s.maximum, rel_tol=1e-12), where
            assert c.is_little_endian and not c.is_signed, where
            assert (c.unit or "") == (s.unit or ""), where
            assert int(c.attributes["SPN"]) == s.spn, where
            cm_special = c.attributes.get("J1939SpecialValues", special_default)
            assert cm_special == special_values(db, s), where
