"""The in-vehicle logger behind ``busmap log``: CAN buses (and GPS) into rotated MCAP files.

Shape (one process, one core is enough for four saturated buses, see bench/bench_logger.py)::

    bus thread per channel ──► blocks of raw frames ──► bounded queue ──► writer (main thread)
    (recv only, no parsing)                              (drop = counted)   numpy conversion,
    gps thread ──► side queue ─────────────────────────────────────────►   McapFrameWriter,
                                                                            flush every second,
                                                                            stats, rotation

* Listen-only: buses are opened with ``receive_own_messages=False`` and their ``send`` is
  replaced by a method that raises, so no code path of the logger can transmit. SocketCAN
  cannot be put in listen-only mode from user space; the interface must be configured so
  with ``ip link set can0 type can bitrate 250000 listen-only on`` (docs/logger.md).
* Timestamps are the receive times the interface gives, never ``time.time()`` after the
  fact. For SocketCAN, python-can's ``capture_message`` (can/interfaces/socketcan/
  socketcan.py, python-can 4.6) reads the kernel's ``SO_TIMESTAMPNS`` control message that
  ``SocketcanBus.__init__`` enables; busmap's own SocketCAN reader reads the same control
  message on python-can's socket, keeping the nanoseconds exact. Other interfaces give
  their driver's (often hardware) timestamps through ``Message.timestamp``.
* Nothing is lost silently: frames dropped because the queue was full, error frames,
  bus-off / bus-error events and interface gaps are counted, written to the
  ``/busmap/stats`` channel once per ``stats_interval_s`` and in the file's summary.
* Crash safety: the MCAP chunk is ended (and fsync'ed) every ``flush_interval_s``, so a
  SIGKILL or a power cut loses at most that much; ``busmap recover`` adds the index back.
"""
from __future__ import annotations

import ctypes
import datetime as _dt
import errno
import json
import os
import queue
import select
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from acquisition import __version__
from acquisition.errors import BusmapError
from acquisition.frames import (CLASSIC_WIDTH, FD_WIDTH, FLAG_BRS, FLAG_ERROR, FLAG_ESI,
                                FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE, FLAG_TX, FrameBatch)
from acquisition.mcap_format import McapFrameWriter

# --- Linux SocketCAN constants (include/uapi/linux/can.h, can/error.h) -----------------
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x000007FF
CAN_MTU = 16                 # sizeof(struct can_frame)
CANFD_MTU = 72               # sizeof(struct canfd_frame)
CANFD_BRS = 0x01
CANFD_ESI = 0x02
#: error classes in the id of an error frame (linux/can/error.h)
CAN_ERR_CRTL = 0x00000004    # controller problems (details in data[1])
CAN_ERR_PROT = 0x00000008    # protocol violations
CAN_ERR_BUSOFF = 0x00000040  # bus off
CAN_ERR_BUSERROR = 0x00000080
CAN_ERR_RESTARTED = 0x00000100
#: struct timespec as the kernel gives it in SO_TIMESTAMPNS (two native longs)
_TIMESPEC = np.dtype([("sec", "=i8"), ("nsec", "=i8")])
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
#: SO_RXQ_OVFL (socket(7)): the kernel puts the socket's cumulative count of frames it
#: dropped because the receive queue was full into every received message's ancillary data.
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_ANC_SIZE = (socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)) if hasattr(socket, "CMSG_SPACE") else 64
#: canfd_frame / can_frame as numpy sees them (can_frame padded to 72 bytes when mixed)
_FRAME_DTYPE = {w: np.dtype([("can_id", "=u4"), ("len", "u1"), ("fdflags", "u1"),
                             ("res", "u1", 2), ("data", "u1", w)]) for w in (8, 64)}

STATS_TOPIC = "/busmap/stats"
GPS_TOPIC = "/gps/nmea"
SUMMARY_NAME = "busmap.logger_summary"
GAP_NAME_PREFIX = "busmap.gap."

#: what Message.timestamp is, per python-can interface (python-can 4.6 sources/docs)
TIME_SOURCES = {
    "socketcan": "kernel receive time (SO_TIMESTAMPNS, CLOCK_REALTIME)",
    "virtual": "python-can virtual bus: time.time() of the in-process sender",
    "pcan": "PCAN driver hardware timestamp, offset to system time by python-can",
    "kvaser": "Kvaser hardware timestamp, offset to system time by python-can",
    "vector": "Vector XL driver hardware timestamp, offset to system time by python-can",
    "slcan": "host receive time (time.time() in python-can's slcan reader)",
}


