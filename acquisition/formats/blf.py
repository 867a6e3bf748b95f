"""Vector BLF (binary logging format), through python-can's BLFReader / BLFWriter.

Round trip busmap -> .blf -> busmap:

* ids, 11/29-bit, remote, CAN FD with BRS/ESI, direction, length and data: exact.
* timestamps: python-can stores the file start truncated to 1 ms and every object's offset
  from it in nanoseconds (``TIME_ONE_NANS``), so the file itself is ns-exact; python-can
  hands them over as float seconds (~0.2 µs resolution at today's epoch), so the reader
  rounds to 1 µs: exact to 1 µs.
* buses are channel numbers (1-based in the file): ``canN`` <-> channel N+1.
* error frames keep time, channel and the id/data python-can writes (CAN_ERROR_EXT).

A file cut off (a logger that died, a copy cut short): a BLF file is a 144-byte header
(``LOGG``: file size, object count, written when the writer closes the file), then objects
(``LOBJ`` header: size, type), frames packed into zlib-compressed LOG_CONTAINER objects of
up to 128 kB. python-can's reader decompresses what there is of the last container with a
streaming zlib decompressor and reads the whole frames in it; busmap stops it before an
object header cut in the middle (where it would raise) and says in the report what was
saved of the cut container and what was lost (:func:`blf_layout`).
"""
from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from acquisition.errors import InputError
from acquisition.formats import (FormatSpec, ImportReport, PrefixReader, messages_to_batches,
                                 write_messages)
from acquisition.frames import FrameBatch

#: BLF file header: signature, header size, versions (8 bytes), file size, uncompressed size,
#: object count (python-can's ``FILE_HEADER_STRUCT``, its first 40 bytes)
_FILE_HEAD = struct.Struct("<4sL8xQQL")
#: object header: signature "LOBJ", header size, header version, object size, object type
_OBJ_HEAD = struct.Struct("<4sHHLL")
#: LOG_CONTAINER: compression method, uncompressed size
_CONTAINER_HEAD = struct.Struct("<H6xL4x")
_LOG_CONTAINER = 10


@dataclass
class BlfLayout:
    """Where a BLF file's whole objects end and what its header claims.

    ``whole_end``: the byte after the last whole object; ``cut_at``: start of the object cut
    off at the end (None: the file ends at an object boundary), ``cut_declared`` /
    ``cut_uncompressed``: that object's size and, for a container, its uncompressed size.
    ``header_file_size`` / ``object_count``: what the header says (144 and 0 while a writer
    still has the file open: python-can writes them on close)."""

    size: int
    header_file_size: int
    object_count: int
    whole_end: int
    cut_at: int | None = None
    cut_declared: int = 0
    cut_uncompressed: int = 0

    @property
    def header_complete(self) -> bool:
        return self.header_file_size > 144 or self.object_count > 0

    @property
    def readable_end(self) -> int:
        """Where python-can may read to without raising: a cut object's headers must be whole."""
        if self.cut_at is not None and self.size - self.cut_at >= _OBJ_HEAD.size + _CONTAINER_HEAD.size:
            return self.size
        return self.whole_end


