"""File formats: the real truck log, exact round trips of every format, bad input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acquisition.errors import BusmapError, InputError
from acquisition.formats import (FORMATS, ImportReport, detect_format, read_frames,
                                 write_frames)
from acquisition.formats.candump import format_log, read_bracket, read_log
from acquisition.frames import (FD_LENGTHS, FLAG_BRS, FLAG_ERROR, FLAG_ESI, FLAG_EXTENDED,
                                FLAG_FD, FLAG_REMOTE, FLAG_TX, FrameBatch, concat)

TRUCK_LOG = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "csu-truck-normal.log"


def read_all(path, fmt=None, **opts) -> tuple[FrameBatch, ImportReport]:
    report = ImportReport(str(path), fmt or "")
    return concat(list(read_frames(path, fmt, report, **opts))), report


def by_time(b: FrameBatch) -> FrameBatch:
    return b.take(np.argsort(b.timestamp_ns, kind="stable"))


def assert_same_frames(a: FrameBatch, b: FrameBatch, time_tolerance_ns: int = 0) -> None:
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.arbitration_id, b.arbitration_id)
    np.testing.assert_array_equal(a.flags, b.flags)
    np.testing.assert_array_equal(a.length, b.length)
    width = max(a.width, b.width)
    np.testing.assert_array_equal(a.with_width(width).data, b.with_width(width).data)
    np.testing.assert_array_equal(a.bus_names().astype(str), b.bus_names().astype(str))
    assert np.abs(a.timestamp_ns - b.timestamp_ns).max(initial=0) <= time_tolerance_ns


# ----------------------------------------------------------------------------- the real log
def test_real_truck_log_imports_every_frame():
    assert TRUCK_LOG.is_file(), f"the real truck log is missing: {TRUCK_LOG}"
    assert detect_format(TRUCK_LOG) == "candump-bracket"
    batch, report = read_all(TRUCK_LOG)
    assert (report.lines, report.frames, report.rejected) == (19957, 19957, 0)
    assert len(batch) == 19957 and batch.buses == ["can0"]
    assert (batch.flags == FLAG_EXTENDED).all()  # all 29-bit J1939 data frames
    ids = set(batch.arbitration_id.tolist())
    for can_id in (0x0CF00400, 0x0CF00300, 0x18FEDF00, 0x0CF00203, 0x18F00503,
                   0x18FEF100, 0x18FEF200):  # EEC1 EEC2 EEC3 ETC1 ETC2 CCVS LFE
        assert can_id in ids, hex(can_id)
    first_eec1 = np.flatnonzero(batch.arbitration_id == 0x0CF00400)[0]
    assert batch.data[first_eec1].tobytes() == bytes.fromhex("21 9B 9B DD 2F 00 0F 9B")
    assert batch.length[first_eec1] == 8
    # " (000.005001)  can0  18FEDF00 ..." is the second line: exact microseconds
    assert batch.timestamp_ns[:2].tolist() == [0, 5_001_000]
    assert batch.arbitration_id[1] == 0x18FEDF00
    assert (np.diff(batch.timestamp_ns) >= 0).all()


def test_real_log_chunked_reading_is_identical():
    whole = concat(list(read_bracket(TRUCK_LOG)))
    pieces = concat(list(read_bracket(TRUCK_LOG, chunk_bytes=4096)))
    assert_same_frames(whole, pieces)


def test_real_log_candump_l_to_mcap_to_candump_l_is_byte_identical(tmp_path):
    batch, _ = read_all(TRUCK_LOG)
    batch.timestamp_ns += 1_543_509_533_000_838_000
    text = format_log(batch)
    src = tmp_path / "truck.log"
    src.write_bytes(text)
    rec, out = tmp_path / "truck.mcap", tmp_path / "again.log"
    assert write_frames(rec, read_frames(src)) == 19957
    assert write_frames(out, (by_time(b) for b in read_frames(rec))) == 19957
    assert out.read_bytes() == text
    assert text.startswith(b"(1543509533.000838) can0 18FCF200#E1FFFFFFFFFFFFFF\n")


# ----------------------------------------------------------------------------- candump -L
SPECIAL_L = b"""(1543509533.000838) can0 0CF00400#207D87481400F087
(1543509533.000900) can0 123#R
(1543509533.000901) can0 123#R3
(1543509533.001000) can1 123##11122334455667788990011AABBCCDDEE
(1543509533.001001) can1 00000123##2
(1543509533.002000) can0 20000080#0000000000000000
(1543509533.003000) can0 7FF#1122 T
(1543509533.004000) can0 00000001#
"""


def test_candump_l_special_frames(tmp_path):
    path = tmp_path / "special.log"
    path.write_bytes(SPECIAL_L)
    assert detect_format(path) == "candump"
    b, report = read_all(path)
    assert (report.frames, report.rejected) == (8, 0)
    assert b.timestamp_ns[0] == 1_543_509_533_000_838_000
    assert b.arbitration_id.tolist() == [0x0CF00400, 0x123, 0x123, 0x123, 0x123, 0x80, 0x7FF, 1]
    assert b.flags.tolist() == [FLAG_EXTENDED, FLAG_REMOTE, FLAG_REMOTE, FLAG_FD | FLAG_BRS,
                                FLAG_EXTENDED | FLAG_FD | FLAG_ESI, FLAG_ERROR, FLAG_TX,
                                FLAG_EXTENDED]
    assert b.length.tolist() == [8, 0, 3, 16, 0, 8, 2, 0]
    assert b.data[3, :16].tobytes() == bytes.fromhex("1122334455667788990011AABBCCDDEE")
    assert b.bus_names().tolist() == ["can0"] * 3 + ["can1"] * 2 + ["can0"] * 3
    assert format_log(b) == SPECIAL_L


BAD_L = b"""(1543509533.000001) can0 123#1122
this is not a frame
(1543509533.000003) can0 123#11223
(1543509533.000004) can0 123#11ZZ
(1543509533.000005) can0 123#112233445566778899
(1543509533.000006) can0 1234#11

