"""Attack and anomaly traffic on the synthetic bus (``busmap synth --attack CLASS[,CLASS]``).

Heavy-vehicle J1939 buses carry traffic no ECU of the vehicle meant to send: denial-of-service
floods, fuzzers, a node that takes over an ECU's address, transport-protocol abuse, request
storms and torque/speed control (TSC1) from a node that is no controller of the engine. Each
class here adds its frames to the synthesised ones (:class:`simulation.synth._Frames`) over an
interval of the drive, with the settings of pipeline.toml ``[synth.attacks.CLASS]``, and
returns what it put on the bus for truth.json (``injected.attacks``): the class, the interval
(s from the drive's start), the source addresses and the frames, so that decode's counts
(:mod:`identification.anomalies`) can be checked against it.

The attacks only add frames; they draw from their own random stream, so the rest of the
recording is frame for frame that of the same drive without them. What an attack would do
to the vehicle (a TSC1 that really cut the torque, a flood that delays the ECUs' frames in
arbitration) is not simulated: the truth of the drive stays the clean drive's.

Sources: J1939-21 (identifiers, Request PGN 59904 §5.4.2, transport protocol §5.10),
J1939-81 (address claiming §4.5), J1939-71 (TSC1, PGN 0); the classes are those of the
attacks tried on heavy-truck logs (DoS, fuzzing, address-claim hijack, TP connection
exhaustion, malicious CTS, BAM blocking, request overload, TSC1 injection).
"""
from __future__ import annotations

import numpy as np

from acquisition.j1939 import (
    GLOBAL_ADDRESS, PGN_ADDRESS_CLAIMED, PGN_REQUEST, PGN_TP_CM, PGN_TP_DT, make_ids,
)

#: The classes ``--attack`` takes, in the order they are injected.
CLASSES = ("flood", "fuzz", "hijack", "tp_exhaustion", "malicious_cts", "bam_blocking",
           "request_overload", "tsc1")
#: TP.CM control bytes (J1939-21 §5.10.3).
CM_RTS, CM_CTS, CM_BAM = 16, 17, 32
#: The largest message the transport protocol carries, and its packets (J1939-21 §5.10.1).
TP_MAX_BYTES, TP_MAX_PACKETS = 1785, 255
#: TSC1 (J1939-71 PGN 0) override control mode "torque control" (SPN 695 = 2).
TSC1_PGN, TSC1_TORQUE_CONTROL = 0, 2
#: PDU formats with a protocol meaning a fuzzer's random ids leave alone, so that its frames
#: stay fuzzing (a random id that hit TSC1 or an address claim would be that attack).
PROTOCOL_PDU_FORMATS = (TSC1_PGN >> 8, PGN_REQUEST >> 8, PGN_TP_DT >> 8, PGN_TP_CM >> 8,
                        PGN_ADDRESS_CLAIMED >> 8)


def parse_attacks(text) -> list[str]:
    """``'flood,hijack'`` -> ['flood', 'hijack'] (in :data:`CLASSES` order); ``'none'``,
    '' or None -> []; ``'all'`` -> every class. Raises BusmapError naming unknown ones."""
    from acquisition.errors import BusmapError

    if text is None:
        return []
    items = ({str(x).strip() for x in text} if isinstance(text, (list, tuple, set))
             else {x.strip() for x in str(text).split(",") if x.strip()})
    if items in ({"none"}, set()):
        return []
    if items == {"all"}:
        return list(CLASSES)
    bad = sorted(items - set(CLASSES))
    if bad:
        raise BusmapError(f"--attack: unknown class(es) {', '.join(bad)}; known: "
                          f"{', '.join(CLASSES)} (or all, none)")
    return [c for c in CLASSES if c in items]


def inject(frames, classes, settings: dict, cfg: dict, enc, end_s: float, seed: int) -> list[dict]:
    """Add the frames of each attack class in ``classes`` to ``frames``; returns one truth
    entry per class. ``settings`` is ``[synth.attacks]`` ({class: its table}), ``cfg`` the
    bus's ``[synth]`` (source addresses, periods), ``enc`` the DBC encoder."""
    from acquisition.errors import BusmapError

    rng = np.random.default_rng([seed, 0xA77AC])  # its own stream: the clean frames stay
    out = []
    for name in classes:
        if name not in settings:
            raise BusmapError(f"pipeline.toml has no [synth.attacks.{name}]")
        s = settings[name]
        try:
            start = max(float(s["start_s"]), 0.3)
            stop = float(end_s) if float(s["end_s"]) <= 0 else min(float(s["end_s"]), float(end_s))
            if stop <= start:  # said in the truth, not left out silently
                out.append({"class": name, "start_s": start, "end_s": stop, "frames": 0,
                            "source_addresses": [], "why": "the drive ends before its start_s"})
                continue
            entry = INJECTORS[name](frames, s, cfg, enc, start, stop, rng)
        except KeyError as err:
            raise BusmapError(f"[synth.attacks.{name}] has no setting {err}") from None
        out.append({"class": name, "start_s": start, "end_s": stop, **entry})
    return out


