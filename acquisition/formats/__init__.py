"""File formats busmap imports and exports, found through one registry.

In the style of python-can's ``can/io``: one reader and one writer per format. Each module in
this package that defines ``FORMATS = (FormatSpec(...), ...)`` is a format; the registry
discovers the modules, so adding a format touches one file.

Every reader is ``reader(path, *, report=None, strict=False, **opts) -> Iterator[FrameBatch]``
and fills the :class:`ImportReport` it is given as it goes (lines read, frames, rejected
lines with examples). Every writer is ``writer(path, batches, *, metadata=None, **opts) -> int``
(frames written).
"""
from __future__ import annotations

import importlib
import io
import pkgutil
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from acquisition.errors import BusmapError, InputError
from acquisition.frames import FrameBatch

#: How many rejected lines an :class:`ImportReport` keeps verbatim.
MAX_EXAMPLES = 10


@dataclass
class ImportReport:
    """What a reader did with one file: nothing dropped goes uncounted.

    ``lines == frames + rejected + skipped`` for the text formats (``skipped``: blank lines and
    candump's error-frame explanation lines, which carry no frame). ``rejected_examples`` holds
    the first :data:`MAX_EXAMPLES` bad lines as ``(line_no, reason, text)``, line numbers from 1.
    ``cut_off[file]``: a file that ends early (a crash, a copy cut short): what its reader got
    back of the cut part and what was lost: ``frames_salvaged``; ``frames_lost``, the frames
    known to be lost (None: none can be counted), all of them if ``lost_exact``; ``lost``, a
    sentence. The frames read are in ``frames`` too.
    """

    path: str
    format: str
    lines: int = 0
    frames: int = 0
    rejected: int = 0
    rejected_examples: list = field(default_factory=list)
    skipped: int = 0
    notes: list = field(default_factory=list)
    cut_off: dict = field(default_factory=dict)

    def cut(self, path: str, lost: str, *, frames_salvaged: int = 0,
            frames_lost: int | None = None, lost_exact: bool = False, **details) -> None:
        """``path`` was cut off: ``lost`` says where and what (also as a note)."""
        self.cut_off[str(path)] = {"frames_salvaged": frames_salvaged, "frames_lost": frames_lost,
                                   "lost_exact": lost_exact, "lost": lost, **details}
        self.note(f"{path} was cut off: {lost}")

    def reject(self, line_no: int, reason: str, text: str) -> None:
        self.rejected += 1
        if len(self.rejected_examples) < MAX_EXAMPLES:
            self.rejected_examples.append((line_no, reason, text))

    def note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)


Reader = Callable[..., Iterator[FrameBatch]]
Writer = Callable[..., int]


@dataclass(frozen=True)
class FormatSpec:
    """One file format: its name, file name endings, and reader/writer (None if unsupported)."""

    name: str
    extensions: tuple
    reader: Reader | None
    writer: Writer | None
    description: str = ""
    #: For shared extensions (``.log``): ``sniff(first_bytes) -> bool``, True if the content is this format.
    sniff: Callable[[bytes], bool] | None = None


class _Registry(Mapping):
    """name -> FormatSpec, filled on first use from the modules of this package.

    Lazy so that importing ``acquisition.formats`` from a format module is not circular and
    asammdf/mcap are only imported when a format is used.
    """

    def __init__(self) -> None:
        self._specs: dict[str, FormatSpec] | None = None

    def _load(self) -> dict[str, FormatSpec]:
        if self._specs is None:
            specs: dict[str, FormatSpec] = {}
            for mod in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
                module = importlib.import_module(f"{__name__}.{mod.name}")
                for spec in getattr(module, "FORMATS", ()):
                    specs[spec.name] = spec
            self._specs = specs
        return self._specs

    def __getitem__(self, name: str) -> FormatSpec:
        return self._load()[name]

    def __iter__(self):
        return iter(self._load())

    def __len__(self) -> int:
        return len(self._load())


FORMATS: Mapping[str, FormatSpec] = _Registry()

_SNIFF_BYTES = 64 * 1024


def _suffix(path: Path) -> str:
    return path.suffix.lower()


