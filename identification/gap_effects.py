"""The gap workflow's catalogue of candidate effects, and how each is fitted to the residual.

Every candidate is a form of :mod:`simulation.effects` whose power is linear in some of its
parameters (the amplitudes) and not in others (switch points, clutch period and phase,
reservoir constants: a grid of *variants*). Linearised around the simulated drive, an
effect that adds crankshaft power P(t) changes the fuel by ≈ ∂F/∂T(n, T) · P/ω (the
identified map's slope at the simulated operating points), seen through the fuel signal's
lag and averaged over the windows. So for each variant the residual is a linear model
r ≈ X θ, fitted by bounded least squares on Gram blocks (one per time block), which makes a
time-blocked cross-validation — with the variant re-chosen in every fold — cheap.

Evidence per candidate: the held-out SSE improvement (%, and t over the folds), ΔBIC
(Schwarz 1978; the grid's parameters counted), the parameters with a 95 % jackknife interval
over the folds, and a plausibility check of the fitted values against physical bounds of
pipeline.toml ``[gap.catalogue]``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from simulation.auxiliaries import ENGINE_RUNNING_RPM
from simulation.effects import AIR_LOADED_CHANNEL, G_M_PER_S2, Effect, _air_prepare

#: Catalogue effects not fitted here yet (named in the report so that nobody assumes they were tried).
NOT_IN_CATALOGUE_YET = ("ambient correction of engine torque (no part-load fuel change in a "
                        "backward run)", "converter slip")


#: Candidates that correct a coefficient the identification states (road load, inertia,
#: mass offset) rather than add an effect the recording does not state.
CORRECTIONS = frozenset({"road_load", "rolling_resistance", "aero_drag", "rotating_inertia",
                         "vehicle_mass"})


@dataclass
class Variant:
    """One choice of a candidate's non-linear parameters: the form's parameters with the
    linear ones at 1 (``linear``: their names), its fuel features X (windows × p) and the
    search bounds of the linear parameters."""

    parameters: dict
    linear: tuple[str, ...]
    X: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


@dataclass
class Candidate:
    effect: str
    form: str
    variants: list[Variant]
    grid_parameters: int
    plausible: object           # f(parameters) -> (bool, why)
    describe: str
    folds: np.ndarray | None = None   # fold of each window (None: the contiguous blocks)
    extra: dict = field(default_factory=dict)
    custom: object = None             # f(r, k) -> the fit dict, for a fit with a prior
    uses: str = ""                    # the evidence (signals, SPNs) the form reads on this drive

    @property
    def crank_side(self) -> bool:
        """A load on the crankshaft (it acts at standstill too), not a road force (∝ v)."""
        return self.form != "road_force"


# ---- features -------------------------------------------------------------------------------
class Linearisation:
    """Fuel features of a crankshaft power on the drive: ∂F/∂T · P/ω through the sensor."""

    def __init__(self, drive, windows, state, cfg) -> None:
        from identification.gap import on_grid

        self.drive, self.windows, self.cfg = drive, windows, cfg
        self.n = on_grid(state.sim, drive, "engine_speed_rpm")
        slope = np.interp(drive.time_s, state.sim["time_s"].to_numpy(), state.slope)
        omega = self.n * 2.0 * np.pi / 60.0
        self.gain = np.where(omega > 10.0, slope / np.maximum(omega, 1e-9), 0.0)
        self.channels = dict(drive.cycle.channels)
        self.channels["vehicle_speed_m_per_s"] = drive.cycle.speed_m_per_s

    def features(self, power_w: np.ndarray) -> np.ndarray:
        from identification.gap import sensor_view

        return self.windows.mean(sensor_view(self.gain * power_w, self.drive, self.cfg["dt_s"]))

    def variant(self, form: str, parameters: dict, linear: tuple[str, ...], lo, hi,
                channels: dict | None = None) -> Variant:
        cols = []
        for name in linear:
            params = {**parameters, **{k: (1.0 if k == name else 0.0) for k in linear}}
            power = Effect("candidate", form, params).power_w(self.n, channels or self.channels)
            cols.append(self.features(power))
        return Variant(parameters, linear, np.column_stack(cols), np.asarray(lo, float),
                       np.asarray(hi, float))


# ---- fitting --------------------------------------------------------------------------------
def _solve(G: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin θᵀGθ − 2cᵀθ within [lo, hi] (bounded least squares on the normal equations)."""
    p = c.size
    ridge = 1e-9 * (np.trace(G) / max(p, 1) + 1e-30)
    if p == 1:
        return np.clip(c / (G[0, 0] + ridge), lo, hi)
    from scipy.optimize import lsq_linear

    L = np.linalg.cholesky(G + ridge * np.eye(p))
    b = np.linalg.solve(L, c)
    return lsq_linear(L.T, b, bounds=(lo, hi), method="bvls").x


def _sse(rr: float, G: np.ndarray, c: np.ndarray, theta: np.ndarray) -> float:
    return float(rr - 2.0 * theta @ c + theta @ G @ theta)


def block_stats(X: np.ndarray, r: np.ndarray, folds: np.ndarray, k: int):
    G = np.stack([X[folds == f].T @ X[folds == f] for f in range(k)])
    c = np.stack([X[folds == f].T @ r[folds == f] for f in range(k)])
    rr = np.array([float(r[folds == f] @ r[folds == f]) for f in range(k)])
    return G, c, rr


