"""Which vehicle a recording is without metadata (identification/vehicle_id.py): the VIN
(VI, PGN 65260, SPN 237) by TP, the engine's NAME from its address claim, the path; the
order of the sources; scan_file on small MCAP files built here; the synthetic bus's VI."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from acquisition.errors import BusmapError
from acquisition.frames import FLAG_EXTENDED, FrameBatch
from acquisition.j1939 import (PGN_ADDRESS_CLAIMED, PGN_TP_CM, PGN_TP_DT,
                               PGN_VEHICLE_IDENTIFICATION, make_ids)
from acquisition.transport import TransportReassembler, bam_packets
from identification.vehicle_id import (SOURCES, choose, compile_vehicle_from, engine_name_id,
                                       parse_vin, place_names, read_frame_ids)

START_NS = 1765000000000000000
VIN = "WDB9066331S123456"
ENGINE_NAME = 0x80007B00000003E9
CFG = {"identify_window_s": 60.0, "engine_address": 0, "vin_min_chars": 8}
TRANSPORT = {"t1_ms": 750, "t2_ms": 1250, "t3_ms": 1250, "t4_ms": 1050, "tr_ms": 200}


# ---- SPN 237 -------------------------------------------------------------------------------
@pytest.mark.parametrize("data, vin", [
    (VIN.encode() + b"*", VIN),
    (VIN.encode() + b"*\xff\xff\xff", VIN),           # a BAM's last packet padded with 0xFF
    (b"  " + VIN.encode() + b"\x00\x00*", VIN),        # padding around it
    (VIN.encode(), VIN),                                # no delimiter: the whole field
    (b"YV3R9L1234A56789*", "YV3R9L1234A56789"),         # 16 characters: not ISO 3779, plausible
    (b"BUS 1234 DEPOT*", "BUS 1234 DEPOT"),             # J1939 allows any ASCII up to 200
])
def test_plausible_vins_are_read(data, vin):
    assert parse_vin(data, 8) == (vin, None)


@pytest.mark.parametrize("data, why", [
    (b"*\xff\xff\xff\xff\xff\xff\xff", "empty"),
    (b"\xff" * 20, "empty"),
    (b"WDB90\x01663*", "byte 0x01 is not printable"),
    (b"ABC12*", "5 characters, fewer than vin_min_chars = 8"),
    (b"0" * 17 + b"*", "one character repeated"),
    (b"-------------*", "no letter or digit"),
    (b"A1" * 101 + b"*", "202 characters, more than SPN 237's 200"),
])
def test_implausible_vins_are_rejected_with_the_reason(data, why):
    vin, reason = parse_vin(data, 8)
    assert vin is None and why in reason, reason


def test_bam_packets_reassemble_to_the_payload():
    """bam_packets is what TransportReassembler reads back, for sizes 9 … 1785 (J1939-21)."""
    rng = random.Random(5)
    for size in (9, 14, 15, 18, 200, 1785):
        payload = bytes(rng.randrange(256) for _ in range(size))
        rows = bam_packets(PGN_VEHICLE_IDENTIFICATION, payload)
        assert rows.shape == (1 + -(-size // 7), 8)
        n = len(rows)
        ids = np.r_[make_ids(7, PGN_TP_CM, 0x17), np.full(n - 1, make_ids(7, PGN_TP_DT, 0x17))]
        got = TransportReassembler().feed(START_NS + 50_000_000 * np.arange(n), np.zeros(n),
                                          ids, rows)
        assert [(m.pgn, m.data, m.kind) for m in got] == [(PGN_VEHICLE_IDENTIFICATION, payload, "bam")]
    with pytest.raises(ValueError, match="9-1785"):
        bam_packets(PGN_VEHICLE_IDENTIFICATION, b"12345678")


# ---- the frames of a file ------------------------------------------------------------------
def _frames(vi_at_s=(0.5,), vin=VIN, claims=((0x00, ENGINE_NAME), (0x03, ENGINE_NAME + 1)),
            end_s=90.0) -> FrameBatch:
    """A small bus: address claims at 10 ms, VI (BAM from 0x17 when over 8 bytes, else one
    frame) at ``vi_at_s``, and a CCVS-like frame from the engine every 100 ms."""
    ts, ids, data = [], [], []
    for k, (sa, name) in enumerate(claims):
        ts.append(0.01 + 0.01 * k)
        ids.append(int(make_ids(6, PGN_ADDRESS_CLAIMED, sa, 0xFF)))
        data.append(np.frombuffer(int(name).to_bytes(8, "little"), np.uint8))
    payload = vin.encode() + b"*"
    for t in vi_at_s:
        if len(payload) <= 8:
            ts.append(t)
            ids.append(int(make_ids(6, PGN_VEHICLE_IDENTIFICATION, 0x17)))
            data.append(np.frombuffer(payload.ljust(8, b"\xff"), np.uint8))
            continue
        rows = bam_packets(PGN_VEHICLE_IDENTIFICATION, payload)
        for k, row in enumerate(rows):
            ts.append(t + 0.05 * k)
            ids.append(int(make_ids(7, PGN_TP_CM if k == 0 else PGN_TP_DT, 0x17)))
            data.append(row)
    for t in np.arange(0.3, end_s, 0.1):
        ts.append(float(t))
        ids.append(int(make_ids(6, 65265, 0x00)))
        data.append(np.zeros(8, np.uint8))
    order = np.argsort(ts, kind="stable")
    n = len(ts)
    return FrameBatch((START_NS + np.rint(np.array(ts) * 1e9)).astype(np.int64)[order],
                      np.array(ids, np.uint32)[order], np.full(n, FLAG_EXTENDED, np.uint8),
                      np.full(n, 8, np.uint8), np.array(data, np.uint8)[order],
                      np.zeros(n, np.int16), ["can0"])


def _mcap(path: Path, batch: FrameBatch, vehicle: str | None = None) -> Path:
    from acquisition.mcap_format import McapFrameWriter

    path.parent.mkdir(parents=True, exist_ok=True)
    with McapFrameWriter(path, metadata={"vehicle": vehicle} if vehicle else None,
                         chunk_size=16 * 1024) as writer:  # several chunks: a window can end early
        writer.write(batch)
    return path


def test_vin_and_engine_name_are_read_from_the_first_frames(tmp_path):
    batch = _frames(vi_at_s=(20.0,))
    rec = _mcap(tmp_path / "a.mcap", batch)
    ids = read_frame_ids(rec, START_NS, CFG, TRANSPORT)
    assert ids["vin"] == VIN and ids["engine_name"] == engine_name_id(ENGINE_NAME)
    assert ids["engine_name"] == "name-80007B00000003E9" and ids["vin_rejected"] == []
    # the first 60 s of the 90 exactly, not the rest
    assert ids["frames_read"] == int((batch.timestamp_ns < START_NS + 60 * 10**9).sum())


def test_the_window_bounds_what_is_read(tmp_path):
    """A VI after the window is not looked for: the file is read to the window's end only."""
    rec = _mcap(tmp_path / "late.mcap", _frames(vi_at_s=(75.0,)))
    ids = read_frame_ids(rec, START_NS, CFG, TRANSPORT)
    assert ids["vin"] is None and ids["engine_name"] == engine_name_id(ENGINE_NAME)
    assert read_frame_ids(rec, START_NS, {**CFG, "identify_window_s": 80.0}, TRANSPORT)["vin"] == VIN


