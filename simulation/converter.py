"""The hydrodynamic (Föttinger) torque converter with lockup clutch.

Yılmazlar & Taymaz (2024, IJASTECH 8(3)) Eq. 4–8 write the converter as T_in = k_in·ω_in²,
T_out = k_out·ω_out², k = f(s), s = ω_out/ω_in, μ = T_out/T_in.  busmap uses the equivalent
VDI 2153 / VECTO ``.vtcc`` form, which tabulates the same capacity as the pump torque at a
reference pump speed of 1000 rpm:

    ν   = n_out / n_in                       speed ratio (the paper's s)
    T_in  = MP1000(ν) · (n_in / 1000)²       pump (input) torque, N m   (k_in = MP1000/ω_1000²)
    T_out = μ(ν) · T_in                      turbine (output) torque, N m
    η   = μ · ν                              efficiency (power out / power in), ν ≤ 1

μ(ν) and MP1000(ν) are interpolated linearly in the :class:`~simulation.maps.ConverterCurve`
(held at the end values beyond the table).  For ν > 1 (overrun: the vehicle drives the
engine) MP1000 < 0 and power flows from turbine to pump; the efficiency is then
1/(μ·ν).  With the lockup clutch closed the converter is a rigid shaft: ν = 1, μ = 1,
T_out = T_in, no slip loss.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulation.maps import REFERENCE_SPEED_RPM, ConverterCurve, read_vtcc

RPM_TO_RAD_PER_S = 2.0 * np.pi / 60.0


class NoConverterSolution(ValueError):
    """No speed ratio in the converter's table gives the requested torque."""


def speed_ratio(pump_speed_rpm, turbine_speed_rpm) -> np.ndarray:
    """ν = n_turbine / n_pump (Eq. 7's s), dimensionless; NaN where the pump stands still."""
    n_in = np.asarray(pump_speed_rpm, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n_in > 0, np.asarray(turbine_speed_rpm, float) / n_in, np.nan)


@dataclass
class ConverterState:
    """One operating point per element (arrays): speeds rpm, torques N m, loss W."""

    speed_ratio: np.ndarray
    torque_ratio: np.ndarray
    pump_speed_rpm: np.ndarray
    turbine_speed_rpm: np.ndarray
    pump_torque_nm: np.ndarray
    turbine_torque_nm: np.ndarray
    loss_w: np.ndarray


