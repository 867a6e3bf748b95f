"""``busmap import``, ``busmap export`` and ``busmap info``: logs in, recordings out, and back.

* ``busmap import LOG... -o REC.mcap`` reads candump (``-L`` and bracket), ASC, BLF, CSV or MF4
  logs into one recording, with the source files, their formats and the vehicle in its
  metadata, and prints what was read and what was rejected (file:line and why).
* ``busmap export REC.mcap -o OUT.log|.asc|.blf|.csv|.mf4`` writes a recording (or a time
  window / some buses of it) for other tools; ``OUT.log`` is ``candump -L`` for canplayer.
  ``--decoded -o OUT.mcap`` writes the decoded signals instead, as MCAP that Foxglove opens
  (one JSON channel per J1939 message, GPS as foxglove.LocationFix): the writer lives in
  identification and is found through the ``busmap.exporters`` entry points.
* ``busmap info REC.mcap`` prints a recording's frames per bus, time span and metadata.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from acquisition.errors import BusmapError
from acquisition.formats import (FORMATS, ImportReport, detect_format, get_format, read_frames,
                                 write_frames)
from acquisition.frames import FrameBatch

#: Files larger than this get a progress line on stderr while importing.
PROGRESS_BYTES = 32 << 20
PROGRESS_EVERY_S = 1.0
#: Rejected-line examples printed per file.
EXAMPLES_SHOWN = 5
#: Timestamps above this (ns) are taken as Unix time when printed (1973), else as relative.
_EPOCH_LIKE_NS = 100_000_000 * 1_000_000_000


# ----------------------------------------------------------------------------- helpers
def _format_names(readable: bool) -> list[str]:
    return sorted(n for n, s in FORMATS.items() if (s.reader if readable else s.writer))


def _existing_file(path: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise BusmapError(f"{p}: no such file")
    if p.is_dir() and not any(p.glob("*.mcap")):
        raise BusmapError(f"{p}: is a folder, not a log file")
    return p


def _time_text(ns: int | None) -> str:
    if ns is None:
        return "-"
    if ns >= _EPOCH_LIKE_NS:
        t = _dt.datetime.fromtimestamp(ns / 1e9, tz=_dt.timezone.utc)
        return t.isoformat(timespec="microseconds").replace("+00:00", "Z")
    return f"{ns / 1e9:.6f} s"


def _span_text(lo: int | None, hi: int | None) -> str:
    if lo is None:
        return "no frames"
    return f"{_time_text(lo)} .. {_time_text(hi)} ({(hi - lo) / 1e9:.3f} s)"


def _renamed(batches: Iterable[FrameBatch], bus: str | None, path: Path) -> Iterator[FrameBatch]:
    """Give every frame of a single-bus log the bus name ``bus``."""
    for batch in batches:
        if bus is not None:
            used = np.unique(batch.bus)
            if len(used) > 1:
                names = ", ".join(batch.buses[i] for i in used)
                raise BusmapError(f"{path}: --bus names one bus but this log has {names}")
            batch = FrameBatch(batch.timestamp_ns, batch.arbitration_id, batch.flags,
                               batch.length, batch.data, np.zeros(len(batch), np.int16), [bus])
        yield batch


class _Progress:
    """A progress line on stderr for big files, at most once a second."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.on = path.is_file() and path.stat().st_size > PROGRESS_BYTES
        self.last = time.monotonic()
        self.t0 = self.last

    def update(self, frames: int) -> None:
        now = time.monotonic()
        if self.on and now - self.last >= PROGRESS_EVERY_S:
            rate = frames / max(now - self.t0, 1e-9)
            print(f"\r  {self.path.name}: {frames:,} frames ({rate:,.0f}/s)", end="",
                  file=sys.stderr, flush=True)
            self.last = now

    def done(self) -> None:
        if self.on and self.last != self.t0:
            print(file=sys.stderr)


