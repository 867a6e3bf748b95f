"""Decode stage: raw frames → one parquet table per J1939 message, in physical units.

Frames are decoded in large chunks, grouped by PGN, with one set of numpy operations per
signal (see :mod:`acquisition.signal_plan`); never a Python loop per frame.
Transport-protocol sessions (J1939-21 §5.10) are reassembled across batches and files,
and the reassembled messages (EC1, …) are decoded like any other.

Every frame is accounted for in the summary: decoded, transport protocol, unknown PGN,
not J1939 (11-bit), error/remote frames, wrong length; every null is counted by kind.
"""
from __future__ import annotations

import json
import threading
import time
from collections import defaultdict, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from acquisition.frames import FrameBatch, concat
from acquisition.j1939 import PGN_ADDRESS_CLAIMED, PGN_TP_CM, PGN_TP_DT, AddressClaimTable
from acquisition.transport import TransportReassembler
from identification.anomalies import AnomalyDetector, format_anomalies
from identification.decode_kernel import (
    ERROR_FRAME, REMOTE_FRAME, SPECIAL_BUCKETS, STANDARD_ID, TRANSPORT, UNKNOWN_PGN, MessageKernel,
    bucket_frames,
)
from identification.repeats import RepeatFilter
from acquisition.signal_plan import (
    NULL_KINDS, MessagePlan, compile_database, load_database, null_kind, physical_values,
    raw_values,
)

PGN_SPACE = 1 << 18  # 18-bit PGNs (J1939-21 §5.1.2)


@dataclass
class MessageStats:
    frames: int = 0
    wrong_length: int = 0
    first_wrong_length_frame: int | None = None
    from_transport: int = 0
    per_source: dict = field(default_factory=dict)  # sa -> [count, first_ns, last_ns]
    nulls: dict = field(default_factory=lambda: defaultdict(lambda: [0] * len(NULL_KINDS)))


class _ParquetSink:
    """Appends decoded chunks of one message to its parquet file, in row groups."""

    def __init__(self, path: Path, schema: pa.Schema, compression: str) -> None:
        self.path = path
        self.schema = schema
        self.compression = compression
        self.writer: pq.ParquetWriter | None = None
        self.rows = 0

    def write(self, table: pa.Table) -> None:
        if self.writer is None:
            self.writer = self._open()
        self.writer.write_table(table)
        self.rows += table.num_rows

    def _open(self) -> pq.ParquetWriter:
        # Byte-stream-split floats compress 2-3x better and faster than plain; dictionaries
        # pay off only for the bus name and the integer (state) columns.
        floats = [f.name for f in self.schema if pa.types.is_floating(f.type)]
        dictionary = [f.name for f in self.schema if not pa.types.is_floating(f.type)]
        return pq.ParquetWriter(self.path, self.schema, compression=self.compression,
                                use_dictionary=dictionary, use_byte_stream_split=floats,
                                write_statistics=["timestamp_s"])

    def close(self) -> None:
        if self.writer is None:  # a message that never came still gets its (empty) table
            self.writer = self._open()
            self.writer.write_table(self.schema.empty_table())
        self.writer.close()


