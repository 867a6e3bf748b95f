"""Attack and anomaly traffic in a recording, counted per class: what, when, which source.

Decode feeds every chunk of J1939 frames (:meth:`AnomalyDetector.feed`), the address claims
(:meth:`~AnomalyDetector.feed_claims`) and the transport protocol's broken sessions and
unmatched TP.CM frames (:meth:`~AnomalyDetector.feed_transport`); :meth:`~AnomalyDetector.summary`
is ``anomalies`` of decoded/summary.json. The classes (docs/attacks.md):

* ``flood`` — an id sent far above its own nominal rate (the median of its frames per second
  over the recording, seconds without it counted as 0): more than ``flood_factor`` × that and
  at least ``flood_min_frames_per_s`` in a second. Counted: the frames above the nominal rate,
  with the bus load of those seconds (``bits_per_frame`` / ``bitrate_bps``).
* ``fuzz`` — ids of PGNs the DBC does not know that occur at most ``fuzz_max_frames_per_id``
  times in the whole recording, in seconds with at least ``fuzz_min_ids_per_s`` of them (a
  real bus's unknown traffic, proprietary or diagnostic, repeats its ids).
* ``hijack`` — a second NAME claiming an address another NAME claimed before (J1939-81 §4.5;
  a swapped ECU looks the same: the report says which NAME held it and which wins
  arbitration, the lower NAME).
* ``tp_exhaustion`` — connection-mode sessions opened by TP.CM_RTS and never given a packet
  (broken by T3 or by the next RTS of the same pair, J1939-21 §5.10.2.4).
* ``malicious_cts`` — TP.CM_CTS for no open session, or asking for packets the originator
  never announced (``bad_cts``).
* ``bam_blocking`` — BAM sessions dropped because a new TP.CM_BAM of the same sender came
  before they completed (J1939-21 §5.10.3.5).
* ``request_overload`` — Requests (PGN 59904, J1939-21 §5.4.2) from one address above
  ``request_max_per_s``.
* ``tsc1`` — TSC1 (PGN 0, J1939-71) from an address not in ``tsc1_controllers``.

Seconds are counted from the first frame; times in the summary are the recording's (s,
like the tables' ``timestamp_s``). The protocol PGNs (Request, TSC1, TP, address claim) are
left out of ``flood`` and ``fuzz``: their own classes count them.
"""
from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np

from acquisition.j1939 import (
    NULL_ADDRESS, PGN_ADDRESS_CLAIMED, PGN_REQUEST, PGN_TP_CM, PGN_TP_DT, parse_names, split_ids,
)

CLASSES = ("flood", "fuzz", "hijack", "tp_exhaustion", "malicious_cts", "bam_blocking",
           "request_overload", "tsc1")
TSC1_PGN = 0
PROTOCOL_PGNS = (TSC1_PGN, PGN_REQUEST, PGN_TP_CM, PGN_TP_DT, PGN_ADDRESS_CLAIMED)
CM_CTS = 17
WHAT = {
    "flood": "an id far above its nominal rate (frames counted above it)",
    "fuzz": "ids of unknown PGNs seen only a few times, many of them a second",
    "hijack": "a second NAME claiming an address in use (J1939-81)",
    "tp_exhaustion": "TP.CM_RTS sessions never given a packet (J1939-21 5.10)",
    "malicious_cts": "TP.CM_CTS for no open session or for packets never announced",
    "bam_blocking": "BAM sessions dropped by a new BAM of the same sender",
    "request_overload": "Requests (PGN 59904) from one address above request_max_per_s",
    "tsc1": "TSC1 (PGN 0) from an address that is no declared controller of the engine",
}
_ID_BITS = 29
_SECOND_SHIFT = _ID_BITS + 8  # key = (second << 37) | (bus << 29) | id
_MERGE_EVERY = 64             # chunks of (second, id) counts between two reductions