def detect_format(path: str | Path, *, for_writing: bool = False) -> str:
    """Format name for ``path``: by extension, and for a shared one (``.log``) by content.

    Raises BusmapError naming the known extensions when none fits.
    """
    path = Path(path)
    ext = _suffix(path)
    candidates = [s for s in FORMATS.values() if ext in s.extensions
                  and (s.writer if for_writing else s.reader) is not None]
    if not candidates:
        known = sorted({e for s in FORMATS.values() for e in s.extensions
                        if (s.writer if for_writing else s.reader) is not None})
        raise BusmapError(f"{path}: unknown file type '{ext or path.name}' "
                          f"(known: {', '.join(known)}; or name one with --format)")
    if len(candidates) == 1 or for_writing:
        return candidates[0].name
    head = _read_head(path)
    for spec in candidates:
        if spec.sniff is not None and spec.sniff(head):
            return spec.name
    raise InputError(f"cannot tell which of {', '.join(s.name for s in candidates)} this is "
                     "from its first lines; name one with --format", path=path)


def _read_head(path: Path) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(_SNIFF_BYTES)
    except FileNotFoundError:
        raise BusmapError(f"{path}: no such file") from None
    except OSError as err:
        raise BusmapError(f"{path}: cannot read: {err.strerror}") from None


def get_format(name: str) -> FormatSpec:
    try:
        return FORMATS[name]
    except KeyError:
        raise BusmapError(f"unknown format '{name}' (known: {', '.join(sorted(FORMATS))})") from None


def read_frames(path: str | Path, fmt: str | None = None, report: ImportReport | None = None,
                **opts) -> Iterator[FrameBatch]:
    """Frames of ``path`` in batches; ``report`` (if given) is filled while reading.

    ``opts`` go to the format's reader (e.g. ``strict=True``: the first bad line raises
    InputError naming the file and line).
    """
    path = Path(path)
    if path.is_dir() and fmt in (None, "mcap"):
        fmt = "mcap"  # a folder of rotated recordings
    elif not path.is_file():
        raise BusmapError(f"{path}: no such file")
    name = fmt or detect_format(path)
    spec = get_format(name)
    if spec.reader is None:
        raise BusmapError(f"busmap cannot read the {name} format (write only)")
    if report is None:
        report = ImportReport(str(path), name)
    report.format = name
    return spec.reader(path, report=report, **opts)


def write_frames(path: str | Path, batches: Iterable[FrameBatch], fmt: str | None = None,
                 metadata: dict | None = None, **opts) -> int:
    """Write ``batches`` to ``path`` in ``fmt`` (default: from the extension); frames written."""
    name = fmt or detect_format(path, for_writing=True)
    spec = get_format(name)
    if spec.writer is None:
        raise BusmapError(f"busmap cannot write the {name} format (read only)")
    return spec.writer(Path(path), batches, metadata=metadata, **opts)


# ----------------------------------------------------------------------------- cut text files
#: Bytes read at a time from a text file's end to find its last newline.
_TAIL_BYTES = 64 * 1024


def whole_lines_end(path: Path) -> tuple[int, bytes]:
    """(byte where the file's whole lines end, the partial line after it: ``b""`` when the file
    ends in a newline). Reads the file's tail only."""
    with open(path, "rb") as fh:
        pos = fh.seek(0, 2)
        tail = b""
        while pos > 0:
            step = min(_TAIL_BYTES, pos)
            pos -= step
            fh.seek(pos)
            tail = fh.read(step) + tail
            nl = tail.rfind(b"\n")
            if nl >= 0:
                return pos + nl + 1, tail[nl + 1:]
    return 0, tail


def note_cut_line(report: ImportReport, path: Path, end: int, tail: bytes,
                  line_no: int | None = None) -> None:
    """A text log whose last line has no newline was cut off while that line was written
    (every writer busmap reads ends its lines): the line is not read, its frame is lost."""
    where = f"line {line_no}" if line_no is not None else f"the line at byte {end}"
    report.cut(str(path), f"the file ends inside {where} ({len(tail)} bytes, no newline): "
               "that line is not read, its frame is lost", frames_lost=1, at_byte=end,
               partial_line=tail[:120].decode("utf-8", "replace"))


