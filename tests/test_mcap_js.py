"""busmap's MCAP files read by @mcap/core, the TypeScript library Foxglove reads MCAP with
(tests/mcap_js/check.mjs under node), through its indexed reader and its stream reader with
CRC validation on: a raw recording, a rotated logger file, a recovered file and a decoded
export must open, with the channels, schemas, message counts, CAN frame counts and metadata
that busmap's own reader claims; every JSON message must match its channel's JSON Schema
(Ajv), every foxglove.LocationFix also the schema Foxglove publishes.

node and tests/mcap_js/node_modules come from `make tools` (tests/setup_tools.py: nodejs,
npm, `npm ci`); without them these tests fail, they do not skip."""
from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from acquisition import cli
from acquisition.formats import read_frames
from acquisition.logger import BusLogger, LoggerConfig
from acquisition.mcap_format import McapFrameWriter, read_metadata, summarize
from acquisition.settings import Settings
from identification import foxglove as fx

REPO = Path(__file__).resolve().parents[1]
MCAP_JS = REPO / "tests" / "mcap_js"
SAMPLE = REPO / "recordings" / "sample" / "recording.mcap"
SETTINGS = Settings.load(REPO / "pipeline.toml")


@pytest.fixture(scope="session")
def node() -> str:
    exe = shutil.which("node")
    if exe is None:
        pytest.fail("node is not installed: `make tools` (tests/setup_tools.py) installs nodejs and npm")
    if not (MCAP_JS / "node_modules" / "@mcap" / "core").is_dir():
        pytest.fail(f"@mcap/core is not installed in {MCAP_JS}: run `npm ci` there (`make tools` does)")
    return exe


def check(node: str, *files: Path) -> list[dict]:
    proc = subprocess.run([node, str(MCAP_JS / "check.mjs"), *map(str, files)], cwd=MCAP_JS,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    results = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["file"] for r in results] == [str(f) for f in files]
    return results


def claims(path: Path) -> dict:
    """What busmap's side (the mcap package and busmap's frame reader) says a file holds."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = summary.schemas
    channels = {c.topic: (schemas[c.schema_id].name if c.schema_id else None,
                          schemas[c.schema_id].encoding if c.schema_id else None,
                          c.message_encoding) for c in summary.channels.values()}
    counts = {summary.channels[cid].topic: n
              for cid, n in summary.statistics.channel_message_counts.items()}
    frames = {f"/can/{bus}": n for bus, n in summarize(path)["frames_per_bus"].items()}
    return {"channels": channels, "messages": counts, "frames": frames,
            "metadata": sorted(read_metadata(path)), "total": summary.statistics.message_count}


def assert_agrees(result: dict, path: Path) -> dict:
    """Both @mcap/core readers opened the file, CRCs checked, and found what busmap claims."""
    want = claims(path)
    for part in ("indexed", "stream"):
        got = result[part]
        assert got["ok"] and got["error"] is None, (part, got["error"])
        assert {c["topic"]: (c["schema_name"], c["schema_encoding"], c["message_encoding"])
                for c in got["channels"]} == want["channels"], part
        assert got["messages"] == {t: n for t, n in want["messages"].items() if n}, part
        assert got["frames"] == want["frames"], part
        assert sorted(got["metadata"]) == want["metadata"], part
    assert result["stream"]["done"]
    stats = result["indexed"]["statistics"]
    assert stats["message_count"] == want["total"]
    assert result["indexed"]["time_ordered"]
    v = result["validation"]
    assert v["invalid"] == 0 and v["not_json"] == 0 and v["location_fix_invalid"] == 0, v["errors"]
    json_topics = [t for t, (_, enc, msg_enc) in want["channels"].items()
                   if enc == "jsonschema" and msg_enc == "json"]
    assert v["messages_checked"] == sum(want["messages"].get(t, 0) for t in json_topics)
    return want


# ----------------------------------------------------------------------------- files
@pytest.fixture(scope="session")
def decoded_export(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("js") / "decoded.mcap"
    assert cli.main(["export", str(SAMPLE), "--decoded", "-o", str(out)]) == 0
    folder = out.parent / "decoded"
    assert cli.main(["decode", str(SAMPLE), "-o", str(folder), "--quiet"]) == 0
    again = fx.export_decoded(folder, out.parent / "again.mcap", SETTINGS)
    return out, again


def _j1939_messages(n: int) -> list[can.Message]:
    """The sample recording's first n frames as python-can messages (real J1939 traffic)."""
    batch = next(iter(read_frames(SAMPLE)))
    base = time.time() - 10.0
    t0 = int(batch.timestamp_ns[0])
    return [can.Message(timestamp=base + (int(batch.timestamp_ns[i]) - t0) / 1e9,
                        arbitration_id=int(batch.arbitration_id[i]), is_extended_id=True,
                        data=batch.data[i, :int(batch.length[i])].tobytes())
            for i in range(n)]


