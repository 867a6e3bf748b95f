"""Decoded J1939 signals as an MCAP file that Foxglove opens without a plugin.

busmap's raw recordings hold CAN frames in a columnar batch schema that only busmap reads.
This module writes the *decoded* tables of :mod:`identification.decode` (one parquet per
J1939 message) as MCAP (https://mcap.dev/spec) in the encodings Foxglove reads natively:

* one channel per J1939 message and sender, topic ``/j1939/<MESSAGE>`` (e.g.
  ``/j1939/EEC1``). A message sent by several source addresses on one bus gets one channel
  per sender, ``/j1939/<MESSAGE>/0x<SA>`` (e.g. ``/j1939/ET1/0x00`` and ``/j1939/ET1/0x21``),
  because two ECUs' values of one signal are two curves, not one; a recording of several
  buses puts the bus name first, ``/j1939/<bus>/<MESSAGE>``. Channel metadata names the
  message, PGN, bus and source address.
* message encoding ``json``, schema encoding ``jsonschema``: each message is one JSON object
  ``{"timestamp": {"sec", "nsec"}, "source_address", ["destination_address",] signal: value}``
  with every signal in its physical unit (the DBC's, named in the column and in the schema's
  description with its SPN, SAE J1939-71). A signal that is *not available* (J1939-71 §5.1.4:
  the "not available" or "error" ranges, or bytes the frame did not carry) is **left out of
  the object**; the schema declares it (``"type": "number"``) but does not require it.
  Foxglove's JSON-schema reader (``parseJsonSchema`` of its ``mcap-support`` package) accepts
  one type per field and rejects ``"type": ["number", "null"]``, so a null-typed schema would
  make the whole channel unreadable there; an absent key is a gap in a Plot panel, as a null
  would be.
* GPS as ``foxglove.LocationFix`` (the schema of Foxglove's ``@foxglove/schemas``), JSON
  encoded, on ``/gps/fix``: latitude and longitude from VP (PGN 65267, SPN 584/585), altitude
  from the same sender's latest VDS (PGN 65256, SPN 580) at most ``altitude_max_age_s`` old,
  so the Map panel draws the route. Messages are found by SPN, not by name.
* ``log_time`` = ``publish_time`` = the frame's receive time in ns, as the decoded tables hold
  it (``timestamp_s``, float64 epoch seconds: within 0.12 µs of the frame's own nanoseconds).
* a Metadata record ``busmap.decoded``: source recording, DBC and its SHA-256, busmap version.

Rows are streamed from the parquet tables and merged into time order window by window
(``window_s``), so memory stays bounded however long the recording; each window's JSON is
built column-wise by polars (``struct.json_encode``), never a Python dict per row.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from acquisition import __version__
from acquisition.errors import BusmapError, InputError

METADATA_NAME = "busmap.decoded"
TOPIC_PREFIX = "/j1939"
GPS_TOPIC = "/gps/fix"
LOCATION_FIX = "foxglove.LocationFix"
SCHEMA_PREFIX = "busmap.j1939."
#: J1939-71 SPNs of the position: latitude, longitude (VP, PGN 65267), altitude (VDS, PGN 65256)
SPN_LATITUDE, SPN_LONGITUDE, SPN_ALTITUDE = 584, 585, 580
#: columns of every decoded table that are not signals (identification.decode)
KEY_COLUMNS = ("timestamp_s", "bus", "source_address", "destination_address")
SETTINGS_KEYS = ("window_s", "compression", "chunk_bytes", "altitude_max_age_s")
_READ_ROWS = 1 << 16
_HEX = [f"{i:02X}" for i in range(256)]

_TIME_SCHEMA = {
    "type": "object", "title": "time",
    "description": "receive time of the frame (Unix epoch)",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"],
}

#: foxglove.LocationFix as Foxglove defines it (@foxglove/schemas, jsonschema/LocationFix):
#: the required fields; the optional heading, velocity and color are not sent.
LOCATION_FIX_SCHEMA = {
    "title": LOCATION_FIX,
    "description": "A navigation satellite fix for any Global Navigation Satellite System",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME_SCHEMA, "description": "Timestamp of the message"},
        "frame_id": {"type": "string", "description": "Frame for the sensor. Latitude and "
                     "longitude readings are at the origin of the frame."},
        "latitude": {"type": "number", "description": "Latitude in degrees"},
        "longitude": {"type": "number", "description": "Longitude in degrees"},
        "altitude": {"type": "number", "description": "Altitude in meters"},
        "position_covariance": {
            "type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9,
            "description": "Position covariance (m^2) defined relative to a tangential plane "
                           "through the reported position. The components are East, North, "
                           "and Up (ENU), in row-major order."},
        "position_covariance_type": {
            "title": "foxglove.PositionCovarianceType",
            "description": "If `position_covariance` is available, `position_covariance_type` "
                           "must be set to indicate the type of covariance.",
            "oneOf": [{"title": "UNKNOWN", "const": 0}, {"title": "APPROXIMATED", "const": 1},
                      {"title": "DIAGONAL_KNOWN", "const": 2}, {"title": "KNOWN", "const": 3}]},
    },
    "required": ["timestamp", "frame_id", "latitude", "longitude", "altitude",
                 "position_covariance", "position_covariance_type"],
}


# ----------------------------------------------------------------------------- tables
@dataclass
class MessageTable:
    """One decoded message's parquet table, as :mod:`identification.decode` wrote it."""

    name: str
    pgn: int
    path: Path
    signals: list[pa.Field]
    pdu1: bool  # PDU1 messages carry a destination address column
    senders: list[tuple[str, int]] = field(default_factory=list)  # (bus, source address)
    rows: int = 0

    def spn_column(self, spn: int) -> str | None:
        for f in self.signals:
            if _meta(f, "spn") == str(spn):
                return f.name
        return None