class Decoder:
    """Streaming J1939 decoder.

    Parameters
    ----------
    plans : dict
        ``{pgn: MessagePlan}`` from :func:`acquisition.signal_plan.compile_database`.
    out_dir : Path or None
        Where the parquet tables go; ``None`` keeps the decoded tables in memory
        (``tables_``) for tests and small files.
    chunk_frames : int
        Frames gathered before one vectorised decode pass (pipeline.toml
        ``[decode] chunk_frames``): big enough to amortise numpy's per-call cost.
    compression : str
        Parquet compression codec.
    transport : TransportReassembler
        The J1939-21 reassembler (its timeouts come from pipeline.toml).
    threads : int
        Messages decoded at once (numpy, the kernel and pyarrow release the GIL).
    use_kernel : bool
        Decode 8-byte little-endian messages with the compiled kernel; ``False`` uses the
        numpy path everywhere (the two must agree; tests compare them).
    anomalies : dict or None
        pipeline.toml ``[decode.anomalies]``: count attack and anomaly traffic
        (:class:`identification.anomalies.AnomalyDetector`, summary ``anomalies``); None: not.
    """

    def __init__(self, plans: dict[int, MessagePlan], out_dir: Path | None, *,
                 chunk_frames: int, compression: str, transport: TransportReassembler,
                 threads: int = 2, use_kernel: bool = True, repeat_horizon_s: float = 10.0,
                 anomalies: dict | None = None) -> None:
        self.plans = plans
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.chunk_frames = int(chunk_frames)
        self.compression = compression
        self.transport = transport
        self.claims = AddressClaimTable()
        self.repeats = RepeatFilter(repeat_horizon_s)
        self.anomalies = (None if anomalies is None else
                          AnomalyDetector(anomalies, [plan.pgn for plan in plans.values()]))
        self._lut = np.full(PGN_SPACE, -1, np.int32)
        self._order = list(plans.values())
        for i, plan in enumerate(self._order):
            self._lut[plan.pgn] = i
        self._pending: list[FrameBatch] = []
        self._pending_n = 0
        self._frames_seen = 0
        self.stats = {plan.name: MessageStats() for plan in self._order}
        self.counts = defaultdict(int)
        self.unknown = defaultdict(int)  # (pgn, sa) -> frames
        self.tp_decoded_unknown = defaultdict(int)
        self._sinks: dict[str, _ParquetSink] = {}
        self._schemas: dict[str, pa.Schema] = {}
        self._bus_names: list[str] = []
        self._kernels = {plan.name: MessageKernel(plan.signals) for plan in self._order
                         if MessageKernel.applies_to(plan.signals)} if use_kernel else {}
        # numpy, numba and pyarrow release the GIL on large arrays: two messages at once
        self._pool = ThreadPoolExecutor(max_workers=threads)
        self._inflight: deque = deque()
        self._last_job: dict = {}
        # transport-protocol messages reach their tables from the transport job
        self._table_locks = {plan.name: threading.Lock() for plan in self._order}
        self.tables_: dict[str, list[pa.Table]] = defaultdict(list)
        self._started = time.perf_counter()

    # -- streaming -------------------------------------------------------------------
    def feed(self, batch: FrameBatch) -> None:
        if not len(batch):
            return
        self._pending.append(batch)
        self._pending_n += len(batch)
        if self._pending_n >= self.chunk_frames:
            self._flush_pending()

    def finish(self) -> dict:
        """Decode what is pending, close the tables, and return the summary."""
        self._flush_pending()
        while self._inflight:
            self._wait(self._inflight.popleft())
        self.transport.finish()
        self._drain_transport()
        self._pool.shutdown()
        for sink in self._sinks.values():
            sink.close()
        if self.out_dir is not None:
            for plan in self._order:  # every DBC message gets a table, so absences are visible
                if plan.name not in self._sinks:
                    _ParquetSink(self.out_dir / f"{plan.name}.parquet", self._schema(plan),
                                 self.compression).close()
            claims = self.claims.to_polars()
            claims.write_parquet(self.out_dir / "address_claims.parquet")
        return self.summary()

    def _flush_pending(self) -> None:
        if not self._pending:
            return
        chunk = concat(self._pending) if len(self._pending) > 1 else self._pending[0]
        self._pending, self._pending_n = [], 0
        self._decode_chunk(chunk)

    # -- one chunk -------------------------------------------------------------------
    def _decode_chunk(self, chunk: FrameBatch) -> None:
        frame_index = np.arange(self._frames_seen, self._frames_seen + len(chunk))
        self._frames_seen += len(chunk)
        bus = self._global_bus(chunk)
        keep = self.repeats.keep(chunk.timestamp_ns, bus, chunk.arbitration_id, chunk.flags,
                                 chunk.length, chunk.data)
        if not keep.all():  # the logger's repeats, not the bus's frames: counted, left out
            rows = np.flatnonzero(keep)
            self.counts["repeated_frames"] += int(len(chunk) - rows.size)
            chunk, bus, frame_index = chunk.take(rows), bus[rows], frame_index[rows]
        pgn, sa, da, bucket, order, starts = bucket_frames(
            chunk.arbitration_id, chunk.flags, self._lut, PGN_TP_CM, PGN_TP_DT, len(self._order))
        sizes = np.diff(starts)
        if self.anomalies is not None:
            j1939 = order[starts[TRANSPORT]:]  # TP, unknown PGN and DBC messages: J1939 data frames
            self.anomalies.feed(chunk.timestamp_ns[j1939], bus[j1939], chunk.arbitration_id[j1939])
        for name, code in (("error_frames", ERROR_FRAME), ("remote_frames", REMOTE_FRAME),
                           ("not_j1939_11bit", STANDARD_ID), ("transport_frames", TRANSPORT),
                           ("unknown_frames", UNKNOWN_PGN)):
            self.counts[name] += int(sizes[code])
        jobs = []
        if sizes[TRANSPORT]:
            # reassembly is Python (a small share of frames) and runs beside the GIL-free decoding
            tp = order[starts[TRANSPORT]:starts[TRANSPORT + 1]]  # stable: in time order
            jobs.append(self._chained("transport", self._feed_transport, chunk, bus, tp))
        if sizes[UNKNOWN_PGN]:
            rows = order[starts[UNKNOWN_PGN]:starts[UNKNOWN_PGN + 1]]
            self._count_unknown(pgn[rows], sa[rows])
        # 8-byte frames: one little-endian word per frame serves every signal
        words = chunk.data.view("<u8")[:, 0] if chunk.width == 8 else None
        for i, plan in enumerate(self._order):
            rows = order[starts[SPECIAL_BUCKETS + i]:starts[SPECIAL_BUCKETS + i + 1]]
            if rows.size:
                if plan.pgn == PGN_ADDRESS_CLAIMED:
                    self.claims.update(chunk.take(rows))
                    if self.anomalies is not None:
                        full = rows[chunk.length[rows] >= 8]
                        self.anomalies.feed_claims(chunk.timestamp_ns[full], bus[full],
                                                   chunk.arbitration_id[full], chunk.data[full])
                jobs.append(self._chained(plan.name, self._emit_rows, plan, chunk, bus, sa, da, rows, words,
                                          frame_index))
        # Messages decode in parallel, and this chunk's decoding overlaps the next chunk's
        # bucketing; two chunks in flight at most, so memory stays bounded.
        self._inflight.append(jobs)
        while len(self._inflight) > 1:
            self._wait(self._inflight.popleft())

    def _chained(self, key: str, fn, *args):
        """Run ``fn`` in the pool after the previous job of the same table (row order)."""
        previous = self._last_job.get(key)

        def run():
            if previous is not None:
                previous.result()
            return fn(*args)

        job = self._last_job[key] = self._pool.submit(run)
        return job

    @staticmethod
    def _wait(jobs) -> None:
        for job in jobs:
            job.result()

    def _global_bus(self, chunk: FrameBatch) -> np.ndarray:
        """Bus index of every frame in the decoder's own list, stable across files."""
        lut = np.empty(len(chunk.buses), np.int16)
        for k, name in enumerate(chunk.buses):
            if name not in self._bus_names:
                self._bus_names.append(name)
            lut[k] = self._bus_names.index(name)
        return lut[chunk.bus]

    def _count_unknown(self, pgn, sa) -> None:
        keys, n = np.unique((pgn.astype(np.int64) << 8) | sa, return_counts=True)
        for key, count in zip(keys.tolist(), n.tolist()):
            self.unknown[(key >> 8, key & 0xFF)] += count

    def _feed_transport(self, chunk: FrameBatch, bus: np.ndarray, tp: np.ndarray) -> None:
        """Reassemble the chunk's TP frames (rows ``tp``, in time order) and decode the results."""
        done = self.transport.feed(chunk.timestamp_ns[tp], bus[tp], chunk.arbitration_id[tp],
                                   chunk.data[tp], length=chunk.length[tp])
        self._drain_transport()
        by_pgn: dict[int, list] = defaultdict(list)
        for m in done:
            by_pgn[m.pgn].append(m)
        for pgn_value, msgs in by_pgn.items():
            i = int(self._lut[pgn_value]) if pgn_value < PGN_SPACE else -1
            if i < 0:
                self.tp_decoded_unknown[pgn_value] += len(msgs)
                continue
            plan = self._order[i]
            width = max(plan.length, max(len(m.data) for m in msgs))
            data = np.zeros((len(msgs), width), np.uint8)
            for k, m in enumerate(msgs):
                data[k, :len(m.data)] = np.frombuffer(m.data, np.uint8)
            self.stats[plan.name].from_transport += len(msgs)
            self._emit(plan,
                       np.array([m.timestamp_ns for m in msgs], np.int64),
                       np.array([m.bus for m in msgs], np.int16),
                       np.array([m.source_address for m in msgs], np.uint8),
                       np.array([m.destination_address for m in msgs], np.uint8),
                       np.array([len(m.data) for m in msgs], np.int32),
                       None, lambda: data)

    def _drain_transport(self) -> None:
        """The transport's broken sessions and unmatched TP.CM frames to the anomaly
        detector, every chunk (the transport keeps a bounded number between drains)."""
        if self.anomalies is not None:
            self.anomalies.feed_transport(self.transport.drain_broken(),
                                          self.transport.drain_unmatched())

    def _emit_rows(self, plan: MessagePlan, chunk: FrameBatch, bus, sa, da, rows, words,
                   frame_index) -> None:
        kernel = self._kernels.get(plan.name) if words is not None else None
        self._emit(plan, chunk.timestamp_ns[rows], bus[rows], sa[rows], da[rows],
                   chunk.length[rows], frame_index[rows],
                   lambda: chunk.data[rows], kernel=kernel, words=words, rows=rows,
                   all_lengths=chunk.length)

    def _emit(self, plan: MessagePlan, ts_ns, bus, sa, da, length, frame_no, get_data,
              *, kernel=None, words=None, rows=None, all_lengths=None) -> None:
        """Decode the frames of one message and append them to its table.

        ``get_data`` gives the (n, width) byte matrix when the numpy path needs it; the
        compiled kernel works from the chunk's ``words`` and ``rows`` instead.
        """
        with self._table_locks[plan.name]:
            self._emit_locked(plan, ts_ns, bus, sa, da, length, frame_no, get_data,
                              kernel=kernel, words=words, rows=rows, all_lengths=all_lengths)

    def _emit_locked(self, plan, ts_ns, bus, sa, da, length, frame_no, get_data,
                     *, kernel, words, rows, all_lengths) -> None:
        st = self.stats[plan.name]
        st.frames += ts_ns.shape[0]
        self._count_sources(st, sa, ts_ns)
        short = length < plan.length
        if short.any():
            st.wrong_length += int(short.sum())
            if st.first_wrong_length_frame is None and frame_no is not None:
                st.first_wrong_length_frame = int(frame_no[np.argmax(short)])
        arrays = [
            pa.array(ts_ns / 1e9, pa.float64()),
            pa.DictionaryArray.from_arrays(pa.array(bus.astype(np.int32)), pa.array(self._bus_names)),
            pa.array(sa, pa.uint8()),
        ]
        if plan.pgn < 0xF000:  # PDU1: the destination is part of the message's meaning
            arrays.append(pa.array(da, pa.uint8()))
        if kernel is not None:
            arrays += self._signals_by_kernel(plan, kernel, words, all_lengths, rows, st)
        else:
            arrays += self._signals_by_numpy(plan, get_data(), length, st)
        self._write(plan, pa.Table.from_arrays(arrays, schema=self._schema(plan)))

    @staticmethod
    def _signals_by_kernel(plan, kernel, words, all_lengths, rows, st) -> list:
        out_f, out_i, valid, counts = kernel.run(words, all_lengths, rows)
        arrays = []
        for j, sig in enumerate(plan.signals):
            values = out_i[j] if sig.integer else out_f[j]
            tally = st.nulls[sig.name]
            if counts[j, 1:].any():
                for k in range(1, 5):
                    tally[k - 1] += int(counts[j, k])
                arrays.append(pa.array(values, mask=~valid[j]))
            else:
                arrays.append(pa.array(values))
        return arrays

    @staticmethod
    def _signals_by_numpy(plan, data, length, st) -> list:
        if data.shape[1] < plan.length:
            data = np.pad(data, ((0, 0), (0, plan.length - data.shape[1])))
        any_short = bool((length < plan.length).any())
        arrays = []
        for sig in plan.signals:
            raw = raw_values(data, sig)
            kind = null_kind(raw, sig)
            if any_short:
                kind[length < sig.last_byte + 1] = 4  # bytes the frame did not carry
            values = physical_values(raw, sig)
            tally = st.nulls[sig.name]
            invalid = kind != 0
            if invalid.any():
                counts = np.bincount(kind, minlength=5)
                for k in range(1, 5):
                    tally[k - 1] += int(counts[k])
                arrays.append(pa.array(values, mask=invalid))
            else:
                arrays.append(pa.array(values))
        return arrays

    @staticmethod
    def _count_sources(st: MessageStats, sa, ts_ns) -> None:
        counts = np.bincount(sa, minlength=256)
        for key in np.flatnonzero(counts).tolist():
            times = ts_ns[sa == key] if counts[key] != len(sa) else ts_ns
            rec = st.per_source.setdefault(key, [0, int(times.min()), int(times.max())])
            rec[0] += int(counts[key])
            rec[1] = min(rec[1], int(times.min()))
            rec[2] = max(rec[2], int(times.max()))

    def _schema(self, plan: MessagePlan) -> pa.Schema:
        cached = self._schemas.get(plan.name)
        if cached is not None:
            return cached
        fields = [pa.field("timestamp_s", pa.float64()),
                  pa.field("bus", pa.dictionary(pa.int32(), pa.string())),
                  pa.field("source_address", pa.uint8())]
        if plan.pgn < 0xF000:
            fields.append(pa.field("destination_address", pa.uint8()))
        for sig in plan.signals:
            meta = {"unit": sig.unit, "spn": str(sig.spn) if sig.spn is not None else ""}
            fields.append(pa.field(sig.name, pa.int64() if sig.integer else pa.float64(),
                                   metadata=meta))
        schema = pa.schema(fields, metadata={"message": plan.name, "pgn": str(plan.pgn)})
        self._schemas[plan.name] = schema
        return schema

    def _write(self, plan: MessagePlan, table: pa.Table) -> None:
        if self.out_dir is None:
            self.tables_[plan.name].append(table)
            return
        sink = self._sinks.get(plan.name)
        if sink is None:
            sink = self._sinks[plan.name] = _ParquetSink(
                self.out_dir / f"{plan.name}.parquet", self._schema(plan), self.compression)
        sink.write(table)

    # -- report ----------------------------------------------------------------------
    def _claims_summary(self) -> list[dict]:
        """Who is at which address (J1939-81), from the NAMEs they claimed with."""
        claims = self.claims.to_polars()
        keep = [c for c in ("bus", "source_address", "name_hex", "function", "manufacturer_code",
                            "industry_group", "claims", "cannot_claim") if c in claims.columns]
        return claims.select(keep).to_dicts()

    def summary(self) -> dict:
        messages = {}
        for plan in self._order:
            st = self.stats[plan.name]
            sources = {}
            for sa, (count, first, last) in sorted(st.per_source.items()):
                span = (last - first) / 1e9
                sources[f"0x{sa:02X}"] = {
                    "frames": count,
                    "rate_hz": round((count - 1) / span, 3) if count > 1 and span > 0 else None,
                }
            messages[plan.name] = {
                "pgn": plan.pgn,
                "length": plan.length,
                "frames": st.frames,
                "from_transport": st.from_transport,
                "wrong_length": st.wrong_length,
                "first_wrong_length_frame": st.first_wrong_length_frame,
                "source_addresses": sources,
                "nulls": {name: dict(zip(NULL_KINDS, tally)) for name, tally in st.nulls.items()},
            }
        unknown = [
            {"pgn": pgn, "source_address": f"0x{sa:02X}", "frames": n}
            for (pgn, sa), n in sorted(self.unknown.items(), key=lambda kv: -kv[1])
        ]
        return {
            "frames": self._frames_seen,
            "counts": dict(self.counts),
            "messages": messages,
            "unknown_ids": unknown,
            "transport": {**self.transport.stats,
                          "reassembled_unknown_pgn": dict(self.tp_decoded_unknown)},
            "address_claims": self._claims_summary(),
            **({"anomalies": self.anomalies.summary(self._bus_names)}
               if self.anomalies is not None else {}),
            "repeats": {"frames": self.repeats.count, "examples": self.repeats.examples,
                        "horizon_s": self.repeats.horizon_ns / 1e9,
                        "what": "exact repeats (same time, bus, id, flags, length, data): the "
                                "logger's, left out of every table"},
            "seconds": round(time.perf_counter() - self._started, 3),
        }


