"""The decoded-MCAP writer for Foxglove (identification/foxglove.py), read back with the
``mcap`` Python reader: values against the parquet tables, counts against the decode
summary and the synthetic truth, the JSON Schemas against what Foxglove's reader accepts,
GPS as foxglove.LocationFix against the true route, and bad input as one-line errors."""
from __future__ import annotations

import io
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader

from acquisition import cli
from acquisition.errors import BusmapError, InputError
from acquisition.formats import read_frames
from acquisition.frames import FrameBatch
from acquisition.mcap_format import McapFrameWriter, summarize
from acquisition.settings import Settings
from identification import foxglove as fx

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "recordings" / "sample"
SETTINGS = Settings.load(REPO / "pipeline.toml")
#: truth.json's injected not-available values: (message, signal in the DBC)
INJECTED = {"EEC1.engine_speed_rpm": ("EEC1", "engine_speed_rpm"),
            "EEC1.actual_engine_torque_pct": ("EEC1", "actual_engine_torque_pct"),
            "ETC1.output_shaft_speed_rpm": ("ETC1", "output_shaft_speed_rpm"),
            "LFE.fuel_rate_l_per_h": ("LFE", "fuel_rate_l_per_h"),
            "CCVS.wheel_based_speed_km_per_h": ("CCVS", "wheel_based_speed_km_per_h")}


def _decode(recording: Path, out: Path, *extra: str) -> None:
    assert cli.main(["--config", str(REPO / "pipeline.toml"), "decode", str(recording),
                     "-o", str(out), "--quiet", *extra]) == 0


def read_export(path: Path) -> tuple[dict, dict[str, list], list[int]]:
    """Channels by topic (schema, metadata), messages by topic (log_time, object) and the
    log times in file order, through the mcap package's reader."""
    channels, messages, order = {}, defaultdict(list), []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic not in channels:
                channels[channel.topic] = {"schema": json.loads(schema.data), "name": schema.name,
                                           "encoding": schema.encoding,
                                           "message_encoding": channel.message_encoding,
                                           "metadata": dict(channel.metadata)}
            messages[channel.topic].append((message.log_time, message.publish_time,
                                            json.loads(message.data)))
            order.append(message.log_time)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        stats = reader.get_summary().statistics
    return {"channels": channels, "metadata": meta, "stats": stats}, messages, order


@pytest.fixture(scope="session")
def sample(tmp_path_factory):
    """The sample recording decoded with ``busmap decode --mcap``, and its export read back."""
    root = tmp_path_factory.mktemp("foxglove")
    _decode(SAMPLE / "recording.mcap", root / "decoded", "--mcap", str(root / "decoded.mcap"))
    info, messages, order = read_export(root / "decoded.mcap")
    summary = json.loads((root / "decoded" / "summary.json").read_text())
    return {"root": root, "decoded": root / "decoded", "mcap": root / "decoded.mcap",
            "info": info, "messages": messages, "order": order, "summary": summary}


# ----------------------------------------------------------------------------- round trip
def test_every_row_comes_back_with_its_values(sample):
    """Each channel holds exactly its sender's rows, in time order, values equal to the
    parquet tables (JSON's shortest round-trip floats: exact), absent where null."""
    tables = {t.name: t for t in fx.read_decoded(sample["decoded"])}
    checked = 0
    for topic, ch in sample["info"]["channels"].items():
        if ch["name"] == fx.LOCATION_FIX:
            continue
        table = tables[ch["metadata"]["message"]]
        sa = int(ch["metadata"]["source_address"], 16)
        df = (pl.read_parquet(table.path).with_columns(pl.col("bus").cast(pl.String))
              .filter((pl.col("bus") == ch["metadata"]["bus"]) & (pl.col("source_address") == sa))
              .sort("timestamp_s", maintain_order=True))
        got = sample["messages"][topic]
        assert len(got) == df.height, topic
        want_ns = np.rint(df["timestamp_s"].to_numpy() * 1e9).astype(np.int64)
        assert np.array_equal([g[0] for g in got], want_ns), topic
        assert all(g[0] == g[1] for g in got)  # publish_time = log_time
        for (log_time, _, obj), ts in zip(got, want_ns):
            assert obj["timestamp"]["sec"] * 10**9 + obj["timestamp"]["nsec"] == log_time
            assert obj["source_address"] == sa
        for f in table.signals:
            values = [obj.get(f.name, math.nan) for _, _, obj in got]
            assert None not in values, (topic, f.name)  # not available: absent, never null
            want = df[f.name].cast(pl.Float64).fill_null(math.nan).to_numpy()
            # shortest round-trip float text: exactly the parquet value
            assert np.array_equal(np.array(values, float), want, equal_nan=True), (topic, f.name)
            checked += int(np.isfinite(want).sum())
    assert checked > 1_000_000