# ----------------------------------------------------------------------------- settings
@dataclass
class LoggerConfig:
    """What ``busmap log`` does; defaults come from pipeline.toml ``[logger]`` (see
    :meth:`from_settings`), the command line overrides them. Times in seconds."""

    interface: str
    channels: list[str]
    output_dir: Path
    vehicle: str
    bitrate_bps: int | None = None
    rotate_bytes: int = 256 << 20
    rotate_s: float = 3600.0
    flush_interval_s: float = 0.5
    fsync: bool = True
    block_frames: int = 2048
    handoff_s: float = 0.1
    queue_blocks: int = 256
    recv_timeout_s: float = 0.05
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 10.0
    stats_interval_s: float = 1.0
    side_queue_items: int = 10000
    compression: str = "zstd"
    batch_frames: int = 1000
    fast_socketcan: bool = True
    bus_options: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)

    @classmethod
    def from_settings(cls, settings, **given) -> "LoggerConfig":
        """Config from a :class:`~acquisition.settings.Settings` plus the given keys."""
        sec = settings.section("logger")
        rec = settings.section("recording")
        keys = ("rotate_bytes", "rotate_s", "flush_interval_s", "fsync", "block_frames",
                "handoff_s", "queue_blocks", "recv_timeout_s", "reconnect_initial_s",
                "reconnect_max_s", "stats_interval_s", "side_queue_items", "fast_socketcan")
        missing = [k for k in keys if k not in sec]
        if missing:
            raise BusmapError(f"{settings.path}: [logger] is missing {', '.join(missing)}")
        values: dict[str, Any] = {k: sec[k] for k in keys}
        values.update(compression=rec["compression"], batch_frames=rec["batch_frames"],
                      bus_options=dict(sec.get("bus_options", {})))
        values.update({k: v for k, v in given.items() if v is not None})
        return cls(**values)


# ----------------------------------------------------------------------------- buses
def _refuse_send(*_args, **_kwargs):
    raise BusmapError("the logger is listen-only: it never transmits")


def open_bus(interface: str, channel: str, bitrate_bps: int | None = None, **options):
    """A python-can bus opened for listening only (``send`` raises).

    ``bitrate_bps`` is passed to interfaces that set it themselves; a SocketCAN
    interface's bitrate and listen-only mode are set by ``ip link`` (docs/logger.md)."""
    import can

    kwargs = dict(options)
    kwargs.update(interface=interface, channel=channel, receive_own_messages=False)
    if bitrate_bps and interface not in ("socketcan", "virtual"):
        kwargs["bitrate"] = int(bitrate_bps)
    bus = can.Bus(**kwargs)
    bus.send = _refuse_send  # belt and braces: no path of the logger may transmit
    return bus


def clock_sync_state() -> str:
    """Whether the kernel says the system clock is synchronised (adjtimex(2) state;
    chrony and gpsd-fed chrony set it), e.g. ``"synchronized"`` or ``"unsynchronized"``."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        buf = ctypes.create_string_buffer(512)  # struct timex is 208 bytes on x86-64; modes=0 reads
        state = libc.adjtimex(buf)
    except (OSError, AttributeError):
        return "unknown"
    # TIME_OK 0, INS 1, DEL 2, OOP 3, WAIT 4, ERROR 5 (= not synchronised), adjtimex(2)
    return {5: "unsynchronized"}.get(state, "synchronized" if 0 <= state <= 4 else "unknown")


def time_source(interface: str, fast_socketcan: bool) -> str:
    src = TIME_SOURCES.get(interface, f"python-can {interface} driver timestamps")
    if interface == "socketcan" and fast_socketcan:
        src += ", exact ns (busmap's reader)"
    return f"{src}; system clock {clock_sync_state()}"


# ----------------------------------------------------------------------------- counters
@dataclass
class BusCounters:
    """Per bus; written by its receive thread (frames, drops, gaps) and the writer (errors)."""

    name: str
    received: int = 0
    written: int = 0
    dropped: int = 0
    error_frames: int = 0
    bus_off: int = 0
    bus_error: int = 0
    controller_problems: int = 0
    restarted: int = 0
    reconnects: int = 0
    gap_since_ns: int | None = None
    gaps: list = field(default_factory=list)
    state: str | None = None
    last_error: str | None = None
    #: frames the kernel dropped before busmap could read them (SO_RXQ_OVFL), all sockets
    dropped_by_kernel: int = 0
    _kernel_base: int = 0
    _kernel_last: int = 0

    def note_kernel_drops(self, cumulative: int) -> None:
        """Take a socket's cumulative SO_RXQ_OVFL count; a smaller one means a new socket."""
        if cumulative < self._kernel_last:
            self._kernel_base += self._kernel_last
        self._kernel_last = cumulative
        self.dropped_by_kernel = self._kernel_base + cumulative

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "name" and not k.startswith("_")}


