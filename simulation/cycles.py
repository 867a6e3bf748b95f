"""Drive cycles: the UITP SORT cycles built from their definitions, and speed traces from CSV.

A :class:`Cycle` is a speed trace over time with the road grade and the stops, held as
numpy arrays (struct-of-arrays, like :class:`acquisition.frames.FrameBatch`), with the
statistics a cycle is judged by: distance, duration, mean speed including stops, idle
share, top speed and the mean acceleration of each acceleration phase.

SORT (Standardised On-Road Test cycles) is the UITP protocol for measuring the energy
consumption of city buses [1]_. Each SORT cycle is three trapezes, each followed by a
stop: accelerate from rest to a target speed, cruise, decelerate at 0.8 m/s² to rest,
stand still. The segment distance is the distance of the whole trapeze (accelerate +
cruise + decelerate). The SORT document prescribes the acceleration as a speed-time curve
whose *mean* acceleration (target speed / time to reach it) is 1.03, 0.77, 0.62, 0.57 and
0.46 m/s² for 20, 30, 40, 50 and 60 km/h; Yılmazlar & Taymaz [2]_ drive those trapezes
(their Table 3) in their virtual SORT tests.

Here the acceleration is *constant at that mean*: it reaches the target speed in the same
time as the SORT curve, but covers less distance doing so (a curve whose acceleration
falls with speed is faster early on), so the cruise phase is a little longer and the mean
speed a little lower than with the curve. The results are SORT 1 12.1 km/h, SORT 2
18.0 km/h, SORT 3 25.3 km/h (the "about 12, 18 and 25 km/h" quoted for SORT).

References
----------
.. [1] UITP, "SORT — Standardised On-Road Test cycles", International Association of
   Public Transport, Brussels, 2nd ed. 2009 / 2014 revision.
.. [2] A. M. Yılmazlar, İ. Taymaz, "Virtual analysis and optimization of fuel consumption
   for diesel-powered buses", Int. J. Automotive Science and Technology 8(3), 354–360,
   2024, §1 (Fig. 3–5) and §2.2 (Table 3). doi:10.29228/ijastech..1487514
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np

from acquisition.errors import InputError
from simulation.textio import is_number

KMH_PER_MS = 3.6
#: Deceleration of every SORT trapeze, m/s² [1].
SORT_DECELERATION_M_PER_S2 = 0.8
#: Mean acceleration from rest to the target speed (km/h -> m/s²), SORT [1], [2] Table 3.
SORT_MEAN_ACCELERATION_M_PER_S2 = {20: 1.03, 30: 0.77, 40: 0.62, 50: 0.57, 60: 0.46}
#: Trapezes of each SORT cycle: (target speed km/h, segment distance m, stop s) [1].
SORT_TRAPEZES = {
    1: ((20, 100.0, 20.0), (30, 200.0, 20.0), (40, 220.0, 20.0)),
    2: ((20, 100.0, 20.0), (40, 220.0, 20.0), (50, 600.0, 20.0)),
    3: ((30, 200.0, 20.0), (50, 600.0, 10.0), (60, 650.0, 10.0)),
}
#: Below this speed a sample of a recorded trace counts as standing still, m/s.
STOP_SPEED_M_PER_S = 0.05
#: An interval whose acceleration exceeds this belongs to an acceleration phase, m/s².
ACCELERATION_THRESHOLD_M_PER_S2 = 0.05
DEFAULT_DT_S = 0.1


@dataclass(frozen=True)
class Cycle:
    """A drive cycle: speed over time, with road grade and stop flags.

    Attributes
    ----------
    time_s : strictly increasing sample times, s.
    speed_m_per_s : vehicle speed, m/s (>= 0).
    grade : road grade as rise/run (0.05 = 5 %), dimensionless.
    stop : True where the vehicle is at a stop (standing still, a dwell of the cycle).
    name : what the cycle is called (``"SORT 1"``, a file name).
    rejected_rows : (line, reason) of the rows of a CSV that were left out.
    channels : measured channels along the trace, by name with the unit in it
        (``parasitic_power_w``, ``ambient_temp_degc``, ``mass_kg``), one value per sample
        (NaN: not available); effects of the ``cycle_channel`` form read them.
    """

    time_s: np.ndarray
    speed_m_per_s: np.ndarray
    grade: np.ndarray
    stop: np.ndarray
    name: str = ""
    rejected_rows: tuple[tuple[int, str], ...] = field(default=())
    channels: dict[str, np.ndarray] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.time_s, dtype=float)
        n = t.shape[0]
        for label in ("speed_m_per_s", "grade", "stop"):
            if np.shape(getattr(self, label)) != (n,):
                raise ValueError(f"{label} has shape {np.shape(getattr(self, label))}, "
                                 f"time_s has ({n},)")
        if n < 2 or np.any(np.diff(t) <= 0):
            raise ValueError("a cycle needs at least two samples at strictly increasing times")
        object.__setattr__(self, "time_s", t)
        object.__setattr__(self, "speed_m_per_s", np.asarray(self.speed_m_per_s, dtype=float))
        object.__setattr__(self, "grade", np.asarray(self.grade, dtype=float))
        object.__setattr__(self, "stop", np.asarray(self.stop, dtype=bool))
        channels = {str(k): np.asarray(v, dtype=float) for k, v in dict(self.channels).items()}
        for label, values in channels.items():
            if values.shape != (n,):
                raise ValueError(f"channel {label} has shape {values.shape}, time_s has ({n},)")
        object.__setattr__(self, "channels", channels)

    def __len__(self) -> int:
        return self.time_s.shape[0]

    # ---- statistics -------------------------------------------------------------------
    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample, s."""
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def position_m(self) -> np.ndarray:
        """Distance travelled up to each sample (trapezoidal rule on the speed), m."""
        steps = 0.5 * (self.speed_m_per_s[1:] + self.speed_m_per_s[:-1]) * np.diff(self.time_s)
        return np.concatenate(([0.0], np.cumsum(steps)))

    @property
    def distance_m(self) -> float:
        """Distance of the whole cycle, m (exact for a piecewise-linear speed trace)."""
        return float(self.position_m[-1])

    @property
    def mean_speed_km_per_h(self) -> float:
        """Distance / duration, stops included, km/h (the SORT 'average speed')."""
        return self.distance_m / self.duration_s * KMH_PER_MS

    @property
    def max_speed_km_per_h(self) -> float:
        """Highest speed of the trace, km/h."""
        return float(self.speed_m_per_s.max() * KMH_PER_MS)

    @property
    def idle_share(self) -> float:
        """Share of the duration spent at a stop (intervals whose both ends are stops), 0..1."""
        idle = self.stop[1:] & self.stop[:-1]
        return float(np.diff(self.time_s)[idle].sum() / self.duration_s)

    @property
    def acceleration_m_per_s2(self) -> np.ndarray:
        """Acceleration at each sample (second-order central differences), m/s²."""
        return np.gradient(self.speed_m_per_s, self.time_s)

    def acceleration_phases(self, threshold_m_per_s2: float = ACCELERATION_THRESHOLD_M_PER_S2
                            ) -> np.ndarray:
        """Sample index ranges ``[[start, end], …]`` of runs of accelerating intervals.

        An interval accelerates when Δv/Δt > ``threshold_m_per_s2``; a phase runs from the
        first sample of its first interval to the last sample of its last one.
        """
        rising = np.diff(self.speed_m_per_s) / np.diff(self.time_s) > threshold_m_per_s2
        edges = np.diff(np.concatenate(([0], rising.astype(np.int8), [0])))
        starts = np.flatnonzero(edges == 1)
        ends = np.flatnonzero(edges == -1)
        return np.column_stack((starts, ends)).astype(np.int64)

    def phase_mean_accelerations_m_per_s2(
            self, threshold_m_per_s2: float = ACCELERATION_THRESHOLD_M_PER_S2) -> np.ndarray:
        """Mean acceleration Δv/Δt of each acceleration phase, m/s².

        This is the SORT definition of mean acceleration (target speed over time to reach
        it). On a resampled trace the phase boundaries fall on the sample grid, so the
        phase can be up to two samples longer than the true one and its mean lower by at
        most 2·dt/phase duration.
        """
        phases = self.acceleration_phases(threshold_m_per_s2)
        s, e = phases[:, 0], phases[:, 1]
        dv = self.speed_m_per_s[e] - self.speed_m_per_s[s]
        return dv / (self.time_s[e] - self.time_s[s])

    def stats(self) -> dict[str, float | list[float]]:
        """All statistics in one JSON-ready dict (SI units and km/h as named)."""
        return {
            "name": self.name,
            "distance_m": self.distance_m,
            "duration_s": self.duration_s,
            "mean_speed_km_per_h": self.mean_speed_km_per_h,
            "max_speed_km_per_h": self.max_speed_km_per_h,
            "idle_share": self.idle_share,
            "phase_mean_accelerations_m_per_s2":
                self.phase_mean_accelerations_m_per_s2().tolist(),
        }

    # ---- transforms ---------------------------------------------------------------------
    def resample(self, dt_s: float = DEFAULT_DT_S) -> "Cycle":
        """The cycle on a fixed time step (linear interpolation), starting at the first sample.

        The last sample is at the first grid point at or after the original end; speed and
        grade are held at their final values up to it (so a cycle that ends at a stop gains
        at most one step of standing still). A new sample is a stop when both original
        samples around it are.
        """
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        t0 = self.time_s[0]
        steps = math.ceil(round(self.duration_s / dt_s, 9))
        t = t0 + dt_s * np.arange(steps + 1)
        speed = np.interp(t, self.time_s, self.speed_m_per_s)
        grade = np.interp(t, self.time_s, self.grade)
        stop = np.interp(t, self.time_s, self.stop.astype(float)) > 1.0 - 1e-9
        channels = {k: np.interp(t, self.time_s, v) for k, v in self.channels.items()}
        return Cycle(t, speed, grade, stop, self.name, self.rejected_rows, channels)

    def repeat(self, times: int) -> "Cycle":
        """The cycle driven ``times`` times back to back (the SORT protocol repeats cycles)."""
        if times < 1:
            raise ValueError(f"times must be >= 1, got {times}")
        t = self.time_s - self.time_s[0]
        period = t[-1]
        tt = np.concatenate([t[(1 if i else 0):] + i * period for i in range(times)])
        def tile(a):
            return np.concatenate([a[(1 if i else 0):] for i in range(times)])
        return Cycle(tt, tile(self.speed_m_per_s), tile(self.grade), tile(self.stop),
                     f"{self.name} ×{times}" if self.name else "",
                     channels={k: tile(v) for k, v in self.channels.items()})


