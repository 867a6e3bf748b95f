"""The logger (acquisition/logger.py, `busmap log`) on python-can's in-process virtual bus,
on a real kernel socket for the SocketCAN reader, and in subprocesses killed by signals."""
from __future__ import annotations

import errno
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from pathlib import Path

import can
from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from acquisition.errors import BusmapError
from acquisition.frames import FLAG_ERROR, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE, concat
from acquisition.logger import (CAN_EFF_FLAG, CAN_ERR_BUSERROR, CAN_ERR_BUSOFF, CAN_ERR_FLAG,
                                CAN_RTR_FLAG, GAP_NAME_PREFIX, STATS_TOPIC, SUMMARY_NAME,
                                BusLogger, DiskFull, LoggerConfig, open_bus, read_json_channel)
from acquisition.mcap_format import McapFrameWriter, ReadReport, iter_batches, read_metadata
from acquisition.settings import Settings

REPO = Path(__file__).resolve().parents[1]
NAME_RE = re.compile(r"^(?P<vehicle>.+)_(?P<start>\d{8}T\d{6}Z)_(?P<seq>\d{4})\.mcap$")


def _channel() -> str:
    return f"test-{uuid.uuid4().hex[:8]}"


def _cfg(tmp_path, channels, **kw) -> LoggerConfig:
    base = dict(interface="virtual", channels=channels, output_dir=tmp_path / "rec", vehicle="bus42",
                bitrate_bps=250000, flush_interval_s=0.1, stats_interval_s=0.1, handoff_s=0.02,
                fsync=False)
    base.update(kw)
    return LoggerConfig(**base)


def _messages(n: int, seed: int = 0, fd: bool = True) -> list[can.Message]:
    """Frames of every kind: 29- and 11-bit, remote, 0..8 bytes, CAN FD, with timestamps."""
    rng = np.random.default_rng(seed)
    out = []
    t = 1_700_000_000.0
    for i in range(n):
        t += 2e-6 + float(rng.exponential(0.0005))  # distinct µs stamps
        kind = i % 17
        ext = kind != 3
        arb = int(rng.integers(0, 1 << 29 if ext else 1 << 11))
        if kind == 5:
            out.append(can.Message(timestamp=t, arbitration_id=arb, is_extended_id=ext,
                                   is_remote_frame=True, dlc=int(rng.integers(0, 9))))
            continue
        if fd and kind == 7:
            data = rng.integers(0, 256, 64 if i % 2 else 12, dtype=np.uint8).tobytes()
            out.append(can.Message(timestamp=t, arbitration_id=arb, is_extended_id=ext, is_fd=True,
                                   bitrate_switch=bool(i % 3), data=data))
            continue
        data = rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8).tobytes()
        out.append(can.Message(timestamp=t, arbitration_id=arb, is_extended_id=ext, data=data))
    return out


def _send_all(channel: str, msgs, logger: BusLogger, stop_after: float | None = 0.3):
    def run():
        assert logger.ready.wait(10)
        bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        for m in msgs:
            bus.send(m)
        bus.shutdown()
        if stop_after is not None:
            time.sleep(stop_after)
            logger.stop("test done")
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def _read_all(source):
    return concat(list(iter_batches(source)))


def _check_same(batch, msgs):
    """Same frames, same order: ids, flags, data (or DLC of remote frames), timestamps."""
    assert len(batch) == len(msgs)
    assert batch.arbitration_id.tolist() == [m.arbitration_id for m in msgs]
    flags = batch.flags.tolist()
    assert [bool(f & FLAG_EXTENDED) for f in flags] == [m.is_extended_id for m in msgs]
    assert [bool(f & FLAG_REMOTE) for f in flags] == [m.is_remote_frame for m in msgs]
    assert [bool(f & FLAG_FD) for f in flags] == [m.is_fd for m in msgs]
    for i, m in enumerate(msgs):
        n = int(batch.length[i])
        if m.is_remote_frame:
            assert n == m.dlc
        else:
            assert batch.data[i, :n].tobytes() == bytes(m.data), i
    # python-can carries float seconds: busmap keeps them to the microsecond
    want_ns = np.array([round(m.timestamp * 1e6) * 1000 for m in msgs], np.int64)
    assert np.array_equal(batch.timestamp_ns, want_ns)