class TorqueConverter:
    """A torque converter from its characteristic curve (:class:`ConverterCurve`)."""

    #: Speed ratios below this count as stall (ν → 0) in the inverse solution.
    NU_MIN = 1e-6

    def __init__(self, curve: ConverterCurve) -> None:
        self.curve = curve
        nu = curve.speed_ratio
        if len(nu) < 2 or np.any(np.diff(nu) <= 0):
            raise ValueError("speed ratio must increase strictly over at least 2 points")

    @classmethod
    def from_file(cls, path) -> "TorqueConverter":
        """Build from a VECTO ``.vtcc`` (or busmap CSV with those columns)."""
        return cls(read_vtcc(path))

    # ------------------------------------------------------------------ characteristic
    def torque_ratio(self, nu) -> np.ndarray:
        """μ(ν), dimensionless, linear in the table."""
        return np.interp(nu, self.curve.speed_ratio, self.curve.torque_ratio)

    def mp1000_nm(self, nu) -> np.ndarray:
        """Pump torque at 1000 rpm pump speed, MP1000(ν), N m."""
        return np.interp(nu, self.curve.speed_ratio, self.curve.mp1000_nm)

    def efficiency(self, nu) -> np.ndarray:
        """η(ν): μ·ν for ν ≤ 1 (pump drives turbine), 1/(μ·ν) for ν > 1 (overrun)."""
        nu = np.asarray(nu, float)
        forward = self.torque_ratio(nu) * nu
        with np.errstate(divide="ignore"):
            return np.where(nu <= 1.0, forward, 1.0 / forward)

    def pump_torque_nm(self, pump_speed_rpm, turbine_speed_rpm) -> np.ndarray:
        """T_in = MP1000(ν)·(n_in/1000)², N m (Eq. 4 in VDI 2153 form)."""
        n_in = np.asarray(pump_speed_rpm, float)
        nu = speed_ratio(n_in, turbine_speed_rpm)
        return np.where(n_in > 0, self.mp1000_nm(nu) * (n_in / REFERENCE_SPEED_RPM) ** 2, 0.0)

    def turbine_torque_nm(self, pump_speed_rpm, turbine_speed_rpm) -> np.ndarray:
        """T_out = μ(ν)·T_in, N m (Eq. 8)."""
        nu = speed_ratio(pump_speed_rpm, turbine_speed_rpm)
        return np.where(np.isnan(nu), 0.0, self.torque_ratio(nu)
                        * self.pump_torque_nm(pump_speed_rpm, turbine_speed_rpm))

    def operate(self, pump_speed_rpm, turbine_speed_rpm, locked=False,
                engine_torque_nm=None) -> ConverterState:
        """The operating point at given pump and turbine speeds.

        Where ``locked`` (bool array or scalar) the lockup clutch is closed: the turbine turns
        with the pump (ν = 1, the turbine speed argument is ignored), μ = 1, and the torque is
        what the engine delivers, ``engine_torque_nm`` (required then), with no slip loss.
        """
        n_in, n_out, lock = np.broadcast_arrays(np.asarray(pump_speed_rpm, float),
                                                np.asarray(turbine_speed_rpm, float),
                                                np.asarray(locked, bool))
        if lock.any() and engine_torque_nm is None:
            raise ValueError("a locked converter passes the engine torque: give engine_torque_nm")
        engine = np.broadcast_to(np.asarray(0.0 if engine_torque_nm is None
                                            else engine_torque_nm, float), n_in.shape)
        n_out = np.where(lock, n_in, n_out)
        nu = np.where(lock, 1.0, speed_ratio(n_in, n_out))
        mu = np.where(lock, 1.0, self.torque_ratio(nu))
        t_in = np.where(lock, engine, self.pump_torque_nm(n_in, n_out))
        t_out = mu * t_in
        loss = (t_in * n_in - t_out * n_out) * RPM_TO_RAD_PER_S
        return ConverterState(nu, mu, n_in, n_out, t_in, t_out, np.where(lock, 0.0, loss))

    # ------------------------------------------------------------------ inverse problems
    def _solve_nu(self, turbine_speed_rpm, target, weight, outside: str) -> np.ndarray:
        """Vectorised bisection for ν with weight(ν)·(n_out/1000)²/ν² = target.

        For a well-formed table the left side falls strictly from +∞ (ν → 0) through 0
        (coupling) to the overrun end of the table, so the root is unique (see
        :meth:`check_monotone`); otherwise bisection still returns one root of a bracket.
        """
        n_out = np.asarray(turbine_speed_rpm, float)
        target = np.asarray(target, float)
        n_out, target = np.broadcast_arrays(n_out, target)
        scale = (n_out / REFERENCE_SPEED_RPM) ** 2

        def residual(nu):
            return weight(nu) * scale / nu ** 2 - target

        lo = np.full(n_out.shape, self.NU_MIN)
        hi = np.full(n_out.shape, float(self.curve.speed_ratio[-1]))
        r_lo, r_hi = residual(lo), residual(hi)
        solvable = (r_lo >= 0) & (r_hi <= 0)
        for _ in range(60):  # 2⁻⁶⁰ of the ν range: below double precision
            mid = 0.5 * (lo + hi)
            above = residual(mid) > 0
            lo = np.where(above, mid, lo)
            hi = np.where(above, hi, mid)
        nu = 0.5 * (lo + hi)
        nu = np.where(solvable, nu, np.nan)
        if outside == "raise" and np.any(~solvable & (n_out > 0)):
            k = np.flatnonzero((~solvable & (n_out > 0)).ravel())[0]
            raise NoConverterSolution(
                f"{int((~solvable & (n_out > 0)).sum())} point(s) have no solution in the "
                f"converter table, the first at turbine {n_out.ravel()[k]:g} rpm, "
                f"{target.ravel()[k]:g} Nm")
        return nu

    def _pump_speed(self, turbine_speed_rpm, torque_nm, weight, stall_weight, outside):
        n_out, torque = np.broadcast_arrays(np.asarray(turbine_speed_rpm, float),
                                            np.asarray(torque_nm, float))
        if np.any(n_out < 0):
            raise ValueError("turbine speed must be ≥ 0 rpm (reverse is not modelled)")
        moving = n_out > 0
        nu = self._solve_nu(np.where(moving, n_out, 1.0), np.where(moving, torque, 0.0),
                            weight, outside)
        with np.errstate(divide="ignore", invalid="ignore"):
            # At stall (n_out = 0, ν = 0): torque = weight(0)·(n_in/1000)², solved directly.
            stall = REFERENCE_SPEED_RPM * np.sqrt(torque / stall_weight)
            n_in = np.where(moving, n_out / nu, stall)
        bad = ~np.isfinite(n_in)
        if bad.any() and outside == "raise":
            k = np.flatnonzero(bad.ravel())[0]
            raise NoConverterSolution(f"no pump speed gives {torque.ravel()[k]:g} Nm at turbine "
                                      f"{n_out.ravel()[k]:g} rpm")
        return np.where(bad, np.nan, n_in)

    def pump_speed_for_turbine_torque_rpm(self, turbine_speed_rpm, turbine_torque_nm,
                                          outside: str = "raise") -> np.ndarray:
        """The pump (engine) speed, rpm, at which the open converter delivers
        ``turbine_torque_nm`` at ``turbine_speed_rpm`` — what a backward vehicle model asks.

        Solves μ(ν)·MP1000(ν)·(n_out/(1000 ν))² = T_out for ν, then n_in = n_out/ν; at
        n_out = 0 (stall) n_in = 1000·√(T_out/(μ(0)·MP1000(0))).  ``outside="nan"`` returns
        NaN where the table has no solution instead of raising :class:`NoConverterSolution`.
        """
        return self._pump_speed(turbine_speed_rpm, turbine_torque_nm,
                                lambda nu: self.torque_ratio(nu) * self.mp1000_nm(nu),
                                float(self.torque_ratio(0.0) * self.mp1000_nm(0.0)), outside)

    def pump_speed_for_pump_torque_rpm(self, turbine_speed_rpm, pump_torque_nm,
                                       outside: str = "raise") -> np.ndarray:
        """The pump speed, rpm, at which the open converter absorbs ``pump_torque_nm`` at
        ``turbine_speed_rpm``: MP1000(ν)·(n_out/(1000 ν))² = T_in (forward models)."""
        return self._pump_speed(turbine_speed_rpm, pump_torque_nm, self.mp1000_nm,
                                float(self.mp1000_nm(0.0)), outside)

    def check_monotone(self, samples: int = 4001) -> bool:
        """True if μ·MP1000/ν² and MP1000/ν² fall strictly with ν over the table, so that
        each inverse problem has exactly one solution."""
        nu = np.linspace(max(self.curve.speed_ratio[0], 1e-3), self.curve.speed_ratio[-1],
                         samples)
        capacity = self.mp1000_nm(nu) / nu ** 2
        return bool(np.all(np.diff(capacity) < 0)
                    and np.all(np.diff(self.torque_ratio(nu) * capacity) < 0))