# ---- SORT ---------------------------------------------------------------------------------
def trapeze_knots(target_km_per_h: float, distance_m: float, stop_s: float,
                  mean_acceleration_m_per_s2: float,
                  deceleration_m_per_s2: float = SORT_DECELERATION_M_PER_S2
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Corner times (from 0) and speeds of one SORT trapeze and its stop, s and m/s.

    Accelerate at the mean acceleration to the target speed, cruise, decelerate, stand
    for ``stop_s``. ``distance_m`` is the whole trapeze (accelerate + cruise + decelerate).
    Raises ValueError when the distance is too short to reach the target speed.
    """
    v = target_km_per_h / KMH_PER_MS
    t_acc = v / mean_acceleration_m_per_s2
    t_dec = v / deceleration_m_per_s2
    cruise_m = distance_m - 0.5 * v * (t_acc + t_dec)
    if cruise_m < -1e-9 * distance_m:
        raise ValueError(f"{distance_m} m is too short to reach {target_km_per_h} km/h")
    t_cruise = max(cruise_m, 0.0) / v
    times = np.cumsum([0.0, t_acc, t_cruise, t_dec, stop_s])
    return times, np.array([0.0, v, v, 0.0, 0.0])


def sort_cycle(number: int, dt_s: float | None = DEFAULT_DT_S) -> Cycle:
    """SORT 1 (heavy urban), 2 (easy urban) or 3 (easy suburban) from its definition [1].

    Three trapezes (:data:`SORT_TRAPEZES`), each followed by its stop, on a flat road, with
    constant acceleration at the SORT mean acceleration (see the module docstring for what
    that changes). ``dt_s=None`` gives the exact piecewise-linear trace at its corners;
    otherwise it is resampled to ``dt_s`` (10 Hz by default).
    """
    if number not in SORT_TRAPEZES:
        raise ValueError(f"SORT cycles are 1, 2 and 3, not {number!r}")
    times, speeds, stops = [np.zeros(1)], [np.zeros(1)], [np.ones(1, dtype=bool)]
    t_end = 0.0
    for target, distance, stop_s in SORT_TRAPEZES[number]:
        t, v = trapeze_knots(target, distance, stop_s, SORT_MEAN_ACCELERATION_M_PER_S2[target])
        times.append(t_end + t[1:])
        speeds.append(v[1:])
        stops.append(np.array([False, False, True, True]))
        t_end += t[-1]
    cycle = Cycle(np.concatenate(times), np.concatenate(speeds),
                  np.zeros(sum(len(t) for t in times)), np.concatenate(stops),
                  f"SORT {number}")
    return cycle if dt_s is None else cycle.resample(dt_s)


def sort_segment_distances_m(number: int) -> tuple[float, ...]:
    """Segment (whole trapeze) distances of SORT ``number``, m."""
    return tuple(d for _, d, _ in SORT_TRAPEZES[number])


# ---- CSV ------------------------------------------------------------------------------------
def _column_roles(header: list[str], path, line: int) -> tuple[int, int, int | None]:
    """Indices of time, speed and (optional) grade in a header row, by name."""
    names = [h.strip().lower() for h in header]
    def find(word):
        hits = [i for i, h in enumerate(names) if word in h]
        return hits[0] if hits else None
    time_i, speed_i, grade_i = find("time"), find("speed"), find("grade")
    if time_i is None or speed_i is None:
        raise InputError(f"header {header!r} needs a 'time' (s) and a 'speed' (km/h) column",
                         path=path, line=line)
    return time_i, speed_i, grade_i


def read_cycle_csv(path: str | PathLike, *, name: str | None = None,
                   on_error: str = "raise", dt_s: float | None = None) -> Cycle:
    """Read a speed trace from CSV: time (s), speed (km/h) and optionally grade (%).

    The first row may be a header; columns are then found by name (containing ``time``,
    ``speed``, ``grade``), and every other named column is a measured channel
    (:attr:`Cycle.channels`, e.g. ``parasitic_power_w``; an empty or ``nan`` value is "not
    available"); without a header they are time, speed[, grade] in that order. Blank lines
    and lines starting with ``#`` are skipped. A bad row (not a number, not finite, a
    negative speed, a time not after the previous row's) raises :class:`InputError`
    naming the file and line; with ``on_error="skip"`` it is left out instead and listed
    in :attr:`Cycle.rejected_rows`. Samples below :data:`STOP_SPEED_M_PER_S` are stops.
    ``dt_s`` resamples the result.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', not {on_error!r}")
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(f"cannot read the cycle: {exc.strerror or exc}", path=path) from exc
    except UnicodeDecodeError as exc:
        raise InputError("not a text (UTF-8) CSV file", path=path) from exc
    roles: tuple[int, int, int | None] | None = None
    channel_cols: dict[str, int] = {}
    rows: list[tuple[float, ...]] = []
    rejected: list[tuple[int, str]] = []

    def reject(line: int, reason: str) -> None:
        if on_error == "raise":
            raise InputError(reason, path=path, line=line)
        rejected.append((line, reason))

    for line, fields in enumerate(csv.reader(text.splitlines()), start=1):
        if not fields or not "".join(fields).strip() or fields[0].lstrip().startswith("#"):
            continue
        if roles is None and not rows and not all(is_number(f) for f in fields if f.strip()):
            roles = _column_roles(fields, path, line)
            channel_cols = {f.strip(): i for i, f in enumerate(fields)
                            if i not in roles and f.strip()}
            continue
        time_i, speed_i, grade_i = roles or (0, 1, 2 if len(fields) > 2 else None)
        need = max(i for i in (time_i, speed_i, grade_i, *channel_cols.values())
                   if i is not None) + 1
        if len(fields) < need:
            reject(line, f"expected {need} fields, found {len(fields)}")
            continue
        try:
            t = float(fields[time_i])
            v = float(fields[speed_i])
            g = float(fields[grade_i]) if grade_i is not None and fields[grade_i].strip() else 0.0
            extra = tuple(float(fields[i]) if fields[i].strip() else math.nan
                          for i in channel_cols.values())
        except ValueError:
            reject(line, f"not a number in {fields!r}")
            continue
        if not (math.isfinite(t) and math.isfinite(v) and math.isfinite(g)):
            reject(line, f"not a finite number in {fields!r}")
        elif v < 0:
            reject(line, f"negative speed {v} km/h")
        elif rows and t <= rows[-1][0]:
            reject(line, f"time {t} s is not after the previous row's {rows[-1][0]} s")
        else:
            rows.append((t, v, g, *extra))
    if len(rows) < 2:
        raise InputError(f"a cycle needs at least two good rows, found {len(rows)}", path=path)
    data = np.array(rows)
    speed = data[:, 1] / KMH_PER_MS
    channels = {label: data[:, 3 + k] for k, label in enumerate(channel_cols)}
    cycle = Cycle(data[:, 0], speed, data[:, 2] / 100.0, speed < STOP_SPEED_M_PER_S,
                  name or path.stem, tuple(rejected), channels)
    return cycle if dt_s is None else cycle.resample(dt_s)


def write_cycle_csv(cycle: Cycle, path: str | PathLike) -> None:
    """Write a cycle as CSV with a header: time_s, speed_km_per_h, grade_pct, then its
    channels by name (``nan`` where not available)."""
    names = list(cycle.channels)
    data = np.column_stack((cycle.time_s, cycle.speed_m_per_s * KMH_PER_MS, cycle.grade * 100,
                            *(cycle.channels[k] for k in names)))
    np.savetxt(path, data, delimiter=",",
               header=",".join(["time_s", "speed_km_per_h", "grade_pct", *names]),
               comments="", fmt="%.10g")