# ----------------------------------------------------------------------------- round trip
def test_log_reads_back_identical(tmp_path):
    ch = _channel()
    msgs = _messages(5000)
    logger = BusLogger(_cfg(tmp_path, [ch]))
    _send_all(ch, msgs, logger)
    summary = logger.run(duration_s=30)
    assert summary.stop_reason == "test done"
    assert summary.frames_written == len(msgs) and summary.dropped_by_busmap == 0
    assert len(summary.files) == 1
    _check_same(_read_all(summary.files[0]), msgs)
    report = ReadReport()
    list(iter_batches(summary.files[0], report=report))
    assert not report.truncated_files


def test_metadata_and_file_name(tmp_path):
    ch = _channel()
    dbc = REPO / "dbc" / "j1939.dbc"
    from acquisition.mcap_format import sha256_file
    logger = BusLogger(_cfg(tmp_path, [ch]), dbc_sha256=sha256_file(dbc))
    _send_all(ch, _messages(10), logger, stop_after=0.1)
    summary = logger.run(duration_s=30)
    name = Path(summary.files[0]).name
    m = NAME_RE.match(name)
    assert m and m["vehicle"] == "bus42" and m["seq"] == "0001"
    meta = read_metadata(summary.files[0])
    rec = meta["busmap.recording"]
    assert rec["vehicle"] == "bus42" and rec["interface"] == "virtual" and rec["channels"] == ch
    assert rec["bitrate_bps"] == "250000" and rec[f"bitrate_bps.{ch}"] == "250000"
    assert rec["dbc_sha256"] == sha256_file(dbc)
    assert rec["host"] == socket.gethostname()
    assert "virtual bus" in rec["time_source"] and "system clock" in rec["time_source"]
    assert rec["busmap_version"]
    assert json.loads(meta[SUMMARY_NAME]["buses"])[ch]["written"] == 10


def test_several_channels_at_once(tmp_path):
    chans = [_channel() for _ in range(3)]
    per = {c: _messages(1500, seed=i) for i, c in enumerate(chans)}
    logger = BusLogger(_cfg(tmp_path, chans))
    threads = [_send_all(c, per[c], logger, stop_after=None) for c in chans]

    def stopper():
        for t in threads:
            t.join()
        time.sleep(0.3)
        logger.stop("test done")
    threading.Thread(target=stopper, daemon=True).start()
    summary = logger.run(duration_s=30)
    for c in chans:
        _check_same(concat(list(iter_batches(summary.files[0], buses={c}))), per[c])
        assert summary.buses[c]["written"] == 1500


def test_rotation_by_size_and_time(tmp_path):
    ch = _channel()
    msgs = _messages(30000, fd=False)
    cfg = _cfg(tmp_path, [ch], rotate_bytes=60_000, batch_frames=500)
    logger = BusLogger(cfg)

    def paced():
        assert logger.ready.wait(10)
        bus = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
        for i in range(0, len(msgs), 1000):
            for m in msgs[i:i + 1000]:
                bus.send(m)
            time.sleep(0.02)
        bus.shutdown()
        time.sleep(0.3)
        logger.stop("test done")
    threading.Thread(target=paced, daemon=True).start()
    summary = logger.run(duration_s=60)
    assert len(summary.files) >= 3, summary.files
    seqs = [int(NAME_RE.match(Path(f).name)["seq"]) for f in summary.files]
    assert seqs == list(range(1, len(seqs) + 1))
    for f in summary.files[:-1]:
        meta = read_metadata(f)
        assert meta[SUMMARY_NAME]["stop_reason"] == "rotation"
    _check_same(_read_all(cfg.output_dir), msgs)  # the folder, in order, nothing lost

    # by time: a new file every 0.25 s
    ch2 = _channel()
    cfg2 = _cfg(tmp_path / "t", [ch2], rotate_s=0.25)
    logger2 = BusLogger(cfg2)
    msgs2 = _messages(3000, seed=3, fd=False)

    def slow():
        assert logger2.ready.wait(10)
        bus = can.Bus(interface="virtual", channel=ch2, preserve_timestamps=True)
        for i in range(0, len(msgs2), 300):
            for m in msgs2[i:i + 300]:
                bus.send(m)
            time.sleep(0.1)
        bus.shutdown()
        time.sleep(0.2)
        logger2.stop("test done")
    threading.Thread(target=slow, daemon=True).start()
    s2 = logger2.run(duration_s=60)
    assert len(s2.files) >= 3
    _check_same(_read_all(cfg2.output_dir), msgs2)