def _meta(f: pa.Field, key: str) -> str:
    return (f.metadata or {}).get(key.encode(), b"").decode()


def read_decoded(folder: str | os.PathLike) -> list[MessageTable]:
    """The message tables of a decoded folder (``busmap decode -o FOLDER``) with their
    senders; tables without rows are listed with none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("no such folder of decoded tables", path=folder)
    tables = []
    for path in sorted(folder.glob("*.parquet")):
        try:
            pf = pq.ParquetFile(path)
        except (pa.ArrowInvalid, OSError) as err:
            raise InputError(f"not a readable parquet table: {err}", path=path) from None
        meta = pf.schema_arrow.metadata or {}
        if b"message" not in meta:
            continue  # not a message table (address_claims.parquet, other tools' files)
        names = pf.schema_arrow.names
        if "timestamp_s" not in names or "bus" not in names or "source_address" not in names:
            raise InputError("a message table without timestamp_s, bus and source_address "
                             "columns (not written by busmap decode?)", path=path)
        table = MessageTable(
            name=meta[b"message"].decode(), pgn=int(meta.get(b"pgn", b"-1")), path=path,
            signals=[f for f in pf.schema_arrow if f.name not in KEY_COLUMNS],
            pdu1="destination_address" in names, rows=pf.metadata.num_rows)
        if table.rows:
            senders = (pl.scan_parquet(path).select(pl.col("bus").cast(pl.String), "source_address")
                       .unique().sort("bus", "source_address").collect())
            table.senders = list(senders.iter_rows())
        tables.append(table)
    if not tables:
        raise InputError("no decoded message tables here (run busmap decode first)", path=folder)
    return tables


# ----------------------------------------------------------------------------- schemas
def message_schema(table: MessageTable) -> dict:
    """The JSON Schema of one message's JSON objects: signals in physical units, each with
    its SPN and unit; a not-available signal is absent, so only the keys are required."""
    props: dict = {
        "timestamp": _TIME_SCHEMA,
        "source_address": {"type": "integer", "minimum": 0, "maximum": 255,
                           "description": "J1939 source address of the sender (J1939-21)"},
    }
    if table.pdu1:
        props["destination_address"] = {"type": "integer", "minimum": 0, "maximum": 255,
                                        "description": "J1939 destination address (PDU1)"}
    for f in table.signals:
        spn, unit = _meta(f, "spn"), _meta(f, "unit")
        what = [f"SPN {spn}" if spn not in ("", "0") else "no SPN",
                f"unit {unit}" if unit else "no unit"]
        props[f.name] = {"type": "integer" if pa.types.is_integer(f.type) else "number",
                         "description": "; ".join(what) + "; absent when not available"}
    pgn = f" (PGN {table.pgn})" if table.pgn >= 0 else ""
    return {"title": f"{SCHEMA_PREFIX}{table.name}", "type": "object",
            "description": f"J1939 message {table.name}{pgn} decoded by busmap: physical "
                           "units; a signal the frame marks not available or error is absent",
            "properties": props, "required": list(props)[:3 if table.pdu1 else 2]}


def topics(tables: list[MessageTable]) -> dict[tuple[str, str, int], str]:
    """``{(message, bus, source address): topic}`` (see the module docstring for the rule)."""
    buses = sorted({bus for t in tables for bus, _ in t.senders})
    out = {}
    for t in tables:
        for bus, sa in t.senders:
            parts = [TOPIC_PREFIX] + ([bus] if len(buses) > 1 else []) + [t.name]
            if sum(1 for b, _ in t.senders if b == bus) > 1:
                parts.append(f"0x{sa:02X}")
            out[(t.name, bus, sa)] = "/".join(parts)
    return out


def gps_topic(bus: str, sa: int, senders: list[tuple[str, int]]) -> str:
    buses = {b for b, _ in senders}
    parts = [GPS_TOPIC] if len(buses) == 1 else ["/gps", bus, "fix"]
    if sum(1 for b, _ in senders if b == bus) > 1:
        parts.append(f"0x{sa:02X}")
    return "/".join(parts)


# ----------------------------------------------------------------------------- JSON rows
def _log_time_ns(ts_s: pl.Expr) -> pl.Expr:
    return (ts_s * 1e9).round().cast(pl.Int64)


def _time_struct(ns: pl.Expr) -> pl.Expr:
    return pl.struct(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def message_json(df: pl.DataFrame, table: MessageTable) -> pl.DataFrame:
    """``log_time`` (ns), ``bus``, ``source_address`` and ``json`` (the message as text) of
    every row, built column-wise; not-available signals are dropped from the objects."""
    ns = _log_time_ns(pl.col("timestamp_s"))
    keys = ["source_address"] + (["destination_address"] if table.pdu1 else [])
    signals = [pl.col(f.name).fill_nan(None) if pa.types.is_floating(f.type) else pl.col(f.name)
               for f in table.signals]
    text = pl.struct(_time_struct(ns).alias("timestamp"), *keys, *signals).struct.json_encode()
    # the keys come first and are never null, so every null field follows a comma
    text = text.str.replace_all(r',"[^"]+":null', "")
    return df.select(ns.alias("log_time"), pl.col("bus").cast(pl.String), "source_address",
                     text.alias("json"))


def location_fix_json(vp: pl.DataFrame, alt: pl.DataFrame | None, lat: str, lon: str,
                      max_age_s: float, name: str = "VP") -> tuple[pl.DataFrame, dict]:
    """foxglove.LocationFix objects from VP rows, altitude from the sender's latest VDS
    (``alt``: timestamp_s, bus, source_address, altitude) at most ``max_age_s`` old.

    A row without latitude or longitude is no fix and is counted, not written; a fix without
    a recent altitude gets 0 m (the schema has no null) and is counted."""
    vp = vp.select("timestamp_s", pl.col("bus").cast(pl.String), "source_address",
                   pl.col(lat).alias("latitude"), pl.col(lon).alias("longitude"))
    no_fix = vp.filter(pl.col("latitude").is_null() | pl.col("longitude").is_null()).height
    vp = vp.drop_nulls(["latitude", "longitude"]).sort("timestamp_s")
    if alt is not None and alt.height:
        vp = vp.join_asof(alt.sort("timestamp_s"), on="timestamp_s", by=["bus", "source_address"],
                          strategy="backward", tolerance=max_age_s, check_sortedness=False)
    else:
        vp = vp.with_columns(altitude=pl.lit(None, pl.Float64))
    no_alt = int(vp["altitude"].is_null().sum())
    ns = _log_time_ns(pl.col("timestamp_s"))
    frame = pl.format("{} 0x{}", pl.lit(name), pl.col("source_address").replace_strict(
        list(range(256)), _HEX, return_dtype=pl.String))
    text = pl.struct(
        _time_struct(ns).alias("timestamp"), frame.alias("frame_id"), "latitude", "longitude",
        pl.col("altitude").fill_null(0.0),
        pl.lit([0.0] * 9, pl.List(pl.Float64)).alias("position_covariance"),
        pl.lit(0, pl.UInt8).alias("position_covariance_type"),  # UNKNOWN: J1939 has no accuracy
    ).struct.json_encode()
    out = vp.select(ns.alias("log_time"), "bus", "source_address", text.alias("json"))
    return out, {"rows_without_position": no_fix, "fixes_without_altitude": no_alt}


# ----------------------------------------------------------------------------- streaming
class _TableStream:
    """A table's rows in time windows, read a record batch at a time. The buffer is kept
    sorted by time, so a window is a slice; a row that comes late (tables are in time order
    per bus, buses interleave by batch) goes into the window being built, never lost."""

    def __init__(self, table: MessageTable) -> None:
        self.table = table
        self._batches = pq.ParquetFile(table.path).iter_batches(batch_size=_READ_ROWS)
        self._buffer: pl.DataFrame | None = None
        self._ts = np.empty(0)
        self.done = table.rows == 0

    def _load(self, t_hi_s: float) -> None:
        while not self.done and (not self._ts.size or self._ts[-1] < t_hi_s):
            try:
                batch = pl.from_arrow(next(self._batches))
            except StopIteration:
                self.done = True
                return
            merged = batch if self._buffer is None else pl.concat([self._buffer, batch])
            ts = merged["timestamp_s"].to_numpy()
            if ts.size > 1 and not np.all(ts[1:] >= ts[:-1]):
                merged = merged.sort("timestamp_s", maintain_order=True)
                ts = merged["timestamp_s"].to_numpy()
            self._buffer, self._ts = merged, ts

    def take_before(self, t_hi_s: float) -> pl.DataFrame | None:
        self._load(t_hi_s)
        k = int(np.searchsorted(self._ts, t_hi_s, side="left"))
        if k == 0:
            return None
        out = self._buffer.slice(0, k)
        self._buffer, self._ts = self._buffer.slice(k), self._ts[k:]
        return out

    def next_time(self) -> float | None:
        return float(self._ts[0]) if self._ts.size else None


@dataclass
class _Channel:
    id: int
    topic: str
    message: str
    bus: str
    source_address: int
    messages: int = 0


class _Writer:
    """The MCAP side: schemas, channels, messages in time order (mcap's Writer, zstd chunks)."""

    def __init__(self, stream, compression: str, chunk_bytes: int) -> None:
        from mcap.writer import CompressionType, Writer

        codecs = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                  "none": CompressionType.NONE}
        if compression not in codecs:
            raise BusmapError(f"[foxglove] compression must be zstd, lz4 or none, not {compression!r}")
        self.mcap = Writer(stream, chunk_size=int(chunk_bytes), compression=codecs[compression])
        self.mcap.start(profile="", library=f"busmap/{__version__}")
        self.channels: dict[tuple[str, str, int], _Channel] = {}
        self._sequence = np.zeros(0, np.int64)  # messages written per channel id

    def add_channels(self, message: str, schema: dict, pgn: int,
                     topic_of: dict[tuple[str, int], str], kind: str = "") -> None:
        schema_id = self.mcap.register_schema(schema["title"], "jsonschema",
                                              json.dumps(schema).encode())
        for (bus, sa), topic in topic_of.items():
            meta = {"message": message, "pgn": str(pgn), "bus": bus,
                    "source_address": f"0x{sa:02X}"}
            cid = self.mcap.register_channel(topic, "json", schema_id, meta)
            self._sequence = np.pad(self._sequence, (0, max(0, cid + 1 - self._sequence.size)))
            self.channels[(kind + message, bus, sa)] = _Channel(cid, topic, message, bus, sa)

    def channel_ids(self, key: str) -> pl.DataFrame:
        rows = [(bus, sa, ch.id) for (k, bus, sa), ch in self.channels.items() if k == key]
        return pl.DataFrame(rows, schema={"bus": pl.String, "source_address": pl.UInt8,
                                          "channel": pl.UInt16}, orient="row")

    def write(self, frame: pl.DataFrame) -> int:
        """Messages of a window (``log_time``, ``channel``, ``json``), written in time order."""
        frame = frame.sort("log_time", maintain_order=True)
        seq = frame.select(pl.int_range(pl.len(), dtype=pl.Int64).over("channel"))[:, 0]
        text = frame["json"].to_arrow(compat_level=pl.CompatLevel.oldest())
        text = text.combine_chunks() if isinstance(text, pa.ChunkedArray) else text
        offsets = np.frombuffer(text.buffers()[1], np.int64)[text.offset:text.offset + len(text) + 1]
        data = memoryview(text.buffers()[2])
        channel = frame["channel"].to_numpy().astype(np.int64)
        sequences = (seq.to_numpy() + self._sequence[channel]) & 0xFFFFFFFF  # per channel
        add = self.mcap.add_message
        for c, t, s, lo, hi in zip(channel.tolist(), frame["log_time"].to_list(),
                                   sequences.tolist(), offsets[:-1].tolist(), offsets[1:].tolist()):
            add(c, log_time=t, publish_time=t, data=data[lo:hi], sequence=s)
        self._sequence += np.bincount(channel, minlength=self._sequence.size)
        return frame.height

    def counts(self) -> dict[int, int]:
        return {ch.id: int(self._sequence[ch.id]) for ch in self.channels.values()}


