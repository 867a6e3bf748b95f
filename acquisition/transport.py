"""Offline reassembly of J1939 transport-protocol messages (SAE J1939-21 §5.10).

Parameter groups longer than 8 bytes (9 … 1785) travel in pieces: a connection-management
frame TP.CM (PGN 60416, §5.10.3) announces them, and data-transfer frames TP.DT (PGN 60160,
§5.10.4) carry 7 bytes each behind a sequence number 1 … 255. Two ways exist:

* BAM, Broadcast Announce Message (§5.10.3.5, §5.10.2.1): TP.CM_BAM to the global address,
  then the DTs, no handshake.
* RTS/CTS, connection mode (§5.10.2.2 … §5.10.2.4): the originator sends TP.CM_RTS, the
  responder grants windows with TP.CM_CTS (packets to send, next packet number), the
  originator sends those DTs, and so on; TP.CM_EndOfMsgAck closes it; either side may send
  TP.Conn_Abort.

:class:`TransportReassembler` watches a recorded bus as a passive third party: it never
answers, it follows both sides' frames, applies the J1939-21 §5.10.2.4 timeouts to the
recorded timestamps, and yields a message only when every byte was seen in order. A
session that goes wrong in any way is counted as broken (with the reason) and never yields
a message: a reassembled message is either exactly what was sent, or absent.

Only TP frames enter the Python loop here (they are a small share of the traffic); picking
them out of a batch is vectorised (:func:`tp_mask`, :func:`tp_frame_mask`).
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .frames import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, FrameBatch
from .j1939 import GLOBAL_ADDRESS, MAX_PGN, PGN_TP_CM, PGN_TP_DT

# TP.CM control bytes (J1939-21 §5.10.3.1 … §5.10.3.5).
CM_RTS = 16
CM_CTS = 17
CM_END_OF_MSG_ACK = 19
CM_BAM = 32
CM_ABORT = 255

#: Message sizes that the (non-extended) transport protocol carries (J1939-21 §5.10.1).
MIN_MESSAGE_SIZE = 9
MAX_MESSAGE_SIZE = 1785
BYTES_PER_PACKET = 7

#: Connection Abort reasons (J1939-21 §5.10.3.4 table; 5 … 9 only in later revisions).
ABORT_REASONS = {
    1: "already in one or more connection-managed sessions",
    2: "system resources were needed for another task",
    3: "a timeout occurred",
    4: "CTS received while data transfer in progress",
    5: "maximum retransmit request limit reached",
    6: "unexpected data transfer packet",
    7: "bad sequence number",
    8: "duplicate sequence number",
    9: "total message size greater than 1785 bytes",
}

_MS = 1_000_000  # ns per ms


def tp_mask(pgn: np.ndarray) -> np.ndarray:
    """True where a PGN (from :func:`acquisition.j1939.split_ids`) is TP.CM or TP.DT."""
    pgn = np.asarray(pgn)
    return (pgn == PGN_TP_CM) | (pgn == PGN_TP_DT)


def tp_frame_mask(batch: FrameBatch) -> np.ndarray:
    """True for the batch's TP.CM and TP.DT data frames (extended id, not remote or error)."""
    good = (batch.flags & (FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR)) == FLAG_EXTENDED
    return good & tp_mask(_pgn_of_tp_candidates(batch.arbitration_id))