(1543509533.000008) can0 0CF00400#207D87481400F087
(1543509533.000009) can0 800#11
"""


def test_candump_l_bad_lines_are_counted_and_good_ones_kept(tmp_path):
    path = tmp_path / "bad.log"
    path.write_bytes(BAD_L)
    b, report = read_all(path, "candump")
    assert (report.lines, report.frames, report.rejected, report.skipped) == (9, 2, 6, 1)
    assert b.arbitration_id.tolist() == [0x123, 0x0CF00400]
    assert b.data[1].tobytes() == bytes.fromhex("207D87481400F087")
    lines = [line for line, _, _ in report.rejected_examples]
    assert lines == [2, 3, 4, 5, 6, 9]
    reasons = dict((line, reason) for line, reason, _ in report.rejected_examples)
    assert "malformed" in reasons[2]
    assert "odd number" in reasons[3]
    assert "bad hex" in reasons[4]
    assert "more than 8" in reasons[5]
    assert "3 or 8" in reasons[6]
    assert "7FF" in reasons[9]
    assert report.rejected_examples[1][2] == "(1543509533.000003) can0 123#11223"


def test_candump_l_strict_names_file_and_line(tmp_path):
    path = tmp_path / "bad.log"
    path.write_bytes(BAD_L)
    with pytest.raises(InputError) as err:
        read_all(path, "candump", strict=True)
    assert err.value.line == 2 and err.value.path == str(path)
    assert f"{path}, line 2" in str(err.value)


def test_candump_l_line_numbers_across_chunks(tmp_path):
    good = b"(1543509533.000001) can0 123#1122\n"
    text = good * 500 + b"(1543509533.000001) can0 123#11G2\n" + good * 500
    path = tmp_path / "many.log"
    path.write_bytes(text)
    report = ImportReport(str(path), "candump")
    b = concat(list(read_log(path, report=report, chunk_bytes=1000)))
    assert len(b) == 1000 and report.rejected == 1
    assert report.rejected_examples[0][0] == 501


# ----------------------------------------------------------------------------- bracket format
BRACKET = b""" (1543509533.000838)  can0  0CF00400   [8]  21 9B 9B DD 2F 00 0F 9B
 (1543509533.000900)  can0  123   [2]  remote request
 (1543509533.001000)  can1  123  [12]  11 22 33 44 55 66 77 88 99 00 AA BB
 (1543509533.002000)  can0  123   [2]  11 22                     '."'
 (1543509533.003000)  can0  20000004   [8]  00 04 00 00 00 00 00 00   ERRORFRAME
\tcontroller-problem{rx-error-warning}
 (1543509533.004000)  can0  TX B E  456  [08]  01 02 03 04 05 06 07 08