def write_decoded_mcap(folder: str | os.PathLike, out: str | os.PathLike, *, window_s: float,
                       compression: str, chunk_bytes: int, altitude_max_age_s: float,
                       metadata: dict[str, str] | None = None) -> dict:
    """Write the decoded tables of ``folder`` as one MCAP file for Foxglove.

    Parameters
    ----------
    folder : a ``busmap decode`` output folder (its ``summary.json``, if there, names the
        source recording and DBC for the metadata).
    out : the ``.mcap`` to write (atomically: ``out.partial`` until complete).
    window_s : rows are merged into time order this many seconds at a time.
    compression, chunk_bytes : MCAP chunk compression (zstd, lz4, none) and size.
    altitude_max_age_s : oldest VDS altitude a LocationFix takes.
    metadata : extra ``busmap.decoded`` metadata keys.

    Returns the export summary: per topic its message, bus, source address and messages
    written, the rows, fixes, what was not written and why, the time and rates.
    """
    started = time.perf_counter()
    tables = read_decoded(folder)
    out = Path(out)
    partial = out.with_name(out.name + ".partial")
    meta = _metadata(Path(folder), metadata)
    try:
        with open(partial, "wb") as stream:
            summary = _write(tables, stream, window_s=float(window_s), compression=compression,
                             chunk_bytes=chunk_bytes, max_age_s=float(altitude_max_age_s),
                             meta=meta)
        os.replace(partial, out)
    finally:
        if partial.exists():
            partial.unlink()
    elapsed = time.perf_counter() - started
    summary.update(output=str(out), seconds=round(elapsed, 3),
                   rows_per_s=round(summary["rows"] / elapsed) if elapsed > 0 else None)
    return summary


