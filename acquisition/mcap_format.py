"""busmap's recording format: raw CAN frames in MCAP, many frames per MCAP message.

A recording is an MCAP file (https://mcap.dev/spec). Each bus has one channel, topic
``/can/<bus>`` (e.g. ``/can/can0``), with channel metadata ``bus`` and ``bitrate_bps``.
One MCAP message holds a *batch* of frames of that bus as a packed, little-endian,
columnar array (layout below), so that a batch of thousands of frames costs one MCAP
record (a per-frame message costs ~47 bytes and ~9 µs of overhead) and decodes with
``numpy.frombuffer`` without a loop. A message's ``log_time`` and ``publish_time`` are the
timestamp of the batch's first frame; frames keep the order they were written in.

Payload of one message (version 1)::

    offset size  field
    0      4     magic b"BMCF"
    4      2     version (uint16) = 1
    6      2     header_size (uint16) = 32; columns start here
    8      4     n_frames (uint32)
    12     2     data_width (uint16): 8, or 64 if a frame of the batch is CAN FD > 8 bytes
    14     2     reserved (0)
    16     8     timestamp_min_ns (int64)
    24     8     timestamp_max_ns (int64)
    then, with no padding:
           8n    timestamp_ns   int64   ns since the Unix epoch
           4n    arbitration_id uint32  11- or 29-bit identifier
           n     flags          uint8   FLAG_* bits of acquisition.frames
           n     length         uint8   data length, bytes (0..8; CAN FD 0..64)
           n*w   data           uint8   payload, zero-padded to data_width w

The file explains itself: the channel's Schema record (name ``busmap.CanFrameBatch``,
encoding ``busmap-columnar/1``; MCAP permits custom schema and message encodings) holds a
JSON document, :data:`SCHEMA_JSON`, that describes this layout field by field, with
dtypes, flag bits and units. Metadata records named ``busmap.recording`` say which buses,
bitrates, vehicle, busmap version and DBC were used.

Reading never loads a whole file: the reader streams records (it does not need the
summary section, which a crashed logger never wrote), stops quietly where a file was cut
off and says so in a :class:`ReadReport`. A Chunk record cut in its compressed data still
gives back the records a streaming zstd / lz4 decompressor can decode from the bytes
before the cut (:class:`Salvage`: what was saved, what was lost). :func:`recover` rewrites
such a file with its summary and index.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable, Iterator, Sequence

import numpy as np
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Message, Metadata, Schema
from mcap.data_stream import ReadDataStream
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from acquisition import __version__
from acquisition.errors import InputError
from acquisition.frames import (
    CLASSIC_WIDTH, FD_WIDTH, FLAG_BRS, FLAG_ERROR, FLAG_ESI, FLAG_EXTENDED, FLAG_FD,
    FLAG_REMOTE, FLAG_TX, FrameBatch,
)

SCHEMA_NAME = "busmap.CanFrameBatch"
SCHEMA_ENCODING = "busmap-columnar/1"
MESSAGE_ENCODING = "busmap-columnar/1"
METADATA_NAME = "busmap.recording"
TOPIC_PREFIX = "/can/"
PAYLOAD_MAGIC = b"BMCF"
PAYLOAD_VERSION = 1
_HEADER = struct.Struct("<4sHHIHHqq")
HEADER_SIZE = _HEADER.size  # 32
#: bytes per frame besides the data column: timestamp 8 + id 4 + flags 1 + length 1
_FIXED_BYTES = 14
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_LEN = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
#: Chunk record fields before its compression string (MCAP spec, Chunk op 0x06):
#: message_start_time, message_end_time, uncompressed_size, uncompressed_crc
_CHUNK_HEAD = struct.Struct("<QQQI")
#: frames per batch yielded by the reader (messages are merged up to about this many)
READ_BATCH_FRAMES = 1 << 18

SCHEMA_JSON: dict = {
    "name": SCHEMA_NAME,
    "encoding": SCHEMA_ENCODING,
    "description": "A batch of raw CAN / CAN FD frames of one bus, columnar, little-endian. "
                   "Columns follow the header back to back (no padding), each n_frames long.",
    "byte_order": "little",
    "header": {
        "size_field": "header_size",
        "fields": [
            {"name": "magic", "offset": 0, "dtype": "S4", "value": PAYLOAD_MAGIC.decode()},
            {"name": "version", "offset": 4, "dtype": "<u2", "value": PAYLOAD_VERSION},
            {"name": "header_size", "offset": 6, "dtype": "<u2", "unit": "bytes",
             "description": "offset of the first column"},
            {"name": "n_frames", "offset": 8, "dtype": "<u4"},
            {"name": "data_width", "offset": 12, "dtype": "<u2", "unit": "bytes",
             "values": [CLASSIC_WIDTH, FD_WIDTH],
             "description": "64 if a frame of the batch has more than 8 data bytes, else 8"},
            {"name": "reserved", "offset": 14, "dtype": "<u2", "value": 0},
            {"name": "timestamp_min_ns", "offset": 16, "dtype": "<i8", "unit": "ns"},
            {"name": "timestamp_max_ns", "offset": 24, "dtype": "<i8", "unit": "ns"},
        ],
    },
    "columns": [
        {"name": "timestamp_ns", "dtype": "<i8", "shape": ["n_frames"], "unit": "ns",
         "description": "receive time since the Unix epoch (or since the log's start where "
                        "the source had no absolute time)"},
        {"name": "arbitration_id", "dtype": "<u4", "shape": ["n_frames"],
         "description": "11-bit or 29-bit identifier (see flag extended); J1939 (SAE "
                        "J1939-21) packs priority, PGN and source address into 29 bits"},
        {"name": "flags", "dtype": "u1", "shape": ["n_frames"],
         "bits": {
             "extended": {"mask": FLAG_EXTENDED, "description": "29-bit identifier"},
             "remote": {"mask": FLAG_REMOTE, "description": "remote transmission request"},
             "error": {"mask": FLAG_ERROR, "description": "error frame"},
             "fd": {"mask": FLAG_FD, "description": "CAN FD frame"},
             "brs": {"mask": FLAG_BRS, "description": "CAN FD bit rate switch"},
             "esi": {"mask": FLAG_ESI, "description": "CAN FD error state indicator"},
             "tx": {"mask": FLAG_TX, "description": "sent by the logging node (not received)"},
         }},
        {"name": "length", "dtype": "u1", "shape": ["n_frames"], "unit": "bytes",
         "description": "data length (0..8; CAN FD 0..64)"},
        {"name": "data", "dtype": "u1", "shape": ["n_frames", "data_width"], "unit": "bytes",
         "description": "payload, row-major, bytes past length are padding"},
    ],
}
SCHEMA_DATA = json.dumps(SCHEMA_JSON, indent=1).encode()

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE, "": CompressionType.NONE}


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file, e.g. the DBC for the ``dbc_sha256`` metadata key."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def encode_payload(ts: np.ndarray, ids: np.ndarray, flags: np.ndarray, length: np.ndarray,
                   data: np.ndarray) -> np.ndarray:
    """One batch's payload (uint8 array) in the version-1 layout; ``data`` (n, >=width)."""
    n = ts.shape[0]
    width = FD_WIDTH if n and int(length.max()) > CLASSIC_WIDTH else CLASSIC_WIDTH
    out = np.empty(HEADER_SIZE + n * (_FIXED_BYTES + width), np.uint8)
    tmin, tmax = (int(ts.min()), int(ts.max())) if n else (0, 0)
    out[:HEADER_SIZE] = np.frombuffer(_HEADER.pack(PAYLOAD_MAGIC, PAYLOAD_VERSION, HEADER_SIZE,
                                                   n, width, 0, tmin, tmax), np.uint8)
    pos = HEADER_SIZE
    for col, dtype in ((ts, "<i8"), (ids, "<u4"), (flags, "u1"), (length, "u1")):
        size = n * np.dtype(dtype).itemsize
        out[pos:pos + size].view(dtype)[:] = col
        pos += size
    out[pos:].reshape(n, width)[:] = data[:, :width]
    return out


