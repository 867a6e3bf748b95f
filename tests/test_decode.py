"""The vectorised decoder against cantools and against known physical values."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings, strategies as st

from acquisition.errors import InputError
from acquisition.frames import FLAG_ERROR, FLAG_EXTENDED, FrameBatch, concat
from acquisition.j1939 import PGN_TP_CM, PGN_TP_DT, make_ids, pgn_of
from identification.decode import decode_batches
from acquisition.signal_plan import compile_database, load_database

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "j1939.dbc"
REAL = REPO.parent / "shared" / "data" / "real" / "csu-truck-normal.log"
TRANSPORT = dict(t1_ms=750, t2_ms=1250, t3_ms=1250, t4_ms=1050, tr_ms=200)


@pytest.fixture(scope="module")
def db():
    return load_database(DBC)


def frames_of(ids, payloads, t0_ns=1_000_000_000, step_ns=10_000_000, flags=FLAG_EXTENDED, lengths=None):
    n = len(ids)
    data = np.zeros((n, 8), np.uint8)
    for i, p in enumerate(payloads):
        data[i, :len(p)] = np.frombuffer(bytes(p), np.uint8)
    if lengths is None:
        lengths = [len(p) for p in payloads]
    return FrameBatch(t0_ns + step_ns * np.arange(n, dtype=np.int64), np.asarray(ids, np.uint32),
                      np.full(n, flags, np.uint8), np.asarray(lengths, np.uint8), data,
                      np.zeros(n, np.int16), ["can0"])


def decode(batches, chunk_frames=1000):
    summary, dec = decode_batches(batches, DBC, None, chunk_frames=chunk_frames,
                                  compression="zstd", transport=TRANSPORT)
    tables = {name: pl.from_arrow(__import__("pyarrow").concat_tables(parts))
              for name, parts in dec.tables_.items()}
    return summary, tables


def test_known_eec1_frame_from_a_real_truck():
    frames = frames_of([0x0CF00400], [bytes.fromhex("219B9BDD2F000F9B")])
    _, tables = decode([frames])
    row = tables["EEC1"].row(0, named=True)
    assert row["engine_speed_rpm"] == pytest.approx(0x2FDD * 0.125)
    assert row["actual_engine_torque_pct"] == 0x9B - 125
    assert row["driver_demand_torque_pct"] == 0x9B - 125
    assert row["source_address"] == 0


def test_all_ff_is_null_not_a_number(db):
    # cantools decodes this as 255.996 km/h; busmap must not.
    ccvs = db.get_message_by_name("CCVS")
    frames = frames_of([ccvs.frame_id], [b"\xff" * 8])
    summary, tables = decode([frames])
    row = tables["CCVS"].row(0, named=True)
    assert row["wheel_based_speed_km_per_h"] is None
    assert row["parking_brake_switch"] is None
    nulls = summary["messages"]["CCVS"]["nulls"]["wheel_based_speed_km_per_h"]
    assert nulls["not_available"] == 1


def test_error_and_reserved_ranges_on_two_byte_signal(db):
    eec1 = db.get_message_by_name("EEC1")
    payloads = [bytes([0xF0, 125, 125, lo, hi, 0, 0xF0, 125]) for lo, hi in
                ((0x00, 0xFE), (0x12, 0xFB), (0xFF, 0xFA), (0x34, 0xFF))]
    summary, tables = decode([frames_of([eec1.frame_id] * 4, payloads)])
    speed = tables["EEC1"]["engine_speed_rpm"].to_list()
    assert speed[0] is None and speed[1] is None and speed[3] is None
    assert speed[2] == pytest.approx(0xFAFF * 0.125)  # the top of the valid range is valid
    counts = summary["messages"]["EEC1"]["nulls"]["engine_speed_rpm"]
    assert counts == {"not_available": 1, "error": 1, "reserved": 1, "missing_bytes": 0}


def test_signals_without_special_values_keep_ff(db):
    # Source address 0xFF in SPN 1483 is a plain number ("no source"), not "not available".
    eec1 = db.get_message_by_name("EEC1")
    frames = frames_of([eec1.frame_id], [bytes([0xF0, 125, 125, 0, 0x20, 0xFF, 0xF0, 125])])
    _, tables = decode([frames])
    assert tables["EEC1"]["torque_control_source_addr"][0] == 0xFF


def _valid_values(msg, draw):
    values = {}
    for sig in msg.signals:
        lo = sig.minimum if sig.minimum is not None else sig.offset
        hi = sig.maximum if sig.maximum is not None else lo
        raw_lo = int(np.ceil((lo - sig.offset) / sig.scale - 1e-9))
        raw_hi = int(np.floor((hi - sig.offset) / sig.scale + 1e-9))
        raw = draw(st.integers(raw_lo, max(raw_lo, raw_hi)))
        values[sig.name] = raw * sig.scale + sig.offset
    return values


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_matches_cantools_on_encoded_frames(data):
    db = load_database(DBC)
    plans = compile_database(db, DBC)
    names = sorted(p.name for p in plans.values()
                   if db.get_message_by_name(p.name).length <= 8 and p.pgn not in (PGN_TP_CM, PGN_TP_DT))
    chosen = data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=30))
    ids, payloads, expected = [], [], []
    for name in chosen:
        msg = db.get_message_by_name(name)
        values = _valid_values(msg, data.draw)
        payload = msg.encode(values, strict=False, scaling=True)
        ids.append(msg.frame_id)
        payloads.append(payload.ljust(8, b"\xff"))
        expected.append((name, msg.decode(payloads[-1], decode_choices=False)))
    _, tables = decode([frames_of(ids, payloads)], chunk_frames=7)
    seen = {}
    for name, values in expected:
        k = seen.get(name, 0)
        seen[name] = k + 1
        row = tables[name].row(k, named=True)
        for sig, value in values.items():
            if row[sig] is None:
                # only a J1939 special raw value may decode as null
                sigdef = db.get_message_by_name(name).get_signal_by_name(sig)
                raw = round((value - sigdef.offset) / sigdef.scale)
                assert sigdef.length >= 2 and raw >= (1 << sigdef.length) - 2 or \
                    (sigdef.length % 8 == 0 and raw >> (sigdef.length - 8) >= 0xFB), (name, sig, value)
            else:
                assert row[sig] == pytest.approx(value, abs=1e-9), (name, sig)


def test_transport_protocol_ec1_is_reassembled_and_decoded(db):
    ec1 = db.get_message_by_name("EC1")
    values = {s.name: (s.minimum or 0) for s in ec1.signals}
    values["reference_engine_torque_nm"] = 1350
    values["idle_speed_rpm"] = 600
    payload = ec1.encode(values, strict=False).ljust(39, b"\xff")[:39]
    packets = -(-len(payload) // 7)
    cm = bytes([32, 39, 0, packets, 0xFF]) + (65251).to_bytes(3, "little")
    ids = list(make_ids(np.full(packets + 1, 7), np.r_[PGN_TP_CM, np.full(packets, PGN_TP_DT)],
                        np.zeros(packets + 1), np.full(packets + 1, 0xFF)))
    payloads = [cm] + [bytes([k + 1]) + payload[7 * k:7 * k + 7].ljust(7, b"\xff") for k in range(packets)]
    frames = frames_of(ids, payloads, step_ns=50_000_000)
    summary, tables = decode([frames.take(slice(0, 3)), frames.take(slice(3, None))], chunk_frames=2)
    row = tables["EC1"].row(0, named=True)
    assert row["reference_engine_torque_nm"] == 1350
    assert row["idle_speed_rpm"] == pytest.approx(600)
    assert row["timestamp_s"] == pytest.approx(frames.timestamp_ns[-1] / 1e9)  # last packet's time
    assert summary["messages"]["EC1"]["from_transport"] == 1
    assert summary["transport"]["complete_bam"] == 1


def test_every_frame_is_accounted_for(db):
    eec1 = db.get_message_by_name("EEC1").frame_id
    good = frames_of([eec1] * 5, [bytes([0xF0, 125, 130, 0, 0x20, 0, 0xF0, 125])] * 5)
    short = frames_of([eec1], [bytes([0xF0, 125, 130])], t0_ns=2_000_000_000)   # DLC 3
    unknown = frames_of([0x18FF1231] * 2, [b"\x00" * 8] * 2, t0_ns=3_000_000_000)
    std = frames_of([0x123], [b"\x01\x02"], t0_ns=4_000_000_000, flags=0)
    err = frames_of([0x20000004], [b"\x00" * 8], t0_ns=5_000_000_000, flags=FLAG_ERROR | FLAG_EXTENDED)
    summary, tables = decode([concat([good, short, unknown, std, err])])
    m = summary["messages"]["EEC1"]
    assert m["frames"] == 6 and m["wrong_length"] == 1
    assert m["first_wrong_length_frame"] == 5
    assert m["nulls"]["engine_speed_rpm"]["missing_bytes"] == 1
    assert tables["EEC1"]["actual_engine_torque_pct"].to_list() == [5] * 6  # byte 3 was there
    c = summary["counts"]
    assert c["unknown_frames"] == 2 and c["not_j1939_11bit"] == 1 and c["error_frames"] == 1
    assert summary["unknown_ids"] == [{"pgn": 0xFF12, "source_address": "0x31", "frames": 2}]
    assert summary["frames"] == 6 + 2 + 1 + 1


def test_source_addresses_are_kept_apart(db):
    lfe = db.get_message_by_name("LFE")
    ids = [(lfe.frame_id & ~0xFF) | sa for sa in (0x00, 0x01) for _ in range(11)]
    base = {s.name: s.minimum or 0 for s in lfe.signals}
    payloads = [lfe.encode({**base, "fuel_rate_l_per_h": 10.0 * (1 + (i >= 11))}, strict=False)
                for i in range(22)]
    summary, tables = decode([frames_of(ids, payloads, step_ns=100_000_000)])
    t = tables["LFE"]
    by_sa = dict(t.group_by("source_address").agg(pl.col("fuel_rate_l_per_h").mean()).iter_rows())
    assert by_sa == {0: pytest.approx(10.0), 1: pytest.approx(20.0)}
    assert set(summary["messages"]["LFE"]["source_addresses"]) == {"0x00", "0x01"}


def test_bad_dbc_names_file_and_line(tmp_path):
    bad = tmp_path / "bad.dbc"
    text = DBC.read_text().splitlines()
    for i, line in enumerate(text):
        if line.startswith(" SG_ "):
            text[i] = line.replace(" : ", " :: ", 1)
            break
    bad.write_text("\n".join(text))
    with pytest.raises(InputError) as err:
        load_database(bad)
    assert "bad.dbc" in str(err.value)
    assert "line" in str(err.value)


def test_real_truck_recording_decodes(tmp_path):
    assert REAL.is_file(), f"the real recording is missing: {REAL}"
    from acquisition.formats import read_frames

    from acquisition.settings import Settings

    anomalies = Settings.load(REPO / "pipeline.toml").section("decode.anomalies")
    summary, dec = decode_batches(read_frames(REAL), DBC, tmp_path, chunk_frames=5000,
                                  compression="zstd", transport=TRANSPORT, anomalies=anomalies)
    # a real truck's normal traffic (several ECUs, proprietary PGNs, BAMs, Requests) is no attack
    assert {c: e["events"] for c, e in summary["anomalies"]["classes"].items()} == \
        dict.fromkeys(summary["anomalies"]["classes"], 0)
    eec1 = pl.read_parquet(tmp_path / "EEC1.parquet")
    first = eec1.row(0, named=True)
    assert first["engine_speed_rpm"] == pytest.approx(1531.625)
    assert first["actual_engine_torque_pct"] == 30
    m = summary["messages"]
    for name in ("EEC1", "EEC2", "EEC3", "ETC1", "ETC2", "CCVS", "LFE"):
        assert m[name]["frames"] > 0, name
    assert m["ETC1"]["source_addresses"]["0x03"]["frames"] == 3000
    assert m["EEC1"]["frames"] == 1499
    assert summary["frames"] == 19957
    accounted = (sum(v["frames"] - v["from_transport"] for v in m.values())
                 + sum(summary["counts"].get(k, 0) for k in
                       ("unknown_frames", "transport_frames", "not_j1939_11bit", "error_frames", "remote_frames")))
    assert accounted == summary["frames"]


def test_decode_cli_writes_tables_and_summary(tmp_path, capsys):
    from acquisition.cli import main

    sample = REPO / "recordings" / "sample" / "recording.mcap"
    assert main(["--config", str(REPO / "pipeline.toml"), "decode", str(sample), "-o", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "EEC1" in out and "TP sessions" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["messages"]["EC1"]["from_transport"] > 0
    assert summary["transport"]["broken"] == 0
    assert (tmp_path / "EEC1.parquet").is_file() and (tmp_path / "address_claims.parquet").is_file()
    claims = pl.read_parquet(tmp_path / "address_claims.parquet")
    assert 0 in claims["source_address"].to_list()


def test_decode_cli_missing_file_is_one_line(tmp_path, capsys):
    from acquisition.cli import main

    rc = main(["--config", str(REPO / "pipeline.toml"), "decode", str(tmp_path / "nope.mcap"), "-o", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "nope.mcap" in err and "Traceback" not in err


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3000), short=st.booleans())
def test_compiled_kernel_equals_numpy_path(seed, n, short):
    db = load_database(DBC)
    rng = np.random.default_rng(seed)
    msgs = [m for m in db.messages if m.length <= 8]
    ids = np.array([m.frame_id for m in msgs], np.uint32)[rng.integers(0, len(msgs), n)]
    lengths = rng.integers(0, 9, n) if short else np.full(n, 8)
    payloads = [bytes(rng.integers(0, 256, 8, dtype=np.uint8)) for _ in range(n)]
    frames = frames_of(ids, payloads, lengths=lengths)
    results = []
    for use_kernel in (True, False):
        summary, dec = decode_batches([frames], DBC, None, chunk_frames=10_000, compression="zstd",
                                      transport=TRANSPORT, use_kernel=use_kernel)
        tables = {k: pl.from_arrow(__import__("pyarrow").concat_tables(v)) for k, v in dec.tables_.items()}
        results.append((summary["messages"], tables))
    (m_kernel, t_kernel), (m_numpy, t_numpy) = results
    assert m_kernel == m_numpy
    assert t_kernel.keys() == t_numpy.keys()
    for name in t_kernel:
        assert t_kernel[name].equals(t_numpy[name], null_equal=True), name