def _metadata(folder: Path, extra: dict | None) -> dict[str, str]:
    from acquisition.mcap_format import sha256_file

    meta = {"busmap_version": __version__,
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "not_available": "absent key (Foxglove's JSON-schema reader has no null type)",
            "log_time": "frame receive time, ns (from float64 seconds: within 0.12 us)"}
    summary_path = folder / "summary.json"
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text())
        except json.JSONDecodeError as err:
            raise InputError(f"not valid JSON: {err}", path=summary_path) from None
        meta["source_recording"] = str(summary.get("input", {}).get("path", ""))
        meta["decoded_frames"] = str(summary.get("frames", ""))
        dbc = summary.get("dbc")
        if dbc:
            meta["dbc"] = Path(dbc).name
            if Path(dbc).is_file():
                meta["dbc_sha256"] = sha256_file(dbc)
    meta.update({str(k): str(v) for k, v in (extra or {}).items()})
    return meta


def _write(tables: list[MessageTable], stream, *, window_s: float, compression: str,
           chunk_bytes: int, max_age_s: float, meta: dict) -> dict:
    if window_s <= 0:
        raise BusmapError(f"[foxglove] window_s must be positive, not {window_s}")
    writer = _Writer(stream, compression, chunk_bytes)
    writer.mcap.add_metadata(METADATA_NAME, meta)
    topic_of = topics(tables)
    streams = []
    for t in tables:
        if not t.senders:
            continue
        writer.add_channels(t.name, message_schema(t), t.pgn,
                            {(b, sa): topic_of[(t.name, b, sa)] for b, sa in t.senders})
        streams.append(_TableStream(t))
    gps = _gps_plan(tables, writer)
    ids = {s.table.name: writer.channel_ids(s.table.name) for s in streams}
    fix_ids = writer.channel_ids("fix:" + gps["vp"].name) if gps else None
    counts = {"rows": 0, "location_fixes": 0, "rows_without_position": 0,
              "fixes_without_altitude": 0, "windows": 0}
    alt_tail: pl.DataFrame | None = None
    t_lo = min((t for t in (_first_time(s) for s in streams) if t is not None), default=None)
    while t_lo is not None:
        t_hi = t_lo + window_s
        parts, window = [], {}
        for s in streams:
            df = s.take_before(t_hi)
            if df is not None:
                window[s.table.name] = df
                parts.append(message_json(df, s.table).join(ids[s.table.name],
                                                            on=["bus", "source_address"]))
        if gps and gps["vp"].name in window:
            alt_now, alt_tail = _altitudes(window.get(gps["vds"].name) if gps["vds"] else None,
                                           gps, alt_tail)
            fixes, c = location_fix_json(window[gps["vp"].name], alt_now, gps["lat"], gps["lon"],
                                         max_age_s, gps["vp"].name)
            parts.append(fixes.join(fix_ids, on=["bus", "source_address"]))
            counts["location_fixes"] += fixes.height
            for k, v in c.items():
                counts[k] += v
        elif gps and gps["vds"] and gps["vds"].name in window:
            _, alt_tail = _altitudes(window[gps["vds"].name], gps, alt_tail)
        if parts:
            frame = pl.concat([p.select("log_time", "channel", "json") for p in parts])
            counts["rows"] += sum(df.height for df in window.values())
            writer.write(frame)
        counts["windows"] += 1
        # every unfinished stream holds its next rows (all at or after t_hi): jump over gaps
        upcoming = [t for t in (s.next_time() for s in streams) if t is not None]
        t_lo = min(upcoming) if upcoming else None
    writer.mcap.finish()
    written = writer.counts()
    for ch in writer.channels.values():
        ch.messages = written[ch.id]
    return {
        "channels": {ch.topic: {"message": ch.message, "bus": ch.bus,
                                "source_address": f"0x{ch.source_address:02X}",
                                "messages": ch.messages}
                     for ch in sorted(writer.channels.values(), key=lambda c: c.id)},
        "messages": sum(ch.messages for ch in writer.channels.values()),
        "tables_without_rows": [t.name for t in tables if not t.senders],
        **counts,
    }