# ----------------------------------------------------------------------------- counters
def test_stats_channel_counts_frames_errors_and_queue(tmp_path):
    ch = _channel()
    msgs = _messages(2000, fd=False)
    errs = [can.Message(timestamp=1_700_000_100.0 + i, arbitration_id=aid, is_extended_id=False,
                        is_error_frame=True, dlc=8, data=bytes(8))
            for i, aid in enumerate([CAN_ERR_BUSOFF, CAN_ERR_BUSERROR, CAN_ERR_BUSERROR, 0x004])]
    logger = BusLogger(_cfg(tmp_path, [ch]))
    _send_all(ch, msgs + errs, logger, stop_after=0.4)
    summary = logger.run(duration_s=30)
    stats = read_json_channel(summary.files[0], STATS_TOPIC)
    assert len(stats) >= 3  # every 0.1 s plus the final one
    last = stats[-1][1]
    b = last["buses"][ch]
    assert b["received"] == b["written"] == len(msgs) + 4
    assert b["error_frames"] == 4 and b["bus_off"] == 1 and b["bus_error"] == 2
    assert b["controller_problems"] == 1
    assert last["dropped_by_busmap"] == 0 and b["dropped"] == 0
    assert 1 <= last["queue_high_water"] <= last["queue_capacity_blocks"]
    times = [t for t, _ in stats]
    assert times == sorted(times)
    assert max(s["buses"][ch]["frames_per_s"] for _, s in stats) > 0


class _SlowWriter(McapFrameWriter):
    def write(self, batch):
        time.sleep(0.05)
        super().write(batch)


def test_queue_full_drops_are_counted_not_silent(tmp_path):
    ch = _channel()
    msgs = _messages(20000, fd=False)
    cfg = _cfg(tmp_path, [ch], queue_blocks=1, block_frames=100, handoff_s=0.001)
    logger = BusLogger(cfg, writer_factory=_SlowWriter)
    _send_all(ch, msgs, logger, stop_after=0.5)
    summary = logger.run(duration_s=60)
    b = summary.buses[ch]
    assert b["dropped"] > 0 and summary.dropped_by_busmap == b["dropped"]
    assert b["written"] + b["dropped"] == len(msgs)
    got = _read_all(summary.files[0])
    assert len(got) == b["written"]
    last = read_json_channel(summary.files[0], STATS_TOPIC)[-1][1]
    assert last["dropped_by_busmap"] == b["dropped"]
    # what was kept is in order and unchanged
    sent_ns = np.array([round(m.timestamp * 1e6) * 1000 for m in msgs], np.int64)
    pos = np.searchsorted(sent_ns, got.timestamp_ns)
    assert np.array_equal(sent_ns[pos], got.timestamp_ns) and (np.diff(pos) > 0).all()
    assert got.arbitration_id.tolist() == [msgs[i].arbitration_id for i in pos]


# ----------------------------------------------------------------------------- listen-only
def test_buses_are_listen_only():
    bus = open_bus("virtual", _channel())
    try:
        assert bus.receive_own_messages is False
        with pytest.raises(BusmapError, match="listen-only"):
            bus.send(can.Message(arbitration_id=1))
    finally:
        bus.shutdown()


# ----------------------------------------------------------------------------- SocketCAN reader
class _SocketBus:
    """Stands in for python-can's SocketcanBus: the logger only reads ``.socket``."""

    def __init__(self, sock):
        self.socket = sock

    def shutdown(self):
        self.socket.close()


def _can_frame(can_id: int, data: bytes, fd: bool = False, fdflags: int = 0) -> bytes:
    if fd:
        return struct.pack("=IBBBB64s", can_id, len(data), fdflags, 0, 0, data)
    return struct.pack("=IBBBB8s", can_id, len(data), 0, 0, 0, data)


