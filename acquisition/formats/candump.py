"""can-utils ``candump`` logs: the ``-L`` log format (read and write) and the bracket format.

``-L`` (what ``candump -l`` writes and ``canplayer`` replays), one frame a line::

    (1543509533.000838) can0 0CF00400#207D87481400F087
    (1543509533.000900) can0 123#R            remote frame (``123#R3``: remote, DLC 3)
    (1543509533.001000) can0 123##1112233     CAN FD: flags nibble (BRS=1, ESI=2), then data
    (1543509533.002000) can0 20000080#0000000000000000   error frame (CAN_ERR_FLAG 0x20000000)
    (1543509533.003000) can0 123#1122 T       ``candump -x``: T = sent by this node, R = received

A 3-hex-digit id is an 11-bit (base) id, an 8-digit one 29-bit (extended), as in can-utils'
``lib.c`` (``parse_canframe``); the distinction is kept both ways. Timestamps are parsed as
integer seconds and fraction digits, so microseconds are exact; the writer truncates below 1 µs.
Round trip ``-L`` → busmap → ``-L`` is byte-identical for what candump writes, except: hex is
written upper case, the FD flags nibble is written without ``CANFD_FDF`` (4, implied by ``##``),
and ``R`` (received) direction markers are not written (only ``T``).

Bracket format (plain ``candump``, ``candump -t a|z|d``), read only::

     (000.005001)  can0  18FEDF00   [8]  8A A0 28 7D 7D FF FF F5
      can0  123   [2]  11 22                      untimestamped (plain candump)
      can0  123   [2]  remote request
      can0  123  [08]  11 22 33 44 55 66 77 88     two-digit length: CAN FD
      can0  TX B -  123  [08]  ...                 candump -x: direction, BRS, ESI

``-t d`` (delta) timestamps are detected (most steps go backwards) and summed; pass
``timestamps="delta"`` or ``"as-is"`` to decide yourself. Untimestamped lines get time 0 with
their order kept (a note in the report says so): their content is still worth decoding, and a
made-up clock would be worse than an obviously absent one. ASCII columns (``-a``) are ignored;
error-frame explanation lines (``-e``, starting with a tab) are counted as skipped.

Both readers are vectorised over 8 MiB chunks with numpy (delimiters located with
``searchsorted``, fields gathered into fixed-width character arrays): no Python per line.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from acquisition.errors import BusmapError, InputError
from acquisition.formats import FormatSpec, ImportReport, note_cut_line
from acquisition.frames import (CLASSIC_WIDTH, FD_LENGTHS, FD_WIDTH, FLAG_BRS, FLAG_ERROR,
                                FLAG_ESI, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE, FLAG_TX,
                                FrameBatch)

#: SocketCAN's error-frame flag in can_id (linux/can.h); CAN_ERR_MASK keeps the class bits.
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
CANFD_BRS = 0x01
CANFD_ESI = 0x02

CHUNK_BYTES = 8 << 20
_CHANNEL_WIDTH = 32

_HEXVAL = np.full(256, 255, np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEXVAL[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEXVAL[_c] = 10 + _i
_DECVAL = np.full(256, 255, np.uint8)
_DECVAL[48:58] = np.arange(10)
_HEXCHARS = np.frombuffer(b"0123456789ABCDEF", np.uint8)
_FD_LENGTH_OK = np.zeros(65, bool)
_FD_LENGTH_OK[list(FD_LENGTHS)] = True

SPACE, TAB, CR, LF = 32, 9, 13, 10


# ----------------------------------------------------------------------------- chunked lines
def _chunks(path: Path, report: ImportReport,
            chunk_bytes: int = CHUNK_BYTES) -> Iterator[tuple[bytes, int]]:
    """(text ending in a newline, number of the chunk's first line counted from 1). A last
    line without a newline was cut off while candump wrote it: it goes to ``report``."""
    line_no = 1
    carry = b""
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise BusmapError(f"{path}: no such file") from None
    with fh:
        while True:
            block = fh.read(chunk_bytes)
            if not block:
                break
            block = carry + block
            cut = block.rfind(b"\n") + 1
            if cut == 0:
                carry = block
                continue
            carry = block[cut:]
            yield block[:cut], line_no
            line_no += block.count(b"\n", 0, cut)
    if carry.strip():
        note_cut_line(report, path, Path(path).stat().st_size - len(carry), carry, line_no)


def _lines(buf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive, trailing whitespace and CR trimmed) of every line."""
    nl = np.flatnonzero(buf == LF)
    starts = np.empty_like(nl)
    starts[0] = 0
    starts[1:] = nl[:-1] + 1
    ends = nl.copy()
    while True:  # trailing blanks: a handful of passes at most
        trim = (ends > starts) & np.isin(buf[np.maximum(ends - 1, 0)], (SPACE, TAB, CR))
        if not trim.any():
            return starts, ends
        ends[trim] -= 1


def _positions(buf: np.ndarray, char: int) -> np.ndarray:
    """Sorted positions of ``char`` with a sentinel past the end, for :func:`_next`."""
    p = np.flatnonzero(buf == char)
    return np.append(p, len(buf))


def _next(pos: np.ndarray, at: np.ndarray) -> np.ndarray:
    """First position in ``pos`` at or after ``at`` (the sentinel when there is none)."""
    return pos[np.minimum(np.searchsorted(pos, at), len(pos) - 1)]


def _skip_spaces(buf: np.ndarray, at: np.ndarray, ends: np.ndarray) -> np.ndarray:
    at = at.copy()
    last = len(buf) - 1
    while True:
        more = (at < ends) & (buf[np.minimum(at, last)] == SPACE)
        if not more.any():
            return at
        at[more] += 1


def _token_end(buf: np.ndarray, begin: np.ndarray, ends: np.ndarray, width: int) -> np.ndarray:
    """First space (or line end) after ``begin``, looking at most ``width`` characters on."""
    last = len(buf) - 1
    out = np.minimum(begin + width, ends)
    pending = np.ones(len(begin), bool)
    for k in range(width):
        hit = pending & (buf[np.minimum(begin + k, last)] == SPACE) & (begin + k < out)
        out[hit] = begin[hit] + k
        pending &= ~hit
        if not pending.any():
            break
    return out


def _gather(buf: np.ndarray, begin: np.ndarray, length: np.ndarray, width: int) -> np.ndarray:
    """(n, width) characters ``buf[begin + k]`` for ``k < length``, 0 beyond.

    Column by column: ``width`` 1-D gathers are much cheaper than one 2-D index matrix.
    """
    last = len(buf) - 1
    out = np.zeros((len(begin), width), np.uint8)
    for k in range(min(width, int(length.max(initial=0)))):
        out[:, k] = np.where(k < length, buf[np.minimum(begin + k, last)], 0)
    return out


def _number(buf, begin, length, width, base):
    """Integer value of the digit strings (Horner, column by column), and the invalid rows."""
    table = _HEXVAL if base == 16 else _DECVAL
    last = len(buf) - 1
    value = np.zeros(len(begin), np.int64)
    bad = (length <= 0) | (length > width)
    for k in range(width):
        active = k < length
        if not active.any():
            break
        digit = table[buf[np.minimum(begin + k, last)]]
        bad |= active & (digit == 255)
        value = np.where(active, value * base + digit, value)
    return value, bad


def _hex_bytes(buf, begin, nbytes, stride, width):
    """(n, width) bytes from hex pairs at ``begin + stride*k``; and rows with a non-hex char."""
    last = len(buf) - 1
    data = np.zeros((len(begin), width), np.uint8)
    bad = np.zeros(len(begin), bool)
    for k in range(min(width, int(nbytes.max(initial=0)))):
        active = k < nbytes
        at = begin + stride * k
        hi = _HEXVAL[buf[np.minimum(at, last)]]
        lo = _HEXVAL[buf[np.minimum(at + 1, last)]]
        bad |= active & ((hi == 255) | (lo == 255))
        data[:, k] = np.where(active, (hi << 4) | (lo & 0x0F), 0)
    return data, bad


def _channels(buf, begin, length) -> tuple[np.ndarray, list[str]]:
    """Bus index of every row and the bus names (in order of first appearance)."""
    if len(begin) == 0:
        return np.zeros(0, np.int16), []
    chars = _gather(buf, begin, length, _CHANNEL_WIDTH)
    if (chars == chars[0]).all():  # the usual case: one bus
        return np.zeros(len(begin), np.int16), [chars[0].tobytes().rstrip(b"\0").decode("latin-1")]
    keys = np.ascontiguousarray(chars).view(f"V{_CHANNEL_WIDTH}").ravel()
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep first-seen order, as FrameBatch.from_messages does
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    names = [chars[first[i]].tobytes().rstrip(b"\0").decode("latin-1") for i in order]
    return rank[inverse.ravel()].astype(np.int16), names


class _Reasons:
    """Per-line rejection codes; the first failed check of a line is its reason."""

    def __init__(self, n: int) -> None:
        self.code = np.zeros(n, np.int16)
        self.text: list[str] = [""]

    def check(self, bad: np.ndarray, reason: str) -> None:
        self.text.append(reason)
        self.code[(self.code == 0) & bad] = len(self.text) - 1

    @property
    def ok(self) -> np.ndarray:
        return self.code == 0


def _report_bad(reasons: _Reasons, rows: np.ndarray, line0: int, chunk: bytes,
                starts, ends, report: ImportReport, strict: bool, path: Path) -> None:
    bad = np.flatnonzero(rows & ~reasons.ok)
    if len(bad) == 0:
        return
    if strict:
        i = int(bad[0])
        raise InputError(f"{reasons.text[reasons.code[i]]}: "
                         f"{chunk[starts[i]:ends[i]].decode('latin-1')!r}",
                         path=path, line=line0 + i)
    room = max(0, 10 - len(report.rejected_examples))
    for i in bad[:room]:
        report.reject(line0 + int(i), reasons.text[reasons.code[i]],
                      chunk[starts[i]:ends[i]].decode("latin-1"))
    report.rejected += len(bad) - min(room, len(bad))


def _ids(raw_id: np.ndarray, id_digits: np.ndarray, reasons: _Reasons):
    """11/29-bit id and flags from a 3- or 8-digit hex id (linux/can.h id layout)."""
    extended = id_digits == 8
    error = extended & ((raw_id & CAN_ERR_FLAG) != 0)
    reasons.check(~extended & (raw_id > CAN_SFF_MASK), "11-bit identifier above 7FF")
    reasons.check(extended & ((raw_id & ~(CAN_EFF_MASK | CAN_ERR_FLAG)) != 0),
                  "identifier above 29 bits (EFF/RTR flag bits set)")
    arb = np.where(error, raw_id & CAN_EFF_MASK, raw_id)
    flags = np.where(error, FLAG_ERROR, np.where(extended, FLAG_EXTENDED, 0))
    return arb.astype(np.uint32), flags.astype(np.uint8)


# ----------------------------------------------------------------------------- -L reader
def _parse_log_chunk(chunk: bytes, line0: int, report: ImportReport, strict: bool,
                     path: Path) -> FrameBatch:
    buf = np.frombuffer(chunk, np.uint8)
    starts, ends = _lines(buf)
    n = len(starts)
    last = len(buf) - 1
    at = lambda p: buf[np.minimum(p, last)]  # noqa: E731 - guarded indexing
    blank = ends == starts
    r = _Reasons(n)
    close = _next(_positions(buf, ord(")")), starts)
    dot = _next(_positions(buf, ord(".")), starts)
    spaces = _positions(buf, SPACE)
    r.check(~blank & ((at(starts) != ord("(")) | (close >= ends) | (dot > close)
                      | (at(close + 1) != SPACE)),
            "malformed line (expected '(seconds.fraction) channel id#data')")
    sec, bad_sec = _number(buf, starts + 1, dot - starts - 1, 12, 10)
    frac_len = close - dot - 1
    frac, bad_frac = _number(buf, dot + 1, frac_len, 9, 10)
    r.check(bad_sec | bad_frac, "bad timestamp")
    chan_end = _next(spaces, close + 2)
    r.check((chan_end >= ends) | (chan_end == close + 2), "malformed line (no channel or id)")
    r.check(chan_end - close - 2 > _CHANNEL_WIDTH, "channel name longer than 32 characters")
    hash_ = _next(_positions(buf, ord("#")), chan_end)
    r.check(hash_ >= ends, "malformed line (no '#' between id and data)")
    id_digits = hash_ - chan_end - 1
    r.check((id_digits != 3) & (id_digits != 8), "identifier must be 3 or 8 hex digits")
    raw_id, bad_id = _number(buf, chan_end + 1, id_digits, 8, 16)
    r.check(bad_id, "bad hex in identifier")
    fd = at(hash_ + 1) == ord("#")
    data_begin = hash_ + 1 + fd * 2  # FD: skip '#' and the flags nibble
    tail = np.minimum(_next(spaces, hash_), ends)
    direction = np.where(tail < ends, at(tail + 1), 0)
    r.check((tail < ends) & ((ends != tail + 2) | ~np.isin(direction, (ord("T"), ord("R")))),
            "unexpected text after the data (only ' T' or ' R' may follow)")
    fd_flags = _HEXVAL[at(hash_ + 2)]
    r.check(fd & ((tail <= hash_ + 2) | (fd_flags == 255)), "bad CAN FD flags nibble")
    remote = ~fd & (at(data_begin) == ord("R"))
    remote_digits = tail - data_begin - 1
    remote_len = np.where(remote_digits == 1, _HEXVAL[at(data_begin + 1)], 0)
    r.check(remote & ((remote_digits > 1) | (remote_len > 8)), "bad remote frame length")
    digits = tail - data_begin
    r.check(~remote & (digits % 2 == 1), "odd number of hex digits in data")
    nbytes = np.where(remote, remote_len, np.maximum(digits, 0) // 2)
    r.check(~fd & (nbytes > 8), "classic CAN frame with more than 8 data bytes")
    r.check(fd & ~_FD_LENGTH_OK[np.minimum(nbytes, 64)] | (nbytes > 64),
            "CAN FD data length is not one of 0-8, 12, 16, 20, 24, 32, 48, 64")
    arb, flags = _ids(raw_id, id_digits, r)
    data, bad_hex = _hex_bytes(buf, data_begin, np.where(remote, 0, np.minimum(nbytes, 64)), 2,
                               FD_WIDTH if (r.ok & (nbytes > 8)).any() else CLASSIC_WIDTH)
    r.check(bad_hex, "bad hex in data")

    good = r.ok & ~blank
    _report_bad(r, ~blank, line0, chunk, starts, ends, report, strict, path)
    report.lines += n
    report.skipped += int(blank.sum())
    flags = (flags | np.where(remote, FLAG_REMOTE, 0)
             | np.where(fd, FLAG_FD, 0)
             | np.where(fd & ((fd_flags & CANFD_BRS) != 0), FLAG_BRS, 0)
             | np.where(fd & ((fd_flags & CANFD_ESI) != 0), FLAG_ESI, 0)
             | np.where(direction == ord("T"), FLAG_TX, 0)).astype(np.uint8)
    ts = sec * 1_000_000_000 + frac * (10 ** (9 - np.clip(frac_len, 0, 9)))
    g = np.flatnonzero(good)
    bus, names = _channels(buf, close[g] + 2, chan_end[g] - close[g] - 2)
    batch = FrameBatch(ts[g], arb[g], flags[g], nbytes[g], data[g], bus, names or ["can0"])
    report.frames += len(batch)
    return batch


def _sniff_log(head: bytes) -> bool:
    """True if the first non-blank line looks like ``(sec.frac) channel id#...``."""
    for line in head.splitlines()[:20]:
        line = line.strip()
        if line:
            parts = line.split()
            return line.startswith(b"(") and len(parts) >= 3 and b"#" in parts[2]
    return False


def read_log(path: Path, *, report: ImportReport | None = None, strict: bool = False,
             chunk_bytes: int = CHUNK_BYTES, **_: object) -> Iterator[FrameBatch]:
    """Frames of a ``candump -L`` file, one batch per chunk; bad lines counted in ``report``."""
    path = Path(path)
    report = report if report is not None else ImportReport(str(path), "candump")
    for chunk, line0 in _chunks(path, report, chunk_bytes):
        batch = _parse_log_chunk(chunk, line0, report, strict, path)
        if len(batch):
            yield batch


# ----------------------------------------------------------------------------- bracket reader
def _parse_bracket_chunk(chunk: bytes, line0: int, report: ImportReport, strict: bool,
                         path: Path):
    buf = np.frombuffer(chunk, np.uint8)
    starts, ends = _lines(buf)
    n = len(starts)
    last = len(buf) - 1
    at = lambda p: buf[np.minimum(p, last)]  # noqa: E731 - guarded indexing
    continuation = (ends > starts) & (buf[starts] == TAB)  # candump -e explanation lines
    first = _skip_spaces(buf, starts, ends)
    blank = (first == ends) | continuation
    r = _Reasons(n)
    timed = at(first) == ord("(")
    close = _next(_positions(buf, ord(")")), first)
    dot = _next(_positions(buf, ord(".")), first)
    r.check(timed & ((close >= ends) | (dot > close)), "malformed timestamp")
    sec, bad_sec = _number(buf, first + 1, dot - first - 1, 12, 10)
    frac_len = close - dot - 1
    frac, bad_frac = _number(buf, dot + 1, frac_len, 9, 10)
    r.check(timed & (bad_sec | bad_frac), "bad timestamp")
    chan_begin = np.where(timed, _skip_spaces(buf, close + 1, ends), first)
    chan_end = _token_end(buf, chan_begin, ends, _CHANNEL_WIDTH + 1)
    lb = _next(_positions(buf, ord("[")), chan_end)
    rb = _next(_positions(buf, ord("]")), lb)
    r.check((chan_end >= ends) | (lb >= ends) | (rb >= ends),
            "malformed line (expected 'channel id [length] data')")
    r.check(chan_end - chan_begin > _CHANNEL_WIDTH, "channel name longer than 32 characters")
    id_end = lb.copy()
    while True:
        back = (id_end > chan_end) & (at(id_end - 1) == SPACE)
        if not back.any():
            break
        id_end[back] -= 1
    # the id is 3 or 8 hex digits (lib.c): look for its leading space there, not by search
    id_begin = np.where(at(id_end - 4) == SPACE, id_end - 3,
                        np.where(at(id_end - 9) == SPACE, id_end - 8, id_end))
    id_digits = id_end - id_begin
    r.check((id_digits != 3) & (id_digits != 8), "identifier must be 3 or 8 hex digits")
    # candump -x puts "TX B E" / "RX - -" between channel and id
    extra = _skip_spaces(buf, chan_end, ends)
    has_extra = extra < id_begin
    direction = np.where(has_extra, at(extra), 0)
    r.check(has_extra & (~np.isin(direction, (ord("T"), ord("R"))) | (at(extra + 1) != ord("X"))
                         | (_skip_spaces(buf, extra + 6, ends) != id_begin)
                         | ~np.isin(at(extra + 3), (ord("B"), ord("-")))
                         | ~np.isin(at(extra + 5), (ord("E"), ord("-")))),
            "malformed line (unexpected text between channel and id)")
    raw_id, bad_id = _number(buf, id_begin, id_digits, 8, 16)
    r.check(bad_id, "bad hex in identifier")
    len_digits = rb - lb - 1
    length, bad_len = _number(buf, lb + 1, len_digits, 2, 10)
    r.check(bad_len | (len_digits > 2), "bad length in [ ]")
    fd = len_digits == 2  # lib.c prints CAN FD lengths as [%02d]
    r.check(~fd & (length > 8), "classic CAN frame with more than 8 data bytes")
    r.check(fd & ~_FD_LENGTH_OK[np.clip(length, 0, 64)] | (length > 64),
            "CAN FD data length is not one of 0-8, 12, 16, 20, 24, 32, 48, 64")
    ds = _skip_spaces(buf, rb + 1, ends)
    quote = np.minimum(_next(_positions(buf, ord("'")), ds), ends)
    # tokens of the data field by a running count of token starts (space, then not space)
    starts_here = np.zeros(len(buf) + 1, np.int32)
    starts_here[2:] = (buf[1:] != SPACE) & (buf[:-1] == SPACE)
    token_count = np.cumsum(starts_here, dtype=np.int32)  # token_count[p+1]: starts <= p
    tokens = token_count[quote] - token_count[ds] + ((ds < quote) & (at(ds - 1) != SPACE))
    data_end = quote.copy()
    while True:  # back over the blanks before an ASCII column
        back = (data_end > ds) & (at(data_end - 1) == SPACE)
        if not back.any():
            break
        data_end[back] -= 1
    last_token = np.maximum(data_end - 10, ds)  # where ERRORFRAME starts, if it is last
    error_label = np.ones(n, bool)
    remote = (tokens == 2)
    for k, c in enumerate(b"ERRORFRAME"):
        error_label &= at(last_token + k) == c
    for k, c in enumerate(b"remote request"):
        remote &= at(ds + k) == c
    error_label &= (tokens > 0)
    tokens = tokens - error_label
    r.check(~remote & (tokens != length),
            "wrong length: [n] does not match the number of data bytes")
    nbytes = np.where(remote, 0, length)
    width = FD_WIDTH if (r.ok & (length > 8)).any() else CLASSIC_WIDTH
    data, bad_hex = _hex_bytes(buf, ds, np.minimum(nbytes, width), 3, width)
    k = np.arange(width)
    sep_at = ds[:, None] + 3 * k + 2
    sep_ok = (at(sep_at) == SPACE) | (sep_at >= ends[:, None]) | (k[None, :] >= nbytes[:, None])
    r.check(bad_hex, "bad hex in data")
    r.check(~sep_ok.all(axis=1), "malformed data (bytes must be two hex digits apart by spaces)")
    arb, flags = _ids(raw_id, id_digits, r)

    good = r.ok & ~blank
    _report_bad(r, ~blank, line0, chunk, starts, ends, report, strict, path)
    report.lines += n
    report.skipped += int(blank.sum())
    flags = (flags | np.where(remote, FLAG_REMOTE, 0) | np.where(fd, FLAG_FD, 0)
             | np.where(has_extra & (at(extra + 3) == ord("B")), FLAG_BRS, 0)
             | np.where(has_extra & (at(extra + 5) == ord("E")), FLAG_ESI, 0)
             | np.where(direction == ord("T"), FLAG_TX, 0)).astype(np.uint8)
    ts = np.where(timed, sec * 1_000_000_000 + frac * (10 ** (9 - np.clip(frac_len, 0, 9))), 0)
    g = np.flatnonzero(good)
    if (~timed[g]).any():
        report.note(f"{int((~timed[g]).sum())} frames had no timestamp (plain candump): "
                    "given time 0, order kept")
    bus, names = _channels(buf, chan_begin[g], chan_end[g] - chan_begin[g])
    remote_len = np.where(remote, length, nbytes)  # a remote request keeps its DLC
    batch = FrameBatch(ts[g], arb[g], flags[g], remote_len[g], data[g], bus, names or ["can0"])
    report.frames += len(batch)
    return batch


def _sniff_bracket(head: bytes) -> bool:
    for line in head.splitlines()[:20]:
        if line.strip():
            return b"[" in line and b"]" in line and b"#" not in line
    return False


def _looks_delta(ts_ns: np.ndarray) -> bool:
    """``candump -t d`` prints the time since the previous frame: most steps then go back."""
    if len(ts_ns) < 3:
        return False
    return float(np.mean(np.diff(ts_ns) < 0)) > 0.25


def read_bracket(path: Path, *, report: ImportReport | None = None, strict: bool = False,
                 timestamps: str = "auto", chunk_bytes: int = CHUNK_BYTES,
                 **_: object) -> Iterator[FrameBatch]:
    """Frames of a bracket-format candump file (plain, ``-t a``, ``-t z`` or ``-t d``).

    ``timestamps``: ``"auto"`` (delta if most steps go backwards in the first chunk),
    ``"delta"`` (cumulative sum) or ``"as-is"``.
    """
    if timestamps not in ("auto", "delta", "as-is"):
        raise BusmapError(f"timestamps must be auto, delta or as-is, not {timestamps!r}")
    path = Path(path)
    report = report if report is not None else ImportReport(str(path), "candump-bracket")
    delta = None if timestamps == "auto" else timestamps == "delta"
    offset_ns = 0
    for chunk, line0 in _chunks(path, report, chunk_bytes):
        batch = _parse_bracket_chunk(chunk, line0, report, strict, path)
        if not len(batch):
            continue
        if delta is None:
            delta = _looks_delta(batch.timestamp_ns)
            if delta:
                report.note("timestamps are deltas (candump -t d): summed from 0")
        if delta:
            batch.timestamp_ns = np.cumsum(batch.timestamp_ns) + offset_ns
            offset_ns = int(batch.timestamp_ns[-1])
        yield batch


# ----------------------------------------------------------------------------- -L writer
def _digits(values: np.ndarray, width: int) -> np.ndarray:
    """(n, width) ASCII decimal digits, zero-padded."""
    out = np.empty((len(values), width), np.uint8)
    v = values.astype(np.int64)
    for k in range(width - 1, -1, -1):
        out[:, k] = 48 + v % 10
        v = v // 10
    return out


def _hex_chars(values: np.ndarray, width: int) -> np.ndarray:
    out = np.empty((len(values), width), np.uint8)
    v = values.astype(np.uint64)
    for k in range(width - 1, -1, -1):
        out[:, k] = _HEXCHARS[(v & np.uint64(15)).astype(np.intp)]
        v = v >> np.uint64(4)
    return out


def _const(n: int, text: bytes) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(np.frombuffer(text, np.uint8), (n, 1)), np.full(n, len(text))


def format_log(batch: FrameBatch) -> bytes:
    """``candump -L`` text of a batch (vectorised: fields as character matrices, then masked)."""
    n = len(batch)
    if n == 0:
        return b""
    ts = batch.timestamp_ns
    if (ts < 0).any():
        raise BusmapError("candump -L cannot hold timestamps before 1970 (negative)")
    sec = ts // 1_000_000_000
    usec = (ts % 1_000_000_000) // 1000  # -L holds microseconds; below is truncated
    sec_width = max(10, len(str(int(sec.max()))))
    f = batch.flags
    error = (f & FLAG_ERROR) != 0
    extended = ((f & FLAG_EXTENDED) != 0) | error
    fd = (f & FLAG_FD) != 0
    remote = ((f & FLAG_REMOTE) != 0) & ~fd
    names = [f"{b} ".encode() for b in batch.buses]
    name_width = max(len(x) for x in names)
    name_mat = np.zeros((len(names), name_width), np.uint8)
    for i, x in enumerate(names):
        name_mat[i, :len(x)] = np.frombuffer(x, np.uint8)
    name_len = np.array([len(x) for x in names])

    ids = _hex_chars(batch.arbitration_id.astype(np.uint64) | np.where(error, CAN_ERR_FLAG, 0).astype(np.uint64), 8)
    ids[~extended, :3] = ids[~extended, 5:8]
    sep = np.zeros((n, 3), np.uint8)
    sep[:, 0] = ord("#")
    sep[:, 1] = np.where(fd, ord("#"), 0)
    nibble = np.where((f & FLAG_BRS) != 0, CANFD_BRS, 0) | np.where((f & FLAG_ESI) != 0, CANFD_ESI, 0)
    sep[:, 2] = _HEXCHARS[nibble]
    length = batch.length.astype(np.int64)
    data = np.empty((n, 2 * batch.width), np.uint8)
    data[:, 0::2] = _HEXCHARS[batch.data >> 4]
    data[:, 1::2] = _HEXCHARS[batch.data & 15]
    data_len = 2 * length
    data[remote, 0] = ord("R")
    data[remote, 1] = _HEXCHARS[np.minimum(length[remote], 15)]
    data_len = np.where(remote, 1 + (length > 0), data_len)
    tx = (f & FLAG_TX) != 0
    fields = [
        _const(n, b"("), (_digits(sec, sec_width), np.full(n, sec_width)),
        _const(n, b"."), (_digits(usec, 6), np.full(n, 6)), _const(n, b") "),
        (name_mat[batch.bus], name_len[batch.bus]),
        (ids, np.where(extended, 8, 3)),
        (sep, np.where(fd, 3, 1)),
        (data, data_len),
        (np.tile(np.frombuffer(b" T", np.uint8), (n, 1)), np.where(tx, 2, 0)),
        _const(n, b"\n"),
    ]
    mats = np.concatenate([m for m, _ in fields], axis=1)
    mask = np.concatenate([np.arange(m.shape[1]) < ln[:, None] for m, ln in fields], axis=1)
    return mats[mask].tobytes()


def write_log(path: Path, batches: Iterable[FrameBatch], *, metadata: dict | None = None,
              **_: object) -> int:
    """Write ``candump -L`` (replayable with ``canplayer -I``); frames written.

    ``metadata`` has no place in this format and is not written.
    """
    count = 0
    with open(path, "wb") as fh:
        for batch in batches:
            fh.write(format_log(batch))
            count += len(batch)
    return count


FORMATS = (
    FormatSpec("candump", (".log",), read_log, write_log,
               "can-utils candump -L log (canplayer's input)", sniff=_sniff_log),
    FormatSpec("candump-bracket", (".log", ".txt"), read_bracket, None,
               "plain candump output, with or without -t a|z|d timestamps", sniff=_sniff_bracket),
)