def _first_time(s: _TableStream) -> float | None:
    s.take_before(float("-inf"))  # loads the first batch
    return s.next_time()


def _gps_plan(tables: list[MessageTable], writer: _Writer) -> dict | None:
    """Which tables carry the position (by SPN), and their LocationFix channels."""
    vp = next((t for t in tables if t.senders and t.spn_column(SPN_LATITUDE)
               and t.spn_column(SPN_LONGITUDE)), None)
    if vp is None:
        return None
    vds = next((t for t in tables if t.senders and t.spn_column(SPN_ALTITUDE)), None)
    writer.add_channels(vp.name, LOCATION_FIX_SCHEMA, vp.pgn,
                        {(b, sa): gps_topic(b, sa, vp.senders) for b, sa in vp.senders},
                        kind="fix:")
    return {"vp": vp, "vds": vds, "lat": vp.spn_column(SPN_LATITUDE),
            "lon": vp.spn_column(SPN_LONGITUDE), "alt": vds.spn_column(SPN_ALTITUDE) if vds else None}


def _altitudes(vds: pl.DataFrame | None, gps: dict, tail: pl.DataFrame | None):
    """This window's altitudes with the last one of each sender before it (for the as-of
    join), and the new last ones."""
    parts = [] if tail is None else [tail]
    if vds is not None and gps["alt"]:
        parts.append(vds.select("timestamp_s", pl.col("bus").cast(pl.String), "source_address",
                                pl.col(gps["alt"]).alias("altitude")).drop_nulls("altitude"))
    if not parts:
        return None, tail
    alt = pl.concat(parts).sort("timestamp_s")
    last = alt.group_by("bus", "source_address", maintain_order=True).last()
    return alt, last.select(alt.columns)


