"""acquisition/python_can.py: the live commands import python-can without its MF4 stack
(asammdf, pandas), and MF4 still works where it is asked for. Each case runs in a fresh
interpreter: what a process imported is only visible from a clean start."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from acquisition.formats import write_frames
from acquisition.frames import FLAG_EXTENDED, FrameBatch

REPO = Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "pipeline.toml")


def _fresh(code: str) -> dict:
    """Run ``code`` in a new interpreter; it prints one JSON object last."""
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


LOADED = ("json.dumps({'asammdf': 'asammdf' in sys.modules, 'pandas': 'pandas' in sys.modules,"
          " **extra})")


def test_import_can_leaves_mf4_out_and_asammdf_importable():
    got = _fresh(f"""
import json, sys
from acquisition.python_can import import_can, has_mf4
can = import_can()
bus = can.Bus(interface="virtual", channel="pc-a")
bus.shutdown()
extra = {{"mf4": has_mf4(can)}}
before = {LOADED}
import asammdf
print(json.dumps({{**json.loads(before), "later": asammdf.__name__}}))
""")
    assert got == {"asammdf": False, "pandas": False, "mf4": False, "later": "asammdf"}


def test_import_can_with_mf4_has_it():
    got = _fresh(f"""
import json, sys
from acquisition.python_can import import_can, has_mf4
can = import_can(mf4=True)
extra = {{"mf4": has_mf4(can)}}
print({LOADED})
""")
    assert got["mf4"] and got["asammdf"]


def test_busmap_log_starts_without_the_mf4_stack(tmp_path):
    got = _fresh(f"""
import json, sys
from acquisition.cli import main
rc = main(["--config", {CONFIG!r}, "log", "--interface", "virtual", "--channel", "pc-log",
           "-o", {str(tmp_path / "rec")!r}, "--duration", "0.3", "--no-status"])
extra = {{"rc": rc}}
print({LOADED})
""")
    assert got == {"asammdf": False, "pandas": False, "rc": 0}
    assert list((tmp_path / "rec").rglob("*.mcap")), "the logger wrote no file"


def test_busmap_replay_of_an_mf4_recording_reads_it(tmp_path):
    n = 50
    rng = np.random.default_rng(3)
    ts = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 2_000_000
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    batch = FrameBatch(ts, rng.integers(0, 1 << 29, n).astype(np.uint32),
                       np.full(n, FLAG_EXTENDED, np.uint8), np.full(n, 8, np.uint8), data,
                       np.zeros(n, np.int16), ["can0"])
    path = tmp_path / "rec.mf4"
    write_frames(path, [batch], fmt="mf4")
    res = subprocess.run([sys.executable, "-m", "acquisition.cli", "--config", CONFIG, "replay",
                          str(path), "--interface", "virtual", "--channel", "pc-mf4"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"busmap replay: {n:,} frames" in res.stderr, res.stderr[-2000:]