def test_a_rejected_vin_is_reported_and_a_later_good_one_used(tmp_path):
    bad = _frames(vi_at_s=(1.0,), vin="0" * 17)
    good = _frames(vi_at_s=(5.0,), claims=(), end_s=0.0)
    rec = _mcap(tmp_path / "two.mcap", _joined(bad, good))
    ids = read_frame_ids(rec, START_NS, CFG, TRANSPORT)
    assert ids["vin"] == VIN
    assert len(ids["vin_rejected"]) == 1 and "one character repeated" in ids["vin_rejected"][0]


def _joined(a: FrameBatch, b: FrameBatch) -> FrameBatch:
    ts = np.r_[a.timestamp_ns, b.timestamp_ns]
    order = np.argsort(ts, kind="stable")
    cat = lambda x, y: np.concatenate([x, y])[order]
    return FrameBatch(ts[order], cat(a.arbitration_id, b.arbitration_id), cat(a.flags, b.flags),
                      cat(a.length, b.length), cat(a.data, b.data), cat(a.bus, b.bus), ["can0"])


def test_a_short_vin_in_one_frame(tmp_path):
    """VI that fits 8 bytes travels as one frame (no TP); vin_min_chars decides."""
    rec = _mcap(tmp_path / "short.mcap", _frames(vin="BUS4711"))
    assert read_frame_ids(rec, START_NS, CFG, TRANSPORT)["vin"] is None
    assert read_frame_ids(rec, START_NS, {**CFG, "vin_min_chars": 5}, TRANSPORT)["vin"] == "BUS4711"