@dataclass
class _Piece:
    """One decoded MCAP message: where its columns are, not yet copied."""
    buf: bytes
    offset: int
    n: int
    width: int
    tmin: int
    tmax: int
    bus: int


def decode_header(buf, offset: int, size: int, where: str) -> tuple[int, int, int, int]:
    """(n_frames, data_width, tmin, tmax) of a payload, checked against its size.

    ``where`` names the message for the error (raised as ``ValueError``)."""
    if size < HEADER_SIZE:
        raise ValueError(f"{where}: payload of {size} bytes is shorter than the header")
    magic, version, hsize, n, width, _, tmin, tmax = _HEADER.unpack_from(buf, offset)
    if magic != PAYLOAD_MAGIC:
        raise ValueError(f"{where}: bad payload magic {magic!r}, expected {PAYLOAD_MAGIC!r}")
    if version != PAYLOAD_VERSION or hsize < HEADER_SIZE:
        raise ValueError(f"{where}: payload version {version} (header {hsize} bytes) is not "
                         f"supported; this busmap reads version {PAYLOAD_VERSION}")
    if width not in (CLASSIC_WIDTH, FD_WIDTH):
        raise ValueError(f"{where}: data width {width}, expected 8 or 64")
    if size != hsize + n * (_FIXED_BYTES + width):
        raise ValueError(f"{where}: payload of {size} bytes does not hold {n} frames of "
                         f"width {width}")
    return n, width, tmin, tmax


# ----------------------------------------------------------------------------- writer