def blf_layout(path: Path) -> BlfLayout:
    """Walk the object headers (a seek per object: containers are ~128 kB)."""
    with open(path, "rb") as fh:
        size = fh.seek(0, io.SEEK_END)
        fh.seek(0)
        head = fh.read(_FILE_HEAD.size)
        if not head or not b"LOGG".startswith(head[:4]):
            raise InputError("not a BLF file (it does not start with 'LOGG')", path=path)
        pos = _FILE_HEAD.unpack(head)[1] if len(head) == _FILE_HEAD.size else size + 1
        if pos > size:
            raise InputError(f"cut inside the BLF file header ({size} bytes): no frames", path=path)
        _, pos, file_size, _, count = _FILE_HEAD.unpack(head)
        layout = BlfLayout(size, file_size, count, min(pos, size))
        while pos < size:
            fh.seek(pos)
            obj = fh.read(_OBJ_HEAD.size + _CONTAINER_HEAD.size)
            if len(obj) < _OBJ_HEAD.size:
                layout.cut_at = pos
                return layout
            signature, _, _, obj_size, obj_type = _OBJ_HEAD.unpack_from(obj)
            if signature != b"LOBJ" or obj_size < _OBJ_HEAD.size:
                raise InputError(f"corrupt BLF object at byte {pos} (signature {signature!r}, "
                                 f"size {obj_size})", path=path)
            end = pos + obj_size + obj_size % 4  # python-can pads to obj_size % 4
            if pos + obj_size > size:
                layout.cut_at, layout.cut_declared = pos, obj_size
                if obj_type == _LOG_CONTAINER and len(obj) == _OBJ_HEAD.size + _CONTAINER_HEAD.size:
                    layout.cut_uncompressed = _CONTAINER_HEAD.unpack_from(obj, _OBJ_HEAD.size)[1]
                return layout
            pos = layout.whole_end = min(end, size)
    return layout


def _note_cut(report: ImportReport, path: Path, layout: BlfLayout, salvaged: int) -> None:
    if layout.cut_at is None and layout.header_complete and layout.header_file_size <= layout.size:
        return  # whole
    if layout.cut_at is None:
        lost = f"the file ends at byte {layout.size}, an object boundary"
    else:
        lost = (f"cut at byte {layout.size} inside the object at byte {layout.cut_at} "
                f"({layout.size - layout.cut_at:,} of its {layout.cut_declared:,} bytes)")
        if layout.cut_uncompressed:
            lost += (f"; {salvaged:,} frames read from what of it decompresses (zlib stream; "
                     f"{layout.cut_uncompressed:,} bytes uncompressed), a frame cut in the "
                     "middle is lost")
    frames_lost = None
    if layout.header_complete:  # closed once, then cut (a copy cut short)
        read = report.frames
        frames_lost = max(layout.object_count - read, 0)
        lost += (f"; the header counts {layout.object_count:,} objects and {layout.header_file_size:,} "
                 f"bytes: {frames_lost:,} not read")
    else:
        lost += "; the header was never completed (the writer did not close the file): the frames lost cannot be counted"
    report.cut(str(path), lost, frames_salvaged=salvaged, frames_lost=frames_lost,
               at_byte=layout.cut_at if layout.cut_at is not None else layout.size)


def read_blf(path: Path, *, report: ImportReport | None = None, strict: bool = False,
             **_: object) -> Iterator[FrameBatch]:
    import can

    report = report if report is not None else ImportReport(str(path), "blf")
    layout = blf_layout(Path(path))
    stream = io.BufferedReader(PrefixReader(open(path, "rb"), layout.readable_end))
    reader = can.BLFReader(stream)
    salvaged = [0]

    def counted():
        # messages python-can yields once it has read the cut object are salvaged ones
        for msg in reader:
            if layout.cut_at is not None and stream.tell() > layout.cut_at:
                salvaged[0] += 1
            yield msg

    try:
        yield from messages_to_batches(counted(), report, time_unit_ns=1000)
    except (can.io.blf.BLFParseError, struct.error, zlib.error) as err:
        where = "" if stream.closed else f" in the object before byte {stream.tell()}"
        raise InputError(f"corrupt BLF data{where}: {err or type(err).__name__}", path=path) from None
    finally:
        reader.stop()
    _note_cut(report, Path(path), layout, salvaged[0])


def write_blf(path: Path, batches: Iterable[FrameBatch], *, metadata: dict | None = None,
              **_: object) -> int:
    import can

    return write_messages(can.BLFWriter(str(path)), batches, "blf")


FORMATS = (FormatSpec("blf", (".blf",), read_blf, write_blf, "Vector BLF (python-can)"),)
