"""The share of the acceleration an accelerometer-based VDS pitch reads
(identification/pitch_acceleration.py): recovered from the drive alone on known truth, left
alone on a GNSS/gyro pitch, said when the drive cannot tell; align applies it."""
from __future__ import annotations

import json

import numpy as np
import pytest

from identification.pitch_acceleration import corrected_pitch_deg, pitch_acceleration_share
from simulation.synth import pitch_reading_deg

CFG = {"bin_m": 25.0, "min_speed_m_per_s": 1.0, "min_samples": 600, "min_share": 0.05}


def stop_and_go(minutes: float = 20.0, seed: int = 0, dt: float = 0.1):
    """A city drive at 10 Hz: accelerate at 1 m/s² to 12 m/s, cruise, brake at 1.2 m/s²,
    stand; over hills of 2 km (grade to ±4 %). Returns t, distance, speed, acceleration,
    grade angle (degrees)."""
    rng = np.random.default_rng(seed)
    a_seq = []
    while len(a_seq) * dt < minutes * 60:
        cruise, stand = rng.uniform(10, 40), rng.uniform(5, 20)
        a_seq += [1.0] * 120 + [0.0] * int(cruise / dt) + [-1.2] * 100 + [0.0] * int(stand / dt)
    a = np.array(a_seq[: int(minutes * 60 / dt)])
    v = np.clip(np.cumsum(a) * dt, 0.0, None)
    a = np.gradient(v, dt)
    d = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    grade_deg = np.degrees(np.arctan(0.04 * np.sin(2 * np.pi * d / 2000.0)
                                     + 0.015 * np.sin(2 * np.pi * d / 700.0 + 1.0)))
    return np.arange(len(a)) * dt, d, v, a, grade_deg


@pytest.mark.parametrize("k, sigma_deg", [(1.0, 0.3), (0.6, 0.5), (0.75, 0.1)])
def test_share_recovered_within_its_interval(k, sigma_deg):
    _, d, v, a, grade = stop_and_go(seed=int(k * 10))
    rng = np.random.default_rng(1)
    pitch = pitch_reading_deg(grade, a, k) + rng.normal(0, sigma_deg, len(a))
    got = pitch_acceleration_share(d, v, a, pitch, CFG)
    assert got["applied"], got
    assert got["k"] == pytest.approx(k, abs=0.03), got
    assert got["ci"][0] <= k <= got["ci"][1], got
    # the corrected pitch is the grade again, up to the noise
    fixed = corrected_pitch_deg(pitch, a, got["k"])
    moving = v > 1.0
    assert np.sqrt(np.mean((fixed - grade)[moving] ** 2)) < 1.3 * sigma_deg


def test_a_gnss_pitch_is_left_as_sent():
    _, d, v, a, grade = stop_and_go(seed=3)
    pitch = grade + np.random.default_rng(2).normal(0, 0.4, len(a))
    got = pitch_acceleration_share(d, v, a, pitch, CFG)
    assert not got["applied"] and ("not clear of 0" in got["why"] or "not beyond" in got["why"])
    assert abs(got["k"]) < 0.05


def test_too_short_a_drive_is_said():
    _, d, v, a, grade = stop_and_go(minutes=0.5)
    got = pitch_acceleration_share(d, v, a, pitch_reading_deg(grade, a, 1.0), CFG)
    assert not got["applied"] and got["k"] is None and "moving samples" in got["why"]


def test_constant_speed_cannot_tell():
    d = np.arange(20000) * 1.0
    v, a = np.full(d.size, 10.0), np.zeros(d.size)
    got = pitch_acceleration_share(d, v, a, np.zeros(d.size), CFG)
    assert not got["applied"] and "does not change" in got["why"]


def test_nan_samples_are_left_out():
    _, d, v, a, grade = stop_and_go(seed=5)
    pitch = pitch_reading_deg(grade, a, 0.8)
    pitch[::7] = np.nan
    got = pitch_acceleration_share(d, v, a, pitch, CFG)
    assert got["applied"] and got["k"] == pytest.approx(0.8, abs=0.02)
    assert np.isnan(corrected_pitch_deg(pitch, a, 0.8)[::7]).all()