def bam_packets(pgn: int, payload: bytes) -> np.ndarray:
    """The data of a BAM carrying ``payload`` (9 … 1785 bytes) of ``pgn``: row 0 the
    TP.CM_BAM (§5.10.3.5: control 32, size, packets, 0xFF, the PGN), then the TP.DT packets
    (§5.10.4: sequence number 1 …, 7 bytes each, the last one's unused bytes 0xFF); what an
    originator sends to the global address, the inverse of :class:`TransportReassembler`."""
    if not MIN_MESSAGE_SIZE <= len(payload) <= MAX_MESSAGE_SIZE:
        raise ValueError(f"a BAM carries {MIN_MESSAGE_SIZE}-{MAX_MESSAGE_SIZE} bytes, "
                         f"not {len(payload)}")
    packets = -(-len(payload) // BYTES_PER_PACKET)
    cm = (bytes([CM_BAM]) + len(payload).to_bytes(2, "little") + bytes([packets, 0xFF])
          + int(pgn).to_bytes(3, "little"))
    dts = b"".join(bytes([k + 1]) + payload[BYTES_PER_PACKET * k: BYTES_PER_PACKET * (k + 1)]
                   .ljust(BYTES_PER_PACKET, b"\xff") for k in range(packets))
    return np.frombuffer(cm + dts, np.uint8).reshape(packets + 1, 8)


def _pgn_of_tp_candidates(ids: np.ndarray) -> np.ndarray:
    # TP.CM and TP.DT are PDU1, so their PGN is bits 8..25 with PS zeroed.
    return ((np.asarray(ids, dtype=np.uint32) >> 8) & (MAX_PGN & ~0xFF)).astype(np.uint32)


@dataclass(frozen=True)
class Reassembled:
    """One transported parameter group, complete and in order.

    ``timestamp_ns`` is the time of its last TP.DT packet; ``data`` has exactly the message
    size announced by the TP.CM; ``pgn`` is the transported PGN (TP.CM bytes 6-8);
    ``destination_address`` is 0xFF for a BAM. ``kind`` is ``"bam"`` or ``"rts_cts"``.
    """

    timestamp_ns: int
    bus: int
    source_address: int
    destination_address: int
    pgn: int
    data: bytes
    kind: str = ""


@dataclass(frozen=True)
class BrokenSession:
    """A session that did not complete: where, why and how far it got (for reports).

    ``reason`` is one of: superseded, bad_cm, sequence_gap, out_of_order,
    conflicting_duplicate, too_many_packets, dt_before_cts, bad_cts, ack_before_complete,
    abort, timeout_t1, timeout_t2, timeout_t3, timeout_t4, incomplete_at_end.
    ``abort_reason`` is the Conn_Abort reason byte (see :data:`ABORT_REASONS`) for ``abort``.
    """

    timestamp_ns: int
    bus: int
    source_address: int
    destination_address: int
    pgn: int
    reason: str
    packets_received: int
    total_packets: int
    kind: str
    abort_reason: int | None = None


@dataclass(frozen=True)
class UnmatchedCM:
    """A TP.CM frame that fits no session (a CTS, EndOfMsgAck or Abort for a session that
    was never opened, or of another PGN): where it came from, for reports of TP abuse."""

    timestamp_ns: int
    bus: int
    source_address: int
    destination_address: int
    control: int
    pgn: int


class _Key(NamedTuple):
    bus: int
    source: int
    destination: int


class _Session:
    """State of one open session (data in a preallocated buffer, 7 bytes per packet)."""

    __slots__ = ("kind", "pgn", "size", "total", "buffer", "have", "next_seq", "window_end",
                 "state", "deadline_ns", "timeout_reason", "last_seq", "last_data",
                 "response_due_ns")

    def __init__(self, kind: str, pgn: int, size: int, total: int) -> None:
        self.kind = kind
        self.pgn = pgn
        self.size = size
        self.total = total
        self.buffer = bytearray(total * BYTES_PER_PACKET)
        self.have = 0            # packets 1..have received in order at least once
        self.next_seq = 1        # the packet the current window expects next
        self.window_end = total if kind == "bam" else 0
        self.state = "data" if kind == "bam" else "wait_cts"
        self.deadline_ns = 0
        self.timeout_reason = ""
        self.last_seq = 0
        self.last_data = b""
        self.response_due_ns: int | None = None


class TransportReassembler:
    """Reassemble BAM and RTS/CTS sessions from recorded TP frames (J1939-21 §5.10).

    Parameters (J1939-21 §5.10.2.4 "connection closure", timeouts in ms)
    ----------
    t1_ms : 750
        T1, the receiver's limit between two TP.DT of one session (BAM, §5.10.2.1, and the
        packets of a CTS window), and from a BAM to its first TP.DT.
    t2_ms : 1250
        T2, the responder's limit from sending a CTS to receiving the first TP.DT.
    t3_ms : 1250
        T3, the originator's limit from sending the last TP.DT of a window (or the RTS) to
        receiving the next CTS (or EndOfMsgAck).
    t4_ms : 1050
        T4, the originator's limit after a CTS "hold the connection open" (0 packets) to
        receiving the next CTS.
    tr_ms : 200
        Tr, the time within which a node must respond (CTS after RTS or after a window's
        last packet). Exceeding it does not break a session (the originator only gives up
        after T3) but is counted as ``late_responses``.
    keep_broken : 10_000
        How many :class:`BrokenSession` records to keep for :meth:`drain_broken`; beyond
        that records are dropped (their counts in :attr:`stats` are always complete).

    A session is keyed by (bus, source, destination): J1939-21 allows one connection-mode
    session per originator/responder pair and one BAM per originator (destination 0xFF).
    Timeouts are applied when a later frame (of any session) shows that time has passed
    the deadline, or when :meth:`feed` is given ``now_ns``.

    Feed successive batches (and successive files of one recording) into one object so
    that sessions crossing a boundary complete; call :meth:`finish` at the end.
    ``bus`` must identify a bus the same way in every call (e.g. an index into one list of
    bus names for the whole recording).
    """

    def __init__(self, t1_ms: float = 750, t2_ms: float = 1250, t3_ms: float = 1250,
                 t4_ms: float = 1050, tr_ms: float = 200, keep_broken: int = 10_000) -> None:
        self.t1_ns = int(t1_ms * _MS)
        self.t2_ns = int(t2_ms * _MS)
        self.t3_ns = int(t3_ms * _MS)
        self.t4_ns = int(t4_ms * _MS)
        self.tr_ns = int(tr_ms * _MS)
        self.keep_broken = keep_broken
        self._open: dict[_Key, _Session] = {}
        # Completed sessions, kept until their EndOfMsgAck / trailing duplicates are due.
        self._done: dict[_Key, tuple[_Session, int]] = {}
        self._earliest_deadline = None
        self._now_ns = 0  # time of the frame being processed (or the latest seen)
        self._broken_log: list[BrokenSession] = []
        self._unmatched_log: list[UnmatchedCM] = []
        self._counts = Counter()
        self._broken_by_reason = Counter()
        self._abort_reasons = Counter()

    # --- public ---------------------------------------------------------------------------

    def feed(self, timestamp_ns, bus, arbitration_id, data, *, length=None,
             now_ns: int | None = None) -> list[Reassembled]:
        """Process TP frames of one batch, in time order; return the messages they complete.

        ``timestamp_ns`` (n,) int64, ``bus`` (n,) ints, ``arbitration_id`` (n,) 29-bit ids,
        ``data`` (n, >= 8) uint8. Frames that are not TP.CM/TP.DT are skipped and counted
        (``non_tp_frames``). ``length`` (n,), if given, marks frames shorter than 8 bytes:
        a TP.CM needs all 8 and a TP.DT the bytes that carry message data (§5.10.4);
        short ones are counted (``short_frames``) and skipped. ``now_ns``: the time the
        recording has reached (e.g. the batch's last frame of any kind), to time out
        sessions whose deadline passed without any later TP frame.
        """
        ts, bus, ids, data, length = _check_arrays(timestamp_ns, bus, arbitration_id, data, length)
        pgn = _pgn_of_tp_candidates(ids)
        tp = tp_mask(pgn)
        self._counts["non_tp_frames"] += int((~tp).sum())
        if not tp.all():
            ts, bus, ids, data, length, pgn = ts[tp], bus[tp], ids[tp], data[tp], length[tp], pgn[tp]
        out: list[Reassembled] = []
        is_cm = (pgn == PGN_TP_CM).tolist()
        sa = (ids & 0xFF).tolist()
        da = ((ids >> 8) & 0xFF).tolist()
        rows = data[:, :8].tobytes()
        for i, (t, b, s, d, cm, n) in enumerate(zip(ts.tolist(), bus.tolist(), sa, da, is_cm,
                                                    length.tolist())):
            self._now_ns = t
            self._expire(t)
            frame = rows[8 * i: 8 * i + 8]
            if cm:
                self._on_cm(t, b, s, d, frame, n)
            else:
                message = self._on_dt(t, b, s, d, frame, n)
                if message is not None:
                    out.append(message)
        if now_ns is not None:
            self._now_ns = max(self._now_ns, int(now_ns))
            self._expire(int(now_ns))
        return out

    def feed_batch(self, batch: FrameBatch, *, now_ns: int | None = None) -> list[Reassembled]:
        """:meth:`feed` with the TP frames of a :class:`FrameBatch` (selected vectorised)."""
        tp = tp_frame_mask(batch)
        if now_ns is None and len(batch):
            now_ns = int(batch.timestamp_ns.max())
        return self.feed(batch.timestamp_ns[tp], batch.bus[tp], batch.arbitration_id[tp],
                         batch.data[tp], length=batch.length[tp], now_ns=now_ns)

    def finish(self) -> list[Reassembled]:
        """Close every open session as broken (``incomplete_at_end``); returns ``[]``."""
        for key in list(self._open):
            self._break(key, "incomplete_at_end")
        self._done.clear()
        self._earliest_deadline = None
        return []

    def drain_broken(self) -> list[BrokenSession]:
        """The :class:`BrokenSession` records collected since the last call (then forgotten)."""
        records, self._broken_log = self._broken_log, []
        return records

    def drain_unmatched(self) -> list[UnmatchedCM]:
        """The :class:`UnmatchedCM` records collected since the last call (then forgotten;
        at most ``keep_broken`` are kept between calls, the count ``unmatched_cm`` is whole)."""
        records, self._unmatched_log = self._unmatched_log, []
        return records

    @property
    def open_sessions(self) -> int:
        return len(self._open)

    @property
    def stats(self) -> dict:
        """Counters; ``sessions_started == complete_bam + complete_rts_cts + broken + open``.

        sessions_started: TP.CM_BAM and TP.CM_RTS seen (malformed ones included);
        complete_bam, complete_rts_cts: messages yielded; broken, broken_by_reason
        {reason: count}: sessions that yielded nothing (see :class:`BrokenSession`);
        open: sessions still running; duplicate_packets: TP.DT repeats, ignored (of the
        last packet of an open session, or of any packet of a message just completed, as
        when the responder asks again after the observer has every byte); orphan_dt: TP.DT with no open session (including the rest of a broken
        one); end_of_msg_ack: TP.CM_EndOfMsgAck seen; abort_reasons {reason byte: count};
        unmatched_cm: CTS/EndOfMsgAck/Abort frames that fit no session (or not its PGN);
        late_responses: CTS later than Tr; short_frames, non_tp_frames: frames skipped.
        """
        c = self._counts
        return {
            "sessions_started": c["sessions_started"],
            "complete_bam": c["complete_bam"],
            "complete_rts_cts": c["complete_rts_cts"],
            "broken": sum(self._broken_by_reason.values()),
            "broken_by_reason": dict(self._broken_by_reason),
            "open": len(self._open),
            "duplicate_packets": c["duplicate_packets"],
            "orphan_dt": c["orphan_dt"],
            "end_of_msg_ack": c["end_of_msg_ack"],
            "abort_reasons": dict(self._abort_reasons),
            "unmatched_cm": c["unmatched_cm"],
            "late_responses": c["late_responses"],
            "short_frames": c["short_frames"],
            "non_tp_frames": c["non_tp_frames"],
        }

    # --- connection management (§5.10.3) --------------------------------------------------

    def _on_cm(self, t: int, bus: int, sa: int, da: int, frame: bytes, length: int) -> None:
        if length < 8:
            self._counts["short_frames"] += 1
            return
        control = frame[0]
        pgn = frame[5] | (frame[6] << 8) | (frame[7] << 16)
        before = self._counts["unmatched_cm"]
        self._dispatch_cm(t, bus, sa, da, control, frame, pgn)
        if self._counts["unmatched_cm"] != before and len(self._unmatched_log) < self.keep_broken:
            self._unmatched_log.append(UnmatchedCM(t, bus, sa, da, control, pgn))

    def _dispatch_cm(self, t: int, bus: int, sa: int, da: int, control: int, frame: bytes,
                     pgn: int) -> None:
        if control in (CM_BAM, CM_RTS):
            self._on_announce(t, _Key(bus, sa, da), control, frame, pgn)
        elif control == CM_CTS:
            self._on_cts(t, _Key(bus, da, sa), frame, pgn)   # the responder sends it back
        elif control == CM_END_OF_MSG_ACK:
            self._on_end_of_msg_ack(t, _Key(bus, da, sa), pgn)
        elif control == CM_ABORT:
            self._on_abort(t, bus, sa, da, frame[1], pgn)
        else:
            self._counts["unmatched_cm"] += 1

    def _on_announce(self, t: int, key: _Key, control: int, frame: bytes, pgn: int) -> None:
        """TP.CM_BAM (§5.10.3.5) or TP.CM_RTS (§5.10.3.1): a new session on ``key``."""
        if key in self._open:
            self._break(key, "superseded")
        self._done.pop(key, None)
        self._counts["sessions_started"] += 1
        kind = "bam" if control == CM_BAM else "rts_cts"
        size = frame[1] | (frame[2] << 8)
        total = frame[3]
        session = _Session(kind, pgn, size, total)
        valid = (MIN_MESSAGE_SIZE <= size <= MAX_MESSAGE_SIZE and total == -(-size // BYTES_PER_PACKET)
                 and pgn <= MAX_PGN and (kind == "bam" or key.destination != GLOBAL_ADDRESS))
        self._open[key] = session
        if not valid:
            self._break(key, "bad_cm")
            return
        if kind == "bam":
            self._set_deadline(session, t + self.t1_ns, "timeout_t1")
        else:
            self._set_deadline(session, t + self.t3_ns, "timeout_t3")
            session.response_due_ns = t + self.tr_ns

    def _on_cts(self, t: int, key: _Key, frame: bytes, pgn: int) -> None:
        """TP.CM_CTS (§5.10.3.2): grants packets next … next + count - 1, or holds (count 0)."""
        session = self._open.get(key)
        if session is None or session.kind != "rts_cts" or session.pgn != pgn:
            if self._lingering(key, t, pgn) is not None:
                # The responder asks again for packets the observer already has in full.
                self._done[key] = (self._done[key][0], t + self.t2_ns)
            else:
                self._counts["unmatched_cm"] += 1
            return
        if session.response_due_ns is not None and t > session.response_due_ns:
            self._counts["late_responses"] += 1
        session.response_due_ns = None
        count, next_seq = frame[1], frame[2]
        if count == 0:
            session.state = "hold"
            self._set_deadline(session, t + self.t4_ns, "timeout_t4")
            return
        # A CTS may ask again for packets already sent (retransmission, §5.10.2.2), never
        # for one beyond what the observer has seen, or the message would have a hole.
        if not 1 <= next_seq <= min(session.have + 1, session.total):
            self._break(key, "bad_cts")
            return
        session.state = "data"
        session.next_seq = next_seq
        session.window_end = min(next_seq + count - 1, session.total)
        self._set_deadline(session, t + self.t2_ns, "timeout_t2")

    def _on_end_of_msg_ack(self, t: int, key: _Key, pgn: int) -> None:
        """TP.CM_EndOfMsgAck (§5.10.3.3): counted; completion does not wait for it."""
        self._counts["end_of_msg_ack"] += 1
        session = self._open.get(key)
        if session is not None and session.kind == "rts_cts" and session.pgn == pgn:
            self._break(key, "ack_before_complete")
            return
        if self._lingering(key, t, pgn) is None:
            self._counts["unmatched_cm"] += 1

    def _on_abort(self, t: int, bus: int, sa: int, da: int, reason: int, pgn: int) -> None:
        """TP.Conn_Abort (§5.10.3.4), sent by the originator or the responder."""
        self._abort_reasons[reason] += 1
        for key in (_Key(bus, sa, da), _Key(bus, da, sa)):
            session = self._open.get(key)
            if session is not None and session.pgn == pgn:
                self._break(key, "abort", reason)
                return
        self._counts["unmatched_cm"] += 1

    # --- data transfer (§5.10.4) --------------------------------------------------------

    def _on_dt(self, t: int, bus: int, sa: int, da: int, frame: bytes, length: int):
        key = _Key(bus, sa, da)
        seq, payload = frame[0], frame[1:8]
        session = self._open.get(key)
        if session is None:
            self._on_dt_without_session(t, key, seq, payload)
            return None
        if length < 8 and length - 1 < min(BYTES_PER_PACKET, session.size - (seq - 1) * BYTES_PER_PACKET):
            self._counts["short_frames"] += 1
            return None
        if session.state == "data" and seq == session.next_seq:
            return self._accept(t, key, session, seq, payload)
        if session.last_seq and seq == session.last_seq:
            if payload == session.last_data:
                self._counts["duplicate_packets"] += 1
                if session.state == "data":   # the originator is still sending
                    self._set_deadline(session, t + self.t1_ns, "timeout_t1")
                return None
            self._break(key, "conflicting_duplicate")
        elif session.state == "wait_cts" and session.have == 0:
            self._break(key, "dt_before_cts")
        elif session.state != "data" or seq > session.window_end:
            self._break(key, "too_many_packets")
        elif seq > session.next_seq:
            self._break(key, "sequence_gap")
        else:
            self._break(key, "out_of_order")
        return None

    def _accept(self, t: int, key: _Key, session: _Session, seq: int, payload: bytes):
        offset = (seq - 1) * BYTES_PER_PACKET
        session.buffer[offset: offset + BYTES_PER_PACKET] = payload
        session.have = max(session.have, seq)
        session.last_seq, session.last_data = seq, payload
        session.next_seq = seq + 1
        if session.have == session.total:
            return self._complete(t, key, session)
        if seq == session.window_end and session.kind == "rts_cts":
            session.state = "wait_cts"
            session.response_due_ns = t + self.tr_ns
            self._set_deadline(session, t + self.t3_ns, "timeout_t3")
        else:
            self._set_deadline(session, t + self.t1_ns, "timeout_t1")
        return None

    def _complete(self, t: int, key: _Key, session: _Session) -> Reassembled:
        del self._open[key]
        self._counts["complete_bam" if session.kind == "bam" else "complete_rts_cts"] += 1
        # Keep it a while: its EndOfMsgAck and repeats of its last packet are still due.
        linger = self.t1_ns if session.kind == "bam" else self.t3_ns
        self._done[key] = (session, t + linger)
        return Reassembled(t, key.bus, key.source, key.destination, session.pgn,
                           bytes(session.buffer[:session.size]), session.kind)

    def _on_dt_without_session(self, t: int, key: _Key, seq: int, payload: bytes) -> None:
        """A repeat of a packet of a just-completed message is a duplicate, else an orphan."""
        session = self._lingering(key, t, None)
        if session is not None and 1 <= seq <= session.total:
            offset = (seq - 1) * BYTES_PER_PACKET
            if payload == session.buffer[offset: offset + BYTES_PER_PACKET]:
                self._counts["duplicate_packets"] += 1
                self._done[key] = (session, t + self.t1_ns)
                return
        self._counts["orphan_dt"] += 1

    def _lingering(self, key: _Key, t: int, pgn: int | None) -> _Session | None:
        """The session completed on ``key`` whose late frames are still due at ``t``."""
        done = self._done.get(key)
        if done is None or t > done[1] or (pgn is not None and done[0].pgn != pgn):
            return None
        return done[0]

    # --- closing --------------------------------------------------------------------------

    def _set_deadline(self, session: _Session, deadline_ns: int, reason: str) -> None:
        session.deadline_ns = deadline_ns
        session.timeout_reason = reason
        if self._earliest_deadline is None or deadline_ns < self._earliest_deadline:
            self._earliest_deadline = deadline_ns

    def _expire(self, t: int) -> None:
        """Break the sessions whose deadline lies before ``t`` (J1939-21 §5.10.2.4)."""
        if self._earliest_deadline is None or t <= self._earliest_deadline:
            return
        for key, session in list(self._open.items()):
            if t > session.deadline_ns:
                self._break(key, session.timeout_reason, at_ns=session.deadline_ns)
        self._earliest_deadline = min((s.deadline_ns for s in self._open.values()), default=None)
        for key in [k for k, (_, until) in self._done.items() if t > until]:
            del self._done[key]

    def _break(self, key: _Key, reason: str, abort_reason: int | None = None,
               at_ns: int | None = None) -> None:
        session = self._open.pop(key)
        self._broken_by_reason[reason] += 1
        if len(self._broken_log) < self.keep_broken:
            self._broken_log.append(BrokenSession(
                self._now_ns if at_ns is None else at_ns, key.bus, key.source, key.destination,
                session.pgn, reason, session.have, session.total, session.kind, abort_reason))


def _check_arrays(timestamp_ns, bus, arbitration_id, data, length):
    ts = np.asarray(timestamp_ns, dtype=np.int64).reshape(-1)
    n = ts.shape[0]
    bus = np.asarray(bus).astype(np.int64, copy=False).reshape(-1)
    ids = np.asarray(arbitration_id).astype(np.uint32, copy=False).reshape(-1)
    data = np.asarray(data, dtype=np.uint8)
    if data.ndim != 2 or data.shape[0] != n or data.shape[1] < 8:
        raise ValueError(f"TP data must have shape ({n}, >=8), got {data.shape}")
    length = np.full(n, 8, np.int64) if length is None else np.asarray(length).astype(np.int64).reshape(-1)
    for name, arr in (("bus", bus), ("arbitration_id", ids), ("length", length)):
        if arr.shape[0] != n:
            raise ValueError(f"{name} has {arr.shape[0]} elements, timestamp_ns has {n}")
    return ts, bus, ids, data, length