@pytest.fixture(scope="session")
def rotated(tmp_path_factory) -> list[str]:
    """A logger run on python-can's virtual bus that rotates every ~60 kB."""
    root = tmp_path_factory.mktemp("rotated")
    channel = f"js-{uuid.uuid4().hex[:8]}"
    cfg = LoggerConfig(interface="virtual", channels=[channel], output_dir=root / "rec",
                       vehicle="bus42", bitrate_bps=250000, flush_interval_s=0.1,
                       stats_interval_s=0.1, handoff_s=0.02, fsync=False, rotate_bytes=60_000,
                       batch_frames=500)
    logger = BusLogger(cfg)
    msgs = _j1939_messages(20_000)

    def send():
        assert logger.ready.wait(10)
        bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        for i in range(0, len(msgs), 1000):
            for m in msgs[i:i + 1000]:
                bus.send(m)
            time.sleep(0.02)
        bus.shutdown()
        time.sleep(0.3)
        logger.stop("test done")
    threading.Thread(target=send, daemon=True).start()
    summary = logger.run(duration_s=60)
    assert len(summary.files) >= 3 and summary.frames_written == len(msgs)
    return summary.files


def _crashed(path: Path) -> Path:
    """A recording whose writer died: chunks flushed, no summary, cut inside a record."""
    frames = next(iter(read_frames(SAMPLE)))
    with open(path, "wb") as f:
        w = McapFrameWriter(f, bitrates={"can0": 250_000}, batch_frames=1000)
        gps = w.register_json_channel("/gps/nmea", "busmap.NmeaSentence",
                                      {"type": "object", "properties": {"sentence": {"type": "string"}},
                                       "required": ["sentence"]})
        for k in range(0, 60_000, 10_000):
            w.write(frames.take(np.arange(k, k + 10_000)))
            w.write_json(gps, int(frames.timestamp_ns[k]), {"sentence": f"$GPGGA,{k}"})
            w.flush()
        w.abandon()
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size - 1000)
    return path


# ----------------------------------------------------------------------------- tests
def test_raw_recording(node):
    result, = check(node, SAMPLE)
    want = assert_agrees(result, SAMPLE)
    assert want["frames"] == {"/can/can0": summarize(SAMPLE)["frames"]} and want["frames"]["/can/can0"] > 280_000
    assert result["indexed"]["channels"][0]["schema_name"] == "busmap.CanFrameBatch"


def test_rotated_logger_files(node, rotated):
    results = check(node, *map(Path, rotated))
    frames = 0
    for result, path in zip(results, rotated):
        want = assert_agrees(result, Path(path))
        assert "/busmap/stats" in want["channels"] and result["validation"]["messages_checked"] > 0
        frames += sum(result["stream"]["frames"].values())
    assert frames == 20_000  # every frame sent, over all files


def test_recovered_file(node, tmp_path, capsys):
    cut = _crashed(tmp_path / "crashed.mcap")
    broken, = check(node, cut)
    assert not broken["indexed"]["ok"]  # no summary: Foxglove could not index it ...
    assert not broken["stream"]["done"]  # ... nor stream it to the end
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(cut), "-o", str(fixed)]) == 0
    result, = check(node, fixed)
    want = assert_agrees(result, fixed)
    # the frames before the cut, as busmap's streaming reader reads the cut file
    assert want["frames"] == {"/can/can0": summarize(cut)["frames"]} and want["frames"]["/can/can0"] >= 50_000
    assert want["messages"]["/gps/nmea"] >= 5