def typical_city_bus_converter() -> ConverterCurve:
    """A typical converter for a 12 m city bus with a ~250 kW diesel and a 4–6 speed automatic.

    These are busmap's typical assumptions, not a supplier's data: the shape follows the
    characteristics plotted in VDI 2153 and the generic VECTO ``.vtcc`` (stall torque ratio
    1.8, MP1000 378 Nm at ν = 0) scaled to a bus converter:

    * stall torque ratio μ(0) = 2.2, falling linearly to μ = 1 at the coupling point ν = 0.87
      (where the stator freewheels; above it the converter is a fluid coupling, μ = 1);
      peak efficiency η = μ·ν ≈ 0.88 near ν = 0.8;
    * MP1000 ≈ 450 Nm up to ν ≈ 0.5, falling to 0 at ν = 1; with ~1300 Nm of engine torque
      this puts the stall speed near 1000·√(1300/450) ≈ 1700 rpm, typical of city buses;
    * overrun (ν > 1): μ = 0.99 and MP1000 negative, growing faster than ν² (as in the
      generic VECTO table) so that the drag torque keeps rising with the overrun speed.
    """
    nu = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.87, 0.9, 0.95, 1.0,
                   1.1, 1.25, 1.5, 2.0, 2.5, 3.0])
    coupling = 0.87
    mu = np.where(nu <= coupling, 2.2 - (2.2 - 1.0) * nu / coupling, 1.0)
    mu[nu > 1.0] = 0.99
    mp = np.array([450.0, 450.0, 449.0, 447.0, 443.0, 436.0, 423.0, 400.0, 355.0, 300.0,
                   260.0, 160.0, 0.0, -60.0, -150.0, -300.0, -620.0, -1060.0, -1650.0])
    return ConverterCurve(nu, np.round(mu, 6), mp)