# ----------------------------------------------------------------------------- receiving
class Receiver(threading.Thread):
    """Reads one bus, hands blocks of frames to the writer, reopens a lost interface.

    The loop does as little as possible per frame: one ``recv`` and one list append. A block
    goes to ``out`` when it holds ``block_frames`` frames or is ``handoff_s`` old; when the
    queue is full the block is dropped and counted (``counters.dropped``)."""

    def __init__(self, index: int, cfg: LoggerConfig, out: queue.Queue, stop: threading.Event,
                 bus_factory: Callable, events: queue.Queue) -> None:
        super().__init__(name=f"busmap-rx-{cfg.channels[index]}", daemon=True)
        self.index, self.cfg, self.out, self.stop_event = index, cfg, out, stop
        self.bus_factory, self.events = bus_factory, events
        self.counters = BusCounters(cfg.channels[index])
        self.high_water = 0
        self.cpu_s = 0.0
        self.bus = None

    @property
    def channel(self) -> str:
        return self.cfg.channels[self.index]

    def run(self) -> None:
        t_cpu = time.thread_time()
        try:
            delay = self.cfg.reconnect_initial_s
            while not self.stop_event.is_set():
                bus, self.bus = (self.bus, None) if self.bus is not None else (self._open(), None)
                if bus is None:
                    self._wait(delay)
                    delay = min(delay * 2, self.cfg.reconnect_max_s)
                    continue
                delay = self.cfg.reconnect_initial_s
                self._end_gap()
                try:
                    self._read(bus)
                except Exception as err:  # noqa: BLE001 - an interface that fails is retried
                    if self.stop_event.is_set():
                        break
                    self._start_gap(err)
                finally:
                    self._close(bus)
            self._end_gap(closing=True)
        finally:
            self.cpu_s = time.thread_time() - t_cpu

    # -- bus life
    def _open(self):
        try:
            bus = self.bus_factory(self.cfg.interface, self.channel, self.cfg.bitrate_bps,
                                   **self.cfg.bus_options)
        except Exception as err:  # noqa: BLE001 - missing adapter: retried with backoff
            self._start_gap(err)
            return None
        return bus

    def open_first(self) -> None:
        """Open the bus before the threads start: a wrong channel name is the user's error
        (one line), not a gap to wait out."""
        try:
            self.bus = self.bus_factory(self.cfg.interface, self.channel, self.cfg.bitrate_bps,
                                        **self.cfg.bus_options)
        except Exception as err:  # noqa: BLE001 - python-can raises many kinds here
            raise BusmapError(f"cannot open {self.cfg.interface} channel {self.channel}: "
                              f"{type(err).__name__}: {err}") from None

    def _close(self, bus) -> None:
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001 - the interface is already gone
            pass

    def _wait(self, delay: float) -> None:
        self.stop_event.wait(delay)

    def _start_gap(self, err: BaseException) -> None:
        c = self.counters
        c.last_error = f"{type(err).__name__}: {err}"
        if c.gap_since_ns is None:
            c.gap_since_ns = time.time_ns()  # wall clock: when the gap began, not a frame time
            self.events.put(("gap_start", self.index, c.gap_since_ns, c.last_error))

    def _end_gap(self, closing: bool = False) -> None:
        c = self.counters
        if c.gap_since_ns is None:
            return
        gap = {"bus": self.channel, "start_ns": c.gap_since_ns, "end_ns": time.time_ns(),
               "error": c.last_error, "ended_by": "logger stop" if closing else "interface back"}
        gap["duration_s"] = (gap["end_ns"] - gap["start_ns"]) / 1e9
        c.gaps.append(gap)
        c.gap_since_ns = None
        if not closing:
            c.reconnects += 1
        self.events.put(("gap_end", self.index, gap))

    # -- reading
    def _read(self, bus) -> None:
        sock = getattr(bus, "socket", None)
        if (self.cfg.fast_socketcan and self.cfg.interface == "socketcan"
                and isinstance(sock, socket.socket)):
            self._read_raw(sock)
        else:
            self._read_messages(bus)

    def _handoff(self, kind: str, block: list) -> None:
        if not block:
            return
        self.counters.received += len(block)
        try:
            self.out.put_nowait((self.index, kind, block))
        except queue.Full:
            self.counters.dropped += len(block)  # reported in stats and summary, never silent
            return
        depth = self.out.qsize()
        if depth > self.high_water:
            self.high_water = depth

    def _read_messages(self, bus) -> None:
        """Any python-can interface: ``recv`` per frame, Message objects handed over as they are."""
        recv, stop, timeout = _receiver_of(bus), self.stop_event.is_set, self.cfg.recv_timeout_s
        limit, handoff_s, clock = self.cfg.block_frames, self.cfg.handoff_s, time.monotonic
        block: list = []
        append = block.append
        due = clock() + handoff_s
        try:
            while not stop():
                msg = recv(timeout)
                if msg is not None:
                    append(msg)
                    if len(block) < limit and clock() < due:
                        continue
                elif clock() < due:
                    continue
                self._handoff("msg", block)
                block = []
                append = block.append
                due = clock() + handoff_s
                self._poll_state(bus)
            # stopping: what the interface already holds was received before the stop
            while len(block) < 64 * limit:
                msg = recv(0)
                if msg is None:
                    break
                append(msg)
        finally:
            self._handoff("msg", block)

    def _read_raw(self, sock: socket.socket) -> None:
        """SocketCAN: drain python-can's socket with ``recvmsg`` until it would block, keeping
        the raw ``can_frame`` bytes and the kernel's SO_TIMESTAMPNS (parsed in bulk later)."""
        recvmsg, stop, timeout = sock.recvmsg, self.stop_event.is_set, self.cfg.recv_timeout_s
        limit, handoff_s, clock = self.cfg.block_frames, self.cfg.handoff_s, time.monotonic
        flags = socket.MSG_DONTWAIT
        try:  # so that frames lost in the kernel's queue are counted, not silent
            sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
        except OSError:
            pass
        block: list = []
        append = block.append
        due = clock() + handoff_s
        try:
            while not stop():
                if select.select([sock], [], [], timeout)[0]:
                    while len(block) < limit:
                        try:
                            append(recvmsg(CANFD_MTU, _ANC_SIZE, flags))
                        except BlockingIOError:
                            break
                if len(block) >= limit or clock() >= due:
                    self._handoff("raw", block)
                    block = []
                    append = block.append
                    due = clock() + handoff_s
            while len(block) < 64 * limit:  # stopping: drain what the socket already holds
                try:
                    append(recvmsg(CANFD_MTU, _ANC_SIZE, flags))
                except BlockingIOError:
                    break
        finally:
            self._handoff("raw", block)

    def _poll_state(self, bus) -> None:
        """python-can's BusState where the interface reports it (pcan, kvaser, ...)."""
        try:
            state = bus.state
        except Exception:  # noqa: BLE001 - NotImplementedError on most interfaces
            return
        self.counters.state = getattr(state, "name", str(state))