"""


def test_bracket_variants(tmp_path):
    path = tmp_path / "b.log"
    path.write_bytes(BRACKET)
    assert detect_format(path) == "candump-bracket"
    b, report = read_all(path)
    assert (report.frames, report.rejected, report.skipped) == (6, 0, 1)
    assert b.arbitration_id.tolist() == [0x0CF00400, 0x123, 0x123, 0x123, 0x4, 0x456]
    assert b.flags.tolist() == [FLAG_EXTENDED, FLAG_REMOTE, FLAG_FD, 0, FLAG_ERROR,
                                FLAG_FD | FLAG_BRS | FLAG_ESI | FLAG_TX]
    assert b.length.tolist() == [8, 2, 12, 2, 8, 8]
    assert b.data[2, :12].tobytes() == bytes.fromhex("112233445566778899 00AABB".replace(" ", ""))
    assert b.bus_names().tolist() == ["can0", "can0", "can1", "can0", "can0", "can0"]
    assert b.timestamp_ns[2] == 1_543_509_533_001_000_000


def test_bracket_untimestamped_keeps_order_at_time_zero(tmp_path):
    path = tmp_path / "plain.log"
    path.write_bytes(b"  can0  123   [2]  11 22\n  can0  124   [1]  33\n")
    b, report = read_all(path)
    assert b.arbitration_id.tolist() == [0x123, 0x124]
    assert b.timestamp_ns.tolist() == [0, 0]
    assert any("no timestamp" in note for note in report.notes)


def test_bracket_delta_timestamps_are_summed(tmp_path):
    deltas_us = [0, 5000, 120, 4000, 300, 4500, 50, 6000]
    text = "".join(f" ({d // 1_000_000:03d}.{d % 1_000_000:06d})  can0  123   [1]  {i:02X}\n"
                   for i, d in enumerate(deltas_us))
    path = tmp_path / "delta.log"
    path.write_text(text)
    b, report = read_all(path)
    assert b.timestamp_ns.tolist() == (np.cumsum(deltas_us) * 1000).tolist()
    assert any("delta" in note for note in report.notes)
    as_is = concat(list(read_bracket(path, timestamps="as-is")))
    assert as_is.timestamp_ns.tolist() == [d * 1000 for d in deltas_us]


BAD_BRACKET = b""" (000.000001)  can0  18FEDF00   [8]  8A A0 28 7D 7D FF FF F5
 (000.000002)  can0  18FEDF00   [8]  8A A0 28 7D 7D FF FF
 (000.000003)  can0  18FEDF00   [8]  8A A0 28 7D 7D FF FF QQ
 garbage line
 (000.000005)  can0  18FEDF00   [2]  8A A0 28
 (000.000006)  can0  0CF00400   [8]  21 9B 9B DD 2F 00 0F 9B
 (000.000007)  can0  1234   [1]  11
