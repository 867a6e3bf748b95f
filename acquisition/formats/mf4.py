"""ASAM MDF 4 (.mf4) bus logging, through python-can's MF4Reader / MF4Writer (asammdf).

python-can writes the ASAM bus-logging layout: channel groups ``CAN_DataFrame``,
``CAN_RemoteFrame`` and ``CAN_ErrorFrame`` with channels ``<group>.BusChannel``, ``.ID``,
``.IDE``, ``.DLC``, ``.DataLength``, ``.DataBytes``, ``.Dir``, ``.EDL``, ``.BRS``, ``.ESI``
(ASAM MDF 4.1 associated standard "bus logging").

Round trip busmap -> .mf4 -> busmap:

* ids, 11/29-bit, remote, CAN FD with BRS/ESI, direction, length and data: exact.
* timestamps: float seconds relative to the header's start time; read back rounded to 1 µs.
* buses are ``BusChannel`` numbers: ``canN`` <-> N.
* writing is vectorised per batch into python-can's record layout (see
  ``BatchMF4Writer``); reading goes through MF4Reader, one Message per frame.
* frames come back merged in time order across the three groups (python-can's reader).

A file cut off cannot be salvaged: asammdf writes the data blocks first and the blocks that
describe their records (data groups, channel groups, channels: ASAM MDF 4.1 §6) after them,
when the file is closed, and the header's links point to them. Before a cut, the data has
no record layout, so busmap raises an :class:`InputError` saying where the file was cut and
which block is missing (:func:`mf4_cut`), instead of asammdf's error.
"""
from __future__ import annotations

import struct
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from acquisition.errors import InputError

from acquisition.formats import (FormatSpec, ImportReport, channel_number, check_channels,
                                 messages_to_batches)
from acquisition.frames import (FLAG_BRS, FLAG_ERROR, FLAG_ESI, FLAG_EXTENDED, FLAG_FD,
                                FLAG_REMOTE, FLAG_TX, FrameBatch)


#: MDF 4 block header ("##XX", reserved, length, link count) and where the header block is
_BLOCK_HEAD = struct.Struct("<4s4xQQ")
_HD_AT = 64


def _link(fh, at: int, size: int, index: int) -> tuple[str, int] | None:
    """(block id, link ``index``) of the block at ``at``; None if the block is not all there."""
    fh.seek(at)
    head = fh.read(_BLOCK_HEAD.size + 8 * (index + 1))
    if at + _BLOCK_HEAD.size > size or len(head) < _BLOCK_HEAD.size + 8 * (index + 1):
        return None
    block_id, length, _ = _BLOCK_HEAD.unpack_from(head)
    if at + length > size:
        return None
    return block_id.decode("latin-1"), struct.unpack_from("<Q", head, _BLOCK_HEAD.size + 8 * index)[0]