class McapFrameWriter:
    """Writes :class:`FrameBatch` es to an MCAP recording, in batches per bus.

    Parameters
    ----------
    path : file path or binary stream (a stream is not closed).
    metadata : extra ``busmap.recording`` keys (e.g. ``vehicle``, ``dbc_sha256``); they win
        over the defaults (``busmap_version``, ``created_utc``, ``buses``,
        ``bitrate_bps.<bus>``).
    compression : ``"zstd"`` (default), ``"lz4"`` or ``"none"``, per MCAP chunk.
    chunk_size : uncompressed bytes per chunk (~4 MiB; :meth:`flush` ends a chunk earlier).
    bitrates : bit/s per bus name, stored in the channel and recording metadata.
    batch_frames : at most this many frames per MCAP message. Frames are buffered per bus
        across :meth:`write` calls until a batch is full, or :meth:`flush` / :meth:`close`.
    """

    def __init__(self, path: str | os.PathLike | IO[bytes], *, metadata: dict[str, str] | None = None,
                 compression: str = "zstd", chunk_size: int = 4 * 1024 * 1024,
                 bitrates: dict[str, int] | None = None, batch_frames: int = 4096) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of zstd, lz4, none, not {compression!r}")
        if batch_frames < 1:
            raise ValueError("batch_frames must be at least 1")
        self.path = None if hasattr(path, "write") else str(path)
        self._stream = open(path, "wb") if self.path is not None else path
        self._writer = Writer(self._stream, chunk_size=chunk_size,
                              compression=_COMPRESSION[compression])
        self._writer.start(profile="", library=f"busmap/{__version__}")
        self._schema_id = self._writer.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, SCHEMA_DATA)
        self.bitrates = {str(k): int(v) for k, v in (bitrates or {}).items()}
        self.batch_frames = int(batch_frames)
        self._channels: dict[str, int] = {}
        self._pending: dict[str, list[tuple]] = {}
        self._pending_n: dict[str, int] = {}
        self.frames_written = 0  # frames handed to MCAP messages (not counting buffered ones)
        self.batches_written = 0
        self._closed = False
        self.add_metadata(METADATA_NAME, {**self._default_metadata(), **(metadata or {})})

    def _default_metadata(self) -> dict[str, str]:
        now = _dt.datetime.now(_dt.timezone.utc)
        meta = {"busmap_version": __version__,
                "created_utc": now.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
                "frame_schema": f"{SCHEMA_NAME} ({SCHEMA_ENCODING})"}
        if self.bitrates:
            meta["buses"] = ",".join(self.bitrates)
            meta.update({f"bitrate_bps.{bus}": str(b) for bus, b in self.bitrates.items()})
        return meta

    def __enter__(self) -> "McapFrameWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def frames_buffered(self) -> int:
        return sum(self._pending_n.values())

    def file_size(self) -> int:
        """Bytes in the file so far (the open chunk and buffered frames not included)."""
        return self._stream.tell()

    def add_metadata(self, name: str, data: dict) -> None:
        """An MCAP Metadata record ``name`` with string keys and values (others go through str)."""
        self._check_open()
        self._writer.add_metadata(str(name), {str(k): str(v) for k, v in data.items()})

    def write(self, batch: FrameBatch) -> None:
        """Add frames (any buses); they keep their order within each bus."""
        self._check_open()
        n = len(batch)
        if n == 0:
            return
        if int(batch.length.max()) > min(batch.width, FD_WIDTH):
            raise ValueError(f"a frame claims {int(batch.length.max())} data bytes but the batch "
                             f"holds {batch.width} per frame (CAN FD has at most 64)")
        if int(batch.bus.min()) < 0 or int(batch.bus.max()) >= len(batch.buses):
            raise ValueError(f"bus index out of range for buses {batch.buses}")
        if batch.width not in (CLASSIC_WIDTH, FD_WIDTH):
            batch = batch.with_width(FD_WIDTH if batch.width > CLASSIC_WIDTH else CLASSIC_WIDTH)
        cols = (batch.timestamp_ns, batch.arbitration_id, batch.flags, batch.length, batch.data)
        if batch.bus[0] == batch.bus[-1] and (batch.bus == batch.bus[0]).all():
            self._append(batch.buses[int(batch.bus[0])], cols)
            return
        order = np.argsort(batch.bus, kind="stable")  # keeps time order within a bus
        sorted_bus = batch.bus[order]
        cols = tuple(c[order] for c in cols)
        edges = np.flatnonzero(np.diff(sorted_bus)) + 1
        for lo, hi in zip(np.r_[0, edges], np.r_[edges, n]):
            self._append(batch.buses[int(sorted_bus[lo])], tuple(c[lo:hi] for c in cols))

    def _append(self, bus: str, cols: tuple) -> None:
        n = cols[0].shape[0]
        have = self._pending_n.get(bus, 0)
        if have + n < self.batch_frames:
            self._pending.setdefault(bus, []).append(tuple(np.array(c) for c in cols))
            self._pending_n[bus] = have + n
            return
        start = 0
        if have:
            start = self.batch_frames - have
            self._pending[bus].append(tuple(c[:start] for c in cols))
            self._emit_pending(bus)
        full_end = start + (n - start) // self.batch_frames * self.batch_frames
        for lo in range(start, full_end, self.batch_frames):
            self._emit(bus, tuple(c[lo:lo + self.batch_frames] for c in cols))
        if full_end < n:
            self._pending[bus] = [tuple(np.array(c[full_end:]) for c in cols)]
            self._pending_n[bus] = n - full_end

    def _emit_pending(self, bus: str) -> None:
        pieces = self._pending.pop(bus, [])
        self._pending_n.pop(bus, None)
        if not pieces:
            return
        width = max(p[4].shape[1] for p in pieces)
        cols = tuple(np.concatenate([p[i] for p in pieces]) for i in range(4))
        data = np.zeros((cols[0].shape[0], width), np.uint8)
        pos = 0
        for p in pieces:
            data[pos:pos + p[4].shape[0], :p[4].shape[1]] = p[4]
            pos += p[4].shape[0]
        self._emit(bus, cols + (data,))

    def _emit(self, bus: str, cols: tuple) -> None:
        channel_id = self._channels.get(bus)
        if channel_id is None:
            channel_id = self._register_channel(bus)
        payload = encode_payload(*cols)
        t0 = int(cols[0][0])
        self._writer.add_message(channel_id, log_time=t0, publish_time=t0,
                                 data=payload.data, sequence=self.batches_written & 0xFFFFFFFF)
        self.frames_written += cols[0].shape[0]
        self.batches_written += 1

    def _register_channel(self, bus: str) -> int:
        meta = {"bus": bus}
        if bus in self.bitrates:
            meta["bitrate_bps"] = str(self.bitrates[bus])
        channel_id = self._writer.register_channel(TOPIC_PREFIX + bus, MESSAGE_ENCODING,
                                                   self._schema_id, meta)
        self._channels[bus] = channel_id
        return channel_id

    def flush(self, *, fsync: bool = False) -> None:
        """Write buffered frames and end the open chunk, so a crash loses only what comes
        after. ``fsync`` also asks the OS to put it on the disk (survives power loss)."""
        self._check_open()
        for bus in list(self._pending):
            self._emit_pending(bus)
        self._writer.flush()
        if fsync and hasattr(self._stream, "fileno"):
            os.fsync(self._stream.fileno())

    def close(self) -> None:
        """Write what is buffered, the summary and the index; close a file we opened."""
        if self._closed:
            return
        for bus in list(self._pending):
            self._emit_pending(bus)
        self._writer.finish()
        self._closed = True
        if self.path is not None:
            self._stream.close()
        else:
            self._stream.flush()

    def abandon(self) -> None:
        """Close the file without the summary (disk full, failing medium): what reached the
        file stays readable up to the last complete chunk, as after a crash."""
        if self._closed:
            return
        self._closed = True
        if self.path is not None:
            self._stream.close()

    # -- channels that are not CAN frames (statistics, GPS, ...) --------------------------
    def register_json_channel(self, topic: str, schema_name: str, schema: dict,
                              metadata: dict[str, str] | None = None) -> int:
        """A JSON channel (MCAP's ``json`` encoding with a ``jsonschema``) beside the frames.

        busmap's frame reader skips such channels and counts them as ignored messages."""
        self._check_open()
        schema_id = self._writer.register_schema(schema_name, "jsonschema",
                                                 json.dumps(schema).encode())
        return self._writer.register_channel(topic, "json", schema_id, dict(metadata or {}))

    def write_json(self, channel_id: int, log_time_ns: int, obj) -> None:
        """One message on a channel from :meth:`register_json_channel`."""
        self._check_open()
        t = int(log_time_ns)
        self._writer.add_message(channel_id, log_time=t, publish_time=t,
                                 data=json.dumps(obj, separators=(",", ":")).encode())

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("McapFrameWriter is closed")