"""


def test_bracket_bad_lines_are_counted_and_good_ones_kept(tmp_path):
    path = tmp_path / "bad.log"
    path.write_bytes(BAD_BRACKET)
    b, report = read_all(path, "candump-bracket")
    assert (report.lines, report.frames, report.rejected) == (7, 2, 5)
    assert b.arbitration_id.tolist() == [0x18FEDF00, 0x0CF00400]
    assert b.timestamp_ns.tolist() == [1000, 6000]
    reasons = {line: reason for line, reason, _ in report.rejected_examples}
    assert set(reasons) == {2, 3, 4, 5, 7}
    assert "3 or 8" in reasons[7]
    assert "wrong length" in reasons[2] and "wrong length" in reasons[5]
    assert "bad hex" in reasons[3]
    assert "malformed" in reasons[4]
    with pytest.raises(InputError, match=r"bad\.log, line 2: wrong length"):
        read_all(path, "candump-bracket", strict=True)


# ----------------------------------------------------------------------------- registry
def test_unknown_extension_is_a_clear_error(tmp_path):
    path = tmp_path / "frames.xyz"
    path.write_text("hello\n")
    with pytest.raises(BusmapError, match=r"unknown file type '\.xyz'.*\.asc"):
        list(read_frames(path))
    with pytest.raises(BusmapError, match="unknown file type"):
        write_frames(tmp_path / "out.xyz", [])
    with pytest.raises(BusmapError, match="unknown format 'nope'"):
        list(read_frames(TRUCK_LOG, "nope"))


def test_missing_file_is_a_busmap_error(tmp_path):
    with pytest.raises(BusmapError, match="no such file"):
        list(read_frames(tmp_path / "absent.log"))


def test_registry_lists_every_format():
    assert {"candump", "candump-bracket", "asc", "blf", "csv", "mf4", "mcap"} <= set(FORMATS)
    for name in ("candump", "asc", "blf", "csv", "mf4", "mcap"):
        assert FORMATS[name].reader and FORMATS[name].writer
    assert FORMATS["candump-bracket"].writer is None


# ----------------------------------------------------------------------------- round trips
@st.composite
def frames(draw, *, buses=("can0", "can1"), fd=True, remote=True, error=True, tx=True,
           absolute=True):
    n = draw(st.integers(1, 25))
    rows = []
    for _ in range(n):
        kind = draw(st.sampled_from(["data"] + ["remote"] * remote + ["fd"] * fd
                                    + ["error"] * error))
        extended = draw(st.booleans())
        can_id = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
        flags = FLAG_EXTENDED if extended else 0
        length = draw(st.integers(0, 8))
        if kind == "fd":
            length = draw(st.sampled_from(FD_LENGTHS))
            flags |= FLAG_FD | draw(st.sampled_from([0, FLAG_BRS, FLAG_ESI, FLAG_BRS | FLAG_ESI]))
        elif kind == "remote":
            flags |= FLAG_REMOTE
        elif kind == "error":
            flags, can_id, length = FLAG_ERROR, draw(st.integers(0, 0x1FF)), 8
        if tx and kind != "error" and draw(st.booleans()):
            flags |= FLAG_TX
        payload = b"" if kind == "remote" else draw(st.binary(min_size=length, max_size=length))
        rows.append((can_id, flags, length, payload, draw(st.sampled_from(buses))))
    start_us = draw(st.integers(1_500_000_000_000_000, 1_800_000_000_000_000)) if absolute else 0
    steps_us = draw(st.lists(st.integers(1, 2_000_000), min_size=n, max_size=n))
    ts = (start_us + np.cumsum(steps_us)) * 1000
    width = 64 if any(r[2] > 8 for r in rows) else 8
    data = np.zeros((n, width), np.uint8)
    for i, r in enumerate(rows):
        data[i, :len(r[3])] = np.frombuffer(r[3], np.uint8)
    names = sorted(set(r[4] for r in rows))
    return FrameBatch(ts, [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows],
                      data, [names.index(r[4]) for r in rows], names)


ROUND_TRIP = settings(max_examples=15, deadline=None,
                      suppress_health_check=[HealthCheck.function_scoped_fixture,
                                             HealthCheck.too_slow])


def round_trip(tmp_path, batch, ext, fmt=None) -> FrameBatch:
    path = tmp_path / f"rt{ext}"
    assert write_frames(path, [batch], fmt) == len(batch)
    back, report = read_all(path, fmt)
    assert report.frames == len(batch) and report.rejected == 0
    return by_time(back)


@ROUND_TRIP
@given(batch=frames())
def test_round_trip_mcap_is_exact(tmp_path, batch):
    batch.timestamp_ns += np.arange(len(batch))  # ns precision survives
    assert_same_frames(round_trip(tmp_path, batch, ".mcap"), batch)


@ROUND_TRIP
@given(batch=frames(absolute=False) | frames())
def test_round_trip_candump_l_is_exact(tmp_path, batch):
    assert_same_frames(round_trip(tmp_path, batch, ".log", "candump"), batch)
    text = (tmp_path / "rt.log").read_bytes()
    assert len(text.splitlines()) == len(batch)


@ROUND_TRIP
@given(batch=frames(error=False))
def test_round_trip_asc(tmp_path, batch):
    back = round_trip(tmp_path, batch, ".asc")
    # relative times exact to 1 µs; the absolute start is the header's millisecond date
    shift = int(back.timestamp_ns[0] - batch.timestamp_ns[0])
    assert -1_000_000 < shift <= 0
    back.timestamp_ns -= shift
    assert_same_frames(back, batch)


@ROUND_TRIP
@given(batch=frames())
def test_round_trip_blf(tmp_path, batch):
    assert_same_frames(round_trip(tmp_path, batch, ".blf"), batch)


@ROUND_TRIP
@given(batch=frames(buses=("can0",), fd=False, tx=False))
def test_round_trip_csv(tmp_path, batch):
    assert_same_frames(round_trip(tmp_path, batch, ".csv"), batch)


@settings(max_examples=10, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(batch=frames())
def test_round_trip_mf4(tmp_path, batch):
    assert_same_frames(round_trip(tmp_path, batch, ".mf4"), batch)


def test_csv_refuses_what_it_cannot_hold(tmp_path):
    two_buses = FrameBatch([1, 2], [1, 2], [0, 0], [0, 0], np.zeros((2, 8)), [0, 1],
                           ["can0", "can1"])
    with pytest.raises(BusmapError, match="one bus"):
        write_frames(tmp_path / "x.csv", [two_buses])
    fd = FrameBatch([1], [1], [FLAG_FD], [0], np.zeros((1, 8)), [0], ["can0"])
    with pytest.raises(BusmapError, match="CAN FD"):
        write_frames(tmp_path / "y.csv", [fd])


def test_channel_number_formats_refuse_merging_buses(tmp_path):
    batch = FrameBatch([1, 2], [1, 2], [0, 0], [0, 0], np.zeros((2, 8)), [0, 1],
                       ["can1", "vcan1"])
    with pytest.raises(BusmapError, match="both be channel 1"):
        write_frames(tmp_path / "x.blf", [batch])


# ----------------------------------------------------------------------------- cut files
def plain_frames(n: int, buses=("can0", "can1"), seed: int = 5) -> FrameBatch:
    """n classic frames with random ids, lengths and data, 1 ms apart."""
    rng = np.random.default_rng(seed)
    length = rng.integers(0, 9, n).astype(np.uint8)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    data[np.arange(8)[None, :] >= length[:, None]] = 0
    return FrameBatch(1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 1_000_000,
                      rng.integers(0, 1 << 29, n).astype(np.uint32),
                      np.full(n, FLAG_EXTENDED, np.uint8), length, data,
                      rng.integers(0, len(buses), n).astype(np.int16), list(buses))


def frame_lines(text: bytes, fmt: str) -> int:
    """Frame lines of a text log written by busmap, counted from the format's layout."""
    import re
    if fmt == "candump":
        return text.count(b"\n")
    if fmt == "csv":
        return max(text.count(b"\n") - 1, 0)  # one header line
    return len(re.findall(rb"(?m)^\s*\d+\.\d+\s+\d+\s", text))  # asc: "time channel id ..."