def test_counts_per_channel_equal_the_decode_summary_and_the_truth(sample):
    truth = json.loads((SAMPLE / "truth.json").read_text())
    exported = {t: len(m) for t, m in sample["messages"].items()}
    stats = sample["info"]["stats"]
    assert stats.message_count == sum(exported.values())
    per_source = defaultdict(int)
    for topic, ch in sample["info"]["channels"].items():
        if ch["name"] != fx.LOCATION_FIX:
            per_source[(ch["metadata"]["message"], ch["metadata"]["source_address"])] += exported[topic]
    for name, m in sample["summary"]["messages"].items():
        for sa, s in m["source_addresses"].items():
            assert per_source.pop((name, sa)) == s["frames"], (name, sa)
    assert not per_source
    # the synthetic bus's own count of what it sent
    for name, frames in truth["frames"]["per_message"].items():
        topics = [t for t, ch in sample["info"]["channels"].items()
                  if ch["metadata"]["message"] == name and ch["name"] != fx.LOCATION_FIX
                  and int(ch["metadata"]["source_address"], 16) != truth["injected"]["silent_node"]["source_address"]]
        assert sum(exported[t] for t in topics) == frames, name
    assert exported["/j1939/EC1"] == truth["frames"]["ec1_broadcasts"]  # reassembled from BAM


def test_not_available_values_are_absent_as_injected(sample):
    """The synthetic bus sent 'not available' (J1939-71 §5.1.4) a known number of times."""
    truth = json.loads((SAMPLE / "truth.json").read_text())
    for key, (message, signal) in INJECTED.items():
        absent = sum(signal not in obj for _, _, obj in sample["messages"][f"/j1939/{message}"])
        assert absent == truth["injected"]["faults"][key]["not_available"], key
    # the node that sends only 0xFF: every signal absent, but the message and its sender are there
    silent = truth["injected"]["silent_node"]
    got = sample["messages"][f"/j1939/{silent['message']}/0x{silent['source_address']:02X}"]
    assert len(got) == silent["frames"]
    assert all(set(obj) == {"timestamp", "source_address"} for _, _, obj in got)


def test_file_is_in_time_order_with_metadata(sample):
    order = np.asarray(sample["order"])
    assert np.all(np.diff(order) >= 0)  # merged across channels, window by window
    meta = sample["info"]["metadata"][fx.METADATA_NAME]
    assert meta["source_recording"].endswith("recording.mcap")
    assert meta["dbc"] == "j1939.dbc" and len(meta["dbc_sha256"]) == 64
    from acquisition import __version__
    assert meta["busmap_version"] == __version__


def test_topics_one_per_message_and_sender(sample):
    topics = set(sample["info"]["channels"])
    assert {"/j1939/EEC1", "/j1939/ETC1", "/j1939/LFE", "/j1939/VP", fx.GPS_TOPIC} <= topics
    # ET1 comes from the engine and from a node that sends only 'not available'
    assert {"/j1939/ET1/0x00", "/j1939/ET1/0x21"} <= topics and "/j1939/ET1" not in topics
    for topic, ch in sample["info"]["channels"].items():
        assert ch["message_encoding"] == "json" and ch["encoding"] == "jsonschema"
        assert set(ch["metadata"]) == {"message", "pgn", "bus", "source_address"}