def decode_batches(batches: Iterable[FrameBatch], dbc_path: str | Path, out_dir: Path | None,
                   *, chunk_frames: int, compression: str, transport: dict,
                   threads: int = 2, use_kernel: bool = True, repeat_horizon_s: float = 10.0,
                   progress=None, anomalies: dict | None = None) -> tuple[dict, Decoder]:
    """Decode a stream of batches; returns the summary and the decoder (for ``tables_``)."""
    plans = compile_database(load_database(dbc_path), dbc_path)
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
    decoder = Decoder(plans, out_dir, chunk_frames=chunk_frames, compression=compression,
                      transport=TransportReassembler(**transport), threads=threads,
                      use_kernel=use_kernel, repeat_horizon_s=repeat_horizon_s,
                      anomalies=anomalies)
    for batch in prefetch(batches):
        decoder.feed(batch)
        if progress is not None:
            progress(decoder._frames_seen + decoder._pending_n)
    return decoder.finish(), decoder


def prefetch(batches: Iterable[FrameBatch], depth: int = 8) -> Iterator[FrameBatch]:
    """Read ahead in a thread: decompressing the next batches overlaps decoding these."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def reader() -> None:
        try:
            for batch in batches:
                while not stop.is_set():
                    try:
                        q.put(batch, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as err:  # handed to the consumer, raised there
            q.put(err)

    thread = threading.Thread(target=reader, name="busmap-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)


def write_summary(summary: dict, path: Path) -> None:
    path.write_text(json.dumps(summary, indent=2, default=str) + "\n")


def format_summary(summary: dict) -> str:
    """The summary as a fixed-width table for the terminal."""
    lines = [f"{'message':<16} {'PGN':>6} {'frames':>9} {'sources (rate Hz)':<34} {'nulls':>7} {'short':>6}"]
    for name, m in summary["messages"].items():
        if not m["frames"]:
            continue
        srcs = ", ".join(f"{sa}@{s['rate_hz'] if s['rate_hz'] is not None else '-'}"
                         for sa, s in m["source_addresses"].items())
        nulls = sum(sum(v.values()) for v in m["nulls"].values())
        tp = " (TP)" if m["from_transport"] else ""
        lines.append(f"{name + tp:<16} {m['pgn']:>6} {m['frames']:>9} {srcs[:34]:<34} {nulls:>7} {m['wrong_length']:>6}")
    c = summary["counts"]
    t = summary["transport"]
    lines.append("")
    lines.append(f"frames {summary['frames']}: unknown PGN {c.get('unknown_frames', 0)}, "
                 f"transport {c.get('transport_frames', 0)}, 11-bit {c.get('not_j1939_11bit', 0)}, "
                 f"error {c.get('error_frames', 0)}, remote {c.get('remote_frames', 0)}, "
                 f"repeated (left out) {c.get('repeated_frames', 0)}")
    lines.append(f"TP sessions: complete BAM {t.get('complete_bam', 0)}, RTS/CTS "
                 f"{t.get('complete_rts_cts', 0)}, broken {t.get('broken', 0)} {t.get('broken_by_reason', {})}")
    for name, m in summary["messages"].items():
        if m["wrong_length"]:
            first = m["first_wrong_length_frame"]
            lines.append(f"{name}: {m['wrong_length']} frames shorter than its {m.get('length', '')} bytes"
                         + (f" (first: frame {first})" if first is not None else "")
                         + "; the bytes they carry are decoded, the rest are null")
    if summary["unknown_ids"]:
        top = ", ".join(f"{u['pgn']}/{u['source_address']}×{u['frames']}" for u in summary["unknown_ids"][:8])
        lines.append(f"unknown PGN/SA (top): {top}")
    lines += format_anomalies(summary["anomalies"]) if "anomalies" in summary else []
    claims = summary["address_claims"]
    lines.append(f"address claims: {len(claims)}" + (": " if claims else "") + ", ".join(
        f"0x{c['source_address']:02X} function {c.get('function')}" for c in claims[:10]))
    return "\n".join(lines)