# ----------------------------------------------------------------------------- reader

@dataclass
class ReadReport:
    """What a read got and what it could not get, per file.

    ``frames`` are frames yielded (after filters), ``frames_filtered`` those read but
    outside the filters, ``batches`` MCAP messages of frames decoded. A file in
    ``truncated_files`` ended early (a logger that did not close it): everything up to the
    cut was read; ``bytes_unread[file]`` bytes of a partial record after it were not, and
    ``lost[file]`` says what they were. ``ignored_messages[file]`` counts messages of
    channels that are not busmap frames (e.g. other sensors). ``salvaged[file]`` says what
    came back from a chunk cut in its compressed data (:class:`Salvage`); those frames are
    in ``frames`` and ``batches`` too.
    """

    files: list[str] = field(default_factory=list)
    frames: int = 0
    batches: int = 0
    frames_filtered: int = 0
    truncated_files: list[str] = field(default_factory=list)
    bytes_unread: dict[str, int] = field(default_factory=dict)
    lost: dict[str, str] = field(default_factory=dict)
    ignored_messages: dict[str, int] = field(default_factory=dict)
    frames_per_file: dict[str, int] = field(default_factory=dict)
    salvaged: dict[str, Salvage] = field(default_factory=dict)

    def _truncated(self, path: str, unread: int, note: str) -> None:
        if path not in self.truncated_files:
            self.truncated_files.append(path)
        self.bytes_unread[path] = unread
        self.lost[path] = note


@dataclass
class Salvage:
    """What a file's last, cut Chunk record (MCAP spec, op 0x06) gave back.

    The chunk header (times, uncompressed size and CRC, compression, length of the
    compressed records) comes before the compressed bytes, so it survives a cut in them.
    zstd and lz4 frames decode front to back block by block (RFC 8878 §3.1.1.2; LZ4 Frame
    Format 1.6.x, "Data Blocks"), so a streaming decompressor gives the uncompressed prefix
    of every whole block before the cut; the whole records in that prefix are read. The
    chunk's CRC covers all of its uncompressed data and cannot be checked on a prefix.

    ``messages``: whole MCAP messages saved (any channel); ``batches`` / ``frames``: busmap
    batches among them and their frames. ``partial_message``: a message was cut in the
    middle and is lost; ``partial_message_frames``: its frames, from its batch header when
    the header was decoded (else ``None``: unknown). Records after it in the chunk
    (``uncompressed_bytes_lost``) and any record after the chunk cannot be counted.
    """

    chunk_offset: int
    compression: str
    compressed_bytes: int
    compressed_bytes_declared: int
    uncompressed_bytes: int = 0
    uncompressed_size: int = 0
    messages: int = 0
    batches: int = 0
    frames: int = 0
    partial_message: bool = False
    partial_message_frames: int | None = None
    crc_checked: bool = False
    error: str = ""

    @property
    def uncompressed_bytes_lost(self) -> int:
        return max(self.uncompressed_size - self.uncompressed_bytes, 0)

    def as_dict(self) -> dict:
        return {**{k: getattr(self, k) for k in self.__dataclass_fields__},
                "uncompressed_bytes_lost": self.uncompressed_bytes_lost, "text": self.text()}

    def text(self) -> str:
        """One line for a terminal or a report."""
        what = (f"salvaged {self.frames:,} frames in {self.batches:,} batches from the cut "
                f"chunk at byte {self.chunk_offset} ({self.compression or 'uncompressed'}, "
                f"{self.compressed_bytes:,} of {self.compressed_bytes_declared:,} bytes present, "
                f"{self.uncompressed_bytes:,} of {self.uncompressed_size:,} decoded; its CRC "
                f"cannot be checked)")
        if self.partial_message:
            n = self.partial_message_frames
            what += (f"; lost: a batch cut in the middle ({n:,} frames)" if n is not None
                     else "; lost: a message cut in the middle (frames unknown)")
        if self.uncompressed_bytes_lost:
            what += f", {self.uncompressed_bytes_lost:,} uncompressed bytes of the chunk"
        return what + (f"; {self.error}" if self.error else "")