@pytest.mark.parametrize("with_fd", [False, True])
def test_socketcan_reader_keeps_kernel_timestamps(tmp_path, with_fd):
    """The bulk reader on a real kernel socket (AF_UNIX datagrams carry the same
    SO_TIMESTAMPNS control message as AF_CAN, which these kernels lack)."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    b.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS, as python-can's SocketcanBus does
    frames = [(CAN_EFF_FLAG | 0x18FEF100, b"\x01\x02\x03\x04\x05\x06\x07\x08", False),
              (0x123, b"\xAA", False),
              (CAN_EFF_FLAG | CAN_RTR_FLAG | 0x1ABCDEF, b"", False),
              (CAN_ERR_FLAG | CAN_ERR_BUSOFF, bytes(8), False)]
    if with_fd:
        frames.append((CAN_EFF_FLAG | 0x0CF00400, bytes(range(48)), True))
    frames = frames * 300
    cfg = _cfg(tmp_path, ["can0"], interface="socketcan")
    logger = BusLogger(cfg, bus_factory=lambda *args, **kw: _SocketBus(b))
    t_before = time.time_ns()

    def feed():
        assert logger.ready.wait(10)
        for cid, data, fd in frames:
            a.send(_can_frame(cid, data, fd, fdflags=1 if fd else 0))
        time.sleep(0.3)
        logger.stop("test done")
    threading.Thread(target=feed, daemon=True).start()
    summary = logger.run(duration_s=30)
    t_after = time.time_ns()
    got = _read_all(summary.files[0])
    assert len(got) == len(frames)
    ids = [cid & (0x1FFFFFFF if cid & CAN_EFF_FLAG else 0x7FF) for cid, _, _ in frames]
    assert got.arbitration_id.tolist() == ids
    assert [bool(f & FLAG_EXTENDED) for f in got.flags.tolist()] == [bool(c & CAN_EFF_FLAG) for c, _, _ in frames]
    assert [bool(f & FLAG_REMOTE) for f in got.flags.tolist()] == [bool(c & CAN_RTR_FLAG) for c, _, _ in frames]
    assert [bool(f & FLAG_ERROR) for f in got.flags.tolist()] == [bool(c & CAN_ERR_FLAG) for c, _, _ in frames]
    assert [bool(f & FLAG_FD) for f in got.flags.tolist()] == [fd for _, _, fd in frames]
    for i, (_, data, _) in enumerate(frames[:10]):
        assert got.data[i, :got.length[i]].tobytes() == data
    ts = got.timestamp_ns
    assert t_before <= ts.min() and ts.max() <= t_after  # kernel receive times, in order
    assert (np.diff(ts) >= 0).all()
    assert summary.buses["can0"]["bus_off"] == 300
    assert "SO_TIMESTAMPNS" in read_metadata(summary.files[0])["busmap.recording"]["time_source"]
    a.close()


# ----------------------------------------------------------------------------- faults
class _FlakyBus:
    """A virtual bus whose recv fails once when told to (a USB adapter pulled)."""

    def __init__(self, channel, fail_event):
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.fail_event = fail_event

    def recv(self, timeout=None):
        if self.fail_event.is_set():
            self.fail_event.clear()
            raise can.CanOperationError("Error receiving: No such device", errno.ENODEV)
        return self.bus.recv(timeout)

    @property
    def state(self):
        return can.BusState.ACTIVE

    def shutdown(self):
        self.bus.shutdown()


def test_vanished_interface_is_retried_and_the_gap_recorded(tmp_path):
    ch = _channel()
    pull = threading.Event()
    opens = {"n": 0}
    down = threading.Event()

    def factory(interface, channel, bitrate, **kw):
        opens["n"] += 1
        if down.is_set():
            raise can.CanInitializationError(f"{channel}: No such device")
        return _FlakyBus(channel, pull)

    cfg = _cfg(tmp_path, [ch], reconnect_initial_s=0.05, reconnect_max_s=0.2)
    logger = BusLogger(cfg, bus_factory=factory)
    before, after = _messages(500, 1, fd=False), _messages(500, 2, fd=False)

    def scenario():
        assert logger.ready.wait(10)
        sender = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
        for m in before:
            sender.send(m)
        time.sleep(0.3)
        down.set()
        pull.set()             # the adapter goes away ...
        time.sleep(0.5)        # ... reopening fails a few times ...
        down.clear()           # ... and it comes back
        deadline = time.monotonic() + 5
        while logger.receivers[0].counters.gap_since_ns is not None and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
        for m in after:
            sender.send(m)
        time.sleep(0.3)
        sender.shutdown()
        logger.stop("test done")
    threading.Thread(target=scenario, daemon=True).start()
    summary = logger.run(duration_s=30)
    b = summary.buses[ch]
    assert b["reconnects"] == 1 and len(b["gaps"]) == 1 and opens["n"] >= 3
    gap = b["gaps"][0]
    assert 0.4 < gap["duration_s"] < 3.0 and "No such device" in gap["error"]
    meta = read_metadata(summary.files[0])
    rec = meta[f"{GAP_NAME_PREFIX}0001"]
    assert rec["bus"] == ch and float(rec["duration_s"]) == pytest.approx(gap["duration_s"])
    stats = [s for _, s in read_json_channel(summary.files[0], STATS_TOPIC)]
    assert any(s["buses"][ch]["in_gap"] for s in stats)
    assert stats[-1]["buses"][ch]["gaps"] == 1
    _check_same(_read_all(summary.files[0]), before + after)


def test_wrong_channel_at_start_is_one_clear_error(tmp_path):
    def factory(*a, **k):
        raise can.CanInitializationError("No such device")
    logger = BusLogger(_cfg(tmp_path, ["nope0"]), bus_factory=factory)
    with pytest.raises(BusmapError, match="cannot open virtual channel nope0"):
        logger.run(duration_s=1)
    assert not (tmp_path / "rec").exists() or not list((tmp_path / "rec").iterdir())


class _DiskFullWriter(McapFrameWriter):
    """Fails like a full disk on the first flush after ``armed`` is set."""

    armed = threading.Event()
    ok_flushes = 0

    def flush(self, *, fsync=False):
        if self.armed.is_set():
            raise OSError(errno.ENOSPC, "No space left on device")
        super().flush(fsync=fsync)
        type(self).ok_flushes += 1


def test_disk_full_stops_with_a_clear_message_and_keeps_the_data(tmp_path):
    ch = _channel()
    msgs = _messages(3000, fd=False)
    _DiskFullWriter.armed.clear()
    logger = BusLogger(_cfg(tmp_path, [ch], flush_interval_s=0.1), writer_factory=_DiskFullWriter)

    def feed():
        assert logger.ready.wait(10)
        bus = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
        for m in msgs:
            bus.send(m)
        bus.shutdown()
        deadline = time.monotonic() + 10
        while logger.writer.frames_written < len(msgs) and time.monotonic() < deadline:
            time.sleep(0.01)
        flushed = _DiskFullWriter.ok_flushes
        while _DiskFullWriter.ok_flushes < flushed + 2 and time.monotonic() < deadline:
            time.sleep(0.01)  # a whole flush after the last frame: all of it is in the file
        _DiskFullWriter.armed.set()
    threading.Thread(target=feed, daemon=True).start()
    with pytest.raises(DiskFull, match="disk full.*busmap recover"):
        logger.run(duration_s=30)
    path = logger.files[0]
    report = ReadReport()
    got = list(iter_batches(path, report=report))
    n = sum(len(b) for b in got)
    assert n == len(msgs)  # everything flushed before the disk filled is kept
    assert report.truncated_files == [path]


def _mount_tmpfs(where: Path, size: str) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    try:
        out = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                             capture_output=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return False
    return out.returncode == 0


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root (CI runs as root)")
def test_disk_full_on_a_real_small_filesystem(tmp_path):
    mnt = tmp_path / "small"
    if not _mount_tmpfs(mnt, "256k"):
        pytest.skip("this kernel/container does not allow mounting a tmpfs")
    try:
        ch = _channel()
        msgs = []
        rng = np.random.default_rng(5)
        for i in range(60000):  # random payloads do not compress: the 256 KiB fill up
            msgs.append(can.Message(timestamp=1_700_000_000 + i * 1e-4, arbitration_id=i,
                                    data=rng.integers(0, 256, 8, dtype=np.uint8).tobytes()))
        cfg = _cfg(tmp_path, [ch], output_dir=mnt, flush_interval_s=0.05, compression="none")
        logger = BusLogger(cfg)

        def feed():
            assert logger.ready.wait(10)
            bus = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
            for k in range(0, len(msgs), 2000):
                for m in msgs[k:k + 2000]:
                    bus.send(m)
                time.sleep(0.02)
            bus.shutdown()
            time.sleep(2)
            logger.stop("not full?")
        threading.Thread(target=feed, daemon=True).start()
        with pytest.raises(DiskFull, match="disk full"):
            logger.run(duration_s=60)
        batches = list(iter_batches(logger.files[0], report=ReadReport()))
        got = sum(len(b) for b in batches)
        assert 1000 < got < len(msgs)
        ids = np.concatenate([b.arbitration_id for b in batches])
        assert np.array_equal(ids, np.arange(got))  # a clean prefix of what was sent
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=10)


# ----------------------------------------------------------------------------- signals, in a subprocess
_SCRIPT = textwrap.dedent('''
    import sys, threading, time
    import can
    from acquisition.cli import main
    config, channel, out, side, rate = sys.argv[1:6]
    rate = float(rate)

    def sender():
        from can.interfaces import virtual
        while len(virtual.channels.get(channel, [])) < 1:  # the logger's bus is open
            time.sleep(0.01)
        bus = can.Bus(interface="virtual", channel=channel)
        t0 = time.monotonic()
        n = 0
        with open(side, "w") as f:
            while True:
                due = t0 + n / rate
                while time.monotonic() < due:
                    time.sleep(0.0005)
                bus.send(can.Message(arbitration_id=n & 0x1FFFFFFF, data=n.to_bytes(8, "little")))
                n += 1
                if n % 50 == 0:
                    f.write(f"{time.time_ns()} {n}\\n")
                    f.flush()

    threading.Thread(target=sender, daemon=True).start()
    sys.exit(main(["--config", config, "log", "--interface", "virtual", "--channel", channel,
                   "-o", out, "--vehicle", "sig", "--no-status"]))
''')


def _start_logger_process(tmp_path, rate=2000.0):
    script = tmp_path / "run_logger.py"
    script.write_text(_SCRIPT)
    side = tmp_path / "sent.txt"
    out = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, str(script), str(REPO / "pipeline.toml"), _channel(),
                             str(out), str(side), str(rate)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until frames flow and a couple of flushes passed
        if side.exists() and len(side.read_text().splitlines()) > 2:
            break
        time.sleep(0.05)
    else:
        proc.kill()
        raise AssertionError(f"the logger subprocess did not start: {proc.communicate()}")
    time.sleep(2.0)
    return proc, side, out


def _sent_log(side: Path) -> list[tuple[int, int]]:
    rows = []
    for line in side.read_text().splitlines():
        parts = line.split()
        if len(parts) == 2:
            rows.append((int(parts[0]), int(parts[1])))
    return rows


def _frames_are_a_clean_prefix(batches) -> int:
    ids = np.concatenate([b.arbitration_id for b in batches]) if batches else np.empty(0)
    data = np.concatenate([b.data for b in batches]) if batches else np.empty((0, 8))
    n = len(ids)
    assert np.array_equal(ids, np.arange(n))
    assert np.array_equal(data.view("<u8").ravel(), np.arange(n, dtype=np.uint64))
    return n


def test_sigterm_closes_the_file_cleanly(tmp_path):
    proc, side, out = _start_logger_process(tmp_path)
    sent_before = _sent_log(side)[-1][1]
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    assert "SIGTERM" in stderr and "dropped by busmap" in stderr
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 1
    report = ReadReport()
    n = _frames_are_a_clean_prefix(list(iter_batches(files[0], report=report)))
    assert not report.truncated_files  # summary and index written
    assert n >= sent_before
    meta = read_metadata(files[0])
    assert meta[SUMMARY_NAME]["stop_reason"] == "SIGTERM"
    assert int(meta[SUMMARY_NAME]["frames_written"]) == n
    assert int(meta[SUMMARY_NAME]["dropped_by_busmap"]) == 0


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    proc, side, out = _start_logger_process(tmp_path)
    t_kill = time.time_ns()
    proc.kill()
    proc.communicate(timeout=30)
    sent = _sent_log(side)
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 1
    report = ReadReport()
    n = _frames_are_a_clean_prefix(list(iter_batches(files[0], report=report)))
    assert report.truncated_files == [str(files[0])]
    sent_1s_before = max(k for t, k in sent if t <= t_kill - 1_000_000_000)
    assert n >= sent_1s_before, (n, sent_1s_before, sent[-1])
    assert n <= sent[-1][1] + 50
    # busmap recover adds the index back; the CLI says what it kept
    fixed = tmp_path / "fixed.mcap"
    res = subprocess.run([str(Path(sys.executable).with_name("busmap")), "--config",
                          str(REPO / "pipeline.toml"), "recover", str(files[0]), "-o", str(fixed)],
                         capture_output=True, text=True, timeout=60, cwd=REPO)
    assert res.returncode == 0, res.stderr
    assert f"{n:,} frames" in res.stderr
    report2 = ReadReport()
    assert sum(len(b) for b in iter_batches(fixed, report=report2)) == n
    assert not report2.truncated_files
    assert read_json_channel(fixed, STATS_TOPIC)  # side channels are kept too


# ----------------------------------------------------------------------------- settings, CLI
def test_config_from_pipeline_toml(tmp_path):
    settings = Settings.load(REPO / "pipeline.toml")
    cfg = LoggerConfig.from_settings(settings, interface="virtual", channels=["x"],
                                     output_dir=tmp_path, vehicle="v")
    sec = settings.section("logger")
    assert cfg.flush_interval_s == sec["flush_interval_s"] < 1.0  # crash loss < 1 s
    assert cfg.flush_interval_s + cfg.handoff_s < 1.0
    assert cfg.batch_frames == settings.get("recording.batch_frames")


def test_cli_log_duration(tmp_path):
    from acquisition.cli import main
    ch = _channel()
    out = tmp_path / "cli"
    rc = main(["--config", str(REPO / "pipeline.toml"), "log", "--interface", "virtual",
               "--channel", ch, "-o", str(out), "--vehicle", "cli", "--duration", "0.5", "--no-status"])
    assert rc == 0
    files = list(out.glob("cli_*_0001.mcap"))
    assert len(files) == 1
    assert read_metadata(files[0])[SUMMARY_NAME]["stop_reason"] == "duration reached"


# ----------------------------------------------------------------------------- the two readers agree
@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, (1 << 29) - 1), st.sampled_from(["data", "rtr", "fd"]),
                          st.binary(min_size=0, max_size=8), st.integers(0, 8)), min_size=1, max_size=40))
def test_socketcan_bytes_and_python_can_messages_give_the_same_batch(frames):
    """busmap's bulk SocketCAN parse equals python-can's Message path for the same frames."""
    from acquisition.logger import messages_to_batch, raw_to_batch
    from acquisition.frames import FD_LENGTHS
    raw, msgs = [], []
    t_ns = 1_700_000_000_000_000_000
    for k, (ext, arb, kind, data, dlc) in enumerate(frames):
        arb = arb if ext else arb & 0x7FF
        cid = arb | (CAN_EFF_FLAG if ext else 0)
        ts = t_ns + k * 1000
        anc = [(socket.SOL_SOCKET, 35, struct.pack("=qq", *divmod(ts, 10**9)))]
        if kind == "rtr":
            raw.append((_can_frame(cid | CAN_RTR_FLAG, b"")[:4] + bytes([dlc]) + bytes(11), anc, 0, None))
            msgs.append(can.Message(timestamp=ts / 1e9, arbitration_id=arb, is_extended_id=ext,
                                    is_remote_frame=True, dlc=dlc))
        elif kind == "fd":
            payload = (data * 8)[:FD_LENGTHS[9 + dlc % 7]].ljust(FD_LENGTHS[9 + dlc % 7], b"\x55")
            raw.append((_can_frame(cid, payload, fd=True, fdflags=1), anc, 0, None))
            msgs.append(can.Message(timestamp=ts / 1e9, arbitration_id=arb, is_extended_id=ext,
                                    is_fd=True, bitrate_switch=True, data=payload))
        else:
            raw.append((_can_frame(cid, data), anc, 0, None))
            msgs.append(can.Message(timestamp=ts / 1e9, arbitration_id=arb, is_extended_id=ext, data=data))
    a = raw_to_batch(raw, 0, ["can0"])
    b = messages_to_batch(msgs, 0, ["can0"])
    assert np.array_equal(a.timestamp_ns, t_ns + np.arange(len(frames)) * 1000)  # exact ns
    assert np.array_equal(b.timestamp_ns // 1000, a.timestamp_ns // 1000)          # python-can: µs
    for col in ("arbitration_id", "flags", "length", "data"):
        assert np.array_equal(getattr(a, col), getattr(b, col)), col


def test_kernel_queue_overflow_is_counted_across_sockets():
    """SO_RXQ_OVFL's cumulative count (socket(7)) becomes dropped_by_kernel, never silent."""
    import socket as socket_mod
    import sys as sys_mod

    from acquisition.logger import _SO_RXQ_OVFL, _SO_TIMESTAMPNS, BusCounters, kernel_drop_count

    def item(drops):
        anc = [(socket_mod.SOL_SOCKET, _SO_TIMESTAMPNS, b"\0" * 16)]
        if drops is not None:
            anc.append((socket_mod.SOL_SOCKET, _SO_RXQ_OVFL, drops.to_bytes(4, sys_mod.byteorder)))
        return (b"\0" * 16, anc, 0, None)

    assert kernel_drop_count([item(None)]) is None
    assert kernel_drop_count([item(1), item(7)]) == 7
    c = BusCounters("vcan0")
    for cumulative in (0, 3, 9):
        c.note_kernel_drops(cumulative)
    c.note_kernel_drops(2)  # the interface came back: a new socket counts from 0
    assert c.dropped_by_kernel == 11
    assert "_kernel_base" not in c.as_dict() and c.as_dict()["dropped_by_kernel"] == 11