def mf4_cut(path: Path) -> str | None:
    """Why a cut MF4 file cannot be read: a data group (HD link 0, then each DG's link 0),
    its channel group (DG link 1, whole) or its data (DG link 2) lies past the end; or None."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        hd = _link(fh, _HD_AT, size, 0)
        if hd is None or hd[0] != "##HD":
            return f"cut at byte {size}, inside the file's header block" if size < 4096 else None
        at, seen = hd[1], set()
        while at and at not in seen:
            seen.add(at)
            links = [_link(fh, at, size, i) for i in range(3)]
            if None in links:
                return (f"cut at byte {size}, before the data group block at byte {at}, which "
                        "says how its records are laid out")
            if _link(fh, links[1][1], size, 0) is None:
                return f"cut at byte {size}, before the channel group block at byte {links[1][1]}"
            if links[2][1] >= size:
                return f"cut at byte {size}, before the data block at byte {links[2][1]}"
            at = links[0][1]
    return None


def read_mf4(path: Path, *, report: ImportReport | None = None, strict: bool = False,
             **_: object) -> Iterator[FrameBatch]:
    import can

    report = report if report is not None else ImportReport(str(path), "mf4")
    why = mf4_cut(Path(path))
    if why is not None:
        raise InputError(f"an MF4 file {why}: without the blocks asammdf writes when it closes "
                         "the file its data cannot be read, no frames are salvaged", path=path)
    try:
        reader = can.MF4Reader(str(path))
    except Exception as err:  # asammdf raises what its parser meets (ValueError, struct.error)
        raise InputError(f"asammdf cannot read it as MF4: {err}", path=path) from None
    try:
        yield from messages_to_batches(reader, report, time_unit_ns=1000)
    finally:
        reader.stop()


def _batch_writer_class():
    import can
    from can.io.mf4 import ERR_DTYPE, RTR_DTYPE, STD_DTYPE
    from can.util import len2dlc

    dlc_of_length = np.array([len2dlc(n) for n in range(65)], np.uint8)

    class BatchMF4Writer(can.MF4Writer):
        """python-can's MF4Writer, fed a whole FrameBatch per call.

        ``on_message_received`` appends one record per call through asammdf (~10 k
        frames/s); this fills python-can's own record layouts (``STD_DTYPE``, ``ERR_DTYPE``,
        ``RTR_DTYPE``, groups 0/1/2) for all frames of a batch at once, with the same values
        ``on_message_received`` writes.
        """

        def write_batch(self, batch: FrameBatch) -> None:
            if not len(batch):
                return
            start_ns = round(self._start_time * 1e6) * 1000
            rel_s = (batch.timestamp_ns - start_ns) / 1e9
            numbers = np.array([channel_number(b) or 0 for b in batch.buses], np.uint8)
            f = batch.flags
            remote = (f & FLAG_REMOTE) != 0
            error = ((f & FLAG_ERROR) != 0) & ~remote
            for group, dtype, rows in ((0, STD_DTYPE, ~remote & ~error), (1, ERR_DTYPE, error),
                                       (2, RTR_DTYPE, remote)):
                if rows.any():
                    self._mdf.extend(group, [(rel_s[rows], None),
                                             (self._records(batch, rows, dtype, numbers), None)])

        @staticmethod
        def _records(batch, rows, dtype, numbers):
            prefix = dtype.names[0].split(".")[0]
            rec = np.zeros(int(rows.sum()), dtype)
            f = batch.flags[rows]
            length = batch.length[rows]
            fd = (f & FLAG_FD) != 0
            rec[f"{prefix}.BusChannel"] = numbers[batch.bus[rows]]
            rec[f"{prefix}.ID"] = batch.arbitration_id[rows]
            rec[f"{prefix}.IDE"] = (f & FLAG_EXTENDED) != 0
            rec[f"{prefix}.Dir"] = (f & FLAG_TX) != 0
            if prefix == "CAN_RemoteFrame":
                rec[f"{prefix}.DLC"] = length
                return rec
            rec[f"{prefix}.DLC"] = np.where(fd, dlc_of_length[length], length)
            rec[f"{prefix}.DataLength"] = length
            rec[f"{prefix}.DataBytes"][:, :batch.width] = batch.data[rows][:, :64]
            rec[f"{prefix}.EDL"] = fd
            rec[f"{prefix}.BRS"] = fd & ((f & FLAG_BRS) != 0)
            rec[f"{prefix}.ESI"] = fd & ((f & FLAG_ESI) != 0)
            return rec

    return BatchMF4Writer


def write_mf4(path: Path, batches: Iterable[FrameBatch], *, metadata: dict | None = None,
              **_: object) -> int:
    count = 0
    with _batch_writer_class()(str(path)) as writer:
        for batch in batches:
            check_channels(batch.buses, "mf4")
            writer.write_batch(batch)
            count += len(batch)
    return count


FORMATS = (FormatSpec("mf4", (".mf4", ".mdf"), read_mf4, write_mf4,
                      "ASAM MDF 4 bus logging (python-can, asammdf)"),)