def test_no_claim_from_the_engine_address_names_no_engine(tmp_path):
    rec = _mcap(tmp_path / "b.mcap", _frames(vi_at_s=(), claims=((0x01, ENGINE_NAME),)))
    assert read_frame_ids(rec, START_NS, CFG, TRANSPORT)["engine_name"] is None
    assert read_frame_ids(rec, START_NS, {**CFG, "engine_address": 1},
                          TRANSPORT)["engine_name"] == engine_name_id(ENGINE_NAME)


# ---- the path and the order ----------------------------------------------------------------
def test_vehicle_from_regex():
    root = Path("/fleet")
    named = compile_vehicle_from(r"depot-\w+/(?P<vehicle>bus-\d+)_")
    first = compile_vehicle_from(r"(\d{3})\.mcap$")
    assert place_names(root, root / "depot-n/bus-101_2026-12-01.mcap", named) == {
        "file name": "bus-101_2026-12-01", "folder": "depot-n", "regex": "bus-101"}
    assert place_names(root, root / "log_117.mcap", first) == {"file name": "log_117", "regex": "117"}
    assert place_names(root, root / "depot-n/other.mcap", named) == {
        "file name": "other", "folder": "depot-n"}           # no match: the next source
    assert "regex" not in place_names(root, root / "x.mcap", compile_vehicle_from(r"(y?)x"))
    assert compile_vehicle_from("") is None and compile_vehicle_from(None) is None
    with pytest.raises(BusmapError, match=r"--vehicle-from '\(bus': not a regular expression"):
        compile_vehicle_from("(bus")
    with pytest.raises(BusmapError, match="needs a group"):
        compile_vehicle_from(r"bus-\d+")


def test_the_first_source_that_names_one_wins():
    found = {"metadata": "m", "vin": "v", "regex": "r", "engine name": "e", "folder": "f",
             "file name": "s"}
    for k, source in enumerate(SOURCES):
        rest = {s: found[s] for s in SOURCES[k:]}
        assert choose({**rest, **{s: None for s in SOURCES[:k]}}) == (found[source], source)
    assert SOURCES == ("metadata", "vin", "regex", "engine name", "folder", "file name")


def test_link_names_a_bus_s_files_as_its_frames_do():
    """A file without a VIN or an engine claim of its own takes what its place-mates'
    frames agree on, an engine NAME tied to one VIN that VIN; on fresh own naming, so
    a second call gives the same and ambiguity lends nothing."""
    from identification.vehicle_id import link

    def f(vehicle, source, place=None, vin=None, name=None):
        return {"vehicle_own": [vehicle, source], "vehicle_place": place,
                "vehicle_ids": {"vin": vin, "engine_name": name}}

    files = {
        "vin": f("V1", "vin", ["folder", "d"], vin="V1", name="name-X"),
        "name only": f("name-X", "engine name", ["folder", "e"], name="name-X"),
        "rotated": f("e", "folder", ["folder", "e"]),              # mate of "name only"
        "regex": f("bus-7", "regex", ["regex", "bus-7"]),
        "regex mate": f("V2", "vin", ["regex", "bus-7"], vin="V2"),
        "two buses": f("g", "folder", ["folder", "g"]),
        "g1": f("name-Y", "engine name", ["folder", "g"], name="name-Y"),
        "g2": f("name-Z", "engine name", ["folder", "g"], name="name-Z"),
        "stem": f("s", "file name"),
        "failed": {"status": "failed"},
    }
    want = {"vin": ("V1", "vin", None), "name only": ("V1", "vin", "engine name"),
            "rotated": ("V1", "vin", "folder"), "regex": ("V2", "vin", "regex"),
            "regex mate": ("V2", "vin", None), "two buses": ("g", "folder", None),
            "g1": ("name-Y", "engine name", None), "g2": ("name-Z", "engine name", None),
            "stem": ("s", "file name", None)}
    for _ in range(2):
        link(list(files.values()))
        got = {k: (v["vehicle"], v["vehicle_source"], v["vehicle_via"])
               for k, v in files.items() if k != "failed"}
        assert got == want
    assert files["failed"] == {"status": "failed"}