@pytest.mark.parametrize("ext,fmt", [("log", "candump"), ("asc", "asc"), ("csv", "csv")])
def test_cut_text_log_gives_back_every_whole_line(tmp_path, ext, fmt):
    """Cut at 10/50/90 % of its bytes: every frame line before the cut comes back exactly; the
    cut line is not taken for a (shorter) frame nor raised on, and the report says so."""
    full = tmp_path / f"full.{ext}"
    write_frames(full, [plain_frames(500, ("can0",) if fmt == "csv" else ("can0", "can1"))])  # ASC writes ~1 ms a frame
    whole, _ = read_all(full)
    blob = full.read_bytes()
    for share in (0.1, 0.5, 0.9):
        cut = int(len(blob) * share)
        path = tmp_path / f"cut_{share}.{ext}"
        path.write_bytes(blob[:cut])
        want = frame_lines(blob[:blob.rindex(b"\n", 0, cut) + 1], fmt)
        got, report = read_all(path)
        assert len(got) == report.frames == want > 0 and report.rejected == 0, share
        assert_same_frames(got, whole.take(slice(0, want)))
        cut_off = report.cut_off[str(path)]
        assert (cut_off["frames_lost"], cut_off["frames_salvaged"]) == (1, 0)
        assert cut_off["at_byte"] == blob.rindex(b"\n", 0, cut) + 1
        assert blob[cut_off["at_byte"]:cut].decode().startswith(cut_off["partial_line"][:20])
        if fmt == "candump":
            assert f"line {want + 1} " in cut_off["lost"]
        assert any("was cut off" in n for n in report.notes)
    # a whole file is not cut, nor an ASC whose "End TriggerBlock" has no newline
    assert not read_all(full)[1].cut_off
    if fmt == "asc":
        path = tmp_path / "no_newline.asc"
        path.write_bytes(blob.rstrip(b"\r\n"))
        got, report = read_all(path)
        assert len(got) == len(whole) and not report.cut_off