def typical_artic_bus_converter() -> ConverterCurve:
    """A typical converter for an 18 m articulated bus with a ~265 kW, 1700 N m diesel.

    busmap's assumptions, not a supplier's data, shaped like the characteristics of
    VDI 2153 but unlike :func:`typical_city_bus_converter` in every number:

    * stall torque ratio μ(0) = 2.6, falling with a slight curve (μ = 2.6 − 1.6 (ν/0.84)^1.15)
      to μ = 1 at the coupling point ν = 0.84; a fluid coupling (μ = 1) above it;
    * MP1000 ≈ 560 N m near stall, falling to 0 at ν = 1; with 1700 N m of engine torque
      the stall speed is near 1000·√(1700/560) ≈ 1740 rpm;
    * overrun (ν > 1): μ = 0.98 and MP1000 negative, growing faster than ν².
    """
    nu = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.78, 0.84, 0.9, 0.95, 1.0,
                   1.1, 1.3, 1.6, 2.0, 2.5, 3.0])
    coupling = 0.84
    mu = np.where(nu <= coupling, 2.6 - 1.6 * (nu / coupling) ** 1.15, 1.0)
    mu[nu > 1.0] = 0.98
    mp = np.array([560.0, 558.0, 555.0, 549.0, 540.0, 526.0, 505.0, 470.0, 425.0, 370.0,
                   290.0, 170.0, 0.0, -80.0, -260.0, -560.0, -980.0, -1500.0, -2200.0])
    return ConverterCurve(nu, np.round(mu, 6), mp)


#: Speed ratios of :func:`parametric_converter`'s table (the coupling point is added):
#: every 0.1 to 0.9, 0.95 and 1 in drive; in overrun 1.1 and every 0.25 from 1.25 (with
#: coarser rows the linear interpolation of MP1000 lets MP1000/ν² rise within a row).
PARAMETRIC_DRIVE_NU = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.0)
PARAMETRIC_OVERRUN_NU = (1.1, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5, 2.75, 3.0)


def parametric_converter(stall_torque_ratio: float, coupling_speed_ratio: float,
                         torque_ratio_exponent: float, overrun_torque_ratio: float,
                         stall_mp1000_nm: float, capacity_exponent_a: float,
                         capacity_exponent_b: float, overrun_capacity: float,
                         overrun_growth: float) -> ConverterCurve:
    """A converter characteristic from nine shape parameters (the random truth buses'
    converters, :mod:`simulation.random_bus`, and the generic converter of
    ``[identification.assumed]``); busmap's parametrisation, shaped like VDI 2153's curves.

    Torque ratio, dimensionless: μ = 1 + (μ0 − 1)(1 − ν/ν_c)^p up to the coupling point ν_c
    (p = 1 a straight fall, p > 1 a sag that meets μ = 1 tangentially), μ = 1 (a fluid
    coupling) from ν_c to 1, ``overrun_torque_ratio`` above 1.

    Capacity, N m at 1000 rpm pump speed: MP1000 = MP0 (1 − ν^a)^b from stall to 0 at ν = 1
    (a ≈ 5.5, b ≈ 0.69 fit :func:`typical_city_bus_converter` within 2.3 % of MP0, a ≈ 4.1,
    b ≈ 0.66 :func:`typical_artic_bus_converter` within 3 %); in overrun (ν > 1)
    −MP0 o (ν − 1)(1 + g (ν − 1)²), which for g ≥ 0.08 keeps MP1000/ν² falling, so that
    every inverse problem has one solution (:meth:`TorqueConverter.check_monotone`).
    """
    nu_c = float(coupling_speed_ratio)
    if not (0.0 < nu_c < 1.0 and stall_torque_ratio > 1.0 and stall_mp1000_nm > 0):
        raise ValueError("need 0 < coupling_speed_ratio < 1, stall_torque_ratio > 1, "
                         "stall_mp1000_nm > 0")
    drive = [x for x in PARAMETRIC_DRIVE_NU if abs(x - nu_c) >= 0.01]
    nu = np.array(sorted(drive + [round(nu_c, 4)]) + list(PARAMETRIC_OVERRUN_NU))
    x = np.clip(nu / nu_c, 0.0, 1.0)
    mu = 1.0 + (stall_torque_ratio - 1.0) * (1.0 - x) ** torque_ratio_exponent
    mu[nu > 1.0] = overrun_torque_ratio
    forward = np.clip(nu, 0.0, 1.0)
    mp = stall_mp1000_nm * (1.0 - forward ** capacity_exponent_a) ** capacity_exponent_b
    over = np.maximum(nu - 1.0, 0.0)
    mp = np.where(nu > 1.0, -stall_mp1000_nm * overrun_capacity * over
                  * (1.0 + overrun_growth * over ** 2), mp)
    return ConverterCurve(nu, np.round(mu, 6), np.round(mp, 3))