def test_scan_file_takes_the_first_source_and_says_which(tmp_path):
    from identification.fleet import scan_file

    identify = {**CFG, "transport": TRANSPORT}
    root = tmp_path / "fleet"
    batch = _frames()
    cases = {  # file: (metadata vehicle, frames, places, expected vehicle, source)
        "meta.mcap": ("bus-9", batch, {"file name": "meta"}, "bus-9", "metadata"),
        "vin/a.mcap": (None, batch, {"file name": "a", "folder": "vin", "regex": "r"}, VIN, "vin"),
        "re/b.mcap": (None, _frames(vi_at_s=()), {"file name": "b", "regex": "r"}, "r", "regex"),
        "name/c.mcap": (None, _frames(vi_at_s=()), {"file name": "c", "folder": "name"},
                        engine_name_id(ENGINE_NAME), "engine name"),
        "dir/d.mcap": (None, _frames(vi_at_s=(), claims=()), {"file name": "d", "folder": "dir"},
                       "dir", "folder"),
        "e.mcap": (None, _frames(vi_at_s=(), claims=()), {"file name": "e"}, "e", "file name"),
    }
    for rel, (meta, frames, places, vehicle, source) in cases.items():
        res = scan_file(str(_mcap(root / rel, frames, meta)), places, identify)
        assert (res["status"], res["vehicle"], res["vehicle_source"]) == ("scanned", vehicle, source), rel
        if source == "file name":
            assert "named by its file stem" in res["vehicle_note"], res["vehicle_note"]
        else:
            assert res["vehicle_note"] is None, (rel, res["vehicle_note"])
    # a placeholder VIN is not used, and the note says why
    res = scan_file(str(_mcap(root / "dir/f.mcap", _frames(vin="0" * 17, claims=()))),
                    {"file name": "f", "folder": "dir"}, identify)
    assert (res["vehicle"], res["vehicle_source"]) == ("dir", "folder")
    assert res["vehicle_note"].startswith("named by folder; VI sent but rejected: '000")
    assert "one character repeated" in res["vehicle_note"]
    # the SHA-256 of the last scan is reused while size and mtime hold, else computed
    path = str(root / "e.mcap")
    first = scan_file(path, {"file name": "e"}, identify)
    known = {"size": first["size"], "mtime_ns": first["mtime_ns"], "sha256": "f" * 64}
    assert scan_file(path, {"file name": "e"}, identify, known)["sha256"] == "f" * 64
    assert scan_file(path, {"file name": "e"}, identify,
                     {**known, "size": 1})["sha256"] == first["sha256"]


# ---- the synthetic bus's VI ----------------------------------------------------------------
def test_synth_sends_the_vin_by_bam_and_names_ecus_per_vehicle():
    from acquisition.j1939 import parse_names
    from simulation.synth import _add_vehicle_identification, _Frames, ecu_name, vehicle_serial

    frames = _Frames(START_NS, 1000)
    cfg = {"vin": VIN, "vi_period_s": 30.0, "cab_sa": 0x17, "bam_packet_gap_s": 0.05}
    assert _add_vehicle_identification(frames, cfg, 100.0) == 4      # 0.5, 30.5, 60.5, 90.5 s
    batch = frames.batch()
    got = TransportReassembler().feed_batch(batch)
    assert [(m.source_address, m.data) for m in got] == [(0x17, VIN.encode() + b"*")] * 4
    assert _add_vehicle_identification(_Frames(START_NS, 1000), {**cfg, "vin": ""}, 100.0) == 0
    a, b = (ecu_name(0x00, 0, vehicle_serial(v)) for v in ("bus-101", "bus-102"))
    fields = parse_names(np.array([list(a.to_bytes(8, "little")), list(b.to_bytes(8, "little"))],
                                  np.uint8))
    assert a != b and list(fields["function"]) == [0, 0] and list(fields["manufacturer_code"]) == [123, 123]


def test_synth_refuses_a_vin_vi_cannot_carry(tmp_path, capsys):
    from acquisition.cli import main

    for vin in ("ABC*DEFGH", "X" * 201, "WDB9066331S12345\u00e9"):
        assert main(["synth", "-o", str(tmp_path / "s"), "--vin", vin]) == 2
        err = capsys.readouterr().err
        assert "printable ASCII without '*'" in err and "Traceback" not in err, err
    assert not (tmp_path / "s").exists()