def _receiver_of(bus) -> Callable:
    """``bus.recv``, or, when no filters are set, python-can's ``_recv_internal`` without the
    ``BusABC.recv`` wrapper (two clock reads, a filter check and a logging call per frame:
    about a third of the per-frame cost on the virtual bus)."""
    inner = getattr(bus, "_recv_internal", None)
    if inner is None or getattr(bus, "filters", None) or type(bus).recv is not _busabc_recv():
        return bus.recv

    def recv(timeout):
        return inner(timeout)[0]
    return recv


def _busabc_recv():
    import can
    return can.BusABC.recv


# ----------------------------------------------------------------------------- conversion
def messages_to_batch(msgs: list, bus: int, buses: list[str]) -> FrameBatch:
    """python-can Messages of one bus -> FrameBatch, column by column (no per-frame numpy)."""
    n = len(msgs)
    ts = np.fromiter([m.timestamp for m in msgs], np.float64, n)
    ids = np.fromiter([m.arbitration_id for m in msgs], np.uint32, n)
    flags = np.fromiter([(m.is_extended_id and FLAG_EXTENDED) | (m.is_remote_frame and FLAG_REMOTE)
                         | (m.is_error_frame and FLAG_ERROR) | (m.is_fd and FLAG_FD)
                         | (m.bitrate_switch and FLAG_BRS) | (m.error_state_indicator and FLAG_ESI)
                         | (0 if m.is_rx else FLAG_TX) for m in msgs], np.uint8, n)
    length = np.fromiter([m.dlc if m.is_remote_frame else len(m.data) for m in msgs], np.uint8, n)
    width = FD_WIDTH if n and int(length.max()) > CLASSIC_WIDTH else CLASSIC_WIDTH
    pad = b"\0" * width
    raw = b"".join([(bytes(m.data) + pad)[:width] if not m.is_remote_frame else pad for m in msgs])
    data = np.frombuffer(raw, np.uint8).reshape(n, width)
    # python-can keeps float seconds: round to the nearest µs-exact ns it can carry
    ts_ns = np.round(ts * 1e6).astype(np.int64) * 1000
    return FrameBatch(ts_ns, ids, flags, length, data, np.full(n, bus, np.int16), buses)