def test_several_buses_get_the_bus_in_the_topic(tmp_path):
    """The same traffic on can0 and can1: /j1939/can0/EEC1 and /j1939/can1/EEC1."""
    src = tmp_path / "two.mcap"
    with McapFrameWriter(src) as w:
        for i, batch in enumerate(read_frames(SAMPLE / "recording.mcap")):
            if i:
                break
            head = batch.take(np.arange(min(len(batch), 40_000)))
            w.write(head)
            w.write(FrameBatch(head.timestamp_ns, head.arbitration_id, head.flags, head.length,
                               head.data, np.zeros(len(head), np.int16), ["can1"]))
    out = tmp_path / "two_decoded.mcap"
    assert cli.main(["export", str(src), "--decoded", "-o", str(out)]) == 0
    info, messages, _ = read_export(out)
    assert len(messages["/j1939/can0/EEC1"]) == len(messages["/j1939/can1/EEC1"]) > 1000
    assert "/gps/can0/fix" in info["channels"] and "/gps/can1/fix" in info["channels"]
    assert not any(t.startswith("/j1939/EEC1") for t in info["channels"])


# ----------------------------------------------------------------------------- schemas
def _valid(value, schema) -> bool:
    """A JSON Schema check of the subset busmap writes (type, properties, required,
    minimum/maximum, items/minItems/maxItems, oneOf of consts)."""
    if "oneOf" in schema:
        return sum(_valid(value, alt) for alt in schema["oneOf"]) == 1
    if "const" in schema and value != schema["const"]:
        return False
    kind = schema.get("type")
    checks = {"object": lambda v: isinstance(v, dict), "array": lambda v: isinstance(v, list),
              "string": lambda v: isinstance(v, str),
              "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
              and math.isfinite(v)}
    if kind is not None and not checks[kind](value):
        return False
    if kind in ("integer", "number"):
        return schema.get("minimum", -math.inf) <= value <= schema.get("maximum", math.inf)
    if kind == "array":
        return (schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", math.inf)
                and all(_valid(v, schema["items"]) for v in value))
    if kind == "object":
        return (all(k in value for k in schema.get("required", []))
                and all(k in schema["properties"] for k in value)
                and all(_valid(v, schema["properties"][k]) for k, v in value.items()))
    return True


def _foxglove_parsable(schema: dict) -> list[str]:
    """What Foxglove's JSON Schema reader (mcap-support parseJsonSchema) would reject: it
    wants "type": "object" at each level, one type string per field, oneOf only of consts."""
    problems = []
    if schema.get("type") != "object":
        return [f"{schema.get('title')}: not an object"]
    for name, field in schema["properties"].items():
        if "oneOf" in field:
            if not all(isinstance(a.get("const"), (int, float)) for a in field["oneOf"]):
                problems.append(f"{name}: oneOf of non-numbers")
        elif field.get("type") == "object":
            problems += _foxglove_parsable(field)
        elif field.get("type") == "array":
            if field["items"].get("type") not in ("boolean", "string", "number", "integer"):
                problems.append(f"{name}: array of {field['items'].get('type')}")
        elif field.get("type") not in ("boolean", "string", "number", "integer"):
            problems.append(f"{name}: type {field.get('type')!r}")
    return problems


def test_every_message_matches_its_schema_and_foxglove_can_read_the_schemas(sample):
    for topic, ch in sample["info"]["channels"].items():
        assert _foxglove_parsable(ch["schema"]) == [], topic
        assert all(_valid(obj, ch["schema"]) for _, _, obj in sample["messages"][topic]), topic
        if ch["name"] != fx.LOCATION_FIX:
            assert ch["name"] == fx.SCHEMA_PREFIX + ch["metadata"]["message"]
    eec1 = sample["info"]["channels"]["/j1939/EEC1"]["schema"]["properties"]
    assert "SPN 190" in eec1["engine_speed_rpm"]["description"]
    assert "unit rpm" in eec1["engine_speed_rpm"]["description"]
    # the check itself: a null, a string and a missing key are caught
    schema = sample["info"]["channels"]["/j1939/EEC1"]["schema"]
    good = sample["messages"]["/j1939/EEC1"][0][2]
    assert _valid(good, schema)
    assert not _valid({**good, "engine_speed_rpm": None}, schema)
    assert not _valid({**good, "engine_speed_rpm": "fast"}, schema)
    assert not _valid({k: v for k, v in good.items() if k != "timestamp"}, schema)
    assert _foxglove_parsable({"type": "object", "properties": {"x": {"type": ["number", "null"]}}})