def _at_eof(f) -> bool:
    try:
        return f.read(1) == b""
    except OSError:
        return False


def _decompress(chunk: Chunk, path: str, offset: int, validate_crc: bool) -> bytes:
    try:
        if chunk.compression == "zstd":
            import zstandard
            data = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame
            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise ValueError(f"unsupported compression {chunk.compression!r}")
    except Exception as err:  # zstd / lz4 raise their own error types
        raise InputError(f"MCAP chunk at byte {offset} does not decompress: {err}", path=path) from err
    if len(data) != chunk.uncompressed_size or (
            validate_crc and chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc):
        raise InputError(f"MCAP chunk at byte {offset} is corrupt (size or CRC mismatch)", path=path)
    return data


def _parse_record(opcode: int, buf: memoryview):
    stream = ReadDataStream(io.BytesIO(buf))
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    return None


def _chunk_records(data: bytes, path: str, offset: int,
                   salvage: Salvage | None = None) -> Iterator[tuple]:
    """Records inside a chunk; messages as ``("msg", channel_id, log_time, buf, off, size)``
    so payloads are decoded in place, never copied. With ``salvage`` (``data`` is the
    decoded prefix of a cut chunk) a record cut at the end is counted there, not an error."""
    pos, end = 0, len(data)
    view = memoryview(data)
    while pos < end:
        whole = pos + 9 <= end and pos + 9 + _OP_LEN.unpack_from(data, pos)[1] <= end
        if not whole:
            if salvage is None:
                raise InputError(f"MCAP chunk at byte {offset} ends inside a record", path=path)
            _note_partial(data, pos, salvage)
            return
        opcode, length = _OP_LEN.unpack_from(data, pos)
        body, pos = pos + 9, pos + 9 + length
        if opcode == Opcode.MESSAGE:
            if salvage is not None:
                salvage.messages += 1
            channel_id, _, log_time, _ = _MSG_HEAD.unpack_from(data, body)
            yield ("msg", channel_id, log_time, data, body + 22, length - 22)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            yield ("rec", _parse_record(opcode, view[body:pos]))


def _note_partial(data: bytes, pos: int, salvage: Salvage) -> None:
    """A record cut at the end of a salvaged prefix: a message's frames are known when its
    batch header made it (the count is in the header, so it needs no further bytes)."""
    if data[pos] != Opcode.MESSAGE:
        return
    salvage.partial_message = True
    head = pos + 9 + _MSG_HEAD.size
    if head + HEADER_SIZE <= len(data) and data[head:head + 4] == PAYLOAD_MAGIC:
        salvage.partial_message_frames = _HEADER.unpack_from(data, head)[3]


def _decompress_prefix(compression: str, data: bytes, limit: int) -> bytes:
    """The uncompressed prefix a streaming decompressor gets from the first bytes of a
    chunk's compressed records (at most ``limit`` bytes, the chunk's declared size)."""
    if compression == "zstd":
        import zstandard
        out = zstandard.ZstdDecompressor().decompressobj().decompress(data)
    elif compression == "lz4":
        import lz4.frame
        out = lz4.frame.LZ4FrameDecompressor().decompress(data)
    elif compression == "":
        out = data
    else:
        raise ValueError(f"unsupported compression {compression!r}")
    return out[:limit]


def _cut_chunk(rest: bytes, offset: int) -> tuple[Salvage, bytes] | None:
    """The header and present compressed bytes of a Chunk record cut at the end of the
    file (``rest``: the file from the record's opcode on); None if the cut is in the header."""
    head = 9 + _CHUNK_HEAD.size
    if len(rest) < head + 4 or rest[0] != Opcode.CHUNK:
        return None
    _, _, uncompressed_size, _ = _CHUNK_HEAD.unpack_from(rest, 9)
    (name_len,) = struct.unpack_from("<I", rest, head)
    data_at = head + 4 + name_len + 8
    if len(rest) < data_at:
        return None
    compression = rest[head + 4:head + 4 + name_len].decode("utf-8", "replace")
    (declared,) = struct.unpack_from("<Q", rest, data_at - 8)
    data = rest[data_at:data_at + declared]
    return Salvage(offset, compression, len(data), declared,
                   uncompressed_size=uncompressed_size), data


