"""busmap's MCAP frame format: round trips, filters, rotation, crashes, recovery, plugin."""
from __future__ import annotations

import json
import math
import tempfile
from importlib.metadata import entry_points
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer

from acquisition import __version__
from acquisition.errors import InputError
from acquisition.frames import (
    FD_LENGTHS, FLAG_BRS, FLAG_ERROR, FLAG_ESI, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE, FLAG_TX,
    FrameBatch, concat,
)
from acquisition import mcap_format as mf
from acquisition.can_plugin import McapCanReader, McapCanWriter

REPO = Path(__file__).resolve().parents[1]
T0_NS = 1_700_000_000 * 10**9


def random_frames(seed: int, n: int, buses=("can0",), fd: bool = True, sorted_time: bool = True) -> FrameBatch:
    """n random frames: 11/29-bit ids, random flag bits, classic 0..8 and FD lengths up to 64."""
    rng = np.random.default_rng(seed)
    extended = rng.random(n) < 0.7
    ids = np.where(extended, rng.integers(0, 1 << 29, n), rng.integers(0, 1 << 11, n)).astype(np.uint32)
    is_fd = (rng.random(n) < 0.3) if fd else np.zeros(n, bool)
    other = rng.choice([0, FLAG_REMOTE, FLAG_ERROR, FLAG_TX, FLAG_TX | FLAG_REMOTE], n)
    fd_bits = np.where(is_fd, FLAG_FD | rng.choice([0, FLAG_BRS, FLAG_ESI, FLAG_BRS | FLAG_ESI], n), 0)
    flags = (np.where(extended, FLAG_EXTENDED, 0) | other | fd_bits).astype(np.uint8)
    length = np.where(is_fd, rng.choice(FD_LENGTHS, n), rng.integers(0, 9, n)).astype(np.uint8)
    width = 64 if fd else 8
    data = rng.integers(0, 256, (n, width), dtype=np.uint8)
    data[np.arange(width)[None, :] >= length[:, None]] = 0  # padding is zero
    steps = rng.integers(0, 2_000_000, n)
    ts = T0_NS + (np.cumsum(steps) if sorted_time else rng.integers(0, 10**10, n))
    bus = rng.integers(0, len(buses), n).astype(np.int16)
    return FrameBatch(ts, ids, flags, length, data, bus, list(buses))


def per_bus(batch: FrameBatch) -> dict[str, FrameBatch]:
    """Frames of each bus, in their order, data widened to 64 for comparison."""
    names = batch.bus_names()
    return {b: batch.take(names == b).with_width(64) for b in set(batch.buses) if (names == b).any()}


def assert_same_frames(got: FrameBatch, want: FrameBatch) -> None:
    g, w = per_bus(got), per_bus(want)
    assert sorted(g) == sorted(w)
    for bus in w:
        for col in ("timestamp_ns", "arbitration_id", "flags", "length", "data"):
            np.testing.assert_array_equal(getattr(g[bus], col), getattr(w[bus], col), err_msg=f"{bus} {col}")


def read_all(source, **kw) -> FrameBatch:
    return concat(list(mf.iter_batches(source, **kw)))


def decode_with_published_schema(schema_json: dict, payload: bytes) -> dict[str, np.ndarray]:
    """A decoder that knows nothing of busmap but the JSON the file carries."""
    header = {f["name"]: np.frombuffer(payload, np.dtype(f["dtype"]), 1, f["offset"])[0]
              for f in schema_json["header"]["fields"]}
    pos = int(header[schema_json["header"]["size_field"]])
    cols = {}
    for col in schema_json["columns"]:
        shape = [int(header[s]) for s in col["shape"]]
        dtype = np.dtype(col["dtype"])
        count = math.prod(shape)
        cols[col["name"]] = np.frombuffer(payload, dtype, count, pos).reshape(shape)
        pos += count * dtype.itemsize
    assert pos == len(payload)
    assert header["magic"] == schema_json["header"]["fields"][0]["value"].encode()
    return cols


