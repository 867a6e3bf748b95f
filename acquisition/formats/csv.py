"""python-can's CSV log (``timestamp,arbitration_id,extended,remote,error,dlc,data``).

Round trip busmap -> .csv -> busmap:

* ids, 11/29-bit, remote, error flag, length and data (base64): exact.
* timestamps: ``repr`` of python-can's float seconds; rounded to 1 µs on reading.
* the format has no bus, no CAN FD flags and no direction: all frames read back on
  ``can0`` as received classic frames. So the writer refuses (BusmapError) a batch with more
  than one bus or with CAN FD frames, rather than lose that silently; export one bus with
  ``--bus`` or use another format for CAN FD.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from acquisition.errors import BusmapError
from acquisition.formats import FormatSpec, ImportReport, messages_to_batches, open_whole_lines
from acquisition.frames import FLAG_BRS, FLAG_ESI, FLAG_FD, FLAG_TX, FrameBatch


def read_csv(path: Path, *, report: ImportReport | None = None, strict: bool = False,
             **_: object) -> Iterator[FrameBatch]:
    import can

    report = report if report is not None else ImportReport(str(path), "csv")
    reader = can.CSVReader(open_whole_lines(path, report))
    try:
        yield from messages_to_batches(reader, report, time_unit_ns=1000)
    finally:
        reader.stop()


def _check_lossless(batch: FrameBatch) -> None:
    if len(batch) and len(np.unique(batch.bus)) > 1:
        raise BusmapError(f"csv has no bus column; the frames are on {', '.join(batch.buses)}: "
                          "export one bus with --bus")
    if (batch.flags & (FLAG_FD | FLAG_BRS | FLAG_ESI)).any():
        raise BusmapError("csv cannot hold CAN FD frames; use candump, asc, blf, mf4 or mcap")


def write_csv(path: Path, batches: Iterable[FrameBatch], *, metadata: dict | None = None,
              **_: object) -> int:
    """Write python-can CSV; the direction (TX flag) is not stored (all read back as RX)."""
    import can

    count = 0
    with can.CSVWriter(str(path)) as writer:
        for batch in batches:
            _check_lossless(batch)
            for msg in batch.to_messages():
                writer.on_message_received(msg)
            count += len(batch)
    return count


FORMATS = (FormatSpec("csv", (".csv",), read_csv, write_csv, "python-can CSV"),)