class _Stats:
    """Frames per bus and time span of what went through."""

    def __init__(self) -> None:
        self.per_bus: dict[str, int] = {}
        self.lo: int | None = None
        self.hi: int | None = None

    def add(self, batch: FrameBatch) -> None:
        if not len(batch):
            return
        counts = np.bincount(batch.bus, minlength=len(batch.buses))
        for name, n in zip(batch.buses, counts):
            if n:
                self.per_bus[name] = self.per_bus.get(name, 0) + int(n)
        lo, hi = int(batch.timestamp_ns.min()), int(batch.timestamp_ns.max())
        self.lo = lo if self.lo is None else min(self.lo, lo)
        self.hi = hi if self.hi is None else max(self.hi, hi)

    @property
    def frames(self) -> int:
        return sum(self.per_bus.values())


def _print_report(report: ImportReport, out) -> None:
    name = Path(report.path).name
    line = f"  {name} ({report.format}): {report.frames:,} frames"
    if report.lines:
        line += f" from {report.lines:,} lines"
    line += f", {report.rejected:,} rejected"
    print(line, file=out)
    for line_no, reason, text in report.rejected_examples[:EXAMPLES_SHOWN]:
        print(f"    {report.path}:{line_no}: {reason}: {text[:120]!r}", file=out)
    if report.rejected > EXAMPLES_SHOWN:
        print(f"    ... and {report.rejected - EXAMPLES_SHOWN:,} more rejected lines", file=out)
    for note in report.notes:
        print(f"    note: {note}", file=out)


# ----------------------------------------------------------------------------- import
def import_command(subparsers) -> None:
    p = subparsers.add_parser(
        "import", help="read candump/asc/blf/csv/mf4 logs into one MCAP recording",
        description="Read one or more CAN logs into one busmap recording (MCAP). Bad lines "
                    "are counted and shown (file:line: reason); every good frame is kept.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="log files")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mcap", help="recording to write")
    p.add_argument("--format", choices=_format_names(readable=True), default=None,
                   help="input format (default: from the extension; .log by content)")
    p.add_argument("--bus", default=None, metavar="NAME",
                   help="bus name for the frames of single-bus logs (e.g. can0)")
    p.add_argument("--vehicle", default=None, metavar="ID", help="vehicle id for the metadata")
    p.add_argument("--strict", action="store_true",
                   help="stop at the first bad line (error names file and line)")
    p.set_defaults(func=run_import)


def run_import(args: argparse.Namespace) -> int:
    from acquisition.mcap_format import McapFrameWriter

    inputs = [_existing_file(p) for p in args.inputs]
    out = Path(args.output)
    if any(p.resolve() == out.resolve() for p in inputs):
        raise BusmapError(f"{out}: the output is also an input")
    formats = [args.format or detect_format(p) for p in inputs]
    for path, fmt in zip(inputs, formats):
        if get_format(fmt).reader is None:
            raise BusmapError(f"{path}: busmap cannot read the {fmt} format")
    meta = {"source_files": ",".join(p.name for p in inputs),
            "source_formats": ",".join(formats)}
    if args.vehicle:
        meta["vehicle"] = args.vehicle
    partial = out.with_name(out.name + ".partial")
    stats, reports = _Stats(), []
    try:
        with McapFrameWriter(partial, metadata=meta) as writer:
            for path, fmt in zip(inputs, formats):
                report = ImportReport(str(path), fmt)
                reports.append(report)
                progress = _Progress(path)
                batches = read_frames(path, fmt, report, strict=args.strict)
                for batch in _renamed(batches, args.bus, path):
                    writer.write(batch)
                    stats.add(batch)
                    progress.update(report.frames)
                progress.done()
            writer.add_metadata("busmap.import", {
                "source_files": meta["source_files"],
                "frames": stats.frames,
                "rejected_lines": sum(r.rejected for r in reports),
                **{f"rejected_lines.{Path(r.path).name}": r.rejected for r in reports},
            })
        os.replace(partial, out)
    finally:
        if partial.exists():
            partial.unlink()
    print(f"busmap import: {len(inputs)} file(s) -> {out}")
    for report in reports:
        _print_report(report, sys.stdout)
    buses = ", ".join(f"{b} ({n:,} frames)" for b, n in stats.per_bus.items()) or "none"
    print(f"  buses: {buses}")
    print(f"  time: {_span_text(stats.lo, stats.hi)}")
    print(f"  total: {stats.frames:,} frames, {sum(r.rejected for r in reports):,} rejected lines")
    if stats.frames == 0:
        print("busmap import: warning: no frames were read", file=sys.stderr)
        return 1
    return 0