def test_file_cut_inside_its_one_chunk_recovered(node, tmp_path):
    """A logger file cut in the middle of its only chunk: recover salvages the batches a
    streaming decompressor decodes, and @mcap/core opens the result with them."""
    frames = next(iter(read_frames(SAMPLE)))
    cut = tmp_path / "cut.mcap"
    with open(cut, "wb") as f:
        w = McapFrameWriter(f, bitrates={"can0": 250_000}, batch_frames=1000)
        w.write(frames.take(np.arange(40_000)))
        w.flush()
        w.abandon()
    with open(cut, "r+b") as f:
        f.truncate(cut.stat().st_size // 2)
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(cut), "-o", str(fixed)]) == 0
    result, = check(node, fixed)
    want = assert_agrees(result, fixed)
    assert 0 < want["frames"]["/can/can0"] == summarize(cut)["salvaged"][str(cut)]["frames"] < 40_000


def test_decoded_export(node, decoded_export):
    out, again = decoded_export
    result, again_result = check(node, out, out.parent / "again.mcap")
    want = assert_agrees(result, out)
    assert_agrees(again_result, out.parent / "again.mcap")
    assert want["messages"] == {t: ch["messages"] for t, ch in again["channels"].items()}
    assert {c["topic"]: c["metadata"] for c in result["indexed"]["channels"]}["/j1939/EEC1"] == {
        "message": "EEC1", "pgn": "61444", "bus": "can0", "source_address": "0x00"}
    assert want["channels"]["/j1939/EEC1"] == ("busmap.j1939.EEC1", "jsonschema", "json")
    assert want["channels"][fx.GPS_TOPIC] == (fx.LOCATION_FIX, "jsonschema", "json")
    v = result["validation"]
    assert v["messages_checked"] == again["messages"] and v["schemas_compiled"] == len(
        {c["schema_name"] for c in result["indexed"]["channels"]})
    assert v["location_fix_checked"] == again["location_fixes"] > 6000
    assert result["indexed"]["metadata"][fx.METADATA_NAME]["dbc"] == "j1939.dbc"


# ----------------------------------------------------------------------------- the checker
def test_checker_sees_a_bad_crc(node, decoded_export, tmp_path):
    out, _ = decoded_export
    data = bytearray(out.read_bytes())
    with open(out, "rb") as f:
        first = make_reader(f).get_summary().chunk_indexes[0]
    at = first.chunk_start_offset + first.chunk_length // 2
    data[at] ^= 0x5A
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    result, = check(node, bad)
    assert not result["indexed"]["ok"] and not result["stream"]["ok"]
    assert result["indexed"]["error"] and result["stream"]["error"]


def test_checker_sees_messages_that_break_their_schema(node, decoded_export, tmp_path):
    out, _ = decoded_export
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    schema = next(s for s in summary.schemas.values() if s.name == "busmap.j1939.EEC1")
    path = tmp_path / "wrong.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema(schema.name, "jsonschema", schema.data)
        fix = w.register_schema(fx.LOCATION_FIX, "jsonschema", json.dumps(fx.LOCATION_FIX_SCHEMA).encode())
        c = w.register_channel("/j1939/EEC1", "json", sid)
        g = w.register_channel(fx.GPS_TOPIC, "json", fix)
        stamp = {"sec": 1, "nsec": 0}
        for i, obj in enumerate([{"timestamp": stamp, "source_address": 0, "engine_speed_rpm": 800.0},
                                 {"timestamp": stamp, "source_address": 0, "engine_speed_rpm": None},
                                 {"timestamp": stamp, "engine_speed_rpm": 800.0}]):
            w.add_message(c, log_time=i, publish_time=i, data=json.dumps(obj).encode())
        w.add_message(g, log_time=5, publish_time=5, data=json.dumps(
            {"timestamp": stamp, "frame_id": "x", "latitude": 1.0, "longitude": 2.0, "altitude": 0.0,
             "position_covariance": [0.0] * 8, "position_covariance_type": 0}).encode())
        w.finish()
    result, = check(node, path)
    v = result["validation"]
    assert v["messages_checked"] == 4 and v["invalid"] == 3, v
    assert v["location_fix_checked"] == 1 and v["location_fix_invalid"] == 1, v
