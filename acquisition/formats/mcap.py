"""busmap's own recording format (MCAP, frames in columnar batches), via
:mod:`acquisition.mcap_format`. Lossless: every FrameBatch field round-trips exactly.

Reading streams the file (bounded memory) and accepts a folder of rotated recordings.
A file cut off by a crashed logger is read up to the cut, a cut chunk's whole batches
included; what was saved and lost goes into the report's ``cut_off`` and notes.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

from acquisition.formats import FormatSpec, ImportReport
from acquisition.frames import FrameBatch


def read_mcap(path: Path, *, report: ImportReport | None = None, strict: bool = False,
              start_ns: int | None = None, end_ns: int | None = None, buses=None, ids=None,
              **_: object) -> Iterator[FrameBatch]:
    """Frames of a recording; ``start_ns <= t < end_ns``, ``buses`` and ``ids`` filter."""
    from acquisition import mcap_format

    report = report if report is not None else ImportReport(str(path), "mcap")
    read = mcap_format.ReadReport()
    try:
        for batch in mcap_format.iter_batches(path, start_ns=start_ns, end_ns=end_ns,
                                              buses=buses, ids=ids, report=read):
            report.frames += len(batch)
            yield batch
    finally:
        for name in read.truncated_files:
            salvage = read.salvaged.get(name)
            lost = f"{read.lost.get(name, '')} ({read.bytes_unread.get(name, 0)} bytes unread)"
            report.cut(name, lost + (f"; {salvage.text()}" if salvage else ""),
                       frames_salvaged=salvage.frames if salvage else 0,
                       frames_lost=salvage.partial_message_frames if salvage else None,
                       bytes_unread=read.bytes_unread.get(name, 0),
                       salvage=salvage.as_dict() if salvage else None)
        for name, n in read.ignored_messages.items():
            report.note(f"{name}: {n} messages of other channels ignored")


def write_mcap(path: Path, batches: Iterable[FrameBatch], *, metadata: dict | None = None,
               compression: str = "zstd", bitrates: dict | None = None, **_: object) -> int:
    """Write a recording; ``metadata`` goes into its ``busmap.recording`` record."""
    from acquisition.mcap_format import McapFrameWriter

    with McapFrameWriter(path, metadata={str(k): str(v) for k, v in (metadata or {}).items()},
                         compression=compression, bitrates=bitrates) as writer:
        for batch in batches:
            writer.write(batch)
    return writer.frames_written


FORMATS = (FormatSpec("mcap", (".mcap",), read_mcap, write_mcap,
                      "busmap recording (MCAP, columnar frame batches)"),)