# ----------------------------------------------------------------------------- export
def export_command(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="write a recording as candump -L, asc, blf, csv or mf4",
        description="Write a recording (or a window / some buses of it) in another format. "
                    "OUT.log is candump -L, which canplayer replays.")
    p.add_argument("recording", metavar="REC.mcap", help="recording (or any readable log)")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="file to write")
    p.add_argument("--format", choices=_format_names(readable=False), default=None,
                   help="output format (default: from the extension)")
    p.add_argument("--start", type=float, default=None, metavar="S",
                   help="first second to export, relative to the recording's first frame")
    p.add_argument("--end", type=float, default=None, metavar="S",
                   help="second to stop at (exclusive), relative to the first frame")
    p.add_argument("--bus", action="append", default=None, metavar="NAME",
                   help="export only this bus (repeatable)")
    p.add_argument("--decoded", action="store_true",
                   help="write the decoded J1939 signals as MCAP for Foxglove (OUT.mcap: one "
                        "JSON channel per message, GPS as foxglove.LocationFix) instead of frames")
    p.set_defaults(func=run_export)


def _time_ordered(batches: Iterable[FrameBatch]) -> Iterator[FrameBatch]:
    """Interleave buses by time again: MCAP stores each bus's frames in its own batches."""
    for batch in batches:
        if len(batch) and batch.bus.min() != batch.bus.max():
            batch = batch.take(np.argsort(batch.timestamp_ns, kind="stable"))
        yield batch


def _window(batches, lo_ns, hi_ns, buses) -> Iterator[FrameBatch]:
    """The time/bus filter for sources whose reader cannot apply it."""
    for batch in batches:
        keep = np.ones(len(batch), bool)
        if lo_ns is not None:
            keep &= batch.timestamp_ns >= lo_ns
        if hi_ns is not None:
            keep &= batch.timestamp_ns < hi_ns
        if buses is not None:
            keep &= np.isin(batch.bus_names().astype(str), list(buses))
        yield batch if keep.all() else batch.take(keep)


def _first_time_ns(path: Path, fmt: str) -> int | None:
    if fmt == "mcap":
        from acquisition.mcap_format import summarize

        return summarize(path)["start_ns"]
    for batch in read_frames(path, fmt):
        if len(batch):
            return int(batch.timestamp_ns.min())
    return None


