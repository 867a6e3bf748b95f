"""Vector ASC (ASCII log of CANoe/CANalyzer), through python-can's ASCReader / ASCWriter.

Round trip busmap -> .asc -> busmap, as exact as the format allows:

* ids, 11/29-bit, remote, CAN FD with BRS/ESI, direction (Rx/Tx), length and data: exact.
* timestamps: written relative to the first frame with 6 decimals, so exact to 1 µs relative
  to the first frame; the absolute start is the ``Begin Triggerblock`` date, which holds
  milliseconds in local time (python-can's unpadded milliseconds are fixed here), so all
  frames share one shift of less than 1 ms; a file read in another time zone is shifted by
  the zone difference, as in CANoe. Read back
  with ``relative_timestamp=False`` (absolute times), rounded to 1 µs.
* buses are channel numbers (1-based in the file): ``canN`` <-> channel N+1; other names are
  read back as ``canN`` (see :func:`acquisition.formats.check_channels`).
* a CAN FD frame with no data comes back from ASCReader as a remote frame; the reader
  clears that remote flag again (CAN FD has no remote frames).
* error frames keep only their time and channel (ASC's ``ErrorFrame`` has no id or data).

Lines python-can does not recognise (comments, statistics, J1939 or other events) are
skipped by ASCReader and cannot be counted; frames it recognises are all kept.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from acquisition.formats import (FormatSpec, ImportReport, messages_to_batches,
                                 open_whole_lines, write_messages)
from acquisition.frames import FLAG_FD, FLAG_REMOTE, FrameBatch


def read_asc(path: Path, *, report: ImportReport | None = None, strict: bool = False,
             **_: object) -> Iterator[FrameBatch]:
    import can

    report = report if report is not None else ImportReport(str(path), "asc")
    # Vector's and python-can's writers end the file with "End TriggerBlock", maybe no newline
    lines = open_whole_lines(path, report, complete=lambda tail: tail.strip() == b"End TriggerBlock")
    reader = can.ASCReader(lines, relative_timestamp=False)
    try:
        for batch in messages_to_batches(reader, report, time_unit_ns=1000):
            # ASCReader takes a CAN FD frame with no data for a remote frame, which CAN FD
            # does not have (ISO 11898-1:2015, 10.4.2.3): undo that.
            fd = (batch.flags & FLAG_FD) != 0
            batch.flags[fd] &= np.uint8(~FLAG_REMOTE & 0xFF)
            yield batch
    finally:
        reader.stop()


def _writer_class():
    import can

    class ASCWriter(can.ASCWriter):
        """python-can 4.6's ASCWriter writes the milliseconds of its dates unpadded
        (``08:50:31.1`` for 1 ms, which its reader and CANoe take as 100 ms): pad them."""

        def _format_header_datetime(self, dt):
            return dt.strftime(self.FORMAT_DATE.format(f"{dt.microsecond // 1000:03d}"))

    return ASCWriter


def write_asc(path: Path, batches: Iterable[FrameBatch], *, metadata: dict | None = None,
              **_: object) -> int:
    return write_messages(_writer_class()(str(path)), batches, "asc")


FORMATS = (FormatSpec("asc", (".asc",), read_asc, write_asc, "Vector ASC (python-can)"),)