# ----------------------------------------------------------------------------- readiness
def test_on_ready_comes_when_every_bus_listens(tmp_path):
    """Frames sent the moment the logger says it is ready (no sleep) are all recorded."""
    channels = [_channel(), _channel()]
    msgs = _messages(300, seed=4, fd=False)
    calls = []

    def ready():
        calls.append(time.monotonic())
        for ch in channels:
            bus = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
            for m in msgs:
                bus.send(m)
            bus.shutdown()

    logger = BusLogger(_cfg(tmp_path, channels), on_ready=ready)
    summary = logger.run(duration_s=1.0)
    assert len(calls) == 1
    assert summary.frames_written == 2 * len(msgs) and summary.dropped_by_busmap == 0


def test_sd_notify_reaches_the_service_manager_socket(tmp_path):
    import tempfile

    from acquisition.sd_notify import notify

    assert notify("READY=1", environ={}) is False  # not run by systemd
    with tempfile.TemporaryDirectory(dir="/tmp") as folder:  # a short path (108 bytes at most)
        path = os.path.join(folder, "notify")
        for address, bind in ((path, path), ("@busmap-test-" + uuid.uuid4().hex[:8], None)):
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            sock.bind(bind if bind else "\0" + address[1:])
            sock.settimeout(5)
            try:
                assert notify("READY=1\nSTATUS=listening", environ={"NOTIFY_SOCKET": address})
                assert sock.recv(4096) == b"READY=1\nSTATUS=listening"
            finally:
                sock.close()
        assert notify("READY=1", environ={"NOTIFY_SOCKET": path + ".gone"}) is False