def read_with_mcap_library(path) -> tuple[FrameBatch, dict]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        parts, channel_meta = [], {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema.name == "busmap.CanFrameBatch"
            assert channel.topic == "/can/" + channel.metadata["bus"]
            channel_meta[channel.metadata["bus"]] = dict(channel.metadata)
            cols = decode_with_published_schema(json.loads(schema.data), message.data)
            assert message.log_time == cols["timestamp_ns"][0]
            n = len(cols["timestamp_ns"])
            parts.append(FrameBatch(cols["timestamp_ns"], cols["arbitration_id"], cols["flags"],
                                    cols["length"], cols["data"], np.zeros(n, np.int16),
                                    [channel.metadata["bus"]]))
    assert summary is not None and summary.statistics.message_count == len(parts)
    return concat(parts), channel_meta


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 400), n_buses=st.integers(1, 3),
       fd=st.booleans(), batch_frames=st.integers(1, 97), chunks=st.integers(1, 4),
       compression=st.sampled_from(["zstd", "lz4", "none"]), sorted_time=st.booleans())
def test_round_trip_exact_through_busmap_and_mcap_readers(seed, n, n_buses, fd, batch_frames, chunks,
                                                          compression, sorted_time):
    buses = [f"can{i}" for i in range(n_buses)]
    frames = random_frames(seed, n, buses, fd, sorted_time)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "r.mcap"
        bitrates = {b: 250_000 * (i + 1) for i, b in enumerate(buses)}
        with mf.McapFrameWriter(path, compression=compression, chunk_size=2048,
                                batch_frames=batch_frames, bitrates=bitrates) as w:
            # several writes, and a flush in between, must not change what is stored
            for part in np.array_split(np.arange(n), chunks):
                w.write(frames.take(part))
                w.flush()
        assert w.frames_written == n
        report = mf.ReadReport()
        got = read_all(path, report=report)
        assert report.frames == n and not report.truncated_files
        if n:
            assert_same_frames(got, frames)
            lib, channel_meta = read_with_mcap_library(path)
            assert_same_frames(lib, frames)
            for bus in set(frames.bus_names()):
                assert channel_meta[bus]["bitrate_bps"] == str(bitrates[bus])