def contiguous_folds(count: int, k: int) -> np.ndarray:
    return np.minimum((np.arange(count) * k) // max(count, 1), k - 1)


def dm_lags(cfg: dict) -> int:
    """The Newey–West bandwidth of the Diebold–Mariano t in windows: ``[gap] dm_lag_s``."""
    return max(1, int(round(cfg["dm_lag_s"] / cfg["window_s"])))


def diebold_mariano(r: np.ndarray, pred: np.ndarray, lags: int = 10) -> float:
    """t of the held-out loss difference d = r² − (r − r̂)² (Diebold & Mariano 1995), its
    variance by Newey–West with ``lags`` windows (the residual is autocorrelated; measured on
    a 20-min drive with a hidden fan: t 2.5, 2.1, 2.0, 1.9, 1.8 at 3, 10, 20, 40, 80 windows
    of 2 s, so the bandwidth is not what keeps a 3-5 % load from significance)."""
    d = r * r - (r - pred) ** 2
    n = d.size
    x = d - d.mean()
    var = float(x @ x) / n
    for j in range(1, min(lags, n - 1) + 1):
        var += 2.0 * (1.0 - j / (lags + 1)) * float(x[j:] @ x[:-j]) / n
    if var <= 0:
        return float("inf") if d.mean() > 0 else 0.0
    return float(d.mean() / math.sqrt(var / n))


def fit_candidate(cand: Candidate, r: np.ndarray, k: int, lags: int = 10) -> dict:
    """In-sample fit (best variant), time-blocked CV with the variant re-chosen per fold,
    BIC and jackknife intervals; ``lags``: the Diebold–Mariano t's bandwidth (windows)."""
    folds = cand.folds if cand.folds is not None else contiguous_folds(r.size, k)
    stats = [block_stats(v.X, r, folds, k) for v in cand.variants]
    rr_fold = stats[0][2]
    best, best_sse, best_theta = None, np.inf, None
    for v, (G, c, rr) in zip(cand.variants, stats):
        Gs, cs = G.sum(0), c.sum(0)
        theta = _solve(Gs, cs, v.lo, v.hi)
        sse = _sse(rr.sum(), Gs, cs, theta)
        if sse < best_sse:
            best, best_sse, best_theta = v, sse, theta
    held_new = np.zeros(k)
    pred = np.zeros(r.size)
    thetas = []
    for f in range(k):
        train = np.arange(k) != f
        choice, choice_sse, choice_theta, ci = None, np.inf, None, None
        for i, (v, (G, c, rr)) in enumerate(zip(cand.variants, stats)):
            Gt, ct = G[train].sum(0), c[train].sum(0)
            theta = _solve(Gt, ct, v.lo, v.hi)
            sse = _sse(rr[train].sum(), Gt, ct, theta)
            if sse < choice_sse:
                choice, choice_sse, choice_theta, ci = v, sse, theta, i
        G, c, rr = stats[ci]
        held_new[f] = _sse(rr[f], G[f], c[f], choice_theta)
        pred[folds == f] = choice.X[folds == f] @ choice_theta
        if choice is best:
            thetas.append(choice_theta)
    gain = rr_fold - held_new
    n = r.size
    p = best.X.shape[1] + cand.grid_parameters
    sse0 = float(rr_fold.sum())
    improvement = 100.0 * float(gain.sum()) / sse0 if sse0 > 0 else 0.0
    t_stat = diebold_mariano(r, pred, lags)
    delta_bic = n * math.log(max(best_sse, 1e-12) / sse0) + p * math.log(n)
    if len(thetas) >= 2:
        th = np.array(thetas)
        half = 1.96 * np.sqrt((len(th) - 1) / len(th) * ((th - th.mean(0)) ** 2).sum(0))
    else:
        half = np.full(best_theta.size, float("nan"))
    if getattr(best, "vector", False):  # one parameter that is a list (per segment)
        params = {**best.parameters, best.linear[0]: [float(x) for x in best_theta]}
        ci = {best.linear[0]: [float(h) for h in half]}
    else:
        params = {**best.parameters, **{name: float(x) for name, x in zip(best.linear, best_theta)}}
        ci = {name: float(h) for name, h in zip(best.linear, half)}
    return {"variant": best, "theta": best_theta, "parameters": params,
            "ci95_half_width": ci, "ci95_vector": half,
            "sse_before": sse0, "sse_after": best_sse,
            "in_sample_improvement_pct": 100.0 * (1 - best_sse / sse0) if sse0 > 0 else 0.0,
            "cv_improvement_pct": improvement, "cv_t": t_stat, "cv_fold_gain": gain.tolist(),
            "delta_bic": float(delta_bic), "fit": best.X @ best_theta, "cv_pred": pred}


def _fit_figures(fit: dict, cfg: dict) -> dict:
    """The held-out and in-sample figures of a candidate fit, as a ranking row and its
    evidence report them."""
    cv_t = round(fit["cv_t"], 2) if math.isfinite(fit["cv_t"]) else 999.0
    return {"cv_improvement_pct": round(fit["cv_improvement_pct"], 2), "cv_t": cv_t,
            "cv_fold_gain_g2_per_h2": [round(x, 1) for x in fit["cv_fold_gain"]],
            "in_sample_improvement_pct": round(fit["in_sample_improvement_pct"], 2),
            "delta_bic": round(fit["delta_bic"], 1),
            "linearised_fuel_g": round(float(fit["fit"].sum() * cfg["window_s"] / 3600), 1)}


def rank_candidates(drive, windows, state, cfg) -> list[dict]:
    """Every candidate the drive allows, fitted and ranked (best held-out improvement first),
    each with ``accepted`` and ``why``; then the pairs, proxies and the standstill order
    (:func:`standstill_choice`)."""
    lin = Linearisation(drive, windows, state, cfg)
    r = state.residual
    k = int(cfg["cv_blocks"])
    still = standstill_windows(lin, cfg)
    added = {e.name for e in state.bus.effects}
    out = []
    for cand in catalogue(lin, state, cfg):
        if isinstance(cand, dict):  # not applicable on this drive
            out.append(cand)
            continue
        fit = cand.custom(r, k) if cand.custom is not None else \
            fit_candidate(cand, r, k, dm_lags(cfg))
        evidence = standstill_evidence(cand, r, still, k, cfg, f"gap_{cand.effect}" in added)
        out.append(_ranked_row(cand, fit, evidence, k, cfg))
    out.sort(key=lambda c: (not c["accepted"], -(c["cv_improvement_pct"] if c["cv_improvement_pct"] is not None else -1e9)))
    # Pairs only when something strong was there but no single candidate could take it
    # (one effect hidden behind another, e.g. behind a road load the identification bent).
    strong = any(c["cv_improvement_pct"] is not None
                 and c["cv_improvement_pct"] >= cfg["strong_cv_improvement_pct"] for c in out)
    if not any(c["accepted"] for c in out) and strong and cfg["pair_top"] >= 2:
        pair = best_pair(out, r, k, cfg)
        if pair is not None:
            out.insert(0, pair)
    standstill_choice(out, r, k, cfg)
    _reject_proxies(out, cfg)
    return out


def _ranked_row(cand: Candidate, fit: dict, still: dict, k: int, cfg: dict) -> dict:
    """A candidate's ranking row: its figures, whether it passes every test and why not."""
    ok, why_not = cand.plausible(fit["parameters"])
    miss = 1.0 if ok or not hasattr(cand.plausible, "miss") \
        else cand.plausible.miss(fit["parameters"])
    weak, other = _reasons(fit, ok, why_not, cfg)
    on_standstill = bool(weak and not other and _standstill_accepts(fit, still, cfg))
    if on_standstill:
        why = (f"accepted on the standstill evidence: held-out improvement "
               f"{still['cv_improvement_pct']:.1f} % there (t = {still['cv_t']:.1f}, "
               f"{still['windows']} windows), {fit['cv_improvement_pct']:.1f} % over the drive "
               f"(t = {fit['cv_t']:.1f})")
    else:
        why = "; ".join(weak + other) if weak or other else "accepted"
    figures = _fit_figures(fit, cfg)
    return {
        "effect": cand.effect, "form": cand.form, "describe": cand.describe,
        "parameters": _round(fit["parameters"]), "accepted": on_standstill or not (weak or other),
        "why": why,
        "plausible": ok, "plausibility": why_not if not ok else "within the bounds",
        "uses": cand.uses, "standstill": still,
        **{key: figures[key] for key in ("cv_improvement_pct", "cv_t", "delta_bic")},
        "evidence": {
            **figures,
            "cv": f"{k} time blocks" if cand.folds is None else cand.extra.get("cv", "folds"),
            "ci95_half_width": _round(fit["ci95_half_width"]),
            "variants_searched": len(cand.variants),
            "plausibility": why_not if not ok else "within the bounds",
            "uses": cand.uses, "standstill": still},
        "_fit": fit, "_cand": cand, "_miss": miss,
        "_weak": "; ".join(weak) if on_standstill else "",
    }


def _reasons(fit: dict, ok: bool, why_not: str, cfg: dict) -> tuple[list, list]:
    """Why a fit is not accepted: (the held-out figures too weak, every other reason)."""
    weak, other = [], []
    if fit["cv_improvement_pct"] < cfg["min_cv_improvement_pct"]:
        weak.append(f"held-out improvement {fit['cv_improvement_pct']:.1f} % < "
                    f"{cfg['min_cv_improvement_pct']:g} %")
    if fit["cv_t"] < _t_needed(fit["cv_improvement_pct"], cfg):
        weak.append(f"not significant over the folds (t = {fit['cv_t']:.1f} < "
                    f"{_t_needed(fit['cv_improvement_pct'], cfg):g})")
    if fit["delta_bic"] > cfg["max_delta_bic"]:
        other.append(f"ΔBIC {fit['delta_bic']:.0f} > {cfg['max_delta_bic']:g}")
    if not ok:
        other.append(f"implausible: {why_not}")
    if not _determined(fit):
        other.append("not determined: every amplitude's 95 % interval (jackknife over the "
                     "folds) includes 0")
    return weak, other


# ---- standstill: what only a crank load can explain ------------------------------------------
def standstill_windows(lin: Linearisation, cfg: dict) -> np.ndarray:
    """Windows in which the bus stands throughout (CCVS SPN 84 below ``[gap]
    standstill_speed_m_per_s``) with the engine running: a road force (∝ v) is 0 there, a
    crankshaft load (fan, A/C, compressor, alternator) is not."""
    v = np.nan_to_num(lin.channels["vehicle_speed_m_per_s"], nan=np.inf)
    still = (v < cfg["standstill_speed_m_per_s"]) & (lin.n > ENGINE_RUNNING_RPM)
    return lin.windows.mean(still.astype(float)) > 0.999


def standstill_evidence(cand: Candidate, r: np.ndarray, still: np.ndarray, k: int,
                        cfg: dict, added: bool = False) -> dict:
    """The candidate fitted on the standstill windows alone, cross-validated over ``k``
    blocks of them in time order: its held-out improvement there (%), t and amplitudes, and
    whether that supports it (``supported``: improvement ≥ ``standstill_min_cv_improvement_pct``,
    t ≥ ``min_cv_t``, an amplitude determined and > 0; never for an effect a step has
    ``added`` already: its amplitude is the re-fit's to correct). A road force cannot act
    there."""
    n = int(still.sum())
    out = {"windows": n, "supported": False}
    if not cand.crank_side:
        return {**out, "why": "a road force: nothing at standstill"}
    if cand.custom is not None or n < cfg["standstill_min_windows"]:
        return {**out, "why": f"{n} standstill windows (< {cfg['standstill_min_windows']})"
                if n < cfg["standstill_min_windows"] else "a fit with a prior"}
    variants = [Variant(v.parameters, v.linear, v.X[still], v.lo, v.hi) for v in cand.variants]
    sub = Candidate(cand.effect, cand.form, variants, cand.grid_parameters, cand.plausible, "")
    fit = fit_candidate(sub, r[still], k, dm_lags(cfg))
    amplitudes = {name: round(float(x), 1) for name, x in zip(fit["variant"].linear,
                                                               fit["theta"])}
    supported = bool(fit["cv_improvement_pct"] >= cfg["standstill_min_cv_improvement_pct"]
                     and fit["cv_t"] >= cfg["min_cv_t"] and _determined(fit)
                     and max(amplitudes.values()) > 0 and not added)
    return {**out, "supported": supported, "cv_improvement_pct": round(fit["cv_improvement_pct"], 2),
            "cv_t": round(fit["cv_t"], 2) if math.isfinite(fit["cv_t"]) else 999.0,
            "amplitudes": amplitudes, "already_added": added,
            "residual_mean_g_per_h": round(float(r[still].mean()), 1)}


def _standstill_accepts(fit: dict, still: dict, cfg: dict) -> bool:
    """A crank load the standstill windows support passes with a smaller held-out
    improvement over the whole drive (``standstill_min_drive_cv_improvement_pct``): the
    drive's accelerations carry most of the residual's variance (map slope and converter
    errors) and hide a 3-5 % load there, but not at idle."""
    return bool(still.get("supported")
                and fit["cv_improvement_pct"] >= cfg["standstill_min_drive_cv_improvement_pct"])


def _supported(row: dict) -> bool:
    return bool((row.get("standstill") or {}).get("supported"))


def _wheel_side(row: dict) -> bool:
    """A road force (zero at standstill), or a pair led by one."""
    cand = row.get("_cand")
    return cand is not None and not cand.crank_side


def _reject_proxies(ranked: list[dict], cfg: dict) -> None:
    """An accepted candidate is a proxy (rejected) when a candidate rejected as implausible
    or not significant explains clearly more of the held-out residual (``proxy_ratio``
    times its improvement): then the residual's structure is something else (a 7 kW
    constant load is not an air compressor loaded most of the time plus an idle offset).
    An implausible one counts only when it misses its bounds by at most ``proxy_max_miss``
    times (a 7 kW alternator, not a 115 kW A/C compressor: that is no effect at all), and
    never when it is a road force (a road load with a negative force or quadratic term is
    a crank load's share bent into road-load terms, not a road load); a road force never
    makes a crank load the standstill windows support a proxy (it is 0 there)."""
    rejected = [c for c in ranked if not c["accepted"] and c["cv_improvement_pct"] is not None
                and c.get("_miss", 1.0) <= cfg["proxy_max_miss"]
                and not (_wheel_side(c) and c.get("plausible") is False)]
    for c in ranked:
        if not c["accepted"]:
            continue
        better = [x for x in rejected if x["cv_improvement_pct"]
                  >= cfg["proxy_ratio"] * max(c["cv_improvement_pct"], 0.0)
                  and not (_supported(c) and _wheel_side(x))]
        if better:
            b = max(better, key=lambda x: x["cv_improvement_pct"])
            c["accepted"] = False
            c["why"] = (f"a proxy: {b['effect']} (rejected: {b['why']}) explains more of the "
                        f"held-out residual ({b['cv_improvement_pct']:.1f} % vs "
                        f"{c['cv_improvement_pct']:.1f} %)")


def _variant_sse(v: Variant, r: np.ndarray) -> float:
    G, c = v.X.T @ v.X, v.X.T @ r
    theta = _solve(G, c, v.lo, v.hi)
    return _sse(float(r @ r), G, c, theta)


def _joint(a: Variant, b: Variant) -> Variant:
    v = Variant({"a": a, "b": b}, a.linear + b.linear, np.column_stack([a.X, b.X]),
                np.r_[a.lo, b.lo], np.r_[a.hi, b.hi])
    return v


def _joint_preselect(va: list[Variant], vb: list[Variant], r: np.ndarray, keep: int,
                     max_combinations: int) -> list[Variant]:
    """The ``keep`` variant pairs with the smallest joint (unbounded) in-sample SSE; each
    side first cut to its best singles so that at most ``max_combinations`` are scored (a
    variant that fits badly alone may fit well beside the other effect: the joint score
    decides)."""
    side = max(1, int(math.sqrt(max_combinations)))
    if len(va) * len(vb) > max_combinations:
        va = sorted(va, key=lambda v: _variant_sse(v, r))[:side] if len(va) > side else va
        vb = sorted(vb, key=lambda v: _variant_sse(v, r))[:max(1, max_combinations // len(va))]
    rr = float(r @ r)
    scored = []
    for a in va:
        for b in vb:
            X = np.column_stack([a.X, b.X])
            G, c = X.T @ X, X.T @ r
            try:
                theta = np.linalg.solve(G + 1e-9 * np.trace(G) * np.eye(c.size), c)
            except np.linalg.LinAlgError:
                continue
            scored.append((rr - float(c @ theta), a, b))
    scored.sort(key=lambda x: x[0])
    return [_joint(a, b) for _, a, b in scored[:keep]]


def _member_parameters(v: Variant, theta: np.ndarray) -> dict:
    """A pair member's parameters from its share of the joint amplitudes (a per-segment
    mass as its list)."""
    if getattr(v, "vector", False):
        return {**v.parameters, v.linear[0]: [float(x) for x in theta]}
    return {**v.parameters, **dict(zip(v.linear, map(float, theta)))}


def _judge_pair(fit: dict, ca: Candidate, cb: Candidate, r: np.ndarray, cfg: dict,
                lead: Candidate | None = None):
    """(a, b, lead, its parameters, partner, its parameters) when the joint fit passes every
    test and both members are plausible, else None. ``lead``: the member that is the step
    (else an effect the recording does not state before a correction, then the one that
    adds more beyond the other)."""
    if (fit["cv_improvement_pct"] < cfg["min_cv_improvement_pct"]
            or fit["cv_t"] < _t_needed(fit["cv_improvement_pct"], cfg)
            or fit["delta_bic"] > cfg["max_delta_bic"]):
        return None
    v = fit["variant"]
    a, b = v.parameters["a"], v.parameters["b"]
    ta, tb = fit["theta"][:len(a.linear)], fit["theta"][len(a.linear):]
    pa, pb = _member_parameters(a, ta), _member_parameters(b, tb)
    if not (ca.plausible(pa)[0] and cb.plausible(pb)[0]):
        return None
    half = fit["ci95_vector"]
    for lo, hi in ((0, len(a.linear)), (len(a.linear), len(half))):
        th, h = fit["theta"][lo:hi], half[lo:hi]
        if np.all(np.isfinite(h)) and not np.any(np.abs(th) > h):
            return None  # a member whose amplitudes are all within their intervals of 0
    if lead is not None:
        a_first = lead is ca
    else:
        sse_joint = fit["sse_after"]
        share_a = float(((r - b.X @ tb) ** 2).sum()) - sse_joint   # what a adds beyond b
        share_b = float(((r - a.X @ ta) ** 2).sum()) - sse_joint
        # An effect the recording does not state leads a correction of an identified
        # road-load coefficient (the identification may have bent it to absorb that
        # effect); else the one that adds more beyond the other.
        a_first = (ca.effect not in CORRECTIONS, share_a) >= (cb.effect not in CORRECTIONS,
                                                              share_b)
    if a_first:
        return a, b, ca, pa, cb, pb
    return a, b, cb, pb, ca, pa


def _best_joint(pairs: list, r: np.ndarray, k: int, cfg: dict, lead_first: bool = False):
    """The pair of ``pairs`` ((candidate, candidate, held-out % to beat)) whose joint fit
    passes :func:`_judge_pair` with the largest held-out improvement, as (fit, a, b, lead,
    its parameters, partner, its parameters), or None. ``lead_first``: the first of each
    pair leads."""
    m = int(cfg["pair_variants"])
    best = None
    for ca, cb, beat in pairs:
        combos = _joint_preselect(ca.variants, cb.variants, r, m * m,
                                  int(cfg["pair_max_combinations"]))
        joint = Candidate(f"{ca.effect}+{cb.effect}", "pair", combos,
                          ca.grid_parameters + cb.grid_parameters, None, "")
        fit = fit_candidate(joint, r, k, dm_lags(cfg))
        if fit["cv_improvement_pct"] <= beat:
            continue
        judged = _judge_pair(fit, ca, cb, r, cfg, ca if lead_first else None)
        if judged is not None and (best is None or fit["cv_improvement_pct"]
                                   > best[0]["cv_improvement_pct"]):
            best = (fit, *judged)
    return best


def _pair_row(best: tuple, k: int, cfg: dict, why: str, lead_row: dict | None) -> dict:
    """The ranking row of a pair found jointly: its lead as the step, the partner in the
    evidence (the next step)."""
    fit, a, b, lead, params, partner, partner_params = best
    ci = {name: float(h) for name, h in zip(a.linear + b.linear,
                                            fit["ci95_half_width"].values())} \
        if isinstance(fit["ci95_half_width"], dict) else {}
    figures = _fit_figures(fit, cfg)
    still = (lead_row or {}).get("standstill")
    return {
        "effect": lead.effect, "form": lead.form, "describe": lead.describe,
        "parameters": _round(params), "accepted": True, "why": why.format(partner=partner.effect),
        "plausible": True, "plausibility": "within the bounds", "uses": lead.uses,
        "standstill": still,
        **{key: figures[key] for key in ("cv_improvement_pct", "cv_t", "delta_bic")},
        "evidence": {
            **figures,
            "cv": f"{k} time blocks, fitted jointly with {partner.effect}",
            "ci95_half_width": _round({n: ci[n] for n in ci if n in params}),
            "variants_searched": int(cfg["pair_variants"]) ** 2,
            "plausibility": "within the bounds", "uses": lead.uses, "standstill": still,
            "partner": {"effect": partner.effect, "form": partner.form,
                        "describe": partner.describe, "parameters": _round(partner_params),
                        "uses": partner.uses}},
        "_cand": lead,
    }


def _pairable(row: dict) -> bool:
    """A fitted single candidate whose variants can be crossed (no prior, no profile)."""
    return "_fit" in row and not row["_cand"].custom


def best_pair(ranked: list[dict], r: np.ndarray, k: int, cfg: dict) -> dict | None:
    """When no single candidate passes: two candidates fitted jointly (their top variants
    crossed), for effects that hide each other (a missing load and an identified road load
    that absorbed it). The accepted pair's member with the larger marginal contribution is
    returned as the step (with the pair's parameters); the greedy loop finds the other."""
    pool = [c for c in ranked if _pairable(c)
            and not any(getattr(v, "vector", False) for v in c["_cand"].variants)]
    pool.sort(key=lambda c: -c["_fit"]["in_sample_improvement_pct"])
    pool = pool[:int(cfg["pair_top"])]
    pairs = [(pool[i]["_cand"], pool[j]["_cand"], -np.inf) for i in range(len(pool))
             for j in range(i + 1, len(pool))]
    best = _best_joint(pairs, r, k, cfg)
    return None if best is None else _pair_row(
        best, k, cfg, "accepted jointly with {partner} (no single candidate passed)", None)


def standstill_choice(ranked: list[dict], r: np.ndarray, k: int, cfg: dict) -> None:
    """Which crank load the standstill windows point to. At idle many crank loads are alike
    (the engine turns at idle speed), so among the plausible ones they support
    (:func:`standstill_evidence`) and fit about as well there (:func:`_best_at_standstill`)
    the one that explains the whole drive best goes first:
    fitted jointly with each of the ``pair_top`` best road forces (a road-load or mass
    correction that is really there takes part of the drive's residual, and may pin the
    crank load's own fit at 0; it cannot take the residual at idle), the pair beating the
    road force alone; where no pair passes, by its own held-out improvement. It goes
    before every other candidate (alone when it passes alone, else as the pair's lead, the
    road force the next step); the others lose an acceptance that rested on the standstill
    evidence alone. The pair is the step when the crank load does not pass alone on the
    drive's figures and the road force takes at least ``min_cv_improvement_pct`` of what
    the crank load leaves (:func:`_pair_adds`): its amplitude is then the one fitted beside
    the road force, which the drive needs."""
    supported = [c for c in ranked if _pairable(c) and _supported(c) and c["plausible"]]
    if not supported:
        return
    fitting = _best_at_standstill(supported, cfg)
    wheel = sorted((c for c in ranked if _pairable(c) and _wheel_side(c)
                    and c["_fit"]["in_sample_improvement_pct"] > 0),
                   key=lambda c: -c["_fit"]["in_sample_improvement_pct"])[:int(cfg["pair_top"])]
    joints = [_best_joint([(s["_cand"], w["_cand"], w["cv_improvement_pct"]) for w in wheel],
                          r, k, cfg, lead_first=True) for s in fitting]
    if any(j is not None for j in joints):
        score = [j[0]["cv_improvement_pct"] if j is not None else -np.inf for j in joints]
    else:
        score = [s["cv_improvement_pct"] for s in fitting]
    best = int(np.argmax(score))
    chosen, joint = fitting[best], joints[best]
    _standstill_for_one(supported, chosen)
    if joint is not None and not (chosen["accepted"] and not chosen["_weak"]) \
            and _pair_adds(joint[0], chosen, cfg):
        ranked.insert(0, _pair_row(joint, k, cfg, "accepted jointly with {partner}: the "
                                   "standstill windows support it, the road force cannot act "
                                   "there", chosen))
    elif chosen["accepted"]:
        ranked.remove(chosen)
        ranked.insert(0, chosen)


def _best_at_standstill(supported: list[dict], cfg: dict) -> list[dict]:
    """The supported crank loads whose held-out SSE on the standstill windows is within
    ``standstill_tie_factor`` of the smallest: the idle residual tells a constant load from a
    clutch that cycles, but not one constant load from another."""
    left = [max(1.0 - c["standstill"]["cv_improvement_pct"] / 100.0, 1e-6) for c in supported]
    return [c for c, x in zip(supported, left) if x <= cfg["standstill_tie_factor"] * min(left)]


def _standstill_for_one(supported: list[dict], chosen: dict) -> None:
    """The supported crank loads other than ``chosen`` lose an acceptance that rested on the
    standstill evidence: it is ``chosen``'s too."""
    for c in supported:
        if c is not chosen and c["_weak"] and c["accepted"]:
            c["accepted"] = False
            c["why"] = (f"{c['_weak']}; the standstill windows support {chosen['effect']} as "
                        f"well (every crank load is alike at idle), which explains more of "
                        f"the drive")


def _pair_adds(joint_fit: dict, single: dict, cfg: dict) -> bool:
    """The joint fit leaves at most 1 − ``min_cv_improvement_pct`` of the held-out SSE the
    single candidate leaves."""
    left_joint = 1.0 - joint_fit["cv_improvement_pct"] / 100.0
    left_single = 1.0 - max(single["cv_improvement_pct"], 0.0) / 100.0
    return left_joint <= (1.0 - cfg["min_cv_improvement_pct"] / 100.0) * left_single


def _t_needed(improvement_pct: float, cfg: dict) -> float:
    """The Diebold–Mariano t a held-out improvement needs: ``min_cv_t``, or ``strong_min_cv_t``
    for an improvement of ``strong_cv_improvement_pct`` or more (an effect that lives in
    short bursts, e.g. a mass in the accelerations, has heavy-tailed loss differences)."""
    if improvement_pct >= cfg["strong_cv_improvement_pct"]:
        return float(cfg["strong_min_cv_t"])
    return float(cfg["min_cv_t"])


def _determined(fit: dict) -> bool:
    """At least one fitted amplitude differs from 0 by more than its 95 % half-width (scalar
    amplitudes with a finite interval; a profile or per-segment vector is not judged here)."""
    values = [(fit["parameters"].get(name), h) for name, h in fit["ci95_half_width"].items()]
    judged = [(v, h) for v, h in values if isinstance(v, float) and isinstance(h, float)
              and math.isfinite(h)]
    return not judged or any(abs(v) > h for v, h in judged)


def _round(d: dict) -> dict:
    def r(v):
        if isinstance(v, float):
            return float(f"{v:.6g}") if math.isfinite(v) else v
        if isinstance(v, (list, tuple)):
            return [r(x) for x in v]
        return v
    return {k: r(v) for k, v in d.items()}


def skipped(effect: str, why: str) -> dict:
    return {"effect": effect, "form": None, "describe": "", "parameters": {}, "accepted": False,
            "why": f"not applicable: {why}", "plausible": None, "cv_improvement_pct": None,
            "cv_t": None, "delta_bic": None}


# ---- the catalogue --------------------------------------------------------------------------
def _bounds_check(checks):
    """f(parameters) -> (ok, why) from (label, value_of(params), lo, hi) tuples; its
    ``miss(parameters)`` is how many times too large (or too small) the worst value is
    (1 within the bounds, inf on the wrong side of 0)."""
    def check(params):
        for label, value_of, lo, hi in checks:
            value = value_of(params)
            if not lo <= value <= hi:
                return False, f"{label} = {value:.4g} outside [{lo:g}, {hi:g}]"
        return True, ""

    def miss(params):
        worst = 1.0
        for _, value_of, lo, hi in checks:
            value = value_of(params)
            if value > hi:
                worst = max(worst, value / hi if hi > 0 else math.inf)
            elif value < lo:
                worst = max(worst, lo / value if value > 0 else math.inf)
        return worst
    check.miss = miss
    return check


def catalogue(lin: Linearisation, state, cfg) -> list:
    """The candidates (or a :func:`skipped` entry saying why one does not apply)."""
    cat = cfg["catalogue"]
    bus = state.bus
    eta = float(np.mean(bus.gearbox.efficiencies)) * bus.gearbox.axle_efficiency
    out: list = [fan_candidate(lin, cat), aircon_candidate(lin, cat, state.residual),
                 air_candidate(lin, cat)]
    # road grade from the GPS/VDS altitude (only when the recording states no grade)
    if "altitude_m" in lin.channels:
        out += grade_candidates(lin, cfg, eta, bus.road.mass_kg)
    else:
        out.append(skipped("road_grade", "the cycle already has the recorded grade "
                                         "(VDS pitch or DEM), or there is no altitude"))
    out += mass_candidates(lin, bus, eta, cfg)
    out += constant_load_candidates(lin, cat)
    out += road_load_candidates(lin, bus, eta, cat)
    return out


# -- cooling fan ------------------------------------------------------------------------------
def _sent(ch: dict, name: str) -> bool:
    """The drive has channel ``name`` with a value somewhere."""
    return name in ch and bool(np.isfinite(ch[name]).any())


def fan_candidate(lin: Linearisation, cat: dict):
    """The cooling fan from the most direct evidence the bus sends: the fan speed FD SPN 1639
    (P = P0 (n_fan / n0)³, engaged or slipping as the speed says), else the fan drive state
    FD SPN 977 (engaged at ≥ 1, the fan at a fixed ratio to the engine speed), else the
    coolant temperature ET1 SPN 110 above a switch point (one variant per switch point)."""
    ch = lin.channels
    if _sent(ch, "fan_drive_state") and np.nanmax(ch["fan_drive_state"]) < 1:
        return skipped("cooling_fan", "FD SPN 977: the fan never engaged")
    if _sent(ch, "fan_speed_rpm") and np.nanmax(ch["fan_speed_rpm"]) > 0:
        variants, uses = [_fan_speed_variant(lin, cat)], _fan_speed_uses(ch)
    elif _sent(ch, "fan_drive_state"):
        variants = [_fan_gated_variant(lin, cat, "fan_drive_state", 1.0)]
        uses = ("FD SPN 977 fan drive state (engaged at ≥ 1); no FD SPN 1639 fan speed: "
                "P ∝ (engine speed)³")
    elif "coolant_temp_degc" in ch:
        variants = [_fan_gated_variant(lin, cat, "coolant_temp_degc", sw)
                    for sw in cat["fan_coolant_switch_degc"]
                    if np.nanmax(ch["coolant_temp_degc"]) >= sw]
        if not variants:
            return skipped("cooling_fan", "no FD, and the coolant (ET1 SPN 110) never reached "
                                          "a switch point")
        uses = ("no FD (SPN 977/1639): engaged while the coolant (ET1 SPN 110) is above a "
                "switch point, P ∝ (engine speed)³")
    else:
        return skipped("cooling_fan", "no FD fan state or speed and no coolant temperature")

    def power_at_top(p):
        top = np.nanmax(ch[p["speed_channel"]]) if p.get("speed_channel") else p["n0_rpm"]
        return p["power_w"] * (top / p["n0_rpm"]) ** 3
    return Candidate("cooling_fan", "fan_cubic", variants, 1 if len(variants) > 1 else 0,
                     _bounds_check([("fan power at its top speed (W)", power_at_top, 0.0,
                                     cat["fan_max_power_w"])]),
                     "P = P0 (n/n0)³, n the fan speed (FD) or the engine's while engaged",
                     uses=uses)


def _fan_engaged(ch: dict) -> np.ndarray:
    """Where the fan is engaged: FD SPN 977 ≥ 1, else (only SPN 1639) where the fan turns
    at more than half its usual engaged ratio to the engine speed."""
    if _sent(ch, "fan_drive_state"):
        return np.nan_to_num(ch["fan_drive_state"], nan=0.0) >= 1.0
    ratio = _fan_ratio(ch)
    return ratio >= 0.5 * np.nanpercentile(ratio, 95)


def _fan_ratio(ch: dict) -> np.ndarray:
    n = np.asarray(ch["engine_speed_rpm"], float)
    return np.where(n > 100.0, np.nan_to_num(ch["fan_speed_rpm"]) / np.maximum(n, 1.0), 0.0)


def _fan_speed_variant(lin: Linearisation, cat: dict) -> Variant:
    """P = P0 (n_fan / n0)³ with n_fan the FD SPN 1639 fan speed (a slipping fan's small
    power included); for cycles without FD the engaged share and fan/engine speed ratio of
    this drive."""
    ch = lin.channels
    on = _fan_engaged(ch)
    share = round(float(np.mean(on)), 4)
    ratio = round(float(np.median(_fan_ratio(ch)[on])) if on.any() else 1.0, 4)
    params = {"n0_rpm": cat["fan_n0_rpm"], "speed_channel": "fan_speed_rpm",
              "default_engaged_share": share, "default_speed_ratio": ratio}
    return lin.variant("fan_cubic", params, ("power_w",), [0.0], [np.inf])


def _fan_speed_uses(ch: dict) -> str:
    state = (f"; FD SPN 977: engaged {100 * np.mean(_fan_engaged(ch)):.0f} % of the time"
             if _sent(ch, "fan_drive_state") else "; no SPN 977 fan drive state")
    return f"FD SPN 1639 fan speed: P ∝ (fan speed)³{state}"


def _fan_gated_variant(lin: Linearisation, cat: dict, channel: str, on_above: float) -> Variant:
    """P = P0 (n / n0)³ of the engine speed while ``channel`` ≥ ``on_above``."""
    share = round(float(np.nanmean(lin.channels[channel] >= on_above)), 4)
    return lin.variant("fan_cubic", {"n0_rpm": cat["fan_n0_rpm"], "engage_channel": channel,
                                     "on_above": on_above, "default_engaged_share": share},
                       ("power_w",), [0.0], [np.inf])


# -- A/C compressor ---------------------------------------------------------------------------
def aircon_candidate(lin: Linearisation, cat: dict, r: np.ndarray):
    """The A/C compressor's clutch cycling; its duty at the drive's ambient temperature (AMB
    SPN 171), implausible below ``aircon_min_ambient_degc``. Without AMB the duty is fitted
    freely at ``aircon_assumed_ambient_degc`` and the ambient cannot be checked."""
    ch = lin.channels
    if "time_s" not in ch:
        return skipped("aircon_compressor", "no time channel")
    checks = [("A/C power (W)", lambda p: p["power_w"], 0.0, cat["aircon_max_power_w"])]
    if _sent(ch, "ambient_temp_degc"):
        amb = float(np.nanmedian(ch["ambient_temp_degc"]))
        checks.append(("ambient (°C)", lambda p: amb, cat["aircon_min_ambient_degc"], np.inf))
        uses = f"AMB SPN 171 ambient {amb:.1f} °C (the duty at it; below " \
               f"{cat['aircon_min_ambient_degc']:g} °C no A/C runs)"
    else:
        amb = float(cat["aircon_assumed_ambient_degc"])
        uses = ("no AMB SPN 171: the duty fitted freely (the ambient assumed "
                f"{amb:g} °C, not checked)")
    return Candidate("aircon_compressor", "aircon_cycling", _aircon_variants(lin, cat, amb, r),
                     3, _bounds_check(checks),
                     "P = P_max min(1, n/n_full) while the clutch is in (duty vs ambient, "
                     "period, phase)", uses=uses)


# -- air compressor ---------------------------------------------------------------------------
def air_candidate(lin: Linearisation, cat: dict):
    """The air compressor loaded where the reservoir pressure rises (AIR1 SPN 46) when the
    bus sends it, else after braking (EBC1 SPN 521: a governor whose phase the noisy pedal
    can only guess)."""
    ch = lin.channels
    pressure = ch.get("air_supply_pressure_kpa")
    if pressure is not None and np.isfinite(pressure).sum() >= 2:
        return _air_from_pressure(lin, cat)
    if all(c in ch for c in ("brake_pedal_pct", "engine_speed_rpm", "time_s")):
        return _air_from_brakes(lin, cat)
    return skipped("air_compressor", "no AIR1 pressure, no brake pedal (EBC1 SPN 521) or "
                                     "engine speed")


def _air_from_pressure(lin: Linearisation, cat: dict):
    ch = lin.channels
    params = {"ref_rpm": cat["air_ref_rpm"], "pressure_channel": "air_supply_pressure_kpa",
              "pressure_window_s": cat["air_pressure_window_s"],
              "min_rise_kpa_per_s": cat["air_min_rise_kpa_per_s"]}
    pre = _air_prepare(dict(ch), **params)
    if not pre[AIR_LOADED_CHANNEL].any():
        return skipped("air_compressor", "the reservoir pressure (AIR1 SPN 46) never rises: "
                                         "no compressor loads")
    params["default_loaded_share"] = round(float(pre[AIR_LOADED_CHANNEL].mean()), 4)
    variant = lin.variant("air_compressor_governor", params, ("loaded_power_w",
                                                              "unloaded_power_w"),
                          [0.0, 0.0], [np.inf, cat["air_max_unloaded_power_w"]], channels=pre)
    return _air_candidate(lin, ch, cat, [variant], 0,
                          "loaded where the reservoir pressure (AIR1 SPN 46) rises, ∝ n",
                          f"AIR1 SPN 46 reservoir pressure: loaded where it rises "
                          f"({100 * params['default_loaded_share']:.0f} % of the time)")


def _air_from_brakes(lin: Linearisation, cat: dict):
    import itertools

    ch = lin.channels
    variants = []
    for use, refill, leak in itertools.product(cat["air_use_bar_per_application"],
                                               cat["air_refill_bar_per_rev"],
                                               cat["air_leak_bar_per_s"]):
        params = {"ref_rpm": cat["air_ref_rpm"], "use_bar_per_application": use,
                  "leak_bar_per_s": leak, "refill_bar_per_rev": refill,
                  "band_bar": cat["air_band_bar"],
                  "pedal_deadband_pct": cat["air_pedal_deadband_pct"]}
        pre = _air_prepare(dict(ch), **params)
        if not pre[AIR_LOADED_CHANNEL].any():
            continue
        params["default_loaded_share"] = round(float(pre[AIR_LOADED_CHANNEL].mean()), 4)
        variants.append(lin.variant("air_compressor_governor", params,
                                    ("loaded_power_w", "unloaded_power_w"), [0.0, 0.0],
                                    [np.inf, cat["air_max_unloaded_power_w"]], channels=pre))
    if not variants:
        return skipped("air_compressor", "the brake use never empties the reservoir to cut-in "
                                         "on any grid point")
    return _air_candidate(lin, ch, cat, variants, 3,
                          "loaded after brake use by a governor with hysteresis, ∝ n",
                          "no AIR1 SPN 46: loaded after brake use (EBC1 SPN 521) by a "
                          "governor with hysteresis")


# -- masses -----------------------------------------------------------------------------------
def mass_candidates(lin: Linearisation, bus, eta: float, cfg: dict) -> list:
    """Vehicle mass: one offset for the drive, and one per stop-to-stop segment."""
    cat = cfg["catalogue"]
    ch = lin.channels
    if not all(c in ch for c in ("acceleration_m_per_s2", "time_s")):
        return []
    mass = bus.road.mass_kg
    grade_ch = "cycle_grade"
    chans = {**ch, grade_ch: lin.drive.cycle.grade}
    mbase = {"efficiency": eta, "grade_channel": grade_ch, "rolling_f": bus.road.f,
             "rotating_mass_factor": bus.road.rotating_mass_factor, "segment_start_s": [0.0]}
    lo, hi = cat["vehicle_mass_total_kg"]
    uses = "acceleration, grade and speed of the drive (a wheel force: nothing at standstill)"
    out = [Candidate("vehicle_mass", "road_force", [_mass_variant(lin, mbase, chans, [0.0])],
                     0, _bounds_check([("mass of the bus with it (kg)",
                                        lambda p: mass + p["segment_mass_kg"][0], lo, hi)]),
                     "Δm (g (f cos θ + sin θ) + (1+e) a) v / η, one Δm for the drive",
                     uses=uses)]
    starts = stop_to_stop_segments(lin.drive, cat["min_segment_s"])
    if len(starts) < 3:
        return out + [skipped("passenger_mass", "fewer than 3 stop-to-stop segments")]
    folds = interleaved_folds(lin.windows, lin.drive, int(cfg["cv_blocks"]), cfg["window_s"])
    seg_variant = _mass_variant(lin, mbase, chans, starts)
    seg = Candidate("passenger_mass", "road_force", [seg_variant], 0,
                    _bounds_check([("lightest segment's mass (kg)",
                                    lambda p: mass + min(p["segment_mass_kg"]), lo, hi),
                                   ("heaviest segment's mass (kg)",
                                    lambda p: mass + max(p["segment_mass_kg"]), lo, hi),
                                   ("load change between segments (kg)",
                                    lambda p: max(p["segment_mass_kg"])
                                    - min(p["segment_mass_kg"]),
                                    0.0, cat["segment_mass_spread_kg"])]),
                    f"Δm per stop-to-stop segment ({len(starts)} segments)", folds=folds,
                    extra={"cv": f"{cfg['cv_blocks']} folds of 10 s chunks interleaved "
                                 "within the segments"}, uses=uses)
    seg.custom = (lambda r, k, v=seg_variant, f=folds:
                  segment_mass_fit(v, r, k, f, cat["segment_mass_sigma_kg"], dm_lags(cfg)))
    return out + [seg]


# -- constant loads ---------------------------------------------------------------------------
def constant_load_candidates(lin: Linearisation, cat: dict) -> list:
    """An alternator's constant load, an idle fuel offset and a cold engine's friction."""
    ch = lin.channels
    inf = np.inf
    out = [Candidate("alternator_load", "constant_power",
                     [lin.variant("constant_power", {}, ("power_w",), [-inf], [inf])], 0,
                     _bounds_check([("power (W)", lambda p: p["power_w"], 0.0,
                                     cat["alternator_max_power_w"])]),
                     "a constant electrical load through the alternator",
                     uses="engine speed (a constant crank load while the engine runs)"),
           Candidate("idle_fuel_offset", "gated_power",
                     [lin.variant("gated_power", {"channel": "vehicle_speed_m_per_s",
                                                  "low": -1.0, "high": 0.05},
                                  ("power_w",), [-inf], [inf])], 0,
                     _bounds_check([("idle offset (W)", lambda p: abs(p["power_w"]), 0.0,
                                     cat["idle_max_power_w"])]),
                     "a constant offset while the bus stands",
                     uses="vehicle speed CCVS SPN 84 ≈ 0")]
    if "coolant_temp_degc" in ch and np.nanmin(ch["coolant_temp_degc"]) < 70.0:
        cold = [lin.variant("gated_power", {"channel": "coolant_temp_degc", "low": -100.0,
                                            "high": T}, ("power_w",), [0.0], [inf])
                for T in (50.0, 60.0, 70.0, 80.0) if np.nanmin(ch["coolant_temp_degc"]) < T]
        out.append(Candidate("cold_engine", "gated_power", cold, 1,
                             _bounds_check([("extra friction power (W)",
                                             lambda p: p["power_w"], 0.0,
                                             cat["idle_max_power_w"] * 2)]),
                             "extra friction while the coolant is below a temperature",
                             uses="coolant temperature ET1 SPN 110"))
    else:
        out.append(skipped("cold_engine", "the engine is warm (coolant ≥ 70 °C) throughout"))
    return out


# -- road load --------------------------------------------------------------------------------
class RoadForce:
    """The bus's road force F(v) = m g (f + k v + w v²) + ρ/2 Cd A v² (N, level road, the
    bus model's road-load equation) with a correction ΔF = c0 + c1 v + c2 v², over the
    drive's speeds 0 … v_max (the highest recorded CCVS SPN 84 speed)."""

    def __init__(self, bus, v_max_m_per_s: float, cat: dict) -> None:
        road = bus.road
        self.mg = road.mass_kg * G_M_PER_S2
        self.rho = bus.ambient.air_density_kg_per_m3
        self.road = road
        v_max = float(v_max_m_per_s)
        self.speeds = np.linspace(0.0, max(v_max, 1.0), int(cat["road_load_sign_points"]))
        self.check_speeds = np.linspace(*cat["road_load_check_speeds_m_per_s"], 8)

    def force_n(self, v: np.ndarray, p: dict) -> np.ndarray:
        """The bus's road force with the correction ``p`` at speeds ``v`` (m/s), N."""
        r = self.road
        return (self.mg * (r.f + r.k_s_per_m * v + r.w_s2_per_m2 * v ** 2)
                + 0.5 * self.rho * r.cd * r.frontal_area_m2 * v ** 2
                + p.get("constant_n", 0.0) + p.get("linear_n_s_per_m", 0.0) * v
                + p.get("quadratic_n_s2_per_m2", 0.0) * v ** 2)

    def least_force_n(self, p: dict) -> float:
        """The smallest road force over 0 … v_max with the correction, N: below 0 the "road
        load" pushes the bus (a negative constant force does this at standstill)."""
        return float(np.min(self.force_n(self.speeds, p)))

    def fall_share(self, p: dict) -> float:
        """The largest fall of the road force with the correction as the speed rises over
        0 … v_max, as a share of the force before the fall: 0 for a road load (f, k, w,
        Cd A ≥ 0 make it rise with speed); a crank load P seen at the wheel is P/v, which
        falls."""
        force = self.force_n(self.speeds, p)
        before = np.maximum.accumulate(force)
        return float(np.max((before - force) / np.maximum(np.abs(before), 1e-9)))

    def sign_check(self) -> tuple:
        return (f"least road force of the bus with it over 0-{self.speeds[-1]:.0f} m/s (N)",
                self.least_force_n, 0.0, np.inf)

    def fall_check(self, cat: dict) -> tuple:
        return (f"fall of the road force with rising speed over 0-{self.speeds[-1]:.0f} m/s "
                "(share)", self.fall_share, 0.0, cat["road_load_max_fall_share"])


def road_load_candidates(lin: Linearisation, bus, eta: float, cat: dict) -> list:
    """Corrections of the road-load coefficients: rolling (c0), drag (c2), rotating inertia
    and the road-load equation's three together, each judged by :func:`road_load_checks`."""
    rf = RoadForce(bus, np.nanmax(lin.channels["vehicle_speed_m_per_s"]), cat)
    uses = "vehicle speed CCVS SPN 84 (a wheel force: nothing at standstill)"
    out = []
    for name, key in (("rolling_resistance", "constant_n"), ("aero_drag", "quadratic_n_s2_per_m2"),
                      ("rotating_inertia", "inertial_mass_kg")):
        out.append(Candidate(name, "road_force",
                             [lin.variant("road_force", {"efficiency": eta}, (key,),
                                          [-np.inf], [np.inf])], 0,
                             road_load_checks(name, rf, cat), f"road-load term {key}",
                             uses=uses))
    out.append(Candidate(
        "road_load", "road_force",
        [lin.variant("road_force", {"efficiency": eta},
                     ("constant_n", "linear_n_s_per_m", "quadratic_n_s2_per_m2"),
                     [-np.inf] * 3, [np.inf] * 3)], 0, road_load_checks("road_load", rf, cat),
        "ΔF = c0 + c1 v + c2 v² (the road-load equation's coefficients)", uses=uses))
    return out


def road_load_checks(name: str, rf: RoadForce, cat: dict):
    """The plausibility check of a road-load correction (a :func:`_bounds_check`): the
    bus's road force with it may not turn negative over 0 … v_max (a negative constant force
    makes it push the bus at standstill) nor fall with rising speed by more than
    ``road_load_max_fall_share`` (:meth:`RoadForce.fall_share`: the P/v of a crank load);
    the coefficient it corrects stays within its
    class bounds (f ``rolling_f``, Cd A ``drag_cda_m2``, e ``rotating_share``); the three
    together (``road_load``) also keep their quadratic term ≥ ``road_load_min_quadratic_
    n_s2_per_m2`` (a negative one bends the road load into P/v, the shape of a crank load
    seen at the wheel) and F(v)/(m g) within ``road_load_f_equivalent`` at
    ``road_load_check_speeds_m_per_s``."""
    road = rf.road
    if name == "road_load":
        def f_equivalent(p):
            """The bus's road load with the correction, as F(v)/(m g), worst over the speeds."""
            f_eq = rf.force_n(rf.check_speeds, p) / rf.mg
            lo, hi = cat["road_load_f_equivalent"]
            return float(f_eq[np.argmax(np.maximum(lo - f_eq, f_eq - hi))])
        return _bounds_check([rf.sign_check(), rf.fall_check(cat),
                              ("quadratic term of the correction (N s²/m²)",
                               lambda p: p["quadratic_n_s2_per_m2"],
                               cat["road_load_min_quadratic_n_s2_per_m2"], np.inf),
                              ("road load F(v)/(m g) of the bus with it", f_equivalent,
                               *cat["road_load_f_equivalent"])])
    key, label, scale, now, bounds = {
        "rolling_resistance": ("constant_n", "f", 1.0 / rf.mg, road.f, cat["rolling_f"]),
        "aero_drag": ("quadratic_n_s2_per_m2", "Cd A (m²)", 2.0 / rf.rho,
                      road.cd * road.frontal_area_m2 + 2.0 * road.w_s2_per_m2 * rf.mg / rf.rho,
                      cat["drag_cda_m2"]),
        "rotating_inertia": ("inertial_mass_kg", "e", G_M_PER_S2 / rf.mg,
                             road.rotating_mass_factor, cat["rotating_share"])}[name]
    checks = [rf.sign_check(), rf.fall_check(cat)] if name != "rotating_inertia" else []
    return _bounds_check(checks + [(f"{label} of the bus with it",
                                    lambda p: now + p[key] * scale, *bounds)])


def _air_candidate(lin: Linearisation, ch: dict, cat: dict, variants: list, grid: int,
                   describe: str, uses: str) -> Candidate:
    """The air compressor's candidate over its variants, judged on its loaded power and the
    share of the running time it is loaded."""
    keys = ("use_bar_per_application", "leak_bar_per_s", "refill_bar_per_rev", "band_bar",
            "pedal_deadband_pct", "pressure_channel", "pressure_window_s", "min_rise_kpa_per_s")

    def loaded_share(p):
        running = ch["engine_speed_rpm"] > 100.0
        loaded = _air_prepare(dict(ch), **{k: p[k] for k in keys if k in p})[AIR_LOADED_CHANNEL]
        return float(loaded[running].mean()) if running.any() else 0.0
    return Candidate("air_compressor", "air_compressor_governor", variants, grid,
                     _bounds_check([("loaded power (W)", lambda p: p["loaded_power_w"], 0.0,
                                     cat["air_max_loaded_power_w"]),
                                    ("share of the time loaded", loaded_share, 0.0,
                                     cat["air_max_loaded_share"])]), describe, uses=uses)


def grade_candidates(lin: Linearisation, cfg: dict, eta: float, mass: float) -> list:
    """Road grade from the GPS/VDS altitude (VDS SPN 580): smoothed altitude profiles (one
    variant per smoothing length), and the altitude fused with the powertrain's energy
    balance (:func:`fused_grade_fit`); both are grade profiles over distance."""
    from identification.gap import altitude_bins, drive_distance_m, smoothed_grade_profile

    cat = cfg["catalogue"]
    ch = lin.channels
    dist = drive_distance_m(ch["time_s"], ch["vehicle_speed_m_per_s"])
    edges, alt, count = altitude_bins(dist, ch["altitude_m"], cat["grade_bin_m"])
    if (count > 0).sum() < 3:
        return [skipped("road_grade", "fewer than 3 distance intervals with an altitude")]
    lo, hi = cat["grade_mass_share"]
    variants = []
    for L in cat["grade_smoothing_m"]:
        centre, g = smoothed_grade_profile(edges, alt, L)
        variants.append(lin.variant("road_force", {
            "efficiency": eta, "grade_distance_m": [round(float(x), 2) for x in centre],
            "grade_profile": [round(float(x), 5) for x in g]}, ("grade_mass_kg",),
            [-np.inf], [np.inf]))
    smooth = Candidate("road_grade", "road_force", variants, 1 if len(variants) > 1 else 0,
                       _bounds_check([("grade mass / bus mass",
                                       lambda p: p["grade_mass_kg"] / mass, lo, hi)]),
                       "ΔF = m g sin(atan G), G from the smoothed GPS/VDS altitude over distance")
    fused = Candidate("road_grade", "road_force", [], 0,
                      _bounds_check([("largest grade", lambda p: max(abs(x) for x in
                                                                     p["grade_profile"]),
                                      0.0, cat["grade_max"])]),
                      "ΔF = m g sin(atan G), G from the GPS/VDS altitude fused with the "
                      "fuel residual (altitude within its error, smooth grade)")
    fused.custom = lambda r, k: fused_grade_fit(lin, r, k, dist, eta, mass, cat)
    return [fused, smooth]


def _fused_system(lin: Linearisation, dist: np.ndarray, eta: float, mass: float,
                  cat: dict) -> dict:
    """The residual-free parts of :func:`fused_grade_fit`'s least squares over the node
    altitudes z (``grade_profile_step_m`` apart): XD (the windows' fuel per unit node
    altitude, through the linearised road force m g G v / η), D (grade = D z), and the
    altitude and smoothness terms A0 z = b0."""
    from scipy import sparse

    from identification.gap import altitude_bins, sensor_view

    step = float(cat["grade_profile_step_m"])
    edges, alt, count = altitude_bins(dist, lin.channels["altitude_m"], step)
    J = edges.size - 1
    rows = np.clip(np.digitize(dist, edges) - 1, 0, J - 1)
    v = np.nan_to_num(lin.channels["vehicle_speed_m_per_s"])
    base = lin.gain * mass * G_M_PER_S2 * v / eta
    M = np.zeros((v.size, J))
    M[np.arange(v.size), rows] = base
    M = np.apply_along_axis(lambda x: sensor_view(x, lin.drive, lin.cfg["dt_s"]), 0, M)
    w = lin.windows
    W = sparse.csr_matrix((1.0 / np.maximum(w.rows[w.index], 1), (w.index, np.arange(v.size))),
                          shape=(w.count, v.size))
    X = np.asarray((W @ M))[w.valid]
    D = (np.eye(J, J + 1, 1) - np.eye(J, J + 1)) / step
    ok = count > 0
    H = 0.5 * (np.eye(J, J + 1) + np.eye(J, J + 1, 1))[ok]
    y = alt[ok]
    D1 = (np.eye(J - 1, J, 1) - np.eye(J - 1, J)) @ D
    sz, sg = float(cat["gps_altitude_sigma_m"]), float(cat["grade_change_sigma"])
    return {"edges": edges, "XD": X @ D, "D": D, "H": H, "y": y,
            "A0": H.T @ H / sz ** 2 + D1.T @ D1 / sg ** 2 + 1e-9 * np.eye(J + 1),
            "b0": H.T @ y / sz ** 2}


def refit_grade_profile(effect: Effect, lin: Linearisation, r: np.ndarray, mass: float,
                        cat: dict) -> Effect:
    """One Gauss-Newton step of :func:`fused_grade_fit` around the model that has the grade
    ``effect``: the same altitude and smoothness terms, the fuel residual ``r`` linearised
    at the re-simulated operating points (where the grade put the engine into fuel cut it
    no longer tells the grade, where it raised the torque the map's slope is steeper).
    The profile comes back on the fused intervals with ``grade_mass_kg`` as the bus's mass
    (a smoothed profile's mass share is folded into its grades)."""
    from dataclasses import replace

    from identification.gap import drive_distance_m
    from identification.gap_tables import white_noise_level

    p = effect.parameters
    eta = float(p["efficiency"])
    dist = drive_distance_m(lin.channels["time_s"], lin.channels["vehicle_speed_m_per_s"])
    fs = _fused_system(lin, dist, eta, mass, cat)
    edges, D, H, y = fs["edges"], fs["D"], fs["H"], fs["y"]
    centre = 0.5 * (edges[1:] + edges[:-1])
    g0 = np.interp(centre, p["grade_distance_m"], p["grade_profile"]) \
        * float(p.get("grade_mass_kg", mass)) / mass
    step = float(edges[1] - edges[0])
    z0 = np.concatenate(([0.0], np.cumsum(g0 * step)))
    z0 += float(np.mean(y - H @ z0)) if y.size else 0.0
    sr = max(white_noise_level(r), 1e-6)
    XD = fs["XD"]
    z = np.linalg.solve(fs["A0"] + XD.T @ XD / sr ** 2,
                        fs["b0"] + XD.T @ (r + XD @ z0) / sr ** 2)
    grade = D @ z
    return replace(effect, parameters={**p, "grade_mass_kg": mass,
                                       "grade_distance_m": [round(float(x), 2) for x in centre],
                                       "grade_profile": [round(float(x), 5) for x in grade]})


def fused_grade_fit(lin: Linearisation, r: np.ndarray, k: int, dist: np.ndarray, eta: float,
                    mass: float, cat: dict) -> dict:
    """The grade profile over distance intervals of ``grade_profile_step_m`` that best
    explains both the altitude (bin means within ``gps_altitude_sigma_m``) and the fuel
    residual (through the linearised road force m g G v / η), with grade changes from one
    interval to the next within ``grade_change_sigma``: a Gaussian (Tikhonov) least squares
    on the node altitudes z, G = Δz/Δs (road-grade estimation from the vehicle's energy
    balance: Sahlholm & Johansson, Control Eng. Practice 18, 2010). Cross-validated with the
    residual of the held-out blocks left out (the altitude is kept: it is an input)."""
    from identification.gap_tables import white_noise_level

    fs = _fused_system(lin, dist, eta, mass, cat)
    XD, D = fs["XD"], fs["D"]
    sr = max(white_noise_level(r), 1e-6)
    A0, b0 = fs["A0"], fs["b0"]
    edges = fs["edges"]
    # The grade is a profile over distance: held-out chunks of 10 s interleaved along the
    # route (the smoothness prior carries the neighbours' information, not the chunk's own).
    folds = interleaved_folds(lin.windows, lin.drive, k, lin.cfg["window_s"])

    def solve(mask):
        A = A0 + XD[mask].T @ XD[mask] / sr ** 2
        return np.linalg.solve(A, b0 + XD[mask].T @ r[mask] / sr ** 2), A

    z, A = solve(np.ones(r.size, bool))
    fit = XD @ z
    pred = np.zeros(r.size)
    gain = np.zeros(k)
    rr = np.array([float(r[folds == f] @ r[folds == f]) for f in range(k)])
    for f in range(k):
        zf, _ = solve(folds != f)
        pred[folds == f] = XD[folds == f] @ zf
        e = r[folds == f] - pred[folds == f]
        gain[f] = rr[f] - float(e @ e)
    sse0, sse1 = float(r @ r), float((r - fit) @ (r - fit))
    edf = float(np.trace(np.linalg.solve(A, XD.T @ XD))) / sr ** 2
    grade = D @ z
    cov = np.linalg.inv(A)
    half = 1.96 * float(np.sqrt(np.mean(np.einsum("ij,jk,ik->i", D, cov, D))))
    centre = 0.5 * (edges[1:] + edges[:-1])
    n = r.size
    return {"variant": None, "theta": grade,
            "parameters": {"efficiency": eta, "grade_mass_kg": mass,
                           "grade_distance_m": [round(float(x), 2) for x in centre],
                           "grade_profile": [round(float(x), 5) for x in grade]},
            "ci95_half_width": {"grade_profile_mean": half},
            "sse_before": sse0, "sse_after": sse1,
            "in_sample_improvement_pct": 100.0 * (1 - sse1 / sse0),
            "cv_improvement_pct": 100.0 * float(gain.sum()) / sse0,
            "cv_t": diebold_mariano(r, pred, dm_lags(lin.cfg)), "cv_fold_gain": gain.tolist(),
            "delta_bic": float(n * math.log(max(sse1, 1e-12) / sse0) + edf * math.log(n)),
            "fit": fit, "cv_pred": pred, "effective_parameters": edf}


def segment_mass_fit(v: Variant, r: np.ndarray, k: int, folds: np.ndarray,
                     sigma_kg: float, lags: int = 10) -> dict:
    """Masses per stop-to-stop segment as random effects around a common mass: Δm_s = μ + u_s,
    u_s ~ N(0, ``sigma_kg``²) (passengers boarding and alighting), μ free; the Gaussian
    (Tikhonov) least squares of the linearised fuel residual, noise from its white-noise
    level (a hierarchical shrinkage estimate, Efron & Morris, JASA 70, 1975). Without the
    prior a segment whose accelerations are held out is told only by its cruise, where a
    mass hardly costs fuel; with it such a segment falls back to the drive's mean."""
    from identification.gap_tables import white_noise_level

    X = v.X
    S = X.shape[1]
    sr = max(white_noise_level(r), 1e-6)
    P = np.eye(S) - np.full((S, S), 1.0 / S)
    prior = P.T @ P / sigma_kg ** 2 + 1e-12 * np.eye(S)

    def solve(mask):
        A = X[mask].T @ X[mask] / sr ** 2 + prior
        return np.linalg.solve(A, X[mask].T @ r[mask] / sr ** 2), A

    theta, A = solve(np.ones(r.size, bool))
    fit = X @ theta
    pred = np.zeros(r.size)
    gain = np.zeros(k)
    for f in range(k):
        tf, _ = solve(folds != f)
        pred[folds == f] = X[folds == f] @ tf
        e_new, e_old = r[folds == f] - pred[folds == f], r[folds == f]
        gain[f] = float(e_old @ e_old - e_new @ e_new)
    sse0, sse1 = float(r @ r), float((r - fit) @ (r - fit))
    edf = float(np.trace(np.linalg.solve(A, X.T @ X))) / sr ** 2
    half = 1.96 * np.sqrt(np.diag(np.linalg.inv(A)))
    n = r.size
    return {"variant": v, "theta": theta,
            "parameters": {**v.parameters, "segment_mass_kg": [float(x) for x in theta]},
            "ci95_half_width": {"segment_mass_kg": [float(h) for h in half]},
            "ci95_vector": half, "sse_before": sse0, "sse_after": sse1,
            "in_sample_improvement_pct": 100.0 * (1 - sse1 / sse0) if sse0 > 0 else 0.0,
            "cv_improvement_pct": 100.0 * float(gain.sum()) / sse0 if sse0 > 0 else 0.0,
            "cv_t": diebold_mariano(r, pred, lags), "cv_fold_gain": gain.tolist(),
            "delta_bic": float(n * math.log(max(sse1, 1e-12) / sse0) + edf * math.log(n)),
            "fit": fit, "cv_pred": pred, "effective_parameters": edf}


def _mass_variant(lin: Linearisation, base: dict, chans: dict, starts) -> Variant:
    """Per-segment masses: one feature per segment (the form is linear in each Δm)."""
    starts = [float(s) for s in starts]
    cols = []
    for j in range(len(starts)):
        dm = [0.0] * len(starts)
        dm[j] = 1.0
        power = Effect("candidate", "road_force",
                       {**base, "segment_start_s": starts, "segment_mass_kg": dm}
                       ).power_w(lin.n, chans)
        cols.append(lin.features(power))
    X = np.column_stack(cols)
    v = Variant({**base, "segment_start_s": starts, "grade_channel": base["grade_channel"]},
                ("segment_mass_kg",), X, np.full(len(starts), -np.inf),
                np.full(len(starts), np.inf))
    v.vector = True
    return v


def stop_to_stop_segments(drive, min_segment_s: float) -> list[float]:
    """Start times of the stop-to-stop segments (a departure after a stop), s; segments
    shorter than ``min_segment_s`` join the next."""
    stop = drive.cycle.stop
    t = drive.cycle.time_s
    departures = t[1:][stop[:-1] & ~stop[1:]]
    starts = [0.0]
    for d in departures:
        if d - starts[-1] >= min_segment_s:
            starts.append(float(d))
    return starts


def interleaved_folds(windows, drive, k: int, window_s: float, chunk_s: float = 10.0) -> np.ndarray:
    """Fold of each window: 10 s chunks dealt in turn to the k folds (every segment appears
    in training and held out)."""
    idx = np.arange(windows.count)[windows.valid]
    return ((idx * window_s) // chunk_s).astype(int) % k


def _aircon_variants(lin: Linearisation, cat: dict, ambient_degc: float, r) -> list[Variant]:
    """Clutch period × phase × duty, coarse; then finer phases and duties around the best."""
    base = {"full_power_rpm": cat["aircon_full_power_rpm"], "duty_ambient_degc": [ambient_degc]}
    t = lin.channels["time_s"]
    share = np.clip(lin.n / cat["aircon_full_power_rpm"], 0.0, 1.0)
    running = lin.n > 100.0
    unit = np.where(running, share, 0.0)

    def make(period, phase, duty):
        if period > 0:
            on = (np.mod(t - phase, period) / period < duty)
            x = lin.features(unit * on)
        else:
            x = lin.features(unit * duty)
        return Variant({**base, "duty": [duty], "period_s": period, "phase_s": phase},
                       ("power_w",), x[:, None], np.array([0.0]), np.array([np.inf]))

    out = [make(0.0, 0.0, d) for d in cat["aircon_duties"]]
    out += [make(P, P * j / cat["aircon_phases"], d) for P in cat["aircon_periods_s"]
            for j in range(cat["aircon_phases"]) for d in cat["aircon_duties"] if d < 1.0]

    def sse(v):
        x = v.X[:, 0]
        c = float(x @ r)
        return -c * c / float(x @ x) if c > 0 and x @ x > 0 else 0.0
    best = min(out, key=sse)
    P, ph, d = best.parameters["period_s"], best.parameters["phase_s"], best.parameters["duty"][0]
    if P > 0:
        step = P / cat["aircon_phases"]
        out += [make(P, ph + step * j / 8.0, dd) for j in range(-8, 9)
                for dd in (d - 0.05, d, d + 0.05) if 0 < dd < 1]
    return out


def to_effect(winner: dict, step: int) -> Effect:
    """The accepted candidate as bus-file data."""
    ev = winner["evidence"]
    params = {k: v for k, v in winner["parameters"].items()}
    ci = {k: v for k, v in ev["ci95_half_width"].items()
          if not (isinstance(v, float) and not math.isfinite(v))
          and not (isinstance(v, list) and not all(math.isfinite(x) for x in v))}
    return Effect(f"gap_{winner['effect']}", winner["form"], params, ci or None,
                  f"fitted: busmap gap step {step} ({winner['describe']}): held-out "
                  f"improvement {ev['cv_improvement_pct']:.1f} % (t = {ev['cv_t']:.1f}, "
                  f"{ev['cv']}), ΔBIC {ev['delta_bic']:.0f}", False)


#: The amplitudes (linear parameters) of each form the gap fits; ``True``: may not go below 0.
AMPLITUDES = {"fan_cubic": {"power_w": True}, "aircon_cycling": {"power_w": True},
              "air_compressor_governor": {"loaded_power_w": True, "unloaded_power_w": True},
              "constant_power": {"power_w": False}, "gated_power": {"power_w": False},
              "road_force": {"constant_n": False, "linear_n_s_per_m": False,
                             "quadratic_n_s2_per_m2": False, "inertial_mass_kg": False,
                             "grade_mass_kg": False, "segment_mass_kg": False}}


def refit_amplitudes(effects: list[Effect], drive, windows, state, cfg) -> list[Effect]:
    """The amplitudes of the effects added so far, re-fitted together on the residual of
    the model that has them all (each was fitted alone, on the residual before the next;
    one that took part of another's share gives it back). Their other parameters stay."""
    from dataclasses import replace

    lin = Linearisation(drive, windows, state, cfg)
    effects = [refit_grade_profile(e, lin, state.residual, state.bus.road.mass_kg,
                                   cfg["catalogue"]) if _is_profile(e) else e for e in effects]
    cols, index, lo = [], [], []
    for j, e in enumerate(effects):
        for name, nonneg in AMPLITUDES.get(e.form, {}).items():
            if name == "grade_mass_kg" and _is_profile(e):
                continue  # its profile was re-fitted instead
            value = e.parameters.get(name)
            if isinstance(value, (list, tuple)):  # one amplitude per segment
                for i in range(len(value)):
                    unit = {**e.parameters, **_zeroed(e), name: [float(i == j2) for j2 in
                                                                 range(len(value))]}
                    cols.append(lin.features(Effect("unit", e.form, unit).power_w(
                        lin.n, _mass_channels(lin, unit))))
                    index.append((j, name, i))
                    lo.append(-float(value[i]) if nonneg else -np.inf)
                continue
            if not isinstance(value, (int, float)) or value == 0:
                continue
            unit = {**e.parameters, **_zeroed(e), name: 1.0}
            cols.append(lin.features(Effect("unit", e.form, unit).power_w(lin.n, lin.channels)))
            index.append((j, name, None))
            lo.append(_refit_lower_bound(e, name, value, nonneg, cfg["catalogue"]))
    if not cols:
        return effects
    X = np.column_stack(cols)
    delta = _solve(X.T @ X, X.T @ state.residual, np.asarray(lo), np.full(len(cols), np.inf))
    out = list(effects)
    for (j, name, i), d in zip(index, delta):
        value = out[j].parameters[name]
        if i is None:
            value = float(f"{value + d:.6g}")
        else:
            value = [float(f"{x + d:.6g}") if k == i else x for k, x in enumerate(value)]
        out[j] = replace(out[j], parameters={**out[j].parameters, name: value})
    return out


def _refit_lower_bound(e: Effect, name: str, value: float, nonneg: bool, cat: dict) -> float:
    """How far the re-fit may lower an amplitude: to 0 for a load, and for the road-load
    equation's three coefficients together no quadratic term below
    ``road_load_min_quadratic_n_s2_per_m2`` (:func:`road_load_checks`); else freely."""
    if nonneg:
        return -float(value)
    three = {"constant_n", "linear_n_s_per_m", "quadratic_n_s2_per_m2"} <= set(e.parameters)
    if name == "quadratic_n_s2_per_m2" and three:
        return min(0.0, float(cat["road_load_min_quadratic_n_s2_per_m2"]) - float(value))
    return -np.inf


def _is_profile(e: Effect) -> bool:
    """A road grade over distance (the gap's road_grade), re-fitted as a profile."""
    return e.form == "road_force" and len(e.parameters.get("grade_profile", ())) > 0


def _zeroed(e: Effect) -> dict:
    """The effect's amplitudes at 0 (lists: every element)."""
    return {k: ([0.0] * len(e.parameters[k]) if isinstance(e.parameters[k], (list, tuple))
                else 0.0) for k in AMPLITUDES.get(e.form, {}) if k in e.parameters}


def _mass_channels(lin: "Linearisation", params: dict) -> dict:
    """The channels a per-segment mass reads (the cycle's grade as its grade channel)."""
    ch = params.get("grade_channel")
    if ch and ch not in lin.channels:
        return {**lin.channels, ch: lin.drive.cycle.grade}
    return lin.channels


def write_bus_with_effects(bus_path, dest, effects, out) -> None:
    """``bus.toml`` with ``effects`` appended as ``[[effects]]`` tables, written to ``dest``;
    the map paths are made relative to ``dest``'s folder."""
    import os
    import re
    from pathlib import Path

    from identification.maps import _toml

    bus_path, dest = Path(bus_path), Path(dest)
    lines = []
    for line in bus_path.read_text(encoding="utf-8").splitlines():
        m = re.match(r'^(fuel_map|full_load|file) = "(.*)"$', line)
        if m and not os.path.isabs(m.group(2)):
            rel = os.path.relpath(bus_path.parent / m.group(2), dest.parent)
            line = f'{m.group(1)} = {_toml(Path(rel).as_posix())}'
        lines.append(line)
    for e in effects:
        d = e.to_dict()
        lines += ["", "[[effects]]"]
        lines += [f"{k} = {_toml(v)}" for k, v in d.items() if not isinstance(v, dict)]
        for k, v in d.items():
            if isinstance(v, dict):
                lines += [f"[effects.{k}]"] + [f"{a} = {_toml(b)}" for a, b in v.items()
                                               if not (isinstance(b, float) and not math.isfinite(b))]
    dest.write_text("\n".join(lines) + "\n", encoding="utf-8")
