"""The genuine sender's frames when an impostor claims its address (J1939-81 address-claim
hijack), told apart by timing and signal continuity.

J1939 puts the sender in the identifier only as a source address; a node that claims the
address of another (J1939-81 §4.5: a second NAME for an address in use, which decode counts,
:mod:`identification.anomalies`) and sends that ECU's messages mixes its frames into the
genuine ones. A periodic ECU keeps its own schedule: before the claim, the address's frames
of the message come from the NAME that held it (the first claimant), whose period and
jitter they show. After the claim, :func:`separate` follows that schedule slot by slot:

* a frame in no slot (outside ``slot ± tolerance``) is the impostor's;
* a lone frame in a slot is the genuine one (timing is the evidence; a genuine signal may
  step, a value test alone would lose it);
* two or more in a slot: the one whose values continue the genuine's last values (each
  signal's change over its largest genuine step before the claim) is kept, when it is
  clearly the nearer (``clear_ratio``) and plausible (``jump_factor``); if two are equally
  plausible the slot is ambiguous and both are dropped. A run of ambiguous slots longer than
  ``left_out_min_s`` is an interval in which the genuine frames cannot be told apart: align
  leaves it out of identification and says so.

The tolerance is the genuine period's own jitter (``slot_jitter_factor`` × its robust
standard deviation) but at least ``slot_tolerance_s``, at most a third of the period.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from identification.anomalies import runs

#: What :func:`_choose` says when no candidate continues the genuine values, or two do alike.
NONE, AMBIGUOUS = -1, -2


@dataclass
class Separation:
    """Which frames are the genuine sender's, and what the rest looked like."""

    keep: np.ndarray                      #: bool per frame (time order)
    period_s: float | None = None         #: the genuine period learnt before the claim
    tolerance_s: float | None = None
    rejected: int = 0
    ambiguous_slots: int = 0
    impostor_period_s: float | None = None
    impostor_last_s: float | None = None  #: the last rejected frame: the impostor's end
    left_out: list = field(default_factory=list)  #: [(t0, t1)] genuine frames not told apart
    why: str = ""


def separate(t: np.ndarray, values: np.ndarray, t_claim: float, cfg: dict) -> Separation:
    """``t`` (n,) frame times in order, ``values`` (n, k) the continuous signals (NaN: not
    available), ``t_claim`` the impostor's claim; ``cfg`` [identification.align.contest]."""
    n = len(t)
    before = t < t_claim
    if before.sum() < cfg["min_frames_before"]:
        return Separation(keep=before, left_out=[(float(t_claim), float(t[-1]))] if n else [],
                          rejected=int((~before).sum()),
                          why=f"fewer than {cfg['min_frames_before']} frames before the claim: "
                              "the genuine sender's schedule is unknown, the rest is left out")
    steps = np.diff(t[before])
    period = float(np.median(steps))
    jitter = 1.4826 * float(np.median(np.abs(steps - period)))
    tol = min(max(cfg["slot_jitter_factor"] * jitter, cfg["slot_tolerance_s"]), period / 3.0)
    genuine_steps = np.abs(np.diff(values[before], axis=0))
    scale = np.nanpercentile(genuine_steps, 99.0, axis=0) if len(genuine_steps) else \
        np.ones(values.shape[1])
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, np.inf)
    keep = before.copy()
    ambiguous = _track(t, values, int(before.sum()), period, tol, scale, keep, cfg)
    out = Separation(keep=keep, period_s=period, tolerance_s=tol,
                     rejected=int((~keep[~before]).sum()), ambiguous_slots=len(ambiguous))
    gone = t[~keep]
    if len(gone):
        out.impostor_last_s = float(gone[-1])
        out.impostor_period_s = float(np.median(np.diff(gone))) if len(gone) > 1 else None
    out.left_out = [(a, b) for a, b in runs(np.asarray(ambiguous), 3 * period)
                    if b - a >= cfg["left_out_min_s"]]
    return out


def _track(t, values, i, period, tol, scale, keep, cfg) -> list[float]:
    """Follow the genuine schedule from frame ``i`` on, setting ``keep``; returns the times
    of the ambiguous slots."""
    n = len(t)
    last_t, last_v = t[i - 1], values[i - 1]
    slot, since, ambiguous = 1, 1, []   # slots since last_t; since the last genuine value
    while i < n:
        expected = last_t + slot * period
        if t[i] < expected - tol:       # between slots: not the genuine schedule
            i += 1
            continue
        if t[i] > expected + tol:       # the genuine frame of this slot is missing
            slot, since = slot + 1, since + 1
            continue
        j = i
        while j < n and t[j] <= expected + tol:
            j += 1
        chosen = 0 if j - i == 1 else _choose(values[i:j], last_v, scale, since, cfg)
        if chosen == AMBIGUOUS:         # the schedule goes on from the slot, the values wait
            ambiguous.append(float(expected))
            last_t, slot, since = expected, 1, since + 1
        elif chosen == NONE:            # none continues the genuine values: it is missing
            slot, since = slot + 1, since + 1
        else:
            keep[i + chosen] = True
            last_t, last_v, slot, since = t[i + chosen], values[i + chosen], 1, 1
        i = j
    return ambiguous


def _choose(candidates: np.ndarray, last: np.ndarray, scale: np.ndarray, slot: int,
            cfg: dict) -> int:
    """The index of the candidate that continues ``last``; :data:`NONE` when none is
    plausible, :data:`AMBIGUOUS` when several are alike."""
    d = np.abs(candidates - last) / scale
    d = np.where(np.isnan(d), 0.0, d).max(axis=1)
    order = np.argsort(d, kind="stable")
    best = d[order[0]]
    if best > cfg["jump_factor"] * slot:
        return NONE
    second = d[order[1]]
    if second <= cfg["jump_factor"] * slot and second < cfg["clear_ratio"] * max(best, 1e-9):
        return AMBIGUOUS
    return int(order[0])