# ----------------------------------------------------------------------------- commands
def settings_for(settings) -> dict:
    """The ``[foxglove]`` keys of pipeline.toml as keyword arguments."""
    section = settings.section("foxglove")
    missing = [k for k in SETTINGS_KEYS if k not in section]
    if missing:
        raise BusmapError(f"{settings.path}: [foxglove] is missing {', '.join(missing)}")
    return {k: section[k] for k in SETTINGS_KEYS}


def export_decoded(folder: str | os.PathLike, out: str | os.PathLike, settings,
                   metadata: dict | None = None) -> dict:
    """:func:`write_decoded_mcap` with the settings of pipeline.toml ``[foxglove]``."""
    return write_decoded_mcap(folder, out, **settings_for(settings), metadata=metadata)


def export_recording(batches: Iterable, out: str | os.PathLike, *, settings, source: str) -> dict:
    """The ``busmap.exporters`` entry point ``decoded`` (``busmap export REC --decoded``):
    decode the frames with the DBC of pipeline.toml ``[decode]`` into a scratch folder
    beside ``out``, then write it as MCAP. Returns the export summary with the decode's."""
    from identification.decode import decode_batches, write_summary

    cfg = settings.section("decode")
    dbc = settings.resolve(cfg["dbc"])
    fox = settings_for(settings)  # a missing key fails before the decoding, not after
    out = Path(out)
    with tempfile.TemporaryDirectory(prefix=".busmap-decoded-", dir=out.parent) as scratch:
        summary, _ = decode_batches(batches, dbc, Path(scratch), chunk_frames=cfg["chunk_frames"],
                                    compression=cfg["compression"], threads=cfg["threads"],
                                    repeat_horizon_s=cfg["repeat_horizon_s"],
                                    transport=settings.section("decode.transport"))
        summary["input"] = {"path": str(source)}
        summary["dbc"] = str(dbc)
        write_summary(summary, Path(scratch) / "summary.json")
        result = write_decoded_mcap(scratch, out, **fox)
    result["decode"] = {"frames": summary["frames"], "counts": summary["counts"],
                        "seconds": summary["seconds"]}
    result["text"] = format_export(result)
    return result


def format_export(result: dict) -> str:
    """A few lines for the terminal: channels and counts, and what was not written."""
    lines = [f"{result['messages']:,} messages on {len(result['channels'])} channels -> "
             f"{result['output']} ({result['rows_per_s']:,} rows/s)"]
    for topic, ch in result["channels"].items():
        lines.append(f"  {topic:<24} {ch['messages']:>9,}")
    if result["rows_without_position"]:
        lines.append(f"  {result['rows_without_position']:,} position rows without latitude/"
                     "longitude (not available): no LocationFix written for them")
    if result["fixes_without_altitude"]:
        lines.append(f"  {result['fixes_without_altitude']:,} fixes without a recent altitude "
                     "(VDS): altitude written as 0 m")
    if result["tables_without_rows"]:
        lines.append("  messages never sent (no channel): " + ", ".join(result["tables_without_rows"]))
    return "\n".join(lines)