def test_batches_are_split_and_time_stamped_by_their_first_frame(tmp_path):
    frames = random_frames(7, 2500, ("can0",), fd=False)
    path = tmp_path / "r.mcap"
    with mf.McapFrameWriter(path, batch_frames=1000) as w:
        w.write(frames)
    with open(path, "rb") as f:
        messages = [m for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert [m.log_time for m in messages] == [int(frames.timestamp_ns[i]) for i in (0, 1000, 2000)]
    assert [len(m.data) for m in messages] == [32 + k * 22 for k in (1000, 1000, 500)]


def test_filters_time_bus_and_ids(tmp_path):
    frames = random_frames(3, 5000, ("can0", "can1", "can2"), fd=True)
    path = tmp_path / "r.mcap"
    with mf.McapFrameWriter(path, batch_frames=300) as w:
        w.write(frames)
    ts = frames.timestamp_ns
    start, end = int(np.quantile(ts, 0.3)), int(np.quantile(ts, 0.6))
    wanted_ids = set(int(i) for i in frames.arbitration_id[::50])
    names = frames.bus_names()
    cases = [
        (dict(start_ns=start, end_ns=end), (ts >= start) & (ts < end)),
        (dict(start_ns=start), ts >= start),
        (dict(end_ns=end), ts < end),
        (dict(buses=["can1", "can2"]), names != "can0"),
        (dict(ids=wanted_ids), np.isin(frames.arbitration_id, list(wanted_ids))),
        (dict(ids=wanted_ids, buses={"can2"}, start_ns=start),
         np.isin(frames.arbitration_id, list(wanted_ids)) & (names == "can2") & (ts >= start)),
    ]
    for kwargs, mask in cases:
        report = mf.ReadReport()
        got = read_all(path, report=report, **kwargs)
        assert report.frames == int(mask.sum()), kwargs
        assert_same_frames(got, frames.take(mask))
        if "buses" not in kwargs:
            assert report.frames + report.frames_filtered == len(frames), kwargs


def test_polars_frames(tmp_path):
    frames = random_frames(5, 1200, ("can0", "can1"), fd=False)
    path = tmp_path / "r.mcap"
    with mf.McapFrameWriter(path) as w:
        w.write(frames)
    dfs = list(mf.iter_frames_polars(path, buses=["can1"]))
    assert sum(len(d) for d in dfs) == int((frames.bus_names() == "can1").sum())
    assert set(dfs[0]["bus"].to_list()) == {"can1"}
    assert_same_frames(concat([FrameBatch.from_polars(d) for d in dfs]),
                       frames.take(frames.bus_names() == "can1"))


def write_crashed(path, frames, **kw) -> "mf.McapFrameWriter":
    """A file whose writer flushed but never closed (a crashed logger)."""
    w = mf.McapFrameWriter(path, **kw)
    w.write(frames)
    w.flush()
    return w  # left open on purpose: no summary, no footer


def test_folder_of_rotated_files_read_in_time_order(tmp_path):
    frames = random_frames(11, 3000, ("can0", "can1"), fd=False)
    parts = [frames.take(slice(0, 1000)), frames.take(slice(1000, 2000)), frames.take(slice(2000, 3000))]
    # names sort differently from time; the last (latest) file crashed and has no summary
    for name, part in (("c.mcap", parts[0]), ("a.mcap", parts[1])):
        with mf.McapFrameWriter(tmp_path / name, batch_frames=128) as w:
            w.write(part)
    crashed = write_crashed(tmp_path / "0.mcap", parts[2], batch_frames=128)
    (tmp_path / "notes.txt").write_text("not a recording")
    report = mf.ReadReport()
    got = read_all(tmp_path, report=report)
    assert [Path(p).name for p in report.files] == ["c.mcap", "a.mcap", "0.mcap"]
    assert_same_frames(got, frames)
    assert report.truncated_files == [str(tmp_path / "0.mcap")]
    summary = mf.summarize(tmp_path)
    assert summary["frames"] == 3000 and summary["truncated"]
    assert summary["frames_per_bus"] == {b: int((frames.bus_names() == b).sum()) for b in ("can0", "can1")}
    assert summary["start_ns"] == int(frames.timestamp_ns.min())
    assert summary["end_ns"] == int(frames.timestamp_ns.max())
    crashed.close()


def test_truncated_file_reads_up_to_the_cut(tmp_path):
    frames = random_frames(13, 4000, ("can0",), fd=True)
    full = tmp_path / "full.mcap"
    with mf.McapFrameWriter(full, chunk_size=16 * 1024, batch_frames=100) as w:
        w.write(frames)
    blob = full.read_bytes()
    with open(full, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 4
    mid = [c.chunk_start_offset + c.chunk_length // 2 for c in chunks[1::2]]
    data_end = chunks[-1].chunk_start_offset + chunks[-1].chunk_length
    cuts = [0, 5, 8, 12, 40, chunks[0].chunk_start_offset + 3, *mid, chunks[2].chunk_start_offset,
            data_end + 5, len(blob) - 30, len(blob) - 4, len(blob) - 1]
    partial_reads = 0
    for cut in cuts:
        path = tmp_path / f"cut_{cut}.mcap"
        path.write_bytes(blob[:cut])
        report = mf.ReadReport()
        got = read_all(path, report=report)
        assert report.truncated_files == [str(path)], cut
        assert report.frames == len(got) <= len(frames)
        assert_same_frames(got, frames.take(slice(0, len(got))))
        assert 0 <= report.bytes_unread[str(path)] <= cut and report.lost[str(path)]
        partial_reads += 0 < len(got) < len(frames)
        if cut in mid:
            assert report.bytes_unread[str(path)] > 0 and "partial CHUNK" in report.lost[str(path)]
        if cut > data_end + 4:  # only the summary is lost
            assert len(got) == len(frames)
    assert partial_reads >= len(mid)


def test_flushed_but_unclosed_file_keeps_all_flushed_frames(tmp_path):
    frames = random_frames(17, 1500, ("can0", "can1"), fd=False)
    path = tmp_path / "live.mcap"
    w = write_crashed(path, frames.take(slice(0, 1000)), batch_frames=4096)
    w.write(frames.take(slice(1000, 1500)))  # buffered, not flushed: may be lost
    report = mf.ReadReport()
    assert_same_frames(read_all(path, report=report), frames.take(slice(0, 1000)))
    assert report.truncated_files == [str(path)]
    w.close()
    report = mf.ReadReport()
    assert_same_frames(read_all(path, report=report), frames)
    assert not report.truncated_files


def test_recover_gives_a_complete_file(tmp_path):
    frames = random_frames(19, 3000, ("can0", "can1"), fd=True)
    full = tmp_path / "full.mcap"
    with mf.McapFrameWriter(full, chunk_size=8 * 1024, batch_frames=64,
                            metadata={"vehicle": "bus 4711"}, bitrates={"can0": 250000}) as w:
        w.write(frames)
    blob = full.read_bytes()
    src, dst = tmp_path / "crashed.mcap", tmp_path / "recovered.mcap"
    src.write_bytes(blob[: len(blob) * 2 // 3])
    report = mf.recover(src, dst)
    assert report.truncated_files == [str(src)] and 0 < report.frames < len(frames)
    with open(dst, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes
    after = mf.ReadReport()
    got = read_all(dst, report=after)
    assert not after.truncated_files and after.frames == report.frames
    assert_same_frames(got, read_all(src))
    assert mf.read_metadata(dst)["busmap.recording"]["vehicle"] == "bus 4711"
    with open(dst, "rb") as f:
        channels = make_reader(f).get_summary().channels.values()
    assert {c.topic: c.metadata.get("bitrate_bps") for c in channels}["/can/can0"] == "250000"


def test_not_mcap_raises_input_error_naming_the_file(tmp_path):
    path = tmp_path / "candump.mcap"
    path.write_text("(1700000000.000000) can0 18FEF100#0011223344556677\n")
    with pytest.raises(InputError) as err:
        read_all(path)
    assert str(path) in str(err.value) and "not an MCAP file" in str(err.value)
    with pytest.raises(InputError, match="no such file"):
        read_all(tmp_path / "missing.mcap")


def test_wrong_schema_and_bad_batch_raise_input_error_with_the_message_index(tmp_path):
    wrong = tmp_path / "wrong.mcap"
    with open(wrong, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("foo.Bar", "jsonschema", b"{}")
        channel = w.register_channel("/can/can0", "json", schema)
        w.add_message(channel, log_time=1, publish_time=1, data=b"{}")
        w.finish()
    with pytest.raises(InputError, match=r"wrong\.mcap.*/can/can0.*message 0.*foo\.Bar"):
        read_all(wrong)

    bad = tmp_path / "bad.mcap"
    good = random_frames(1, 10, ("can0",), fd=False)
    with open(bad, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema(mf.SCHEMA_NAME, mf.SCHEMA_ENCODING, mf.SCHEMA_DATA)
        channel = w.register_channel("/can/can0", mf.MESSAGE_ENCODING, schema, {"bus": "can0"})
        payload = mf.encode_payload(good.timestamp_ns, good.arbitration_id, good.flags, good.length, good.data)
        w.add_message(channel, log_time=1, publish_time=1, data=payload.tobytes())
        w.add_message(channel, log_time=2, publish_time=2, data=payload.tobytes()[:-3])
        w.finish()
    with pytest.raises(InputError, match=r"bad\.mcap.*MCAP message 1.*does not hold 10 frames"):
        read_all(bad)


def test_other_channels_are_skipped_and_counted(tmp_path):
    path = tmp_path / "mixed.mcap"
    frames = random_frames(2, 50, ("can0",), fd=False)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ours = w.register_channel("/can/can0", mf.MESSAGE_ENCODING,
                                  w.register_schema(mf.SCHEMA_NAME, mf.SCHEMA_ENCODING, mf.SCHEMA_DATA))
        gps = w.register_channel("/gps", "json", 0)
        w.add_message(gps, log_time=1, publish_time=1, data=b'{"lat": 52.5}')
        payload = mf.encode_payload(frames.timestamp_ns, frames.arbitration_id, frames.flags,
                                    frames.length, frames.data)
        w.add_message(ours, log_time=2, publish_time=2, data=payload.tobytes())
        w.finish()
    report = mf.ReadReport()
    assert_same_frames(read_all(path, report=report), frames)
    assert report.ignored_messages == {str(path): 1}


def test_metadata_round_trip(tmp_path):
    dbc = REPO / "dbc" / "j1939.dbc"
    digest = mf.sha256_file(dbc)
    path = tmp_path / "r.mcap"
    with mf.McapFrameWriter(path, metadata={"vehicle": "Citaro 0815", "dbc_sha256": digest},
                            bitrates={"can0": 250000, "can1": 500000}) as w:
        w.write(random_frames(1, 100, ("can0", "can1"), fd=False))
        w.add_metadata("site", {"depot": "Nord", "lines": 3})
    meta = mf.read_metadata(path)
    rec = meta["busmap.recording"]
    assert rec["vehicle"] == "Citaro 0815" and rec["dbc_sha256"] == digest and len(digest) == 64
    assert rec["busmap_version"] == __version__
    assert rec["buses"] == "can0,can1"
    assert rec["bitrate_bps.can0"] == "250000" and rec["bitrate_bps.can1"] == "500000"
    assert rec["created_utc"].endswith("Z")
    assert meta["site"] == {"depot": "Nord", "lines": "3"}
    # the same from a crashed file (no summary, so no metadata index)
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(path.read_bytes()[:-100])
    assert mf.read_metadata(crashed) == meta
    summary = mf.summarize(path)
    assert summary["metadata"] == meta and not summary["truncated"] and summary["frames"] == 100


def test_writer_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="compression"):
        mf.McapFrameWriter(tmp_path / "x.mcap", compression="gzip")
    with mf.McapFrameWriter(tmp_path / "y.mcap") as w:
        bad = random_frames(1, 5, fd=False)
        bad.length[2] = 9
        with pytest.raises(ValueError, match="9 data bytes"):
            w.write(bad)
    with pytest.raises(ValueError, match="closed"):
        w.write(random_frames(1, 5))


def sample_messages() -> list[can.Message]:
    return [
        can.Message(timestamp=1700000000.000123, arbitration_id=0x18FEF100, is_extended_id=True,
                    data=bytes(range(8)), channel="can0"),
        can.Message(timestamp=1700000000.001, arbitration_id=0x123, is_extended_id=False,
                    data=b"\x01\x02", channel="can1", is_rx=False),
        can.Message(timestamp=1700000000.002, arbitration_id=0x1ABCDEF0, is_extended_id=True, is_fd=True,
                    bitrate_switch=True, data=bytes(range(48)), channel="can0"),
        can.Message(timestamp=1700000000.003, arbitration_id=0x7FF, is_extended_id=False,
                    is_remote_frame=True, dlc=0, channel="can1"),  # FrameBatch keeps no DLC for RTR
        can.Message(timestamp=1700000000.004, arbitration_id=0x0CF00400, data=b"\xff" * 8, channel=None),
    ]


def assert_messages_equal(got, want, default_channel="can0"):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert abs(g.timestamp - w.timestamp) < 1e-6
        assert (g.arbitration_id, g.is_extended_id, g.is_fd, g.bitrate_switch, g.is_remote_frame, g.is_rx) == \
               (w.arbitration_id, w.is_extended_id, w.is_fd, w.bitrate_switch, w.is_remote_frame, w.is_rx)
        assert bytes(g.data) == bytes(w.data) and g.dlc == w.dlc
        assert g.channel == (w.channel or default_channel)


def test_can_plugin_classes_round_trip(tmp_path):
    path = tmp_path / "plugin.mcap"
    messages = sample_messages()
    writer = McapCanWriter(path, channel="can0", bitrate=250000, batch_frames=2,
                           metadata={"vehicle": "test"}, some_bus_option="ignored")
    for m in messages:
        writer.on_message_received(m)
    assert writer.file_size() > 0
    writer.stop()
    reader = McapCanReader(path)
    got = list(reader)
    # the reader returns frames per bus in order; compare bus by bus
    for bus in ("can0", "can1"):
        assert_messages_equal([g for g in got if g.channel == bus],
                              [w for w in messages if (w.channel or "can0") == bus])
    assert mf.read_metadata(path)["busmap.recording"]["bitrate_bps.can0"] == "250000"
    assert [m.arbitration_id for m in McapCanReader(path, buses=["can1"])] == [0x123, 0x7FF]
    with pytest.raises(ValueError, match="appended"):
        McapCanWriter(tmp_path / "other.mcap", append=True)


def test_can_logger_and_log_reader_through_entry_points(tmp_path):
    names = {ep.name for ep in entry_points(group="can.io.message_reader")}
    assert ".mcap" in names, "pip install -e . registers the .mcap python-can plugins"
    path = tmp_path / "logger.mcap"
    messages = [m for m in sample_messages() if m.channel in (None, "can0")]
    with can.Logger(str(path)) as logger:
        assert isinstance(logger, McapCanWriter)
        for m in messages:
            logger(m)
    assert_messages_equal(list(can.LogReader(str(path))), messages)


# ----------------------------------------------------------------------------- salvage
def chunk_layout(path) -> tuple[list[int], list[tuple[int, int, str, list[int]]]]:
    """A whole file's layout by the official reader (mcap's make_reader and records): frames
    of each busmap batch in file order, and per chunk (start, length, compression, where
    each message record starts and ends in its CRC-checked uncompressed data)."""
    import io as _io, struct as _struct, zlib as _zlib
    import lz4.frame, zstandard
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    with open(path, "rb") as f:
        reader = make_reader(f)
        indexes = reader.get_summary().chunk_indexes
        sizes = [int(np.frombuffer(m.data, "<u4", 1, 8)[0])
                 for _, _, m in reader.iter_messages(log_time_order=False)]
    blob = Path(path).read_bytes()
    chunks = []
    for index in indexes:
        start, length = index.chunk_start_offset, index.chunk_length
        chunk = Chunk.read(ReadDataStream(_io.BytesIO(blob[start + 9:start + length])))
        data = {"zstd": zstandard.decompress, "lz4": lz4.frame.decompress,
                "": bytes}[chunk.compression](chunk.data)
        assert _zlib.crc32(data) == chunk.uncompressed_crc
        pos, ends = 0, []
        while pos < len(data):
            op, size = _struct.unpack_from("<BQ", data, pos)
            if op == 0x05:
                ends.append((pos, pos + 9 + size))
            pos += 9 + size
        chunks.append((start, length, chunk.compression, ends))
    return sizes, chunks


def decodable_bytes(compression: str, data: bytes) -> int:
    """Uncompressed bytes the first compressed bytes of a chunk decode to, worked out apart
    from busmap's reader: zstd through its stream_reader; lz4 by counting the frame's whole
    blocks (LZ4 Frame Format 1.6: a 7-byte header (+8 with content size), then blocks of a
    4-byte size and data (+4 with block checksums); 64 KiB each at the default block size)."""
    import io as _io
    if compression == "":
        return len(data)
    if compression == "zstd":
        import zstandard
        return len(zstandard.ZstdDecompressor().stream_reader(_io.BytesIO(data)).read(1 << 30))
    flg, bd = data[4], data[5]
    assert (bd >> 4) & 7 == 4, "64 KiB blocks"
    pos, whole, checksum = 7 + (8 if flg & 0x08 else 0), 0, 4 if flg & 0x10 else 0
    while pos + 4 <= len(data):
        size = int.from_bytes(data[pos:pos + 4], "little") & 0x7FFFFFFF
        if size == 0 or pos + 4 + size + checksum > len(data):
            break
        whole += 1
        pos += 4 + size + checksum
    return whole * 65536


def expected_salvage(blob: bytes, cut: int, sizes, chunks) -> tuple[int, int, bool, int | None]:
    """(batches whole before the cut, of them in the cut chunk, whether a message was cut
    in the middle, its frames if its batch header was decoded): chunks whole before the
    cut, then the cut chunk's messages whose record ends within what its compressed bytes
    before the cut decode to."""
    done = 0
    for start, length, compression, ends in chunks:
        if start + length <= cut:
            done += len(ends)
            continue
        head = start + 9 + 28  # opcode, length; start/end time, size, crc (MCAP spec, Chunk)
        name_len = int.from_bytes(blob[head:head + 4], "little")
        data_at = head + 4 + name_len + 8
        if cut < data_at:
            return done, 0, False, None
        decoded = decodable_bytes(compression, blob[data_at:cut])
        saved = sum(e <= decoded for _, e in ends)
        if saved == len(ends) or ends[saved][0] >= decoded:
            return done + saved, saved, False, None
        header_end = ends[saved][0] + 9 + 22 + mf.HEADER_SIZE  # record, message, batch headers
        return done + saved, saved, True, sizes[done + saved] if header_end <= decoded else None
    return done, 0, False, None


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("chunk_size", [24 * 1024, 4 * 1024 * 1024], ids=["chunks", "one_chunk"])
def test_cut_file_gives_back_every_whole_batch_before_the_cut(tmp_path, compression, chunk_size):
    """Cut at 10/50/90 % of its bytes, a file gives back exactly the batches whole before the
    cut, a cut chunk's included as far as its compressed blocks before the cut decode; the
    counts say how many frames were saved and how many the batch cut in the middle held."""
    frames = random_frames(23, 64_000, ("can0", "can1"), fd=False)  # 1.4 MB: 11 zstd blocks
    full = tmp_path / "full.mcap"
    with mf.McapFrameWriter(full, compression=compression, chunk_size=chunk_size, batch_frames=500) as w:
        w.write(frames)
    whole = read_all(full)  # file order: batch by batch
    sizes, chunks = chunk_layout(full)
    assert (len(chunks) == 1) == (chunk_size == 4 * 1024 * 1024)
    blob = full.read_bytes()
    for share in (0.1, 0.5, 0.9):
        path = tmp_path / f"cut_{share}.mcap"
        path.write_bytes(blob[:int(len(blob) * share)])
        batches, in_cut_chunk, partial, lost = expected_salvage(blob, int(len(blob) * share), sizes, chunks)
        n = sum(sizes[:batches])
        report = mf.ReadReport()
        got = read_all(path, report=report)
        assert report.truncated_files == [str(path)]
        assert (report.batches, report.frames, len(got)) == (batches, n, n), share
        for col in ("timestamp_ns", "arbitration_id", "flags", "length", "data", "bus"):
            np.testing.assert_array_equal(getattr(got, col), getattr(whole, col)[:n], err_msg=col)
        salvage = report.salvaged[str(path)]
        assert (salvage.batches, salvage.frames) == (in_cut_chunk, sum(sizes[batches - in_cut_chunk:batches]))
        assert (salvage.partial_message, salvage.partial_message_frames) == (partial, lost)
        assert not salvage.crc_checked and "CRC cannot be checked" in salvage.text()
        if lost is not None:
            assert f"batch cut in the middle ({lost:,} frames)" in salvage.text()
        if len(chunks) == 1:  # the case: a file cut inside its one chunk
            assert salvage.frames > 0, share
        summary = mf.summarize(path)
        assert summary["frames"] == n and summary["salvaged"][str(path)]["frames"] == salvage.frames


def test_recover_and_decode_say_what_a_cut_chunk_gave_back(tmp_path, capsys):
    """A file cut in the middle of its one chunk: ``busmap recover`` writes a file the official
    reader opens with every salvaged batch, and prints the saved and lost frames; decode's
    summary.json and the run report carry the same counts."""
    from acquisition import cli
    from identification.report import _decode_document

    frames = random_frames(29, 30_000, ("can0",), fd=False)
    full = tmp_path / "full.mcap"
    with mf.McapFrameWriter(full, compression="lz4", batch_frames=1000,
                            metadata={"vehicle": "bus 4711"}) as w:
        w.write(frames)
    blob = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(blob[:len(blob) // 2])
    report = mf.ReadReport()
    saved = read_all(cut, report=report)
    salvage = report.salvaged[str(cut)]
    assert 0 < len(saved) == salvage.frames < len(frames) and salvage.partial_message_frames == 1000

    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(cut), "-o", str(fixed)]) == 0
    err = capsys.readouterr().err
    assert f"{len(saved):,} frames in {salvage.batches:,} batches" in err
    assert f"salvaged {len(saved):,} frames" in err and "batch cut in the middle (1,000 frames)" in err
    lib, _ = read_with_mcap_library(fixed)  # summary present, message count = batches
    assert_same_frames(lib, frames.take(slice(0, len(saved))))
    assert mf.read_metadata(fixed)["busmap.recording"]["vehicle"] == "bus 4711"

    out = tmp_path / "decoded"
    assert cli.main(["decode", str(cut), "-o", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == len(saved)
    cut_off = summary["input"]["cut_off"][str(cut)]
    assert (cut_off["frames_salvaged"], cut_off["frames_lost"], cut_off["lost_exact"]) == (len(saved), 1000, False)
    doc = _decode_document(summary)
    assert doc["counts"]["frames_salvaged"] == len(saved) and doc["counts"]["frames_known_lost"] == 1000
    assert doc["not_identified"][0]["what"] == f"the frames after the cut of {cut}"