def _times(frames, start: float, stop: float, rate_hz: float, rng) -> np.ndarray:
    """Send times at ``rate_hz`` over [start, stop) with a random phase, logger resolution."""
    t = np.arange(start + rng.uniform(0.0, 1.0 / rate_hz), stop, 1.0 / rate_hz)
    return frames.quantise(t)


def _add(frames, t: np.ndarray, ids, data) -> None:
    """Frames with given 29-bit ids (PDU1 destinations in them) straight into the collection."""
    n = len(t)
    frames.ts.append(frames.start_ns + np.rint(np.asarray(t) * 1e9).astype(np.int64))
    frames.ids.append(np.broadcast_to(np.asarray(ids, np.uint32), (n,)).copy())
    frames.data.append(np.broadcast_to(np.asarray(data, np.uint8), (n, 8)).copy())


def _cm(control: int, a: int, b: int, c: int, d: int, pgn: int) -> np.ndarray:
    """A TP.CM frame: control byte, four bytes, the PGN (J1939-21 §5.10.3)."""
    return np.array([control, a, b, c, d, pgn & 0xFF, (pgn >> 8) & 0xFF, pgn >> 16], np.uint8)


def _addresses(s: dict, key: str = "source_addresses") -> list[int]:
    lo, hi = s[key]
    return list(range(int(lo), int(hi) + 1))


# ---- one function per class --------------------------------------------------------------
def flood(frames, s, cfg, enc, start, stop, rng) -> dict:
    """Denial of service: one high-priority id at ``rate_hz`` (its data ``data_byte``)."""
    t = _times(frames, start, stop, s["rate_hz"], rng)
    ident = int(make_ids(s["priority"], s["pgn"], s["source_address"],
                         s.get("destination_address", GLOBAL_ADDRESS)))
    _add(frames, t, ident, np.full(8, s["data_byte"], np.uint8))
    return {"source_addresses": [s["source_address"]], "frames": len(t),
            "id": f"0x{ident:08X}", "rate_hz": s["rate_hz"]}


def fuzz(frames, s, cfg, enc, start, stop, rng) -> dict:
    """Random 29-bit ids with random data at ``rate_hz``: none of the DBC's PGNs and none
    with a protocol meaning (:data:`PROTOCOL_PDU_FORMATS`)."""
    t = _times(frames, start, stop, s["rate_hz"], rng)
    known = {plan.pgn for plan in (m.plan for m in enc.messages.values())}
    ids = rng.integers(0, 1 << 29, len(t), dtype=np.int64)
    for _ in range(100):  # redraw the few that hit a known PGN or a protocol id
        pf = (ids >> 16) & 0xFF
        pgn = np.where(pf < 240, (ids >> 8) & 0x3FF00, (ids >> 8) & 0x3FFFF)
        bad = np.isin(pf, PROTOCOL_PDU_FORMATS) | np.isin(pgn, list(known))
        if not bad.any():
            break
        ids[bad] = rng.integers(0, 1 << 29, int(bad.sum()), dtype=np.int64)
    _add(frames, t, ids.astype(np.uint32), rng.integers(0, 256, (len(t), 8), dtype=np.uint8))
    return {"source_addresses": sorted(set((ids & 0xFF).tolist())), "frames": len(t),
            "distinct_ids": int(len(np.unique(ids)))}


def hijack(frames, s, cfg, enc, start, stop, rng) -> dict:
    """Address-claim hijack of the engine's address (J1939-81 §4.5): an impostor claims it
    with its own NAME (``impostor_name``), the engine claims it again (it keeps sending,
    as ECUs that do not give up their address do), and the impostor sends EEC1 from that
    address at its own period with values of its own (random within the ranges given)."""
    sa = cfg["engine_sa"]
    claim = np.frombuffer(int(s["impostor_name"]).to_bytes(8, "little"), np.uint8)
    frames.add(frames.quantise(np.array([start])), PGN_ADDRESS_CLAIMED, sa, claim[None, :])
    if s["genuine_reclaims"]:
        from simulation.synth import bus_ecu_name
        own = np.frombuffer(int(bus_ecu_name(cfg, "engine_sa")).to_bytes(8, "little"), np.uint8)
        frames.add(frames.quantise(np.array([start + s["reclaim_delay_s"]])),
                   PGN_ADDRESS_CLAIMED, sa, own[None, :])
    t = _times(frames, start + s["reclaim_delay_s"], stop, 1.0 / s["period_s"], rng)
    eec1 = enc["EEC1"]
    torque = rng.uniform(*s["torque_pct"], len(t))
    values = {"engine_speed_rpm": rng.uniform(*s["engine_speed_rpm"], len(t)),
              "actual_engine_torque_pct": torque, "driver_demand_torque_pct": torque,
              "engine_demand_torque_pct": torque}
    frames.add(t, eec1.plan.pgn, sa, eec1.encode(values, len(t)),
               priority=(eec1.plan.frame_id >> 26) & 7)
    return {"source_addresses": [sa], "frames": len(t), "claims": 1,
            "impostor_name": f"{int(s['impostor_name']):016X}", "message": "EEC1",
            "period_s": s["period_s"]}