def blf_objects_before(blob: bytes, cut: int) -> int:
    """Frames a BLF file cut at ``cut`` holds whole, worked out from the format (objects of
    "LOBJ" header: signature, header size, version, object size, type; LOG_CONTAINER type
    10: method 2 = zlib, its data the objects, split across containers) with zlib's
    streaming decompressor on the cut container, apart from python-can's reader."""
    import struct
    import zlib
    pos = struct.unpack_from("<L", blob, 4)[0]
    stream = b""
    while pos + 32 <= cut:
        _, _, _, size, kind = struct.unpack_from("<4sHHLL", blob, pos)
        assert kind == 10
        method = struct.unpack_from("<H", blob, pos + 16)[0]
        body = blob[pos + 32:min(pos + size, cut)]
        stream += zlib.decompressobj().decompress(body) if method == 2 else body
        pos += size + size % 4
    count, at = 0, 0
    while at + 16 <= len(stream):
        at = stream.index(b"LOBJ", at)
        size = struct.unpack_from("<L", stream, at + 8)[0]
        if at + size > len(stream):
            break
        count += 1
        at += size
    return count


def test_cut_blf_gives_back_every_whole_frame_and_counts_the_rest(tmp_path):
    full = tmp_path / "full.blf"
    write_frames(full, [plain_frames(6000)])
    whole, _ = read_all(full)
    blob = full.read_bytes()
    starts = [144]
    while starts[-1] + struct_size(blob, starts[-1]) < len(blob):
        starts.append(starts[-1] + struct_size(blob, starts[-1]))
    assert len(starts) >= 3
    cuts = [int(len(blob) * share) for share in (0.1, 0.5, 0.9)]
    for cut in cuts + [starts[1] + 7, starts[1] + 20]:  # inside a container's headers too
        path = tmp_path / f"cut_{cut}.blf"
        path.write_bytes(blob[:cut])
        want = blf_objects_before(blob, cut)
        got, report = read_all(path)
        assert len(got) == report.frames == want, cut
        assert_same_frames(got, whole.take(slice(0, want)))
        cut_off = report.cut_off[str(path)]
        # the header of a file closed, then cut (a copy cut short) counts what is missing
        assert cut_off["frames_lost"] == len(whole) - want and "header counts 6,000 objects" in cut_off["lost"]
        cut_container = max(s for s in starts if s < cut)
        whole_headers = cut - cut_container >= 32  # else python-can is stopped before it
        assert cut_off["frames_salvaged"] == (want - blf_objects_before(blob, cut_container) if whole_headers else 0)
    # a crashed writer's header (file size 144, no objects): the loss cannot be counted
    crashed = bytearray(blob[:cuts[1]])
    crashed[16:24] = (144).to_bytes(8, "little")
    crashed[32:36] = bytes(4)
    path = tmp_path / "crashed.blf"
    path.write_bytes(bytes(crashed))
    got, report = read_all(path)
    assert len(got) == blf_objects_before(blob, cuts[1])
    assert report.cut_off[str(path)]["frames_lost"] is None and "cannot be counted" in report.cut_off[str(path)]["lost"]
    path.write_bytes(blob[:100])
    with pytest.raises(InputError, match=r"crashed\.blf.*cut inside the BLF file header"):
        read_all(path)
    corrupt = bytearray(blob)
    corrupt[starts[0] + 40] ^= 0xFF  # in the first container's zlib stream: bad input, no traceback
    path.write_bytes(bytes(corrupt))
    with pytest.raises(InputError, match=r"crashed\.blf.*corrupt BLF data in the object before byte"):
        read_all(path)


def struct_size(blob: bytes, pos: int) -> int:
    """Size of the BLF object at ``pos`` with its padding."""
    size = int.from_bytes(blob[pos + 8:pos + 12], "little")
    return size + size % 4


def test_cut_mf4_is_a_clear_error_naming_the_missing_block(tmp_path):
    full = tmp_path / "full.mf4"
    write_frames(full, [plain_frames(500)])
    blob = full.read_bytes()
    for share in (0.1, 0.5, 0.9, 0.99):
        path = tmp_path / f"cut_{share}.mf4"
        path.write_bytes(blob[:int(len(blob) * share)])
        with pytest.raises(InputError, match=rf"cut_{share}\.mf4.*cut at byte {int(len(blob) * share)}, "
                                             r"before the (data group|channel group|data) block"):
            read_all(path)
    assert len(read_all(full)[0]) == 500