class PrefixReader(io.RawIOBase):
    """The first ``limit`` bytes of a binary file, as a readable raw stream."""

    def __init__(self, fh, limit: int) -> None:
        self.fh, self.left = fh, limit

    def readable(self) -> bool:
        return True

    def tell(self) -> int:
        return self.fh.tell()

    def readinto(self, buf) -> int:
        n = self.fh.readinto(memoryview(buf)[:min(len(buf), self.left)])
        self.left -= n
        return n

    def close(self) -> None:
        self.fh.close()
        super().close()


def open_whole_lines(path: Path, report: ImportReport, complete=lambda tail: False):
    """A text stream of ``path`` that ends with its last whole line, for python-can's text
    readers, which take a cut last line for a frame or raise on it; the cut line goes to
    ``report`` (:func:`note_cut_line`) unless ``complete(tail)`` says the file ends so."""
    import locale

    end, tail = whole_lines_end(path)
    if tail.strip() and not complete(tail):
        note_cut_line(report, path, end, tail)
    else:
        end += len(tail)
    raw = PrefixReader(open(path, "rb"), end)
    # python-can opens a path in the locale's encoding; the same here
    return io.TextIOWrapper(io.BufferedReader(raw), encoding=locale.getpreferredencoding(False))


# ----------------------------------------------------------------------------- python-can formats
#: Messages converted per batch by the python-can based readers: bounded memory on GB files.
MESSAGE_CHUNK = 50_000


def channel_name(channel) -> str:
    """busmap bus name of a python-can channel: ints (0-based) become ``canN``."""
    if channel is None:
        return "can0"
    text = str(channel)
    return f"can{text}" if text.isdigit() else text


def channel_number(name: str) -> int | None:
    """The python-can channel number a bus name is written as (``can3`` -> 3), as
    ``can.util.channel2int`` does; None for names without a trailing number."""
    digits = len(name) - len(name.rstrip("0123456789"))
    return int(name[-digits:]) if digits else None


def messages_to_batches(messages: Iterable, report: ImportReport, *, time_unit_ns: int = 1,
                        chunk: int = MESSAGE_CHUNK) -> Iterator[FrameBatch]:
    """python-can ``Message`` objects -> FrameBatch es of ``chunk`` messages.

    Timestamps are rounded to ``time_unit_ns`` (the format's precision), which removes the
    float64 noise (~0.2 µs at today's epoch seconds) python-can's float timestamps carry.
    """
    import itertools

    it = iter(messages)
    while True:
        msgs = list(itertools.islice(it, chunk))
        if not msgs:
            return
        batch = FrameBatch.from_messages(msgs)
        remote = [i for i, m in enumerate(msgs) if m.is_remote_frame]
        if remote:  # a remote frame has a DLC but no data; from_messages counts data bytes
            batch.length[remote] = [min(msgs[i].dlc, batch.width) for i in remote]
        batch.buses = [channel_name(b) for b in batch.buses]
        if time_unit_ns > 1:
            half = time_unit_ns // 2
            batch.timestamp_ns = (batch.timestamp_ns + half) // time_unit_ns * time_unit_ns
        report.frames += len(batch)
        yield batch


def check_channels(buses: list, fmt: str) -> None:
    """Refuse bus names that a channel-number format would merge into one channel.

    Names are written as their trailing number (``vcan1`` -> channel 1, read back as
    ``can1``; no number -> channel 0); only a collision loses information, so only that is
    an error.
    """
    seen: dict[int, str] = {}
    for name in buses:
        number = channel_number(name) or 0
        if number in seen:
            raise BusmapError(f"{fmt} stores buses as channel numbers: {seen[number]} and {name} "
                              f"would both be channel {number}; export one bus at a time "
                              "with --bus")
        seen[number] = name


def write_messages(writer, batches: Iterable[FrameBatch], fmt: str) -> int:
    """Feed batches to a python-can writer as Messages; frames written."""
    count = 0
    with writer:
        for batch in batches:
            check_channels(batch.buses, fmt)
            for msg in batch.to_messages():
                writer.on_message_received(msg)
            count += len(batch)
    return count


__all__ = ["FORMATS", "FormatSpec", "ImportReport", "detect_format", "get_format",
           "read_frames", "write_frames", "MAX_EXAMPLES"]