def test_busmap_log_says_when_it_listens(tmp_path):
    """`busmap log`: "opening" before the buses are open, "listening on" once they are, and
    READY=1 to $NOTIFY_SOCKET at the same moment."""
    import tempfile

    with tempfile.TemporaryDirectory(dir="/tmp") as folder:
        address = os.path.join(folder, "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(address)
        sock.settimeout(60)
        try:
            res = subprocess.run(
                [sys.executable, "-m", "acquisition.cli", "--config", str(REPO / "pipeline.toml"),
                 "log", "--interface", "virtual", "--channel", "ready-test", "-o",
                 str(tmp_path / "rec"), "--duration", "0.5", "--no-status"],
                cwd=REPO, capture_output=True, text=True, timeout=120,
                env={**os.environ, "NOTIFY_SOCKET": address})
            assert res.returncode == 0, res.stderr[-2000:]
            message = sock.recv(4096).decode()
        finally:
            sock.close()
    lines = res.stderr.splitlines()
    opening = next(i for i, l in enumerate(lines) if l.startswith("busmap log: opening virtual"))
    listening = next(i for i, l in enumerate(lines)
                     if l.startswith("busmap log: listening on virtual ready-test -> "))
    assert opening < listening
    assert message.startswith("READY=1\nSTATUS=busmap log: listening on virtual ready-test")