class AnomalyDetector:
    """Counts attack and anomaly traffic of one recording (settings: ``[decode.anomalies]``).

    ``known_pgns``: the PGNs of the DBC (their frames are never fuzzing).
    """

    def __init__(self, cfg: dict, known_pgns) -> None:
        self.cfg = dict(cfg)
        self.controllers = {int(x) for x in cfg["tsc1_controllers"]}
        self.known_pgns = {int(p) for p in known_pgns}
        self._t0_ns: int | None = None
        self._keys: list[np.ndarray] = []
        self._counts: list[np.ndarray] = []
        self._claims: list[tuple[int, int, int, int]] = []  # (t_ns, bus, sa, name)
        self._tp: list[tuple[str, int, int, int, str]] = []  # (class, t_ns, bus, sa, reason)

    # -- feeding ------------------------------------------------------------------------
    def feed(self, timestamp_ns: np.ndarray, bus: np.ndarray, arbitration_id: np.ndarray) -> None:
        """Frames per (second, bus, id) of one chunk of extended data frames."""
        if not len(timestamp_ns):
            return
        if self._t0_ns is None:
            self._t0_ns = int(timestamp_ns.min())
        second = np.maximum((timestamp_ns - self._t0_ns) // 1_000_000_000, 0).astype(np.int64)
        key = ((second << _SECOND_SHIFT) | (bus.astype(np.int64) << _ID_BITS)
               | arbitration_id.astype(np.int64))
        keys, counts = np.unique(key, return_counts=True)
        self._keys.append(keys)
        self._counts.append(counts)
        if len(self._keys) >= _MERGE_EVERY:
            self._reduce()

    def feed_claims(self, timestamp_ns, bus, arbitration_id, data) -> None:
        """Address Claimed frames (J1939-81 §4.5.2): who claimed which address with which NAME."""
        names = parse_names(data)["name"]
        sa = np.asarray(arbitration_id) & 0xFF
        self._claims += list(zip(np.asarray(timestamp_ns).tolist(), np.asarray(bus).tolist(),
                                 sa.tolist(), names.tolist()))

    def feed_transport(self, broken, unmatched) -> None:
        """Broken sessions and unmatched TP.CM frames of :mod:`acquisition.transport`, mapped
        to their classes (the rest, e.g. a session cut by the end of the recording, are only
        the transport's counts)."""
        for b in broken:
            cls = None
            if b.kind == "bam" and b.reason == "superseded":
                cls = "bam_blocking"
            elif b.kind == "rts_cts" and b.reason == "bad_cts":
                cls = "malicious_cts"
            elif b.kind == "rts_cts" and b.packets_received == 0 and b.reason in (
                    "timeout_t3", "superseded"):
                cls = "tp_exhaustion"
            if cls is not None:
                self._tp.append((cls, b.timestamp_ns, b.bus, b.source_address, b.reason))
        for u in unmatched:
            if u.control == CM_CTS:
                self._tp.append(("malicious_cts", u.timestamp_ns, u.bus, u.source_address,
                                 "cts_without_session"))

    def _reduce(self) -> None:
        keys = np.concatenate(self._keys)
        counts = np.concatenate(self._counts)
        uniq, inverse = np.unique(keys, return_inverse=True)
        self._keys = [uniq]
        self._counts = [np.bincount(inverse, weights=counts, minlength=len(uniq)).astype(np.int64)]

    # -- the summary ----------------------------------------------------------------------
    def summary(self, bus_names: list[str]) -> dict:
        """``anomalies`` of summary.json: per class the events counted and their intervals."""
        t0 = (self._t0_ns or 0) / 1e9
        out = {"first_frame_s": t0, "settings": self.cfg, "classes": {}}
        found: dict[str, list[dict]] = {c: [] for c in CLASSES}
        if self._keys:
            self._reduce()
            found.update(self._frame_classes(self._keys[0], self._counts[0], t0))
        found["hijack"] = self._hijacks()
        for cls in ("tp_exhaustion", "malicious_cts", "bam_blocking"):
            found[cls] = self._tp_intervals(cls)
        limit = int(self.cfg["max_intervals"])
        for cls in CLASSES:
            items = found[cls]
            for item in items:
                if "bus" in item:
                    item["bus"] = bus_names[item["bus"]] if item["bus"] < len(bus_names) else item["bus"]
            out["classes"][cls] = {"what": WHAT[cls],
                                   "events": int(sum(i["events"] for i in items)),
                                   "intervals": items[:limit],
                                   "intervals_not_listed": max(0, len(items) - limit)}
        return out

    def _frame_classes(self, keys, counts, t0: float) -> dict[str, list[dict]]:
        second = keys >> _SECOND_SHIFT
        bus = (keys >> _ID_BITS) & 0xFF
        ident = (keys & ((1 << _ID_BITS) - 1)).astype(np.uint32)
        f = split_ids(ident)
        pgn, sa = f.pgn.astype(np.int64), f.source_address.astype(np.int64)
        active = {b: len(np.unique(second[bus == b])) for b in np.unique(bus).tolist()}
        bus_second, inv = np.unique((bus << 32) | second, return_inverse=True)
        total_per_second = (bus_second, np.bincount(inv, weights=counts))  # every id's frames
        protocol = np.isin(pgn, PROTOCOL_PGNS)
        return {
            "flood": self._floods(second, bus, ident, counts, ~protocol, active, total_per_second, t0),
            "fuzz": self._fuzz(second, bus, ident, sa, counts, pgn, protocol, t0),
            "request_overload": self._requests(second, bus, sa, counts, pgn == PGN_REQUEST, t0),
            "tsc1": self._tsc1(second, bus, sa, f.destination_address, counts, pgn == TSC1_PGN, t0),
        }

    def _floods(self, second, bus, ident, counts, eligible, active, total_per_second, t0):
        cfg = self.cfg
        group = (bus.astype(np.int64) << _ID_BITS) | ident
        out = []
        # only an id with a second above the floor can flood (the fuzzer's thousands cannot)
        for g in np.unique(group[eligible & (counts > cfg["flood_min_frames_per_s"])]).tolist():
            rows = np.flatnonzero(group == g)
            b = g >> _ID_BITS
            nominal = _median_with_zeros(counts[rows], active[b])
            limit = max(cfg["flood_factor"] * nominal, cfg["flood_min_frames_per_s"])
            hot = rows[counts[rows] > limit]
            if not hot.size:
                continue
            excess = np.maximum(counts[rows] - nominal, 0.0)
            for lo, hi in runs(second[hot], cfg["merge_gap_s"]):
                # the interval's edge seconds hold part of it too: their frames above nominal
                inside = (second[rows] >= lo - 1) & (second[rows] <= hi + 1)
                keys, totals = total_per_second
                span = (keys >= (b << 32) | lo) & (keys <= (b << 32) | hi)
                load = (totals[span].sum() * cfg["bits_per_frame"] / cfg["bitrate_bps"]
                        / (hi - lo + 1))
                out.append({"bus": b, "id": f"0x{g & 0x1FFFFFFF:08X}",
                            "source_address": f"0x{g & 0xFF:02X}",
                            "start_s": t0 + lo, "end_s": t0 + hi + 1,
                            "events": int(round(excess[inside].sum())),
                            "nominal_rate_hz": float(nominal),
                            "peak_rate_hz": int(counts[hot][(second[hot] >= lo)
                                                            & (second[hot] <= hi)].max()),
                            "bus_load_pct": round(100.0 * load, 1)})
        return sorted(out, key=lambda i: i["start_s"])

    def _fuzz(self, second, bus, ident, sa, counts, pgn, protocol, t0):
        cfg = self.cfg
        unknown = ~protocol & ~np.isin(pgn, list(self.known_pgns))
        group = (bus.astype(np.int64) << _ID_BITS) | ident
        g, inv = np.unique(group, return_inverse=True)
        per_id = np.bincount(inv, weights=counts)
        rare = unknown & (per_id[inv] <= cfg["fuzz_max_frames_per_id"])
        out = []
        for b in np.unique(bus[rare]).tolist():
            rows = np.flatnonzero(rare & (bus == b))
            secs, distinct = np.unique(second[rows], return_counts=True)
            hot = secs[distinct >= cfg["fuzz_min_ids_per_s"]]
            for lo, hi in runs(hot, cfg["merge_gap_s"]):
                inside = rows[(second[rows] >= lo - 1) & (second[rows] <= hi + 1)]
                out.append({"bus": b, "start_s": t0 + lo, "end_s": t0 + hi + 1,
                            "events": int(counts[inside].sum()),
                            "distinct_ids": int(len(np.unique(ident[inside]))),
                            **_sources(sa[inside], counts[inside])})
        return sorted(out, key=lambda i: i["start_s"])

    def _requests(self, second, bus, sa, counts, is_request, t0):
        out = []
        for b, s in sorted(set(zip(bus[is_request].tolist(), sa[is_request].tolist()))):
            rows = np.flatnonzero(is_request & (bus == b) & (sa == s))
            secs, inv = np.unique(second[rows], return_inverse=True)
            per_second = np.bincount(inv, weights=counts[rows])
            hot = secs[per_second > self.cfg["request_max_per_s"]]
            for lo, hi in runs(hot, self.cfg["merge_gap_s"]):
                inside = (secs >= lo - 1) & (secs <= hi + 1)
                out.append({"bus": b, "source_address": f"0x{s:02X}", "start_s": t0 + lo,
                            "end_s": t0 + hi + 1, "events": int(per_second[inside].sum()),
                            "peak_rate_hz": int(per_second.max())})
        return sorted(out, key=lambda i: i["start_s"])

    def _tsc1(self, second, bus, sa, da, counts, is_tsc1, t0):
        foreign = is_tsc1 & ~np.isin(sa, list(self.controllers))
        out = []
        for b, s, d in sorted(set(zip(bus[foreign].tolist(), sa[foreign].tolist(),
                                      da[foreign].tolist()))):
            rows = np.flatnonzero(foreign & (bus == b) & (sa == s) & (da == d))
            for lo, hi in runs(np.unique(second[rows]), self.cfg["merge_gap_s"]):
                inside = rows[(second[rows] >= lo) & (second[rows] <= hi)]
                out.append({"bus": b, "source_address": f"0x{s:02X}",
                            "destination_address": f"0x{d:02X}", "start_s": t0 + lo,
                            "end_s": t0 + hi + 1, "events": int(counts[inside].sum())})
        return sorted(out, key=lambda i: i["start_s"])

    def _hijacks(self) -> list[dict]:
        """Per address, every NAME after the first that claimed it (J1939-81 §4.5.3)."""
        by_address = defaultdict(list)
        for t, b, sa, name in sorted(self._claims):
            if sa != NULL_ADDRESS:
                by_address[(b, sa)].append((t, name))
        out = []
        for (b, sa), claims in sorted(by_address.items()):
            holder = claims[0][1]
            others = defaultdict(list)
            for t, name in claims:
                if name != holder:
                    others[name].append(t)
            for name, times in others.items():
                again = [t for t, n in claims if n == holder and t > times[0]]
                out.append({"bus": b, "source_address": f"0x{sa:02X}",
                            "start_s": times[0] / 1e9, "end_s": times[-1] / 1e9,
                            "events": len(times), "holder_name": f"{holder:016X}",
                            "holder_claimed_at_s": claims[0][0] / 1e9,
                            "claimant_name": f"{name:016X}",
                            "holder_claimed_again_at_s": again[0] / 1e9 if again else None,
                            "arbitration_winner": f"{min(holder, name):016X}"})
        return sorted(out, key=lambda i: i["start_s"])

    def _tp_intervals(self, cls: str) -> list[dict]:
        events = sorted((t, b, sa, r) for c, t, b, sa, r in self._tp if c == cls)
        out = []
        for b in sorted({e[1] for e in events}):
            mine = [e for e in events if e[1] == b]
            t = np.array([e[0] for e in mine], np.int64)
            for lo, hi in runs(t, self.cfg["merge_gap_s"] * 1e9, index=True):
                chunk = mine[lo:hi + 1]
                out.append({"bus": b, "start_s": chunk[0][0] / 1e9, "end_s": chunk[-1][0] / 1e9,
                            "events": len(chunk),
                            "reasons": dict(Counter(e[3] for e in chunk)),
                            **_sources(np.array([e[2] for e in chunk]), np.ones(len(chunk)))})
        return sorted(out, key=lambda i: i["start_s"])


def _median_with_zeros(counts: np.ndarray, seconds: int) -> float:
    """The median of ``counts`` padded with zeros to ``seconds`` values."""
    values = np.zeros(max(seconds, len(counts)))
    values[:len(counts)] = counts
    return float(np.median(values))


def runs(values: np.ndarray, gap, index: bool = False) -> list[tuple]:
    """(first, last) of each run of sorted ``values`` whose steps are at most ``gap``
    (with ``index``: their positions instead)."""
    values = np.asarray(values)
    if not values.size:
        return []
    cut = np.flatnonzero(np.diff(values) > gap)
    lo = np.concatenate(([0], cut + 1))
    hi = np.concatenate((cut, [values.size - 1]))
    if index:
        return list(zip(lo.tolist(), hi.tolist()))
    return list(zip(values[lo].tolist(), values[hi].tolist()))


def _sources(sa: np.ndarray, weights: np.ndarray, top: int = 8) -> dict:
    """The source addresses of an interval: how many, and the ``top`` by frames."""
    keys, inv = np.unique(sa, return_inverse=True)
    n = np.bincount(inv, weights=weights)
    order = np.argsort(-n, kind="stable")[:top]
    return {"distinct_source_addresses": int(len(keys)),
            "source_addresses": {f"0x{int(keys[i]):02X}": int(n[i]) for i in order}}


def format_anomalies(anomalies: dict) -> list[str]:
    """Lines for the terminal summary: one per class with events."""
    lines = []
    t0 = anomalies.get("first_frame_s", 0.0)
    for cls, entry in anomalies["classes"].items():
        if not entry["events"]:
            continue
        spans = ", ".join(f"{i['start_s'] - t0:.0f}-{i['end_s'] - t0:.0f} s"
                          + (f" {i['source_address']}" if "source_address" in i else "")
                          for i in entry["intervals"][:4])
        lines.append(f"anomaly {cls}: {entry['events']} ({spans})")
    return lines