def test_location_fix_follows_the_true_route(sample):
    """/gps/fix: VP's latitude/longitude, VDS altitude, against the synthetic route."""
    fixes = sample["messages"][fx.GPS_TOPIC]
    vp = sample["messages"]["/j1939/VP"]
    assert len(fixes) == len(vp)  # VP never says 'not available' on the sample
    for (t_fix, _, fix), (t_vp, _, row) in zip(fixes, vp):
        assert t_fix == t_vp and fix["latitude"] == row["latitude_deg"]
        assert fix["longitude"] == row["longitude_deg"]
        assert fix["position_covariance"] == [0.0] * 9 and fix["position_covariance_type"] == 0
        assert fix["frame_id"] == "VP 0x1C"
    # altitude: the latest VDS altitude, at most altitude_max_age_s old (else 0 m)
    vds = sample["messages"]["/j1939/VDS"]
    t_vds = np.array([t for t, _, _ in vds])
    alt = np.array([o.get("altitude_m", np.nan) for _, _, o in vds])
    max_age = SETTINGS.get("foxglove.altitude_max_age_s") * 1e9
    for t, _, fix in fixes:
        k = np.searchsorted(t_vds, t, side="right") - 1
        want = alt[k] if k >= 0 and t - t_vds[k] <= max_age else 0.0
        assert fix["altitude"] == pytest.approx(want, abs=1e-9)
    # the route the synthetic bus drove (GPS noise: 2 m correlated + 0.5 m white, truth.json)
    truth = pl.read_parquet(SAMPLE / "truth_trace.parquet")
    t0_s = SETTINGS.get("synth.start_ns") / 1e9
    t = np.array([t for t, _, _ in fixes]) / 1e9 - t0_s
    lat = np.interp(t, truth["time_s"].to_numpy(), truth["latitude_deg"].to_numpy())
    lon = np.interp(t, truth["time_s"].to_numpy(), truth["longitude_deg"].to_numpy())
    north = (np.array([f["latitude"] for _, _, f in fixes]) - lat) * 111_195.0
    east = (np.array([f["longitude"] for _, _, f in fixes]) - lon) * 111_195.0 * np.cos(np.radians(lat))
    error_m = np.hypot(north, east)
    assert np.percentile(error_m, 95) < 10.0, np.percentile(error_m, 95)


def test_fix_without_position_is_counted_not_written():
    vp = pl.DataFrame({"timestamp_s": [1.0, 2.0, 3.0], "bus": ["can0"] * 3,
                       "source_address": pl.Series([0x1C] * 3, dtype=pl.UInt8),
                       "lat": [44.0, None, 44.1], "lon": [20.0, 20.1, 20.2]})
    alt = pl.DataFrame({"timestamp_s": [0.5], "bus": ["can0"],
                        "source_address": pl.Series([0x1C], dtype=pl.UInt8), "altitude": [120.0]})
    out, counts = fx.location_fix_json(vp, alt, "lat", "lon", max_age_s=1.0)
    assert counts == {"rows_without_position": 1, "fixes_without_altitude": 1}
    objs = [json.loads(s) for s in out["json"]]
    assert [o["latitude"] for o in objs] == [44.0, 44.1]
    assert [o["altitude"] for o in objs] == [120.0, 0.0]  # 2.5 s old at t = 3 s: too old