class _FileScan:
    """Streams one file's records, tolerant of a cut-off end (see :class:`ReadReport`)."""

    def __init__(self, path: str, report: ReadReport, *, validate_crcs: bool = True,
                 decompress: bool = True) -> None:
        self.path, self.report = path, report
        self.validate_crcs, self.decompress = validate_crcs, decompress
        self.data_complete = False  # DataEnd seen: every message of the file was read
        self.salvage: Salvage | None = None  # set while records of a cut chunk are yielded

    def count_batch(self, n: int) -> None:
        """A busmap batch of ``n`` frames was read (from a salvaged chunk or not)."""
        self.report.batches += 1
        if self.salvage is not None:
            self.salvage.batches += 1
            self.salvage.frames += n

    def records(self) -> Iterator[tuple]:
        """``("rec", record)`` and ``("msg", channel_id, log_time, buf, offset, size)``."""
        try:
            f = open(self.path, "rb")
        except OSError as err:
            raise InputError(f"cannot open: {err.strerror}", path=self.path) from err
        with f:
            head = f.read(len(_MCAP_MAGIC))
            if head != _MCAP_MAGIC:
                if _MCAP_MAGIC.startswith(head):
                    self.report._truncated(self.path, len(head), "cut inside the MCAP magic: no data")
                    return
                raise InputError("not an MCAP file (it does not start with the MCAP magic)",
                                 path=self.path)
            yield from self._records(f)

    def _records(self, f) -> Iterator[tuple]:
        good_end = f.tell()
        it = StreamReader(f, skip_magic=True, emit_chunks=True).records
        while True:
            try:
                record = next(it)
            except StopIteration:
                return
            except (McapError, struct.error, UnicodeDecodeError, ValueError, MemoryError) as err:
                if not _at_eof(f):
                    raise InputError(f"corrupt MCAP record at byte {good_end}: {err}",
                                     path=self.path) from err
                self._note_cut(f, good_end)
                if self.decompress:
                    yield from self._salvage(f, good_end)
                return
            offset, good_end = good_end, f.tell()
            if isinstance(record, Chunk):
                if self.decompress:
                    yield from _chunk_records(_decompress(record, self.path, offset,
                                                          self.validate_crcs), self.path, offset)
                else:
                    yield ("chunk", record)
            elif isinstance(record, Message):
                yield ("msg", record.channel_id, record.log_time, record.data, 0, len(record.data))
            else:
                if isinstance(record, DataEnd):
                    self.data_complete = True
                yield ("rec", record)

    def _salvage(self, f, offset: int) -> Iterator[tuple]:
        """The whole records of a Chunk record cut in its compressed data (see :class:`Salvage`)."""
        f.seek(offset)
        if f.read(1) != bytes([Opcode.CHUNK]):
            return  # a cut summary, attachment, ...: nothing of it is frames
        f.seek(offset)
        found = _cut_chunk(f.read(), offset)
        if found is None:
            return
        salvage, data = found
        self.report.salvaged[self.path] = salvage
        try:
            prefix = _decompress_prefix(salvage.compression, data, salvage.uncompressed_size)
        except Exception as err:  # zstd / lz4 raise their own types on corrupt input
            salvage.error = f"its compressed bytes do not decode: {err}"
            return
        salvage.uncompressed_bytes = len(prefix)
        self.salvage = salvage
        try:
            yield from _chunk_records(prefix, self.path, offset, salvage)
        finally:
            self.salvage = None

    def _note_cut(self, f, good_end: int) -> None:
        size = f.seek(0, io.SEEK_END)
        f.seek(good_end)
        head = f.read(9)
        what = "the end of the file (no footer)"
        if len(head) >= 1:
            try:
                what = f"a partial {Opcode(head[0]).name} record"
            except ValueError:
                what = f"a partial record of unknown opcode {head[0]}"
            if len(head) == 9:
                what += f" (declared {_OP_LEN.unpack(head)[1]} bytes)"
        if self.data_complete:
            note = f"all data present; summary cut at byte {good_end}"
        else:
            note = f"cut at byte {good_end} of {size}: {what} and no summary"
        self.report._truncated(self.path, size - good_end, note)


def _bus_files(source) -> list[str]:
    path = Path(source)
    if path.is_dir():
        files = sorted(str(p) for p in path.iterdir() if p.suffix.lower() == ".mcap" and p.is_file())
        return sorted(files, key=lambda p: (_start_time_ns(p), Path(p).name))
    if not path.exists():
        raise InputError("no such file or folder", path=source)
    return [str(path)]