def raw_to_batch(items: list, bus: int, buses: list[str]) -> FrameBatch:
    """``recvmsg`` results of a SocketCAN socket -> FrameBatch, parsed in bulk.

    Each item is ``(frame_bytes, ancillary, msg_flags, address)``; the frame is a
    ``struct can_frame`` (16 bytes) or ``struct canfd_frame`` (72), the ancillary data the
    ``SO_TIMESTAMPNS`` timespec (frames without one, which the kernel does not produce,
    get the conversion time and are counted in ``raw_to_batch.untimed``)."""
    n = len(items)
    frames = [it[0] for it in items]
    fd = np.fromiter([len(f) == CANFD_MTU for f in frames], bool, n)
    width = FD_WIDTH if fd.any() else CLASSIC_WIDTH
    size = CANFD_MTU if width == FD_WIDTH else CAN_MTU
    buf = b"".join([f.ljust(size, b"\0") for f in frames]) if width == FD_WIDTH else b"".join(frames)
    rec = np.frombuffer(buf, _FRAME_DTYPE[width], n)
    stamps = []
    untimed = 0
    for it in items:
        stamp = next((payload[:16] for _, kind, payload in it[1] if kind == _SO_TIMESTAMPNS), None)
        if stamp is not None:
            stamps.append(stamp)
        else:
            untimed += 1
            stamps.append(struct.pack("=qq", *divmod(time.time_ns(), 1_000_000_000)))
    raw_to_batch.untimed += untimed
    tspec = np.frombuffer(b"".join(stamps), _TIMESPEC, n)
    ts_ns = tspec["sec"] * 1_000_000_000 + tspec["nsec"]
    can_id = rec["can_id"]
    ext = (can_id & CAN_EFF_FLAG) != 0
    ids = np.where(ext, can_id & CAN_EFF_MASK, can_id & CAN_SFF_MASK).astype(np.uint32)
    dont_route = np.fromiter([bool(it[2] & socket.MSG_DONTROUTE) for it in items], bool, n)
    fdflags = np.where(fd, rec["fdflags"], 0)
    flags = (np.where(ext, FLAG_EXTENDED, 0) | np.where(can_id & CAN_RTR_FLAG, FLAG_REMOTE, 0)
             | np.where(can_id & CAN_ERR_FLAG, FLAG_ERROR, 0) | np.where(fd, FLAG_FD, 0)
             | np.where(fdflags & CANFD_BRS, FLAG_BRS, 0) | np.where(fdflags & CANFD_ESI, FLAG_ESI, 0)
             | np.where(dont_route, FLAG_TX, 0)).astype(np.uint8)
    length = np.minimum(rec["len"], width).astype(np.uint8)
    data = np.ascontiguousarray(rec["data"])
    data = np.where(np.arange(width) < length[:, None], data, 0).astype(np.uint8)
    return FrameBatch(ts_ns, ids, flags, length, data, np.full(n, bus, np.int16), buses)


raw_to_batch.untimed = 0


def kernel_drop_count(items: list) -> int | None:
    """The cumulative SO_RXQ_OVFL count of the socket at the last ``recvmsg`` item, if any."""
    if not items:
        return None
    for _, kind, payload in items[-1][1]:
        if kind == _SO_RXQ_OVFL and len(payload) >= 4:
            return int.from_bytes(payload[:4], sys.byteorder)
    return None


def count_errors(batch: FrameBatch, c: BusCounters) -> None:
    """Error frames and their classes (linux/can/error.h) into the bus's counters."""
    err = (batch.flags & FLAG_ERROR) != 0
    if not err.any():
        return
    ids = batch.arbitration_id[err]
    c.error_frames += int(err.sum())
    c.bus_off += int(((ids & CAN_ERR_BUSOFF) != 0).sum())
    c.bus_error += int(((ids & (CAN_ERR_BUSERROR | CAN_ERR_PROT)) != 0).sum())
    c.controller_problems += int(((ids & CAN_ERR_CRTL) != 0).sum())
    c.restarted += int(((ids & CAN_ERR_RESTARTED) != 0).sum())


# ----------------------------------------------------------------------------- side channels
_JSON_SCHEMAS = {
    STATS_TOPIC: ("busmap.LoggerStats", {
        "type": "object", "description": "logger counters, cumulative since start unless *_per_s",
        "properties": {"time_ns": {"type": "integer", "description": "wall clock, ns since epoch"},
                       "buses": {"type": "object"}, "queue_depth": {"type": "integer"},
                       "queue_high_water": {"type": "integer"},
                       "queue_capacity_blocks": {"type": "integer"},
                       "dropped_by_busmap": {"type": "integer"},
                       "dropped_by_kernel": {"type": "integer"}, "gps": {"type": "object"}}}),
    GPS_TOPIC: ("busmap.NmeaSentence", {
        "type": "object", "description": "one NMEA 0183 sentence as received, and its parse",
        "properties": {"receive_time_ns": {"type": "integer"}, "sentence": {"type": "string"},
                       "talker": {"type": "string"}, "type": {"type": "string"},
                       "checksum_ok": {"type": "boolean"}, "fields": {"type": "object"}}}),
}


class SideChannels:
    """JSON channels (``/busmap/stats``, ``/gps/nmea``, ...) in the same MCAP as the frames.

    The frame reader skips these channels (counted as ``ignored_messages``);
    :func:`read_json_channel` reads them."""

    def __init__(self, frame_writer: McapFrameWriter) -> None:
        self.fw = frame_writer
        self.ids: dict[str, int] = {}

    def channel(self, topic: str, schema_name: str | None = None, schema: dict | None = None) -> int:
        if topic not in self.ids:
            name, body = _JSON_SCHEMAS.get(topic, (schema_name, schema))
            if name is None:
                raise ValueError(f"no schema known for topic {topic}")
            self.ids[topic] = self.fw.register_json_channel(topic, name, body)
        return self.ids[topic]

    def write(self, topic: str, log_time_ns: int, obj: dict) -> None:
        self.fw.write_json(self.channel(topic), log_time_ns, obj)


