"""identification/repeats.py and decode: exact repeats of frames (a logger writing its last
block twice) are counted and left out; frames that differ in any field are kept."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings, strategies as st

from acquisition.frames import FLAG_EXTENDED, FrameBatch
from identification.decode import decode_batches
from identification.repeats import RepeatFilter

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "j1939.dbc"
TRANSPORT = dict(t1_ms=750, t2_ms=1250, t3_ms=1250, t4_ms=1050, tr_ms=200)
EEC1, CCVS = 0x0CF00400, 0x18FEF100


def stream(n: int, seed: int = 1) -> FrameBatch:
    """EEC1 and CCVS frames 5 ms apart with random payloads."""
    rng = np.random.default_rng(seed)
    ts = 1_765_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 5_000_000
    ids = np.where(np.arange(n) % 2 == 0, EEC1, CCVS).astype(np.uint32)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    return FrameBatch(ts, ids, np.full(n, FLAG_EXTENDED, np.uint8), np.full(n, 8, np.uint8),
                      data, np.zeros(n, np.int16), ["can0"])


def blocks_with_the_tail_twice(frames: FrameBatch, block: int, tail: int) -> list[FrameBatch]:
    """The stream in blocks, each block followed by its last ``tail`` frames again."""
    out = []
    for start in range(0, len(frames), block):
        b = frames.take(np.arange(start, min(start + block, len(frames))))
        out += [b, b.take(np.arange(max(0, len(b) - tail), len(b)))]
    return out


def decode(batches, tmp_path: Path, name: str, chunk_frames: int = 700) -> tuple[dict, pl.DataFrame]:
    summary, _ = decode_batches(batches, DBC, tmp_path / name, chunk_frames=chunk_frames,
                                compression="zstd", transport=TRANSPORT)
    return summary, pl.read_parquet(tmp_path / name / "EEC1.parquet")


def test_a_block_tail_written_twice_is_counted_and_left_out(tmp_path):
    frames = stream(5000)
    clean_summary, clean = decode([frames], tmp_path, "clean")
    batches = blocks_with_the_tail_twice(frames, block=1000, tail=15)
    summary, got = decode(batches, tmp_path, "repeated")
    assert summary["frames"] == len(frames) + 5 * 15
    assert summary["counts"]["repeated_frames"] == 5 * 15
    assert summary["repeats"]["frames"] == 75 and len(summary["repeats"]["examples"]) == 5
    assert summary["messages"]["EEC1"]["frames"] == clean_summary["messages"]["EEC1"]["frames"]
    assert got.equals(clean)
    assert clean_summary["counts"].get("repeated_frames", 0) == 0


@settings(max_examples=60, deadline=None)
@given(field=st.sampled_from(["timestamp", "id", "data", "length", "bus", "flags"]),
       row=st.integers(0, 199), byte=st.integers(0, 7))
def test_a_frame_that_differs_in_any_field_is_no_repeat(field, row, byte):
    frames = stream(200, seed=3)
    ts, ids = frames.timestamp_ns.copy(), frames.arbitration_id.copy()
    flags, length = frames.flags.copy(), frames.length.copy()
    data, bus = frames.data.copy(), frames.bus.copy()
    twin = {"timestamp": ts, "id": ids, "data": data, "length": length, "bus": bus,
            "flags": flags}
    changed = twin[field]
    if field == "data":
        changed[row, byte] ^= 1
    elif field == "timestamp":
        changed[row] += 1
    else:
        changed[row] ^= 1
    f = RepeatFilter(10.0)
    assert f.keep(frames.timestamp_ns, frames.bus, frames.arbitration_id, frames.flags,
                  frames.length, frames.data).all()
    keep = f.keep(ts, bus, ids, flags, length, data)
    assert np.flatnonzero(keep).tolist() == [row]  # only the changed frame is new
    assert f.count == 199


def test_repeats_are_looked_for_within_the_horizon_only():
    frames = stream(10)
    f = RepeatFilter(horizon_s=1.0)
    args = lambda b: (b.timestamp_ns, b.bus, b.arbitration_id, b.flags, b.length, b.data)  # noqa: E731
    assert f.keep(*args(frames)).all()
    later = stream(400)  # 2 s of frames: the first ten are the same again, then newer ones
    assert f.keep(*args(later.take(np.arange(10, 400)))).all()
    # the first ten are now older than the horizon behind the newest frame: not held
    assert f.keep(*args(frames)).all() and f.count == 0


@pytest.mark.parametrize("chunk_frames", [50, 100000])
def test_repeats_across_chunks(tmp_path, chunk_frames):
    frames = stream(600)
    batches = blocks_with_the_tail_twice(frames, block=100, tail=30)
    summary, got = decode(batches, tmp_path, f"c{chunk_frames}", chunk_frames=chunk_frames)
    _, clean = decode([frames], tmp_path, f"clean{chunk_frames}", chunk_frames=chunk_frames)
    assert summary["counts"]["repeated_frames"] == 6 * 30
    assert got.equals(clean)
