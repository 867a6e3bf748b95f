"""``busmap log``, ``busmap replay`` and ``busmap recover``: the live side of busmap.

* ``busmap log --interface socketcan --channel can0 [--channel can1 ...] -o recordings/``
  records buses (listen-only) into rotated MCAP files until SIGTERM/SIGINT or
  ``--duration``; see :mod:`acquisition.logger` and docs/logger.md.
* ``busmap replay REC.mcap|REC.log --channel vcan0 [--speed 2] [--loop]`` sends a recording
  at its recorded timing, onto virtual buses only unless ``--allow-physical-bus CHANNEL``;
  see :mod:`acquisition.replay`.
* ``busmap recover FILE [-o OUT]`` rewrites a recording cut off by a crash with its index.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from acquisition.errors import BusmapError
from acquisition.settings import Settings


def _settings(args) -> Settings:
    return Settings.load(args.config)


def _option(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, not {text!r}")
    for conv in (int, float):
        try:
            return key, conv(value)
        except ValueError:
            pass
    return key, {"true": True, "false": False}.get(value.lower(), value)


def _install_signals(stop) -> dict:
    """SIGTERM and SIGINT call ``stop(name)``; returns the old handlers."""
    old = {}
    if threading.current_thread() is not threading.main_thread():
        return old
    for sig in (signal.SIGTERM, signal.SIGINT):
        old[sig] = signal.signal(sig, lambda signum, _frame: stop(signal.Signals(signum).name))
    return old


def _restore_signals(old: dict) -> None:
    for sig, handler in old.items():
        signal.signal(sig, handler)


# ----------------------------------------------------------------------------- log
def log_command(subparsers) -> None:
    p = subparsers.add_parser(
        "log", help="record CAN buses (listen-only) and GPS into rotated MCAP files",
        description="Record one or more CAN buses through python-can (socketcan, pcan, kvaser, "
                    "vector, slcan, virtual, ...) into MCAP files under OUTPUT, rotated by size "
                    "and time, flushed every second. Never transmits: configure SocketCAN "
                    "listen-only with 'ip link set can0 type can bitrate 250000 listen-only on'. "
                    "Stops cleanly on SIGTERM/SIGINT. Defaults: pipeline.toml [logger].")
    p.add_argument("--interface", default=None, help="python-can interface (default [logger] interface)")
    p.add_argument("--channel", action="append", default=None, metavar="CH",
                   help="bus to record, repeatable (default [logger] channels)")
    p.add_argument("--bitrate", type=int, default=None, metavar="BIT_PER_S",
                   help="bit rate for interfaces that set it (pcan, kvaser, ...); recorded in the "
                        "metadata (default [logger] bitrate_bps)")
    p.add_argument("-o", "--output", default=None, metavar="DIR",
                   help="folder of the recordings (default [logger] output_dir)")
    p.add_argument("--vehicle", default=None, help="vehicle id in file names and metadata "
                                                   "(default [vehicle] id)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--gps", default=None, metavar="SOURCE",
                   help="NMEA GPS: gpsd, gpsd://HOST:PORT, serial:/dev/ttyUSB0@9600, file:PATH")
    p.add_argument("--rotate-bytes", type=int, default=None, help="start a new file past this size")
    p.add_argument("--rotate-s", type=float, default=None, help="start a new file after this long")
    p.add_argument("--bus-option", action="append", type=_option, default=[], metavar="KEY=VALUE",
                   help="extra python-can bus argument, repeatable (e.g. driver_mode=... for a "
                        "silent Kvaser)")
    p.add_argument("--dbc", default=None, help="DBC whose SHA-256 goes into the metadata "
                                                "(default [decode] dbc)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--status", dest="status", action="store_true", default=None,
                       help="live status line on stderr (default: when stderr is a terminal)")
    group.add_argument("--no-status", dest="status", action="store_false")
    p.set_defaults(func=_run_log)


def _dbc_hash(settings: Settings, given: str | None) -> str | None:
    from acquisition.mcap_format import sha256_file

    path = Path(given) if given else settings.resolve(settings.get("decode.dbc"))
    if not path.is_file():
        if given:
            raise BusmapError(f"{path}: no such DBC")
        return None
    return sha256_file(path)


def _ready(line: str) -> None:
    """Say that the command is ready, once: a line on stderr (a script waits for it) and
    READY=1 to systemd (``Type=notify``, acquisition/sd_notify.py)."""
    from acquisition.sd_notify import notify

    print(line, file=sys.stderr, flush=True)
    notify(f"READY=1\nSTATUS={line}")


def _run_log(args) -> int:
    from acquisition.python_can import import_can

    import_can()  # the logger writes MCAP only: python-can without its MF4 stack (fast start)
    from acquisition.logger import BusLogger, LoggerConfig

    settings = _settings(args)
    sec = settings.section("logger")
    out_dir = Path(args.output) if args.output else settings.resolve(sec["output_dir"])
    cfg = LoggerConfig.from_settings(
        settings, interface=args.interface or sec["interface"],
        channels=args.channel or list(sec["channels"]), output_dir=out_dir,
        vehicle=args.vehicle or settings.get("vehicle.id"),
        bitrate_bps=args.bitrate or sec.get("bitrate_bps"),
        rotate_bytes=args.rotate_bytes, rotate_s=args.rotate_s)
    cfg.bus_options.update(dict(args.bus_option))
    gps = None
    if args.gps:
        from acquisition.gps import GpsReader, open_source

        gps = GpsReader(open_source(args.gps, default_baud=sec["gps_baud"]), retry_s=sec["gps_retry_s"])
    status = sys.stderr.isatty() if args.status is None else args.status
    where = f"{cfg.interface} {', '.join(cfg.channels)}"
    logger = BusLogger(cfg, gps=gps, status=status, dbc_sha256=_dbc_hash(settings, args.dbc),
                       on_ready=lambda: _ready(f"busmap log: listening on {where} -> {out_dir}"))
    print(f"busmap log: opening {where} (listen-only; SIGTERM or Ctrl-C stops)",
          file=sys.stderr, flush=True)
    old = _install_signals(logger.stop)
    try:
        summary = logger.run(duration_s=args.duration)
    finally:
        _restore_signals(old)
    _print_log_summary(summary)
    return 0


def _print_log_summary(s) -> None:
    out = sys.stderr
    print(f"busmap log: {s.stop_reason}; {s.frames_written:,} frames in {len(s.files)} file(s), "
          f"{s.duration_s:.1f} s", file=out)
    for name, b in s.buses.items():
        line = (f"  {name}: {b['written']:,} frames, {b['error_frames']} error frames "
                f"({b['bus_off']} bus-off, {b['bus_error']} bus-error), {len(b['gaps'])} gaps")
        if b["dropped"]:
            line += f", {b['dropped']:,} DROPPED by busmap (queue full)"
        print(line, file=out)
    if s.gps_sentences or s.gps_bad_checksum:
        print(f"  gps: {s.gps_sentences:,} sentences, {s.gps_bad_checksum} bad checksum", file=out)
    print(f"  queue high-water mark {s.queue_high_water} blocks; "
          f"{s.dropped_by_busmap:,} frames dropped by busmap, "
          f"{s.dropped_by_kernel:,} dropped by the kernel before busmap read them", file=out)
    for f in s.files:
        print(f"  {f}", file=out)


# ----------------------------------------------------------------------------- replay
def replay_command(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="send a recording onto a (virtual) CAN bus at its recorded timing",
        description="Send a recording (MCAP, a folder of them, or candump/asc/blf/... logs) at "
                    "its recorded timing, drift-free. Only virtual buses (python-can 'virtual', "
                    "SocketCAN vcan/vxcan) unless --allow-physical-bus names the channel: "
                    "frames injected into a vehicle's bus can make it act.")
    p.add_argument("recording", metavar="REC", help="REC.mcap, a folder of recordings, or a log")
    p.add_argument("--channel", required=True, help="CAN channel to send on, e.g. vcan0")
    p.add_argument("--interface", default=None, help="python-can interface (default [replay] interface)")
    p.add_argument("--speed", type=float, default=1.0, help="time factor (2.0: twice as fast)")
    p.add_argument("--loop", action="store_true", help="repeat until stopped")
    p.add_argument("--bus", action="append", default=None, metavar="NAME",
                   help="replay only these buses of the recording (default all, merged in time)")
    p.add_argument("--allow-physical-bus", default=None, metavar="CHANNEL",
                   help="allow sending on this non-virtual channel (must equal --channel)")
    p.add_argument("--bus-option", action="append", type=_option, default=[], metavar="KEY=VALUE")
    p.set_defaults(func=_run_replay)


def _run_replay(args) -> int:
    from acquisition import replay as rp

    settings = _settings(args)
    sec = settings.section("replay")
    interface = args.interface or sec["interface"]
    rec = Path(args.recording)
    if not rec.exists():
        raise BusmapError(f"{rec}: no such recording")
    from acquisition.python_can import import_can

    import_can(mf4=rec.suffix.lower() == ".mf4")
    why = rp.check_virtual(interface, args.channel, args.allow_physical_bus)
    print(f"busmap replay: {rec} -> {why}", file=sys.stderr)
    bus = rp.open_send_bus(interface, args.channel, **dict(args.bus_option))
    stop = threading.Event()
    old = _install_signals(lambda _name: stop.set())
    try:
        send, prepare = rp.sender_for(bus, interface)
        replayer = rp.Replayer(send, prepare=prepare, speed=args.speed, spin_s=sec["spin_s"],
                               retry_s=sec["retry_s"],
                               max_retries=sec["max_retries"], stop=stop,
                               progress=rp.print_progress if sys.stderr.isatty() else None)
        _ready(f"busmap replay: sending on {interface} {args.channel}")
        report = replayer.run(lambda: rp.recording_frames(rec, args.bus), loop=args.loop)
    finally:
        _restore_signals(old)
        bus.shutdown()
    d = report.as_dict()
    print(f"\nbusmap replay: {d['frames_sent']:,} frames in {d['passes']} pass(es), "
          f"{d['duration_s']:.2f} s; late p50 {d['late_p50_s'] * 1e3:.3f} ms, p99 "
          f"{d['late_p99_s'] * 1e3:.3f} ms, max {d['late_max_s'] * 1e3:.3f} ms; "
          f"{d['send_retries']} send retries, {d['error_frames_skipped']} error frames not sent"
          f"{' (stopped)' if d['stopped'] else ''}", file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------- recover
def recover_command(subparsers) -> None:
    p = subparsers.add_parser(
        "recover", help="rewrite a recording cut off by a crash, with its index",
        description="Rewrite an MCAP recording that a crash or power cut left without its "
                    "summary and index: every record up to the cut is kept, and the whole "
                    "records of a chunk cut in its compressed data that a streaming "
                    "decompressor can decode (saved and lost frames are printed).")
    p.add_argument("file", metavar="FILE", help="the cut-off recording")
    p.add_argument("-o", "--output", default=None, metavar="OUT.mcap",
                   help="where to write (default FILE with .recovered.mcap)")
    p.set_defaults(func=_run_recover)


def _run_recover(args) -> int:
    from acquisition.mcap_format import recover

    src = Path(args.file)
    if not src.is_file():
        raise BusmapError(f"{src}: no such file")
    dst = Path(args.output) if args.output else src.with_name(src.stem + ".recovered.mcap")
    settings = _settings(args)
    report = recover(src, dst, compression=settings.get("recording.compression"))
    state = report.lost.get(str(src), "complete: nothing was cut off")
    print(f"busmap recover: {report.frames:,} frames in {report.batches:,} batches -> {dst}",
          file=sys.stderr)
    print(f"  {src}: {state}", file=sys.stderr)
    if str(src) in report.salvaged:  # what of the cut record came back, and what did not
        print(f"  {report.salvaged[str(src)].text()}", file=sys.stderr)
    elif str(src) in report.bytes_unread:
        print(f"  {report.bytes_unread[str(src)]:,} bytes after the cut could not be read", file=sys.stderr)
    return 0