def read_json_channel(path: str | os.PathLike, topic: str) -> list[tuple[int, dict]]:
    """(log_time_ns, object) of every message of a JSON channel, in file order; reads
    files cut off by a crash up to the cut."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    out: list[tuple[int, dict]] = []
    wanted: set[int] = set()
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel) and rec.topic == topic:
                    wanted.add(rec.id)
                elif isinstance(rec, Message) and rec.channel_id in wanted:
                    out.append((rec.log_time, json.loads(rec.data)))
        except Exception:  # noqa: BLE001 - a cut-off end: what came before is kept
            pass
    return out


# ----------------------------------------------------------------------------- the logger
@dataclass
class LogSummary:
    """What a run of the logger did (also written as the ``busmap.logger_summary`` record)."""

    files: list[str]
    buses: dict[str, dict]
    frames_written: int
    dropped_by_busmap: int
    queue_high_water: int
    dropped_by_kernel: int
    gps_sentences: int
    gps_bad_checksum: int
    duration_s: float
    stop_reason: str
    writer_cpu_s: float = 0.0
    receiver_cpu_s: float = 0.0


class DiskFull(BusmapError):
    """The output file system is full: logging stopped, what was written is kept."""


class BusLogger:
    """Logs the configured buses until :meth:`stop` (signal handler), ``duration_s``, or a
    fatal error (disk full). ``bus_factory(interface, channel, bitrate_bps, **options)``
    opens a bus (default :func:`open_bus`); ``gps`` is a :class:`acquisition.gps.GpsReader`
    or None; ``writer_factory`` makes the :class:`McapFrameWriter` (tests inject faults)."""

    def __init__(self, cfg: LoggerConfig, *, bus_factory: Callable = open_bus, gps=None,
                 writer_factory: Callable = McapFrameWriter, status: bool = False,
                 status_stream=None, dbc_sha256: str | None = None,
                 on_ready: Callable[[], None] | None = None) -> None:
        if not cfg.channels:
            raise BusmapError("busmap log needs at least one --channel")
        if len(set(cfg.channels)) != len(cfg.channels):
            raise BusmapError(f"a channel is named twice: {cfg.channels}")
        self.cfg = cfg
        self.bus_factory, self.gps, self.writer_factory = bus_factory, gps, writer_factory
        self.on_ready = on_ready  # called once every bus is open and its receiver runs
        self.status, self.status_stream = status, status_stream or sys.stderr
        self.dbc_sha256 = dbc_sha256
        self.queue: queue.Queue = queue.Queue(maxsize=cfg.queue_blocks)
        self.events: queue.Queue = queue.Queue()
        self.side: queue.Queue = queue.Queue(maxsize=cfg.side_queue_items)
        self._stop = threading.Event()
        self.ready = threading.Event()  # set once every bus is open and read
        self.stop_reason = "not started"
        self.receivers: list[Receiver] = []
        self.files: list[str] = []
        self.writer: McapFrameWriter | None = None
        self.sides: SideChannels | None = None
        self._seq = 0
        self._file_frames: dict[str, int] = {}
        self._gap_records = 0
        self.side_dropped = 0
        self._last_stats: dict | None = None

    # -- control
    def stop(self, reason: str = "stopped") -> None:
        """Ask the logger to finish (safe from a signal handler: sets a flag)."""
        if not self._stop.is_set():
            self.stop_reason = reason
        self._stop.set()

    def side_put(self, topic: str, log_time_ns: int, obj: dict, wait_s: float = 0.0) -> None:
        """A JSON message for a side channel from another thread (GPS), waiting at most
        ``wait_s`` for room; counted in ``side_dropped`` if there is none."""
        try:
            self.side.put((topic, log_time_ns, obj), timeout=wait_s) if wait_s else \
                self.side.put_nowait((topic, log_time_ns, obj))
        except queue.Full:
            self.side_dropped += 1

    # -- files
    def _metadata(self) -> dict:
        cfg = self.cfg
        meta = {"vehicle": cfg.vehicle, "interface": cfg.interface, "channels": ",".join(cfg.channels),
                "host": socket.gethostname(), "time_source": time_source(cfg.interface, cfg.fast_socketcan),
                "busmap_version": __version__, "logger": "busmap log", "file_sequence": str(self._seq),
                "rotate_bytes": str(cfg.rotate_bytes), "rotate_s": str(cfg.rotate_s),
                "flush_interval_s": str(cfg.flush_interval_s), "listen_only": "true"}
        if cfg.bitrate_bps:
            meta["bitrate_bps"] = str(cfg.bitrate_bps)
        if self.dbc_sha256:
            meta["dbc_sha256"] = self.dbc_sha256
        if self.gps is not None:
            meta["gps_source"] = self.gps.describe()
        meta.update({str(k): str(v) for k, v in cfg.metadata.items()})
        return meta

    def _open_next(self) -> None:
        self._seq += 1
        start = _dt.datetime.now(_dt.timezone.utc)
        self.cfg.output_dir.mkdir(parents=True, exist_ok=True)
        while True:
            path = self.cfg.output_dir / f"{self.cfg.vehicle}_{start:%Y%m%dT%H%M%SZ}_{self._seq:04d}.mcap"
            if not path.exists():
                break
            self._seq += 1
        rates = {ch: self.cfg.bitrate_bps for ch in self.cfg.channels} if self.cfg.bitrate_bps else None
        self.writer = self.writer_factory(path, metadata=self._metadata(), compression=self.cfg.compression,
                                          bitrates=rates, batch_frames=self.cfg.batch_frames)
        self.sides = SideChannels(self.writer)
        self.files.append(str(path))
        self._file_frames = {ch: 0 for ch in self.cfg.channels}
        self._file_t0 = time.monotonic()

    def _close_file(self, final: bool) -> None:
        w, self.writer = self.writer, None
        if w is None:
            return
        summary = {**self._totals(), "frames_in_file": json.dumps(self._file_frames),
                   "end_utc": _utc_text(time.time_ns()), "last_file": str(final).lower(),
                   "stop_reason": self.stop_reason if final else "rotation"}
        w.add_metadata(SUMMARY_NAME, summary)
        w.close()

    def _totals(self) -> dict:
        return {"frames_written": str(sum(r.counters.written for r in self.receivers)),
                "dropped_by_busmap": str(sum(r.counters.dropped for r in self.receivers)),
                "dropped_by_kernel": str(sum(r.counters.dropped_by_kernel for r in self.receivers)),
                "queue_high_water": str(max((r.high_water for r in self.receivers), default=0)),
                "buses": json.dumps({r.channel: r.counters.as_dict() for r in self.receivers}),
                "gps_dropped_side_queue": str(self.side_dropped)}

    # -- run
    def run(self, duration_s: float | None = None) -> LogSummary:
        t_start, cpu0 = time.monotonic(), time.thread_time()
        self.stop_reason = "duration reached" if duration_s else "stopped"
        self.receivers = [Receiver(i, self.cfg, self.queue, self._stop, self.bus_factory, self.events)
                          for i in range(len(self.cfg.channels))]
        try:
            for r in self.receivers:
                r.open_first()
            try:
                self._open_next()
            except OSError as err:
                raise BusmapError(f"{self.cfg.output_dir}: cannot create a recording: "
                                  f"{err.strerror}") from None
        except BusmapError:
            for r in self.receivers:
                if r.bus is not None:
                    r._close(r.bus)
            raise
        self._last_stats = {"time_ns": time.time_ns(), "buses": {c: {"received": 0} for c in self.cfg.channels}}
        for r in self.receivers:
            r.start()
        if self.gps is not None:
            self.gps.start(self)
        self.ready.set()
        if self.on_ready is not None:
            self.on_ready()
        fatal: BaseException | None = None
        try:
            self._loop(t_start, duration_s)
        except OSError as err:
            fatal = err
        finally:
            self._stop.set()
            for r in self.receivers:
                r.join()
            if self.gps is not None:
                self.gps.stop()
            if fatal is None:
                try:
                    self._drain()
                    self._write_stats(time.time_ns())
                    self._close_file(final=True)
                except OSError as err:
                    fatal = err
            self._end_status()
            if fatal is not None:
                self._abandon(fatal)
        writer_cpu = time.thread_time() - cpu0
        return self._summary(time.monotonic() - t_start, writer_cpu)

    def _loop(self, t_start: float, duration_s: float | None) -> None:
        next_flush = time.monotonic() + self.cfg.flush_interval_s
        next_stats = time.monotonic() + self.cfg.stats_interval_s
        get = self.queue.get
        while not self._stop.is_set():
            try:
                self._write_block(*get(timeout=0.05))
            except queue.Empty:
                pass
            now = time.monotonic()
            if duration_s is not None and now - t_start >= duration_s:
                self.stop("duration reached")
            if now >= next_stats:
                self._events_and_side()
                self._write_stats(time.time_ns())
                next_stats = now + self.cfg.stats_interval_s
            if now >= next_flush:
                self._events_and_side()
                self.writer.flush(fsync=self.cfg.fsync)
                next_flush = now + self.cfg.flush_interval_s
                self._maybe_rotate(now)

    def _write_block(self, bus: int, kind: str, block: list) -> None:
        batch = (raw_to_batch if kind == "raw" else messages_to_batch)(block, bus, self.cfg.channels)
        self.writer.write(batch)
        c = self.receivers[bus].counters
        if kind == "raw":
            drops = kernel_drop_count(block)
            if drops is not None:
                c.note_kernel_drops(drops)
        c.written += len(batch)
        self._file_frames[c.name] += len(batch)
        count_errors(batch, c)

    def _drain(self) -> None:
        while True:
            try:
                self._write_block(*self.queue.get_nowait())
            except queue.Empty:
                break
        self._events_and_side()

    def _maybe_rotate(self, now: float) -> None:
        if self.writer.file_size() >= self.cfg.rotate_bytes or now - self._file_t0 >= self.cfg.rotate_s:
            self._close_file(final=False)
            self._open_next()

    def _events_and_side(self) -> None:
        while True:
            try:
                topic, t_ns, obj = self.side.get_nowait()
            except queue.Empty:
                break
            self.sides.write(topic, t_ns, obj)
        while True:
            try:
                event = self.events.get_nowait()
            except queue.Empty:
                break
            if event[0] == "gap_end":
                self._gap_records += 1
                gap = event[2]
                self.writer.add_metadata(f"{GAP_NAME_PREFIX}{self._gap_records:04d}", {
                    **{k: v for k, v in gap.items() if k not in ("start_ns", "end_ns")},
                    "start_utc": _utc_text(gap["start_ns"]), "end_utc": _utc_text(gap["end_ns"]),
                    "start_ns": gap["start_ns"], "end_ns": gap["end_ns"]})

    def _write_stats(self, t_ns: int) -> None:
        buses = {}
        last = self._last_stats or {}
        dt = max((t_ns - last.get("time_ns", t_ns)) / 1e9, 1e-9)
        for r in self.receivers:
            c = r.counters
            d = c.as_dict()
            d["gaps"] = len(c.gaps)
            d["in_gap"] = c.gap_since_ns is not None
            prev = last.get("buses", {}).get(c.name, {}).get("received", c.received)
            d["frames_per_s"] = (c.received - prev) / dt
            buses[c.name] = d
        stats = {"time_ns": t_ns, "buses": buses, "queue_depth": self.queue.qsize(),
                 "queue_high_water": max((r.high_water for r in self.receivers), default=0),
                 "queue_capacity_blocks": self.cfg.queue_blocks,
                 "dropped_by_busmap": sum(r.counters.dropped for r in self.receivers),
                 "dropped_by_kernel": sum(r.counters.dropped_by_kernel for r in self.receivers),
                 "side_dropped": self.side_dropped,
                 "file": Path(self.files[-1]).name if self.files else None}
        if self.gps is not None:
            stats["gps"] = self.gps.counts()
        self.sides.write(STATS_TOPIC, t_ns, stats)
        self._last_stats = stats
        if self.status:
            self._status_line(stats)

    def _status_line(self, s: dict) -> None:
        parts = [f"{name} {b['received']:,} ({b['frames_per_s']:,.0f}/s) err {b['error_frames']}"
                 f"{' BUS-OFF' if b['bus_off'] else ''}{' GAP' if b['in_gap'] else ''}"
                 for name, b in s["buses"].items()]
        line = (" | ".join(parts) + f" | queue hw {s['queue_high_water']}/{s['queue_capacity_blocks']}"
                f" | dropped {s['dropped_by_busmap']} (kernel {s['dropped_by_kernel']})")
        if "gps" in s:
            line += f" | gps {s['gps'].get('sentences', 0)} bad {s['gps'].get('bad_checksum', 0)}"
        line += f" | {s['file']}"
        print("\r" + line[:200].ljust(120), end="", file=self.status_stream, flush=True)

    def _end_status(self) -> None:
        if self.status:
            print(file=self.status_stream, flush=True)

    def _abandon(self, err: OSError) -> None:
        """The disk is full (or failing): keep what is on disk, say so, stop."""
        w, self.writer = self.writer, None
        if w is not None:
            try:
                w.abandon()  # what reached the file stays; the open chunk is lost
            except OSError:
                pass
        path = self.files[-1] if self.files else str(self.cfg.output_dir)
        written = sum(r.counters.written for r in self.receivers)
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFull(f"{path}: disk full ({err.strerror}); logging stopped. The frames "
                           f"flushed before (up to {self.cfg.flush_interval_s:g} s before the stop, "
                           f"{written:,} frames handed to the writer) are kept: "
                           f"run 'busmap recover {path}' to add the index") from None
        raise BusmapError(f"{path}: writing failed ({err.strerror}); logging stopped, "
                          f"run 'busmap recover {path}'") from None

    def _summary(self, duration_s: float, writer_cpu_s: float) -> LogSummary:
        return LogSummary(
            files=list(self.files),
            buses={r.channel: r.counters.as_dict() for r in self.receivers},
            frames_written=sum(r.counters.written for r in self.receivers),
            dropped_by_busmap=sum(r.counters.dropped for r in self.receivers),
            dropped_by_kernel=sum(r.counters.dropped_by_kernel for r in self.receivers),
            queue_high_water=max((r.high_water for r in self.receivers), default=0),
            gps_sentences=self.gps.counts().get("sentences", 0) if self.gps else 0,
            gps_bad_checksum=self.gps.counts().get("bad_checksum", 0) if self.gps else 0,
            duration_s=duration_s, stop_reason=self.stop_reason, writer_cpu_s=writer_cpu_s,
            receiver_cpu_s=sum(r.cpu_s for r in self.receivers))


def _utc_text(ns: int) -> str:
    t = _dt.datetime.fromtimestamp(ns / 1e9, tz=_dt.timezone.utc)
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")