def tp_exhaustion(frames, s, cfg, enc, start, stop, rng) -> dict:
    """TP connection exhaustion: RTS for the largest message (J1939-21 §5.10.3.1) to the
    engine from a range of (spoofed) addresses in turn, never followed by data."""
    t = _times(frames, start, stop, s["rate_hz"], rng)
    sas = np.resize(np.array(_addresses(s)), len(t))
    ids = make_ids(7, PGN_TP_CM, sas, cfg["engine_sa"])
    _add(frames, t, ids, _cm(CM_RTS, TP_MAX_BYTES & 0xFF, TP_MAX_BYTES >> 8, TP_MAX_PACKETS,
                             0xFF, s["pgn"]))
    return {"source_addresses": sorted(set(sas.tolist())), "frames": len(t), "sessions": len(t)}


def malicious_cts(frames, s, cfg, enc, start, stop, rng) -> dict:
    """Clear-to-send frames (J1939-21 §5.10.3.2) to the engine for sessions it never
    opened, asking for random packets."""
    t = _times(frames, start, stop, s["rate_hz"], rng)
    ids = make_ids(7, PGN_TP_CM, s["source_address"], cfg["engine_sa"])
    data = np.tile(_cm(CM_CTS, 0, 0, 0xFF, 0xFF, s["pgn"]), (len(t), 1))
    data[:, 1] = rng.integers(1, 16, len(t))    # packets granted
    data[:, 2] = rng.integers(1, 256, len(t))   # next packet
    _add(frames, t, ids, data)
    return {"source_addresses": [s["source_address"]], "frames": len(t)}


def bam_blocking(frames, s, cfg, enc, start, stop, rng) -> dict:
    """BAM blocking: right after each BAM announcement of the target's address (the engine's
    EC1) a spoofed TP.CM_BAM from that address announces the largest message, so the
    receivers drop the genuine session (J1939-21 §5.10.3.5: a new BAM replaces the open one)
    and wait for packets that never complete it."""
    sa = cfg["engine_sa"]
    bam_id = int(make_ids(7, PGN_TP_CM, sa))
    ts = np.concatenate(frames.ts)
    ids = np.concatenate(frames.ids)
    data = np.concatenate(frames.data)
    t0 = (ts[(ids == bam_id) & (data[:, 0] == CM_BAM)] - frames.start_ns) / 1e9
    t = frames.quantise(np.sort(t0[(t0 >= start) & (t0 < stop)]) + s["delay_s"])
    _add(frames, t, bam_id, _cm(CM_BAM, TP_MAX_BYTES & 0xFF, TP_MAX_BYTES >> 8, TP_MAX_PACKETS,
                                0xFF, s["pgn"]))
    return {"source_addresses": [sa], "frames": len(t), "blocked_broadcasts": len(t)}


def request_overload(frames, s, cfg, enc, start, stop, rng) -> dict:
    """Request (PGN 59904, J1939-21 §5.4.2) of ``requested_pgn`` to the engine at ``rate_hz``."""
    t = _times(frames, start, stop, s["rate_hz"], rng)
    ident = make_ids(6, PGN_REQUEST, s["source_address"], cfg["engine_sa"])
    pgn = int(s["requested_pgn"])
    _add(frames, t, ident, np.array([pgn & 0xFF, (pgn >> 8) & 0xFF, pgn >> 16, 255, 255, 255,
                                     255, 255], np.uint8))
    return {"source_addresses": [s["source_address"]], "frames": len(t),
            "requested_pgn": pgn}


def tsc1(frames, s, cfg, enc, start, stop, rng) -> dict:
    """TSC1 (J1939-71 PGN 0, torque control, ``requested_torque_pct``) to the engine from an
    address that is no controller of it, every ``period_s`` (TSC1's 10 ms)."""
    t = _times(frames, start, stop, 1.0 / s["period_s"], rng)
    ident = make_ids(3, TSC1_PGN, s["source_address"], cfg["engine_sa"])
    torque = int(round(s["requested_torque_pct"] + 125))  # SPN 518: 1 %/bit, offset -125 %
    _add(frames, t, ident, np.array([TSC1_TORQUE_CONTROL, 255, 255, torque, 255, 255, 255, 255],
                                    np.uint8))
    return {"source_addresses": [s["source_address"]], "frames": len(t)}


INJECTORS = {"flood": flood, "fuzz": fuzz, "hijack": hijack, "tp_exhaustion": tp_exhaustion,
             "malicious_cts": malicious_cts, "bam_blocking": bam_blocking,
             "request_overload": request_overload, "tsc1": tsc1}