def run_export(args: argparse.Namespace) -> int:
    src = _existing_file(args.recording)
    out = Path(args.output)
    if src.resolve() == out.resolve():
        raise BusmapError(f"{out}: the output is also the input")
    src_fmt = "mcap" if src.is_dir() else detect_format(src)
    if args.decoded:
        exporter = _decoded_exporter(out, args.format)
    else:
        out_fmt = args.format or detect_format(out, for_writing=True)
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise BusmapError(f"--end {args.end} s is not after --start {args.start} s")
    lo_ns = hi_ns = None
    if args.start is not None or args.end is not None:
        t0 = _first_time_ns(src, src_fmt) or 0
        lo_ns = None if args.start is None else t0 + round(args.start * 1e9)
        hi_ns = None if args.end is None else t0 + round(args.end * 1e9)
    buses = None if args.bus is None else set(args.bus)
    report = ImportReport(str(src), src_fmt)
    if src_fmt == "mcap":
        batches = read_frames(src, src_fmt, report, start_ns=lo_ns, end_ns=hi_ns, buses=buses)
    else:
        batches = _window(read_frames(src, src_fmt, report), lo_ns, hi_ns, buses)
    stats = _Stats()

    def counted():
        for batch in _time_ordered(batches):
            stats.add(batch)
            yield batch

    if args.decoded:
        return _run_decoded_export(exporter, counted(), out, src, stats, report, args.config)
    n = write_frames(out, counted(), out_fmt)
    print(f"busmap export: {n:,} frames -> {out} ({out_fmt}); {_span_text(stats.lo, stats.hi)}")
    for note in report.notes:
        print(f"  note: {note}")
    if n == 0:
        print("busmap export: warning: no frames in the selection", file=sys.stderr)
        return 1
    return 0


def _decoded_exporter(out: Path, fmt: str | None):
    """The ``decoded`` exporter of the ``busmap.exporters`` entry points (identification)."""
    from importlib.metadata import entry_points

    if fmt not in (None, "mcap") or out.suffix.lower() != ".mcap":
        raise BusmapError(f"{out}: --decoded writes MCAP; name the output .mcap")
    found = [ep for ep in entry_points(group="busmap.exporters") if ep.name == "decoded"]
    if not found:
        raise BusmapError("--decoded needs busmap's identification package (no 'decoded' "
                          "exporter is installed)")
    try:
        return found[0].load()
    except (ImportError, AttributeError) as err:
        raise BusmapError(f"--decoded: the decoded exporter cannot be loaded: {err}") from None


def _run_decoded_export(exporter, batches, out: Path, src: Path, stats: _Stats,
                        report: ImportReport, config) -> int:
    from acquisition.settings import Settings

    result = exporter(batches, out, settings=Settings.load(config), source=str(src))
    print(f"busmap export --decoded: {stats.frames:,} frames, {_span_text(stats.lo, stats.hi)}")
    print(result["text"])
    for note in report.notes:
        print(f"  note: {note}")
    if stats.frames == 0:
        print("busmap export: warning: no frames in the selection", file=sys.stderr)
        return 1
    return 0


# ----------------------------------------------------------------------------- info
def info_command(subparsers) -> None:
    p = subparsers.add_parser("info", help="frames, buses, time span and metadata of a recording")
    p.add_argument("recording", metavar="REC.mcap", help="recording (or folder of them)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run_info)


def run_info(args: argparse.Namespace) -> int:
    from acquisition.mcap_format import summarize

    src = _existing_file(args.recording)
    if src.is_file() and detect_format(src) != "mcap":
        raise BusmapError(f"{src}: not an MCAP recording (busmap info reads .mcap; "
                          "busmap import converts logs)")
    summary = summarize(src)
    if args.json:
        print(json.dumps(summary, indent=1, default=str))
        return 0
    print(f"{src}: {summary['frames']:,} frames in {summary['batches']:,} batches, "
          f"{len(summary['files'])} file(s)")
    for bus, n in summary["frames_per_bus"].items():
        print(f"  bus {bus}: {n:,} frames")
    print(f"  time: {_span_text(summary['start_ns'], summary['end_ns'])}")
    for name in summary.get("truncated_files", []):
        print(f"  cut off: {name}: {summary['lost'].get(name, '')} "
              f"({summary['bytes_unread'].get(name, 0):,} bytes unread)")
        if name in summary.get("salvaged", {}):
            print(f"    {summary['salvaged'][name]['text']}")
    for name, n in summary.get("ignored_messages", {}).items():
        print(f"  {name}: {n:,} messages of other channels ignored")
    for record, values in summary["metadata"].items():
        print(f"  metadata {record}:")
        for key, value in values.items():
            print(f"    {key} = {value}")
    return 0