# ----------------------------------------------------------------------------- commands
def test_export_decoded_equals_decode_mcap(sample, tmp_path):
    """`busmap export REC --decoded` (through the busmap.exporters entry point) writes the
    same messages as `busmap decode --mcap`."""
    out = tmp_path / "export.mcap"
    assert cli.main(["export", str(SAMPLE / "recording.mcap"), "--decoded", "-o", str(out)]) == 0
    _, messages, _ = read_export(out)
    assert {t: len(m) for t, m in messages.items()} == {t: len(m) for t, m in sample["messages"].items()}
    assert messages["/j1939/EEC1"][:50] == sample["messages"]["/j1939/EEC1"][:50]
    assert not list(tmp_path.glob(".busmap-decoded-*")) and not list(tmp_path.glob("*.partial"))


def test_export_window_and_small_windows(sample, tmp_path):
    """--start/--end select frames before decoding; a small window_s changes nothing."""
    out = tmp_path / "part.mcap"
    assert cli.main(["export", str(SAMPLE / "recording.mcap"), "--decoded", "--start", "60",
                     "--end", "120", "-o", str(out)]) == 0
    _, messages, _ = read_export(out)
    eec1 = np.array([t for t, _, _ in messages["/j1939/EEC1"]])
    first = summarize(SAMPLE / "recording.mcap")["start_ns"]  # --start counts from here
    assert 60e9 - 1e3 <= eec1.min() - first and eec1.max() - first < 120e9 + 1e3
    assert abs(len(eec1) - 60 * 50) <= 2  # EEC1 at 50 Hz
    small = tmp_path / "small.mcap"
    cfg = {**fx.settings_for(SETTINGS), "window_s": 7.3}
    fx.write_decoded_mcap(sample["decoded"], small, **cfg)
    _, again, order = read_export(small)
    assert again == sample["messages"] and np.all(np.diff(order) >= 0)


def _one_line_error(capsys, argv) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("busmap: error:")]
    assert len(errors) == 1 and "Traceback" not in "\n".join(err), err
    return errors[0]


def test_bad_input_gives_one_line_errors(tmp_path, capsys):
    missing = tmp_path / "nothing.mcap"
    assert "no such file" in _one_line_error(capsys, ["export", str(missing), "--decoded",
                                                      "-o", str(tmp_path / "x.mcap")])
    line = _one_line_error(capsys, ["export", str(SAMPLE / "recording.mcap"), "--decoded",
                                    "-o", str(tmp_path / "x.log")])
    assert "x.log" in line and ".mcap" in line
    with pytest.raises(InputError, match="no such folder"):
        fx.write_decoded_mcap(tmp_path / "none", tmp_path / "o.mcap", **fx.settings_for(SETTINGS))
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "summary.json").write_text("{}")
    with pytest.raises(InputError, match="no decoded message tables") as err:
        fx.write_decoded_mcap(empty, tmp_path / "o.mcap", **fx.settings_for(SETTINGS))
    assert str(empty) in str(err.value)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "EEC1.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(InputError, match="EEC1.parquet: not a readable parquet"):
        fx.write_decoded_mcap(broken, tmp_path / "o.mcap", **fx.settings_for(SETTINGS))
    assert not (tmp_path / "o.mcap").exists() and not list(tmp_path.glob("*.partial"))


def test_missing_setting_is_named(tmp_path, capsys):
    text = (REPO / "pipeline.toml").read_text().replace("altitude_max_age_s", "altitude_age")
    config = tmp_path / "pipeline.toml"
    config.write_text(text.replace('dbc = "dbc/j1939.dbc"', f'dbc = "{REPO / "dbc" / "j1939.dbc"}"'))
    line = _one_line_error(capsys, ["--config", str(config), "decode", str(SAMPLE / "recording.mcap"),
                                    "-o", str(tmp_path / "d"), "--mcap", str(tmp_path / "d.mcap")])
    assert "[foxglove]" in line and "altitude_max_age_s" in line
    assert not (tmp_path / "d").exists()  # failed before decoding
    with pytest.raises(BusmapError, match="compression must be zstd, lz4 or none"):
        fx._Writer(io.BytesIO(), "brotli", 1 << 20)