def _start_time_ns(path: str) -> float:
    """A file's first log time: from its statistics, or from its first message if the
    summary is missing (a crashed file); files without messages sort last."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None and summary.statistics and summary.statistics.message_count:
            return summary.statistics.message_start_time
    except Exception:  # no usable summary: fall back to streaming
        pass
    scan = _FileScan(path, ReadReport())
    for item in scan.records():
        if item[0] == "msg":
            return item[2]
    return float("inf")


class _Channels:
    """Which channels carry busmap frames, checked once per channel."""

    def __init__(self, path: str, bus_names: list[str], buses: set[str] | None) -> None:
        self.path, self.bus_names, self.buses = path, bus_names, buses
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.bus_of: dict[int, int | None] = {}  # channel id -> bus index, None: skip

    def add(self, record) -> None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
            self.bus_of.pop(record.id, None)

    def lookup(self, channel_id: int, index: int) -> int | None | bool:
        """Bus index, ``None`` (wanted busmap frames but filtered out) or ``False``
        (not a busmap channel)."""
        if channel_id in self.bus_of:
            return self.bus_of[channel_id]
        channel = self.channels.get(channel_id)
        if channel is None:
            raise InputError(f"MCAP message {index} is on channel {channel_id}, which was never "
                             f"defined", path=self.path)
        schema = self.schemas.get(channel.schema_id)
        ours = schema is not None and schema.name == SCHEMA_NAME
        if not ours:
            if channel.topic.startswith(TOPIC_PREFIX):
                got = "no schema" if schema is None else f"schema {schema.name!r}"
                raise InputError(f"channel {channel.topic} (MCAP message {index}) has {got}, "
                                 f"expected {SCHEMA_NAME!r}", path=self.path)
            self.bus_of[channel_id] = False
            return False
        if schema.encoding != SCHEMA_ENCODING or channel.message_encoding != MESSAGE_ENCODING:
            raise InputError(f"channel {channel.topic} (MCAP message {index}) has encoding "
                             f"{schema.encoding!r}/{channel.message_encoding!r}, expected "
                             f"{SCHEMA_ENCODING!r}", path=self.path)
        name = channel.metadata.get("bus") or channel.topic.removeprefix(TOPIC_PREFIX)
        if self.buses is not None and name not in self.buses:
            self.bus_of[channel_id] = None
            return None
        if name not in self.bus_names:
            self.bus_names.append(name)
        self.bus_of[channel_id] = self.bus_names.index(name)
        return self.bus_of[channel_id]


def _iter_pieces(path: str, report: ReadReport, bus_names: list[str], buses: set[str] | None,
                 validate_crcs: bool = True) -> Iterator[_Piece]:
    """Every busmap batch of one file as an undecoded :class:`_Piece`, in file order."""
    chans = _Channels(path, bus_names, buses)
    scan = _FileScan(path, report, validate_crcs=validate_crcs)
    index = -1
    ignored = 0
    for item in scan.records():
        if item[0] == "rec":
            chans.add(item[1])
            continue
        index += 1
        _, channel_id, log_time, buf, off, size = item
        bus = chans.lookup(channel_id, index)
        if bus is False:
            ignored += 1
            continue
        try:
            n, width, tmin, tmax = decode_header(buf, off, size, f"MCAP message {index}")
        except ValueError as err:
            raise InputError(f"{err} (channel {chans.channels[channel_id].topic})", path=path) from err
        scan.count_batch(n)
        if bus is not None:
            yield _Piece(buf, off, n, width, tmin, tmax, bus)
    if ignored:
        report.ignored_messages[path] = ignored


def _assemble(pieces: Sequence[_Piece], bus_names: list[str]) -> FrameBatch:
    """One writable batch from many pieces: each column copied once, straight from the
    decompressed chunks."""
    total = sum(p.n for p in pieces)
    width = max(p.width for p in pieces)
    ts = np.empty(total, np.int64)
    ids = np.empty(total, np.uint32)
    flags = np.empty(total, np.uint8)
    length = np.empty(total, np.uint8)
    data = np.empty((total, width), np.uint8)
    bus = np.empty(total, np.int16)
    pos = 0
    for p in pieces:
        n, end, o = p.n, pos + p.n, p.offset + HEADER_SIZE
        ts[pos:end] = np.frombuffer(p.buf, "<i8", n, o)
        ids[pos:end] = np.frombuffer(p.buf, "<u4", n, o + 8 * n)
        flags[pos:end] = np.frombuffer(p.buf, np.uint8, n, o + 12 * n)
        length[pos:end] = np.frombuffer(p.buf, np.uint8, n, o + 13 * n)
        block = np.frombuffer(p.buf, np.uint8, n * p.width, o + 14 * n).reshape(n, p.width)
        if p.width == width:
            data[pos:end] = block
        else:
            data[pos:end, :p.width] = block
            data[pos:end, p.width:] = 0
        bus[pos:end] = p.bus
        pos = end
    return FrameBatch(ts, ids, flags, length, data, bus, list(bus_names))


def iter_batches(source: str | os.PathLike, *, start_ns: int | None = None,
                 end_ns: int | None = None, buses: Iterable[str] | None = None,
                 ids: Iterable[int] | None = None, report: ReadReport | None = None,
                 validate_crcs: bool = True) -> Iterator[FrameBatch]:
    """Frames of a recording, or of a folder of rotated recordings (read in order of their
    start time, ties by name), streamed in batches of about 262k frames (bounded memory).

    Filters: ``start_ns <= timestamp_ns < end_ns`` (ns, the recording's time base),
    ``buses`` (names, e.g. ``{"can0"}``), ``ids`` (arbitration ids). Frames keep the
    file's order. A file cut off by a crash is read up to the cut and listed in
    ``report.truncated_files``; anything else wrong raises :class:`InputError`.
    """
    report = report if report is not None else ReadReport()
    bus_set = None if buses is None else {str(b) for b in buses}
    id_arr = None if ids is None else np.unique(np.fromiter(ids, np.int64)).astype(np.uint32)
    bus_names: list[str] = []
    for path in _bus_files(source):
        report.files.append(path)
        before = report.frames
        pending: list[_Piece] = []
        count = 0
        partial = False
        for piece in _iter_pieces(path, report, bus_names, bus_set, validate_crcs):
            if (start_ns is not None and piece.tmax < start_ns) or (
                    end_ns is not None and piece.tmin >= end_ns):
                report.frames_filtered += piece.n
                continue
            partial |= (start_ns is not None and piece.tmin < start_ns) or (
                end_ns is not None and piece.tmax >= end_ns)
            pending.append(piece)
            count += piece.n
            if count >= READ_BATCH_FRAMES:
                yield from _filtered(_assemble(pending, bus_names), partial, start_ns, end_ns, id_arr, report)
                pending, count, partial = [], 0, False
        if pending:
            yield from _filtered(_assemble(pending, bus_names), partial, start_ns, end_ns, id_arr, report)
        report.frames_per_file[path] = report.frames - before


def _filtered(batch: FrameBatch, partial: bool, start_ns, end_ns, id_arr, report: ReadReport):
    mask = None
    if partial:
        mask = np.ones(len(batch), bool)
        if start_ns is not None:
            mask &= batch.timestamp_ns >= start_ns
        if end_ns is not None:
            mask &= batch.timestamp_ns < end_ns
    if id_arr is not None:
        hit = np.isin(batch.arbitration_id, id_arr)
        mask = hit if mask is None else mask & hit
    if mask is not None and not mask.all():
        report.frames_filtered += len(batch) - int(mask.sum())
        batch = batch.take(mask)
    if len(batch):
        report.frames += len(batch)
        yield batch


def iter_frames_polars(source: str | os.PathLike, **filters) -> Iterator:
    """:func:`iter_batches` as polars DataFrames (:meth:`FrameBatch.to_polars`)."""
    for batch in iter_batches(source, **filters):
        yield batch.to_polars()


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """Metadata records of a recording by name (records of one name merged, later keys
    win). Uses the summary's index when the file has one, else streams the file."""
    path = str(path)
    out: dict[str, dict[str, str]] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            if reader.get_summary() is not None:
                for record in reader.iter_metadata():
                    out.setdefault(record.name, {}).update(record.metadata)
                return out
    except Exception:  # no summary (a crashed file) or not MCAP: the scan below says which
        out = {}
    for item in _FileScan(path, ReadReport(), decompress=False).records():
        if item[0] == "rec" and isinstance(item[1], Metadata):
            out.setdefault(item[1].name, {}).update(item[1].metadata)
    return out


def summarize(source: str | os.PathLike) -> dict:
    """Frames per bus, first/last frame time, batches, metadata (of the first file) and
    whether files were cut off, reading only batch headers."""
    report = ReadReport()
    bus_names: list[str] = []
    frames = {}
    t_lo, t_hi = None, None
    files = _bus_files(source)
    for path in files:
        report.files.append(path)
        for p in _iter_pieces(path, report, bus_names, None):
            frames[bus_names[p.bus]] = frames.get(bus_names[p.bus], 0) + p.n
            report.frames += p.n
            if p.n:
                t_lo = p.tmin if t_lo is None else min(t_lo, p.tmin)
                t_hi = p.tmax if t_hi is None else max(t_hi, p.tmax)
    return {
        "files": files,
        "frames": report.frames,
        "frames_per_bus": frames,
        "batches": report.batches,
        "start_ns": t_lo,
        "end_ns": t_hi,
        "metadata": read_metadata(files[0]) if files else {},
        "truncated": bool(report.truncated_files),
        "truncated_files": report.truncated_files,
        "bytes_unread": report.bytes_unread,
        "lost": report.lost,
        "salvaged": {name: sv.as_dict() for name, sv in report.salvaged.items()},
        "ignored_messages": report.ignored_messages,
    }


def recover(src: str | os.PathLike, dst: str | os.PathLike, *, compression: str = "zstd",
            chunk_size: int = 4 * 1024 * 1024) -> ReadReport:
    """Rewrite a recording (typically cut off by a crash) as a complete MCAP file with its
    summary and index. Every record read is copied as it is (schemas, channels, messages of
    any channel, metadata, attachments); busmap batches are checked on the way. The report
    says what could not be read from ``src``."""
    src, dst = str(src), str(dst)
    if Path(src).resolve() == Path(dst).resolve():
        raise InputError("recover needs a destination other than its source", path=src)
    if compression not in _COMPRESSION:
        raise ValueError(f"compression must be one of zstd, lz4, none, not {compression!r}")
    report = ReadReport(files=[src])
    chans = _Channels(src, [], None)
    schema_map: dict[int, int] = {0: 0}
    channel_map: dict[int, int] = {}
    index = -1
    with open(dst, "wb") as out:
        writer = Writer(out, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        writer.start(profile="", library=f"busmap/{__version__} recover")
        scan = _FileScan(src, report)
        for item in scan.records():
            if item[0] == "rec":
                _copy_record(writer, item[1], chans, schema_map, channel_map)
                continue
            index += 1
            _, channel_id, log_time, buf, off, size = item
            if chans.lookup(channel_id, index) is not False:
                try:
                    n = decode_header(buf, off, size, f"MCAP message {index}")[0]
                except ValueError as err:
                    raise InputError(str(err), path=src) from err
                report.frames += n
                scan.count_batch(n)
            else:
                report.ignored_messages[src] = report.ignored_messages.get(src, 0) + 1
            payload = memoryview(buf)[off:off + size]
            writer.add_message(channel_map[channel_id], log_time=log_time, publish_time=log_time,
                               data=payload, sequence=index & 0xFFFFFFFF)
        writer.finish()
    report.frames_per_file[src] = report.frames
    return report


def _copy_record(writer: Writer, record, chans: _Channels, schema_map: dict, channel_map: dict) -> None:
    chans.add(record)
    if isinstance(record, Schema) and record.id not in schema_map:
        schema_map[record.id] = writer.register_schema(record.name, record.encoding, record.data)
    elif isinstance(record, Channel) and record.id not in channel_map:
        channel_map[record.id] = writer.register_channel(
            record.topic, record.message_encoding, schema_map.get(record.schema_id, 0),
            dict(record.metadata))
    elif isinstance(record, Metadata):
        writer.add_metadata(record.name, dict(record.metadata))
    elif isinstance(record, Attachment):
        writer.add_attachment(record.create_time, record.log_time, record.name,
                              record.media_type, record.data)
