"""Full-load and motoring curves of the bare engine, on the VECTO map axis.

Sources (SAE J1939-71; docs/identification.md for the aligned columns):

* full load — the upper envelope of ``engine_map_torque_nm`` = (SPN 513 − SPN 514 +
  SPN 2978) × SPN 544 where the driver asks for full load: accelerator pedal (SPN 91) near
  100 % or the torque at the EC1 torque-curve limit, in an engine torque mode (SPN 899) in
  which the driver's demand rules. Per speed bin a high quantile (robust to noise and
  quantisation, unlike the max); the EC1 engine configuration's torque-curve points
  (PGN 65251: idle, points 3–5, point 2) cross-check it, and outside the speed range the
  data support the curve follows EC1 converted to the bare engine's brake torque, flagged
  as such (:class:`EC1Curve`).
* EC1's basis — J1939-71 defines EC1 as "the speed dependent available *indicated*
  torque", the basis of SPN 513, so its brake full load is EC1 % × SPN 544 − friction;
  many ECUs (and busmap's synthetic buses unless told otherwise) send the brake full load
  itself. :func:`decide_ec1_basis` takes the basis that fits the full-pedal bins, else the
  ``ec1_basis`` setting (``auto``: J1939-71's indicated); an EC1 that no basis makes
  plausible, or whose points are impossible (:func:`ec1_refusal`), is refused and named in
  ``not_identified``, and then nothing of it is used.
* motoring — minus ``engine_friction_torque_nm`` = (SPN 514 − SPN 2978) × SPN 544, the
  bare engine's friction, fitted over speed as a polynomial (the Chen–Flynn friction form
  FMEP = a + b n + c n², Heywood, *Internal Combustion Engine Fundamentals*, 2nd ed. §13.6)
  by robust least squares: the fit averages the 1 % quantisation of SPN 514 that bin
  medians would keep; fuel-cut events (LFE SPN 183 ≈ 0 while the engine is dragged above
  idle) check it: there SPN 513 ≈ 0, so the map torque is the motoring torque. The same
  fit converts an indicated EC1 to brake torque.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl

from identification.driveline import (col, has, missing, read_aligned, robust_stats,
                                      stage_document, write_json)


# ---- EC1 -------------------------------------------------------------------------------------
#: EC1 torque-curve points (J1939-71 PGN 65251) in the speed order J1939-71 gives them:
#: (field prefix, label, speed SPN, percent-torque SPN). Point 2 is the last point of the
#: curve (the endspeed governor's kick-in, or high idle where the ECU sends the whole curve);
#: point 6 (SPN 532, high idle) and the governor gain (SPN 545) are not part of it.
EC1_POINTS = (("idle", "point 1 (idle)", 188, 539), ("point3", "point 3", 529, 541),
              ("point4", "point 4", 530, 542), ("point5", "point 5", 531, 543),
              ("point2", "point 2", 528, 540))
#: Bases of EC1's percent torques (``[identification.torque] ec1_basis``).
EC1_BASES = ("indicated", "brake")
#: What ``ec1_basis = "auto"`` takes without full-pedal evidence: J1939-71's definition.
EC1_DEFAULT_BASIS = "indicated"


def ec1_points(ec1: dict | None) -> list[dict]:
    """The torque-curve points EC1 sent (``aligned.json`` → ``identified.ec1``), in
    J1939-71's order (:data:`EC1_POINTS`): [{key, point, speed_rpm, torque_pct}], a point
    left out where its speed or torque is not available (or the speed is 0)."""
    out = []
    for key, label, _, _ in EC1_POINTS:
        n, pct = (ec1 or {}).get(f"{key}_speed_rpm"), (ec1 or {}).get(f"{key}_torque_pct")
        if n is not None and pct is not None and n > 0:
            out.append({"key": key, "point": label, "speed_rpm": float(n),
                        "torque_pct": float(pct)})
    return out


def _fmt(x: float) -> str:
    """A number as a message shows it: whole or one decimal, minus sign U+2212."""
    text = f"{x:.0f}" if float(x).is_integer() else f"{x:.1f}"
    return text.replace("-", "\u2212")


def ec1_refusal(points: list[dict]) -> str | None:
    """Why these EC1 points (:func:`ec1_points`) cannot be a torque curve, or None.

    J1939-71 PGN 65251 orders the points in speed: idle (point 1) < point 3 < point 4 <
    point 5 ≤ point 2; a percent torque (SPN 539–543, % of SPN 544) is never negative, on
    either basis (indicated torque at full fuel, or the bare engine's full load), and at
    idle and points 3–5 it is above 0 (0 % is point 2's at high idle, brake basis). Fewer
    than 3 points describe no curve. E.g. ``"EC1 refused: point 3 torque −10 % is
    negative"``."""
    if len(points) < 3:
        return (f"EC1 refused: {len(points)} torque-curve point(s) sent "
                "(J1939-71 PGN 65251 needs at least 3 of idle, points 3, 4, 5, 2)")
    why = []
    for p in points:
        if p["torque_pct"] < 0:
            why.append(f"{p['point']} torque {_fmt(p['torque_pct'])} % is negative")
        elif p["torque_pct"] == 0 and p["key"] != "point2":
            why.append(f"{p['point']} torque is 0 %: no full load there")
    for a, b in zip(points, points[1:]):
        strict = b["key"] != "point2"
        if b["speed_rpm"] < a["speed_rpm"] or (strict and b["speed_rpm"] == a["speed_rpm"]):
            why.append(f"{b['point']} at {_fmt(b['speed_rpm'])} rpm is not above "
                       f"{a['point']} at {_fmt(a['speed_rpm'])} rpm (J1939-71: idle < point 3 "
                       "< point 4 < point 5 \u2264 point 2)")
    return "EC1 refused: " + "; ".join(why) if why else None


@dataclass(frozen=True)
class EC1Curve:
    """EC1's torque curve as sent: the points (:func:`ec1_points`) in speed order, % of the
    reference torque SPN 544 (N m), interpolated linearly between points in their own basis.

    :meth:`brake_nm` is the bare engine's full load on the map axis: the percent torque ×
    SPN 544 on the brake basis; on the indicated basis (J1939-71) minus the friction
    T_f(n), N m (positive; the motoring fit of (SPN 514 − SPN 2978) × SPN 544,
    :func:`conversion_friction`) at the same speed — interpolating the indicated points and
    converting each speed keeps the friction's curvature, which a conversion of the points
    alone would lose."""

    speed_rpm: np.ndarray
    torque_pct: np.ndarray
    reference_nm: float
    labels: tuple[str, ...]

    @classmethod
    def from_points(cls, points: list[dict], reference_nm: float) -> "EC1Curve":
        """From points :func:`ec1_refusal` accepts; where point 2 shares point 5's speed
        (the governor's kick-in at rated speed) the lower torque of the two is the limit."""
        kept: list[dict] = []
        for p in points:
            if kept and p["speed_rpm"] == kept[-1]["speed_rpm"]:
                if p["torque_pct"] < kept[-1]["torque_pct"]:
                    kept[-1] = p
                continue
            kept.append(p)
        return cls(np.array([p["speed_rpm"] for p in kept]),
                   np.array([p["torque_pct"] for p in kept]), float(reference_nm),
                   tuple(p["point"] for p in kept))

    @property
    def range_rpm(self) -> tuple[float, float]:
        return float(self.speed_rpm[0]), float(self.speed_rpm[-1])

    def sent_nm(self, speed_rpm) -> np.ndarray:
        """The curve as sent, % × SPN 544, N m; NaN outside idle … point 2."""
        n = np.asarray(speed_rpm, float)
        return np.interp(n, self.speed_rpm, self.torque_pct, left=np.nan,
                         right=np.nan) / 100.0 * self.reference_nm

    def brake_nm(self, speed_rpm, basis: str, friction: Callable | None) -> np.ndarray:
        """The bare engine's full load, N m (≥ 0), on ``basis``; NaN outside idle … point 2.
        ``friction(n)`` (N m, positive) is needed on the indicated basis."""
        t = self.sent_nm(speed_rpm)
        if basis == "indicated":
            t = t - np.asarray(friction(np.asarray(speed_rpm, float)), float)
        return np.maximum(t, 0.0)

    def limit(self, basis: str, friction: Callable | None) -> Callable:
        """``brake_nm`` as a function of speed alone (the full-load mask's limit)."""
        return lambda n: self.brake_nm(n, basis, friction)


def read_ec1(meta: dict) -> tuple[EC1Curve | None, str | None]:
    """aligned.json's EC1 as an :class:`EC1Curve`, or (None, why): no EC1 or no reference
    torque (SPN 544), or refused by :func:`ec1_refusal`."""
    ec1 = meta.get("ec1")
    ref = (meta.get("reference_torque_nm") or {}).get("value")
    if not ec1:
        return None, "no EC1 (PGN 65251) torque-curve points in aligned.json"
    if not ref:
        return None, "no reference torque (EC1 SPN 544) to read EC1's percent torques with"
    points = ec1_points(ec1)
    if not points:
        return None, "no EC1 (PGN 65251) torque-curve points in aligned.json (all not available)"
    why = ec1_refusal(points)
    if why:
        return None, why
    return EC1Curve.from_points(points, ref), None


def ec1_curve(ec1: dict | None, reference_torque_nm: float | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The EC1 torque curve (J1939-71 PGN 65251) as sent, (speed rpm, torque N m = % × SPN 544)
    in speed order; None without EC1 or the reference torque, or when :func:`ec1_refusal`
    refuses its points."""
    curve, _ = read_ec1({"ec1": ec1, "reference_torque_nm": {"value": reference_torque_nm}})
    if curve is None:
        return None
    return curve.speed_rpm, curve.torque_pct / 100.0 * curve.reference_nm


# ---- full load -------------------------------------------------------------------------------
def full_load_mask(df: pl.DataFrame, cfg: dict, limit: Callable | None) -> tuple[np.ndarray, dict]:
    """Samples where the engine gives its full load: pedal ≥ ``full_pedal_pct``, or map
    torque ≥ ``ec1_limit_share`` × ``limit(n)`` (the EC1 curve on the map axis, N m, NaN
    outside its speeds; None: the pedal alone); in an accepted torque mode (SPN 899; a
    missing mode is accepted); not during a shift; engine running."""
    n, t = col(df, "engine_speed_rpm"), col(df, "engine_map_torque_nm")
    pedal, mode = col(df, "accelerator_pedal_pct"), col(df, "engine_torque_mode")
    ok = np.isfinite(n) & np.isfinite(t) & (n >= cfg["min_engine_speed_rpm"])
    asked = pedal >= cfg["full_pedal_pct"]
    if limit is not None:
        with np.errstate(invalid="ignore"):
            lim = limit(n)
            asked |= (t >= cfg["ec1_limit_share"] * lim) & (lim > 0)
    mode_ok = ~np.isfinite(mode) | np.isin(mode, cfg["full_load_torque_modes"])
    calm = ~(col(df, "shift_in_process") == 1)
    mask = ok & asked & mode_ok & calm
    counts = {"candidates": int((ok & asked).sum()),
              "rejected_torque_mode": int((ok & asked & ~mode_ok).sum()),
              "rejected_shift": int((ok & asked & mode_ok & ~calm).sum()), "used": int(mask.sum())}
    return mask, counts


def envelope_excess(speed: np.ndarray, torque: np.ndarray, curve_nm: np.ndarray, ref_nm: float,
                    cfg: dict) -> dict:
    """How far the engine's samples lie above a full-load curve: per speed bin
    (``bin_rpm``, ≥ ``ec1_envelope_min_samples`` samples) the ``ec1_envelope_quantile`` of
    (map torque − curve at the sample's own speed), % of SPN 544; the largest over bins
    and its speed. A full-load curve the engine exceeds is not its full load."""
    ok = np.isfinite(speed) & np.isfinite(torque) & np.isfinite(curve_nm)
    if not ok.any():
        return {"excess_pct": None, "speed_rpm": None, "bins": 0}
    excess = (torque[ok] - curve_nm[ok]) / ref_nm * 100.0
    bins = binned_quantile(speed[ok], excess, cfg["bin_rpm"], cfg["ec1_envelope_quantile"],
                           cfg["ec1_envelope_min_samples"])
    if not len(bins["value"]):
        return {"excess_pct": None, "speed_rpm": None, "bins": 0}
    i = int(np.argmax(bins["value"]))
    return {"excess_pct": float(bins["value"][i]), "speed_rpm": float(bins["speed_rpm"][i]),
            "bins": int(len(bins["value"]))}


def decide_ec1_basis(curve: EC1Curve, friction: Callable | None, pedal_bins: dict,
                     speed: np.ndarray, torque: np.ndarray, cfg: dict) -> dict:
    """Which basis EC1's percent torques are on, from the data, and whether EC1 is usable.

    Per basis (``ec1_basis`` "auto": both; "brake"/"indicated": that one) the evidence is

    * the median over the full-pedal bins (pedal ≥ ``full_pedal_pct`` alone, so that the
      EC1 under test does not pick its own samples) of (EC1 brake torque − measured) at the
      bin speed, % of SPN 544 (``deviation_pct``), where such bins exist;
    * the samples' envelope above the EC1 brake curve (:func:`envelope_excess`).

    A basis is ruled out when the envelope exceeds its curve by more than
    ``ec1_margin_pct`` (the engine gave more than it says it can), or the indicated basis
    when there is no friction curve to convert with. With full-pedal bins the remaining
    basis of least |deviation_pct| is taken, and EC1 is refused when even that is beyond
    ``ec1_margin_pct``; without them "auto" takes J1939-71's indicated basis
    (:data:`EC1_DEFAULT_BASIS`) unless ruled out. Returns {basis (None: refused), setting,
    decision, evidence {basis: {...}}, refused (why or None), friction}."""
    setting = cfg["ec1_basis"]
    if setting not in ("auto", *EC1_BASES):
        raise ValueError(f"[identification.torque] ec1_basis = {setting!r}: auto, indicated or brake")
    margin = float(cfg["ec1_margin_pct"])
    ref = curve.reference_nm
    bases = list(EC1_BASES) if setting == "auto" else [setting]
    inside = ((pedal_bins["speed_rpm"] >= curve.range_rpm[0])
              & (pedal_bins["speed_rpm"] <= curve.range_rpm[1]))
    evidence, ruled_out = {}, {}
    for basis in bases:
        if basis == "indicated" and friction is None:
            ruled_out[basis] = "no friction curve (EEC3 SPN 514 − SPN 2978) to convert it with"
            evidence[basis] = {"usable": False, "why": ruled_out[basis]}
            continue
        at_bins = curve.brake_nm(pedal_bins["speed_rpm"][inside], basis, friction)
        dev = (at_bins - pedal_bins["value"][inside]) / ref * 100.0
        env = envelope_excess(speed, torque, curve.brake_nm(speed, basis, friction), ref, cfg)
        e = {"usable": True, "full_pedal_bins": int(inside.sum()),
             "deviation_pct": float(np.median(dev)) if len(dev) else None,
             "envelope_excess_pct": env["excess_pct"], "envelope_excess_at_rpm": env["speed_rpm"],
             "envelope_bins": env["bins"]}
        if env["excess_pct"] is not None and env["excess_pct"] > margin:
            ruled_out[basis] = (f"the samples' envelope ({cfg['ec1_envelope_quantile']:g} quantile) "
                                f"lies {env['excess_pct']:.1f} % of SPN 544 above it at "
                                f"{env['speed_rpm']:.0f} rpm (margin {margin:g} %)")
            e.update(usable=False, why=ruled_out[basis])
        evidence[basis] = e
    out = {"basis": None, "setting": setting, "evidence": evidence, "refused": None,
           "margin_pct": margin}
    left = [b for b in bases if b not in ruled_out]
    if not left:
        out["refused"] = "EC1 refused: " + "; ".join(f"on the {b} basis {w}" for b, w in ruled_out.items())
        out["decision"] = "refused"
        return out
    with_bins = [b for b in left if evidence[b]["deviation_pct"] is not None]
    if with_bins:
        best = min(with_bins, key=lambda b: abs(evidence[b]["deviation_pct"]))
        d = evidence[best]["deviation_pct"]
        others = ", ".join(f"{b} {evidence[b]['deviation_pct']:+.1f} %" for b in with_bins if b != best)
        if abs(d) > margin:
            out["refused"] = (f"EC1 refused: on the {best} basis (the closest) its curve lies "
                              f"{d:+.1f} % of SPN 544 from the measured full load (median of "
                              f"{evidence[best]['full_pedal_bins']} full-pedal bins), beyond "
                              f"ec1_margin_pct {margin:g} %")
            out["decision"] = "refused"
            return out
        out["basis"] = best
        out["decision"] = (f"{best}: fits the {evidence[best]['full_pedal_bins']} full-pedal bins "
                           f"with a median {d:+.1f} % of SPN 544"
                           + (f" (the other basis: {others})" if others else "")
                           + (f"; ruled out: {'; '.join(f'{b}: {w}' for b, w in ruled_out.items())}"
                              if ruled_out else "")
                           + ("" if setting == "auto" else " (ec1_basis setting)"))
        return out
    basis = EC1_DEFAULT_BASIS if EC1_DEFAULT_BASIS in left else left[0]
    if setting != "auto":
        why = "ec1_basis setting"
    elif basis == EC1_DEFAULT_BASIS:
        why = "no full-pedal bins: J1939-71's definition (EC1 is indicated torque, as SPN 513)"
    else:
        why = f"no full-pedal bins; {EC1_DEFAULT_BASIS} ruled out: {ruled_out[EC1_DEFAULT_BASIS]}"
    out["basis"] = basis
    out["decision"] = f"{basis}: {why}"
    return out


def binned_quantile(speed: np.ndarray, value: np.ndarray, bin_rpm: float, q: float,
                    min_n: int) -> dict[str, np.ndarray]:
    """Per speed bin (width ``bin_rpm``): median speed, the ``q`` quantile of ``value``, n;
    only bins with at least ``min_n`` samples."""
    k = np.floor(speed / bin_rpm).astype(int)
    rows = []
    for b in np.unique(k):
        sel = k == b
        if sel.sum() >= min_n:
            rows.append((float(np.median(speed[sel])), float(np.quantile(value[sel], q)),
                         int(sel.sum()), float(np.subtract(*np.percentile(value[sel], [75, 25])))))
    arr = np.array(rows).reshape(-1, 4)
    return {"speed_rpm": arr[:, 0], "value": arr[:, 1], "n": arr[:, 2].astype(int),
            "iqr": arr[:, 3]}


def binned_mean(speed: np.ndarray, value: np.ndarray, bin_rpm: float, min_n: int) -> dict:
    """Per speed bin (width ``bin_rpm``): mean speed, mean value, n (bins with ≥ ``min_n``)."""
    k = np.floor(speed / bin_rpm).astype(int)
    rows = [(speed[k == b].mean(), value[k == b].mean(), (k == b).sum()) for b in np.unique(k)
            if (k == b).sum() >= min_n]
    arr = np.array(rows, float).reshape(-1, 3)
    return {"speed_rpm": arr[:, 0], "value": arr[:, 1], "n": arr[:, 2].astype(int)}


def speed_grid(df: pl.DataFrame, ec1_range: tuple[float, float] | None, cfg: dict) -> np.ndarray:
    """Idle to cut-off (EC1's idle and point 2, ``ec1_range``; else the speeds seen), every
    ``grid_step_rpm``."""
    if ec1_range is not None:
        lo, hi = float(ec1_range[0]), float(ec1_range[1])
    else:
        n = col(df, "engine_speed_rpm")
        n = n[np.isfinite(n) & (n >= cfg["min_engine_speed_rpm"])]
        if not len(n):
            return np.array([])
        lo, hi = np.percentile(n, [0.5, 99.5])
    step = cfg["grid_step_rpm"]
    grid = np.arange(math.floor(lo / step) * step, hi + step / 2, step)
    grid = np.unique(np.clip(grid, lo, hi))
    return np.union1d(grid, [lo, hi])


def reference_condition_factor(df: pl.DataFrame, cfg: dict, relative_humidity: float
                               ) -> tuple[np.ndarray, str]:
    """Per sample the engine's full-load derating in the air it breathes, min(1, fac(T, p))
    of ISO 1585 / Yılmazlar & Taymaz 2024 Eq. 2 (:func:`simulation.ambient.torque_correction_factor`,
    exponents ``ambient_cp``/``ambient_ct``), from AMB SPN 171 and SPN 108 with the assumed
    humidity (J1939 AMB sends none); 1 where AMB is missing. The ECU holds the declared curve in
    cooler air, so only derating is undone: the curve is brought to the reference conditions."""
    from simulation.ambient import celsius_to_kelvin, dry_air_pressure_kpa, torque_correction_factor

    temp, pres = col(df, "ambient_air_temp_degc"), col(df, "barometric_pressure_kpa")
    ok = np.isfinite(temp) & np.isfinite(pres) & (pres > 0)
    factor = np.ones(df.height)
    if not ok.any():
        return factor, "no AMB (PGN 65269): full load taken as measured, not corrected to ISO 1585"
    tk = celsius_to_kelvin(temp[ok])
    fac = torque_correction_factor(tk, dry_air_pressure_kpa(pres[ok], tk, relative_humidity),
                                   cp=cfg["ambient_cp"], ct=cfg["ambient_ct"])
    factor[ok] = np.minimum(1.0, fac)
    return factor, (f"corrected to ISO 1585 reference air (99 kPa dry, 298 K): median derating "
                    f"{float(np.median(factor[ok])):.4f}")


def full_load(df: pl.DataFrame, meta: dict, cfg: dict, relative_humidity: float,
              friction: Callable | None = None, friction_source: str | None = None
              ) -> tuple[dict | None, dict, list[dict]]:
    """identified.full_load of torque.json, its counts and what could not be identified.

    ``friction(n)``: the bare engine's friction, N m (positive), to convert an indicated
    EC1 with (:func:`decide_ec1_basis`); ``friction_source`` says where it came from."""
    curve, why_no_ec1 = read_ec1(meta)
    nid = []
    if curve is None:
        nid.append({"what": "EC1 cross-check and full load outside the measured speeds",
                    "why": why_no_ec1})
    why = missing(df, "engine_speed_rpm", "engine_map_torque_nm")
    if why:
        return None, {}, nid + [{"what": "full-load curve", "why": why}]
    factor, ambient_note = reference_condition_factor(df, cfg, relative_humidity)
    speed = col(df, "engine_speed_rpm")
    torque = col(df, "engine_map_torque_nm") / factor
    running = np.isfinite(speed) & (speed >= cfg["min_engine_speed_rpm"])
    bin_args = (cfg["bin_rpm"], cfg["full_load_quantile"], cfg["min_bin_samples"])
    decision, limit = None, None
    if curve is not None:
        pedal_mask, _ = full_load_mask(df, cfg, None)
        pedal_bins = binned_quantile(speed[pedal_mask], torque[pedal_mask], *bin_args)
        decision = decide_ec1_basis(curve, friction, pedal_bins, np.where(running, speed, np.nan),
                                    torque, cfg)
        decision["friction"] = friction_source if friction is not None else None
        if decision["basis"] is None:
            nid.append({"what": "EC1 cross-check and full load outside the measured speeds",
                        "why": decision["refused"]})
            curve = None
        else:
            limit = curve.limit(decision["basis"], friction)
    mask, counts = full_load_mask(df, cfg, limit)
    bins = binned_quantile(speed[mask], torque[mask], *bin_args)
    grid = speed_grid(df, curve.range_rpm if curve is not None else None, cfg)
    measured = len(bins["speed_rpm"]) > 0
    if not measured and curve is None:
        return None, counts, nid + [{"what": "full-load curve", "why": "no full-load samples "
                                     f"(pedal ≥ {cfg['full_pedal_pct']} %) and no usable EC1"}]
    if measured:
        # Supported between the outermost bins' speeds: beyond them an interpolation would
        # hold the last bin's torque flat, wrong where the curve falls at rated power.
        lo, hi = float(bins["speed_rpm"][0]), float(bins["speed_rpm"][-1])
        supported = [max(lo, float(grid[0])), min(hi, float(grid[-1]))]
        inside = (grid >= supported[0]) & (grid <= supported[1])
        torque_grid = np.interp(grid, bins["speed_rpm"], bins["value"])
    else:
        supported, inside, torque_grid = None, np.zeros(len(grid), bool), np.zeros(len(grid))
    source = "measured envelope"
    if curve is not None:
        # Outside the supported speeds: EC1 itself on the map axis (converted from the
        # indicated basis where it is on it), not scaled to the measured level.
        e = curve.brake_nm(grid, decision["basis"], friction)
        if measured:
            source = (f"measured envelope; outside the supported speeds EC1 ({decision['basis']} "
                      "basis) on the map axis")
        else:
            source = f"EC1 torque-curve points ({decision['basis']} basis; no full-load samples)"
            nid.append({"what": "measured full-load curve",
                        "why": f"no full-load samples (pedal ≥ {cfg['full_pedal_pct']} %)"})
        torque_grid = np.where(inside, torque_grid, e)
    elif measured:
        grid, torque_grid, inside = grid[inside], torque_grid[inside], inside[inside]
    check, ec1_doc = [], None
    if curve is not None:
        brake_pts = curve.brake_nm(curve.speed_rpm, decision["basis"], friction)
        for label, sp, pct, tq in zip(curve.labels, curve.speed_rpm, curve.torque_pct, brake_pts):
            entry = {"point": label, "speed_rpm": float(sp), "torque_pct": float(pct),
                     "ec1_nm": float(tq), "measured_nm": None, "diff_pct": None}
            if measured and supported[0] <= sp <= supported[1]:
                m = float(np.interp(sp, bins["speed_rpm"], bins["value"]))
                entry.update(measured_nm=m, diff_pct=(m - tq) / tq * 100.0 if tq else None)
            check.append(entry)
    if decision is not None:
        ec1_doc = {k: decision[k] for k in ("basis", "setting", "decision", "refused",
                                            "margin_pct", "evidence", "friction")}
    result = {"speed_rpm": grid.tolist(), "torque_nm": np.maximum(torque_grid, 0.0).tolist(),
              "extrapolated": (~inside).tolist(), "supported_rpm": supported, "source": source,
              "ec1": ec1_doc, "ec1_check": check, "quantile": cfg["full_load_quantile"],
              "ambient": ambient_note,
              "bins": {"speed_rpm": bins["speed_rpm"].tolist(), "torque_nm": bins["value"].tolist(),
                       "n": bins["n"].tolist(), "iqr_nm": bins["iqr"].tolist()}}
    return result, counts, nid


# ---- motoring --------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrictionFit:
    """The bare engine's friction over speed, T_f(n) = Σ p_k ((n − x0)/1000)^k, N m
    (positive), fitted to the equally weighted speed-bin means of
    ``engine_friction_torque_nm`` ((SPN 514 − SPN 2978) × SPN 544) of a warm engine."""

    params: np.ndarray
    x0_rpm: float
    degree: int
    bins: dict
    residual_rms_nm: float

    def design(self, speed_rpm) -> np.ndarray:
        return np.vander((np.asarray(speed_rpm, float) - self.x0_rpm) / 1000.0, self.degree + 1)

    def __call__(self, speed_rpm) -> np.ndarray:
        """Friction torque, N m (positive), at ``speed_rpm`` (the polynomial beyond the bins)."""
        return self.design(np.atleast_1d(speed_rpm)) @ self.params

    @property
    def supported_rpm(self) -> list[float]:
        return [float(self.bins["speed_rpm"][0]), float(self.bins["speed_rpm"][-1])]


def fit_friction(df: pl.DataFrame, cfg: dict) -> tuple[FrictionFit | None, dict, str | None]:
    """The robust polynomial of :class:`FrictionFit` (degree ``motoring_degree``), its
    counts, and why not where it cannot be fitted."""
    why = missing(df, "engine_speed_rpm", "engine_friction_torque_nm")
    if why:
        return None, {}, why
    n, f = col(df, "engine_speed_rpm"), col(df, "engine_friction_torque_nm")
    ok = np.isfinite(n) & np.isfinite(f) & (n >= cfg["min_engine_speed_rpm"])
    coolant = col(df, "coolant_temp_degc")
    warm = ~np.isfinite(coolant) | (coolant >= cfg["min_coolant_temp_degc"])
    use = ok & warm
    counts = {"samples": int(ok.sum()), "rejected_cold": int((ok & ~warm).sum())}
    bins = binned_mean(n[use], f[use], cfg["bin_rpm"], cfg["motoring_min_bin_samples"])
    if len(bins["speed_rpm"]) < cfg["motoring_degree"] + 1:
        return None, counts, "too few speed bins with EEC3 friction (SPN 514) samples"
    # Bin means, equally weighted: the mean keeps what dither the known auxiliaries give the
    # 1 % steps of SPN 514 − SPN 2978 (a median would keep the steps), and equal weights stop
    # the hours at idle from pulling the curve there.
    x0 = float(np.mean(bins["speed_rpm"]))
    design = np.vander((bins["speed_rpm"] - x0) / 1000.0, cfg["motoring_degree"] + 1)
    params, *_ = np.linalg.lstsq(design, bins["value"], rcond=None)
    resid = bins["value"] - design @ params
    counts["used"] = int(use.sum())
    return (FrictionFit(params, x0, int(cfg["motoring_degree"]), bins,
                        float(np.sqrt(np.mean(resid ** 2)))), counts, None)


def aligned_friction(meta: dict) -> tuple[Callable, tuple[float, float]] | None:
    """aligned.json's friction curve (``identified.friction``, :class:`identification.align.FrictionCurve`:
    a polynomial in n/1000 rpm, N m) and the speeds it was fitted over, or None."""
    fr = meta.get("friction") or {}
    coef, span = fr.get("coefficients_nm"), fr.get("speed_range_rpm")
    if not coef or not span:
        return None
    return (lambda n: np.polyval(np.asarray(coef, float), np.asarray(n, float) / 1000.0),
            (float(span[0]), float(span[1])))


def conversion_friction(friction: Callable, supported_rpm) -> Callable:
    """The friction T_f(n), N m, that converts an indicated EC1 to brake torque: ``friction``
    over the speeds it was fitted on; beyond them its tangent at the end, never falling
    (friction rises with speed, Chen–Flynn; a quadratic fitted over a few hundred rpm
    can bend down and below 0 a thousand rpm further), and never below 0."""
    lo, hi = float(supported_rpm[0]), float(supported_rpm[1])
    h = 1.0  # rpm, for the end slopes
    f_lo, f_hi = float(friction(np.array([lo]))[0]), float(friction(np.array([hi]))[0])
    s_lo = max(0.0, (float(friction(np.array([lo + h]))[0]) - f_lo) / h)
    s_hi = max(0.0, (f_hi - float(friction(np.array([hi - h]))[0])) / h)

    def convert(speed_rpm) -> np.ndarray:
        n = np.asarray(speed_rpm, float)
        inside = np.asarray(friction(np.clip(n, lo, hi)), float)
        out = np.where(n > hi, f_hi + s_hi * (n - hi), np.where(n < lo, f_lo - s_lo * (lo - n), inside))
        return np.maximum(out, 0.0)
    return convert


def motoring(df: pl.DataFrame, grid: np.ndarray, cfg: dict, fit: tuple | None = None
             ) -> tuple[dict | None, dict, list[dict]]:
    """identified.motoring: −friction fitted over speed (robust polynomial), the bins behind
    it, the fuel-cut check; counts; not identified. ``fit``: :func:`fit_friction`'s result
    where the caller has it."""
    friction, counts, why = fit if fit is not None else fit_friction(df, cfg)
    if friction is None:
        return None, counts, [{"what": "motoring curve", "why": why}]
    bins = friction.bins
    supported = friction.supported_rpm
    if len(grid) == 0:
        grid = np.arange(supported[0], supported[1] + 1, cfg["grid_step_rpm"])
    # Beyond the data the polynomial (the friction law's own form) is extrapolated, flagged.
    inside = (grid >= supported[0]) & (grid <= supported[1])
    values = friction.design(grid) @ friction.params
    counts = dict(counts)
    result = {"speed_rpm": grid.tolist(), "torque_nm": (-values).tolist(),
              "extrapolated": (~inside).tolist(), "supported_rpm": supported,
              "source": "EEC3 nominal friction (SPN 514 − SPN 2978) × SPN 544, robust "
                        f"polynomial of degree {cfg['motoring_degree']} in speed",
              "residual_rms_nm": friction.residual_rms_nm,
              "bins": {"speed_rpm": bins["speed_rpm"].tolist(),
                       "torque_nm": (-bins["value"]).tolist(), "n": bins["n"].tolist()}}
    result["fuel_cut_check"], counts["fuel_cut"] = fuel_cut_check(df, grid, -values, cfg)
    return result, counts, []


def fuel_cut_check(df: pl.DataFrame, grid: np.ndarray, motoring_nm: np.ndarray,
                   cfg: dict) -> tuple[dict | None, dict]:
    """Fuel cut: LFE rate ≤ ``fuel_cut_g_per_h`` with the pedal released above idle: there the
    map torque should be the motoring torque; per speed bin the median difference."""
    fuel = col(df, "fuel_rate_raw_g_per_h")
    if not np.isfinite(fuel).any():
        fuel = col(df, "fuel_rate_g_per_h")
    if not np.isfinite(fuel).any():
        return None, {"why": missing(df, "fuel_rate_g_per_h")}
    n, t = col(df, "engine_speed_rpm"), col(df, "engine_map_torque_nm")
    pedal, act = col(df, "accelerator_pedal_pct"), col(df, "actual_torque_pct")
    cut = (fuel <= cfg["fuel_cut_g_per_h"]) & np.isfinite(t) & (n >= cfg["fuel_cut_min_rpm"])
    if np.isfinite(pedal).any():
        cut &= pedal <= cfg["released_pedal_pct"]
    counts = {"samples": int(cut.sum())}
    if cut.sum() < cfg["min_bin_samples"]:
        return None, counts
    bins = binned_quantile(n[cut], t[cut], cfg["bin_rpm"], 0.5, cfg["min_bin_samples"])
    curve = np.interp(bins["speed_rpm"], grid, motoring_nm)
    return {"speed_rpm": bins["speed_rpm"].tolist(), "map_torque_nm": bins["value"].tolist(),
            "motoring_nm": curve.tolist(), "diff_nm": (bins["value"] - curve).tolist(),
            "n": bins["n"].tolist(),
            "median_actual_torque_pct": float(np.nanmedian(act[cut])) if np.isfinite(act[cut]).any() else None,
            "note": "SPN 513 near 0 % in fuel cut: it reports indicated torque, so the map "
                    "torque there is the motoring torque"}, counts


# ---- the stage -------------------------------------------------------------------------------
def plot(df: pl.DataFrame, meta: dict, ident: dict, cfg: dict, path: Path) -> None:
    """Full-load and motoring curves with the samples behind them and the EC1 points (as
    sent, and on the map axis where EC1 was used)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, t = col(df, "engine_speed_rpm"), col(df, "engine_map_torque_nm")
    fig, ax = plt.subplots(figsize=(8, 5))
    ok = np.isfinite(n) & np.isfinite(t)
    ax.plot(n[ok][::7], t[ok][::7], ".", ms=1, color="0.75", label="all samples (1 in 7)")
    fl = ident.get("full_load")
    sent = ec1_curve(meta.get("ec1"), (meta.get("reference_torque_nm") or {}).get("value"))
    if fl:
        check = fl.get("ec1_check") or []
        limit = None
        if check:
            sp, tq = np.array([c["speed_rpm"] for c in check]), np.array([c["ec1_nm"] for c in check])
            limit = lambda s: np.interp(s, sp, tq, left=np.nan, right=np.nan)  # noqa: E731
        mask, _ = full_load_mask(df, cfg, limit)
        ax.plot(n[mask], t[mask], ".", ms=2.5, color="tab:orange", label="full-load samples")
        g, tq, ex = (np.array(fl[k]) for k in ("speed_rpm", "torque_nm", "extrapolated"))
        ax.plot(g, np.where(ex, np.nan, tq), "-", color="tab:red", lw=2, label="full load (measured)")
        ax.plot(g, np.where(ex, tq, np.nan), "--", color="tab:red", lw=1, label="full load (EC1 shape)")
        if check and (fl.get("ec1") or {}).get("basis") == "indicated":
            ax.plot([c["speed_rpm"] for c in check], [c["ec1_nm"] for c in check], "ks", ms=5,
                    label="EC1 points on the map axis (indicated − friction)")
    if sent is not None:
        ax.plot(*sent, "ks", ms=5, mfc="none", label="EC1 torque-curve points as sent")
    mo = ident.get("motoring")
    if mo:
        g, tq, ex = (np.array(mo[k]) for k in ("speed_rpm", "torque_nm", "extrapolated"))
        ax.plot(g, np.where(ex, np.nan, tq), "-", color="tab:blue", lw=2, label="motoring (EEC3)")
        ax.plot(g, np.where(ex, tq, np.nan), "--", color="tab:blue", lw=1)
        fc = mo.get("fuel_cut_check")
        if fc:
            ax.plot(fc["speed_rpm"], fc["map_torque_nm"], "v", color="tab:green", ms=5,
                    label="fuel-cut medians")
    ax.set_xlabel("engine speed, rpm (EEC1 SPN 190)")
    ax.set_ylabel("map torque, N m ((SPN 513 − 514 + 2978) × SPN 544)")
    ax.set_title("Full-load and motoring curves")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_stage(aligned: Path, out: Path, cfg: dict, assumed: dict) -> dict:
    """Read aligned.parquet (+ aligned.json), identify, write torque.json and the plot."""
    started = time.monotonic()
    df, meta = read_aligned(aligned)
    out.mkdir(parents=True, exist_ok=True)
    ident: dict = {}
    fit = fit_friction(df, cfg)
    friction, friction_source = None, None
    if fit[0] is not None:
        friction = conversion_friction(fit[0], fit[0].supported_rpm)
        friction_source = ("this stage's motoring fit ((SPN 514 − SPN 2978) × SPN 544, robust "
                           "polynomial in speed); beyond {:.0f}-{:.0f} rpm its tangent, never "
                           "falling".format(*fit[0].supported_rpm))
    elif (fallback := aligned_friction(meta)) is not None:
        friction = conversion_friction(*fallback)
        friction_source = ("aligned.json identified.friction; beyond {:.0f}-{:.0f} rpm its "
                           "tangent, never falling".format(*fallback[1]))
    fl, c_fl, nid = full_load(df, meta, cfg, assumed["relative_humidity"], friction,
                              friction_source)
    ident["full_load"] = fl
    curve, _ = read_ec1(meta)
    usable = fl is not None and fl.get("ec1") and fl["ec1"]["basis"] is not None
    grid = (np.array(fl["speed_rpm"]) if fl else
            speed_grid(df, curve.range_rpm if curve is not None and usable else None, cfg))
    mo, c_mo, nid_mo = motoring(df, grid, cfg, fit)
    ident["motoring"] = mo
    nid += nid_mo
    if not has(df, "reference_torque_nm"):
        nid.append({"what": "torques in N m", "why": "no reference torque (EC1 SPN 544)"})
    counts = {"rows": df.height, "full_load": c_fl, "motoring": c_mo}
    plots = []
    if fl or mo:
        plot(df, meta, ident, cfg, out / "full_load.png")
        plots.append({"file": f"{out.name}/full_load.png", "title": "Full-load and motoring curves"})
    doc = stage_document("torque", ["aligned.parquet", "aligned.json"], cfg, ident, nid, counts,
                         plots, started, ["full_load", "motoring"])
    write_json(doc, out / "torque.json")
    return doc


__all__ = ["EC1_POINTS", "EC1Curve", "ec1_points", "ec1_refusal", "read_ec1", "ec1_curve",
           "decide_ec1_basis", "envelope_excess", "full_load_mask", "binned_quantile",
           "full_load", "FrictionFit", "fit_friction", "conversion_friction", "motoring",
           "fuel_cut_check",
           "run_stage", "robust_stats"]
