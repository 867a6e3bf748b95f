"""SocketCAN for real: busmap's logger and replay on a kernel vcan, can-utils as the peer.

The scenarios (tests/vm/scenarios/vcan_scenarios.py) run once per session where a vcan is:
natively if this kernel has SocketCAN and vcan0/vcan1 can be had, else inside the test VM
(tests/vm/vm.py, qemu; this machine's kernel has no AF_CAN). They only drive processes
and keep the captures; the checks are here, with busmap's own readers. ``BUSMAP_VCAN=vm``
or ``=native`` forces a mode.

Tolerances, stated once:
- busmap's timestamp of a frame equals candump's within ``SAME_STAMP_NS`` (both are the
  kernel's receive time of the same skb; a user-space clock would be off by far more).
- replay timing: the error of each frame's offset from the first, against the recording's
  offset / speed, has its 99th percentile within the larger of ``REPLAY_P99_TOL_S[mode]``
  and ``CANPLAYER_FACTOR`` x canplayer's, and its median within the larger of
  ``REPLAY_MEDIAN_TOL_S[mode]`` and ``CANPLAYER_FACTOR`` x canplayer's: can-utils' own
  canplayer, sending the same file in the same run, is the yardstick (the VM's emulated
  CPU, shared with whatever else the host runs, delays every sender alike).
"""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from acquisition.formats import read_frames, write_frames
from acquisition.frames import FLAG_EXTENDED, FLAG_REMOTE, FrameBatch, concat
from acquisition.mcap_format import ReadReport, iter_batches

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "vm"))
sys.path.insert(0, str(REPO))
import vm  # noqa: E402

SCRIPT = REPO / "tests" / "vm" / "scenarios" / "vcan_scenarios.py"
SAME_STAMP_NS = 10_000
#: The VM's CPU is emulated (TCG): a sender's sleeps overshoot by up to tens of ms.
REPLAY_P99_TOL_S = {"vm": 0.050, "native": 0.005}
REPLAY_MEDIAN_TOL_S = {"vm": 0.005, "native": 0.0005}
CANPLAYER_FACTOR = 3.0
#: SIGKILL may lose at most this much of the traffic before the kill (the issue's bound;
#: the logger flushes at least every second).
KILL_LOSS_S = 1.0
VM_TIMEOUT_S = 900.0
INSTALL = ("apt-get install qemu-system-x86 busybox-static can-utils "
           "(the kernel is fetched with apt-get download on first use)")

CANSEND = ["123#DEADBEEF", "18FEF100#0102030405060708", "7FF#", "00000001#11",
           "0CF00400#F0FFFF7D0A00FFFF", "000#00"]
COUNTER_DATA_WIDTH = 8


@dataclass
class VcanRun:
    mode: str              # "vm" or "native"
    results: Path          # the scenarios' JSON files and captures
    inputs: Path
    console: str           # the scenarios' output
    boot_s: float | None   # VM: qemu start to the command's start

    def scenario(self, name: str) -> dict:
        path = self.results / f"{name}.json"
        if not path.exists():
            pytest.fail(f"scenario {name} wrote no result; console:\n{self.console[-4000:]}")
        res = json.loads(path.read_text())
        if res.get("error"):
            pytest.fail(f"scenario {name} failed in the {self.mode} run: {res['error']}\n"
                        f"{res.get('traceback', '')}\nconsole:\n{self.console[-3000:]}")
        return res


def choose_mode() -> str:
    """native, vm, or a pytest failure that says what to install (never a skip: CI must run these)."""
    wanted = os.environ.get("BUSMAP_VCAN", "auto")
    why_not_native = vm.native_vcan()
    if wanted == "native" or (wanted == "auto" and why_not_native is None):
        if why_not_native is not None:
            pytest.fail(f"BUSMAP_VCAN=native, but {why_not_native}")
        return "native"
    try:
        vm.qemu_binary()
        vm._busybox()
    except vm.VmError as exc:
        pytest.fail(f"no vcan here ({why_not_native}) and no test VM ({exc}): {INSTALL}")
    return "vm"


def truth_frames(n: int = 600, seed: int = 3) -> FrameBatch:
    """A known frame sequence: 29-bit J1939-like and 11-bit ids, 0-8 bytes, gaps 1-5 ms."""
    rng = np.random.default_rng(seed)
    extended = rng.random(n) < 0.7
    ids = np.where(extended, rng.integers(0, 1 << 29, n), rng.integers(0, 1 << 11, n))
    length = rng.integers(0, 9, n)
    data = rng.integers(0, 256, (n, 8)).astype(np.uint8)
    data[np.arange(8)[None, :] >= length[:, None]] = 0
    ts = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(1_000_000, 5_000_000, n))
    return FrameBatch(ts, ids, np.where(extended, FLAG_EXTENDED, 0), length, data,
                      np.zeros(n, np.int16), ["vcan0"])


def make_inputs(inputs: Path) -> None:
    inputs.mkdir(parents=True, exist_ok=True)
    truth = truth_frames()
    write_frames(inputs / "truth.log", [truth], fmt="candump")
    write_frames(inputs / "truth.mcap", [truth], fmt="mcap")
    (inputs / "cansend.json").write_text(json.dumps(CANSEND))


@pytest.fixture(scope="session")
def vcan_run(tmp_path_factory) -> VcanRun:
    reuse = os.environ.get("BUSMAP_VCAN_REUSE")  # a finished run's folder: re-check without rerunning
    if reuse:
        share = Path(reuse)
        return VcanRun(os.environ.get("BUSMAP_VCAN", "vm"), share / "results", share / "inputs",
                       (share / "console.txt").read_text() if (share / "console.txt").exists() else "", None)
    mode = choose_mode()
    share = tmp_path_factory.mktemp("vcan")
    inputs, results = share / "inputs", share / "results"
    make_inputs(inputs)
    args = [sys.executable, str(SCRIPT), "--out", str(results), "--inputs", str(inputs), "--mode", mode]
    if mode == "native":
        proc = subprocess.run(args, capture_output=True, text=True, timeout=VM_TIMEOUT_S, cwd=REPO)
        console, boot_s, rc = proc.stdout + proc.stderr, None, proc.returncode
    else:
        try:
            res = vm.run(shlex.join(args), out_dir=share, timeout_s=VM_TIMEOUT_S)
        except vm.VmError as exc:
            pytest.fail(f"the test VM cannot start: {exc}: {INSTALL}")
        console, boot_s, rc = res.output, res.boot_s, res.returncode
        if boot_s != boot_s:  # NaN: never reached the command
            pytest.fail(f"the test VM did not boot (exit {rc}); boot log:\n{res.boot_log[-4000:]}")
    (share / "console.txt").write_text(console)
    if rc != 0:
        pytest.fail(f"the vcan scenarios exited with {rc} ({mode}); console:\n{console[-4000:]}")
    return VcanRun(mode, results, inputs, console, boot_s)


# --- helpers -------------------------------------------------------------------------------

def candump_frames(path: Path) -> FrameBatch:
    """A candump -L capture through busmap's own reader (which must take all of it)."""
    batches = list(read_frames(path, fmt="candump", strict=True))
    return concat(batches) if batches else FrameBatch.empty()


def recording(folder: Path, report: ReadReport | None = None) -> FrameBatch:
    """Every frame busmap's logger wrote under ``folder`` (rotated files in name order)."""
    files = sorted(p for p in folder.rglob("*.mcap") if not p.name.endswith(".recovered.mcap"))
    assert files, f"busmap log wrote no .mcap under {folder}"
    batches = [b for f in files for b in iter_batches(f, report=report)]
    return concat(batches) if batches else FrameBatch.empty()


def window(batch: FrameBatch, begin_s: float, end_s: float) -> FrameBatch:
    ts = batch.timestamp_ns
    return batch.take(np.flatnonzero((ts >= int(begin_s * 1e9)) & (ts <= int(end_s * 1e9))))


def assert_same_frames(got: FrameBatch, want: FrameBatch, what: str) -> None:
    """ids, 11/29-bit, remote flag, length, data, order and count, frame by frame."""
    assert len(got) == len(want), f"{what}: {len(got)} frames, expected {len(want)}"
    mask = FLAG_EXTENDED | FLAG_REMOTE
    checks = {"id": (got.arbitration_id, want.arbitration_id),
              "flags": (got.flags & mask, want.flags & mask),
              "length": (got.length, want.length),
              "data": (got.with_width(8).data, want.with_width(8).data)}
    for name, (a, b) in checks.items():
        bad = np.flatnonzero((a != b).reshape(len(a), -1).any(axis=1))
        assert bad.size == 0, (f"{what}: {name} differs at {bad.size} frames, first #{bad[0]}: "
                               f"{a[bad[0]]!r} != {b[bad[0]]!r}")


def counters(batch: FrameBatch, can_id: int) -> np.ndarray:
    """cangen -D i payloads (a little-endian counter) of the frames with ``can_id``."""
    sel = batch.take(np.flatnonzero(batch.arbitration_id == can_id))
    return np.ascontiguousarray(sel.with_width(8).data).view("<u8").ravel()


def offsets_s(ts_ns: np.ndarray) -> np.ndarray:
    return (ts_ns - ts_ns[0]) / 1e9


# --- the detection helper (no VM needed) ----------------------------------------------------

def test_native_vcan_detection_agrees_with_the_kernel():
    import socket

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        has_af_can = True
    except OSError:
        has_af_can = False
    why_not = vm.native_vcan()
    if not has_af_can:
        assert why_not is not None and "SocketCAN" in why_not
    elif why_not is None:
        assert Path("/sys/class/net/vcan0/type").read_text().strip() == "280"


@pytest.mark.vcan
def test_vm_run_gives_output_exit_code_and_the_share(tmp_path):
    """The tool behind ``make vm-run``: the command's output and exit code come back, the
    out share is writable at the same path, the repository is at the same path."""
    try:
        vm.qemu_binary()
    except vm.VmError as exc:
        if vm.native_vcan() is None:
            pytest.skip(f"native vcan here, the VM is not used ({exc})")
        pytest.fail(f"{exc}: {INSTALL}")
    res = vm.run('echo "in $(pwd)"; cat /sys/class/net/vcan1/type > "$VM_OUT/type"; exit 7',
                 out_dir=tmp_path, timeout_s=300)
    assert res.returncode == 7, res.boot_log[-2000:]
    assert f"in {REPO}" in res.output
    assert (tmp_path / "type").read_text().strip() == "280"  # ARPHRD_CAN
    assert res.boot_s < res.elapsed_s


# --- can-utils alone ------------------------------------------------------------------------

@pytest.mark.vcan
def test_detection_helper_finds_the_vcan(vcan_run):
    res = vcan_run.scenario("canutils")
    assert res["native_vcan"] is None, res["native_vcan"]
    for dev in ("vcan0", "vcan1"):
        assert "vcan" in res["links"][dev].split("\n", 2)[-1] and "UP" in res["links"][dev], res["links"][dev]


@pytest.mark.vcan
@pytest.mark.parametrize("dev", ["vcan0", "vcan1"])
def test_cansend_to_candump(vcan_run, dev):
    vcan_run.scenario("canutils")
    got = candump_frames(vcan_run.results / "canutils" / f"cansend_{dev}.log")
    assert len(got) == len(CANSEND)
    for i, text in enumerate(CANSEND):
        ident, payload = text.split("#")
        assert int(got.arbitration_id[i]) == int(ident, 16)
        assert bool(got.flags[i] & FLAG_EXTENDED) == (len(ident) == 8)
        assert got.data[i, :got.length[i]].tobytes() == bytes.fromhex(payload)
    assert set(got.buses) == {dev}


@pytest.mark.vcan
def test_cangen_counter_burst_arrives_complete_and_in_order(vcan_run):
    res = vcan_run.scenario("canutils")
    assert res["cangen"]["returncode"] == 0, res["cangen"]["stderr"]
    got = candump_frames(vcan_run.results / "canutils" / "cangen.log")
    assert np.array_equal(counters(got, 0x123), np.arange(500))  # cangen -D i counts from 0


@pytest.mark.vcan
def test_python_af_can_socket_roundtrip(vcan_run):
    res = vcan_run.scenario("canutils")["python_socket"]
    assert res == {"can_id": 0x18FEF100 | 0x80000000, "dlc": 8, "data": bytes(range(8)).hex()}


# --- busmap log and busmap replay ------------------------------------------------------------

def console(vcan_run, logger: str) -> str:
    path = vcan_run.results / "loggers" / f"{logger}.console"
    return path.read_text()[-3000:] if path.exists() else "(no console)"


def _roundtrip(vcan_run) -> tuple[dict, FrameBatch]:
    res = vcan_run.scenario("roundtrip")  # fails with the logger's error if it did not start
    return res, recording(vcan_run.results / "loggers" / "main")


def _phase(res: dict, name: str) -> dict:
    phase = res["phases"][name]
    assert phase["returncode"] == 0, f"{name}: {shlex.join(phase['cmd'])} -> {phase['returncode']}: {phase['stderr']}"
    return phase


@pytest.mark.vcan
@pytest.mark.parametrize("phase", ["canplayer", "cangen", "cangen_std"])
def test_busmap_log_records_what_candump_records(vcan_run, phase):
    res, rec = _roundtrip(vcan_run)
    p = _phase(res, phase)
    dump = candump_frames(vcan_run.results / "roundtrip" / f"{phase}.log")
    got = window(rec, p["begin_s"] - 0.05, p["end_s"] + 0.5)
    assert_same_frames(got, dump, f"busmap log vs candump ({phase})")
    worst = np.abs(got.timestamp_ns - dump.timestamp_ns).max()
    assert worst <= SAME_STAMP_NS, f"{phase}: timestamps differ from candump's by up to {worst} ns"
    if phase == "canplayer":
        assert_same_frames(got, truth_frames(), "busmap log vs the file canplayer sent")


@pytest.mark.vcan
def test_busmap_log_listens_when_it_says_so(vcan_run):
    """The scenarios start the traffic on the loggers' "listening on" line, with no sleep
    (acquisition/live_commands.py): at that line the kernel already lists every logger's
    socket, and the round trip above finds every frame recorded."""
    res, _ = _roundtrip(vcan_run)
    assert res["receivers_at_ready"] is not None and res["receivers_at_ready"] >= res["loggers"], res


@pytest.mark.vcan
def test_busmap_log_stops_cleanly_on_sigterm(vcan_run):
    """The main logger, after the round trip, the crash traffic, the load and the flood."""
    res = vcan_run.scenario("load")
    assert res["logger"]["returncode"] == 0, console(vcan_run, "main")
    report = ReadReport()
    rec = recording(vcan_run.results / "loggers" / "main", report)
    assert not report.truncated_files, f"SIGTERM left cut files: {report.truncated_files}"
    assert len(rec) == report.frames > 0


@pytest.mark.vcan
@pytest.mark.parametrize("phase,speed", [("replay_mcap", 1.0), ("replay_log_x2", 2.0)])
def test_busmap_replay_sends_the_recording_at_its_timing(vcan_run, phase, speed):
    res = vcan_run.scenario("replay")
    _phase(res, phase)
    got = candump_frames(vcan_run.results / "replay" / f"{phase}.log")
    truth = truth_frames()
    assert_same_frames(got, truth, f"candump -L of busmap replay ({phase})")
    err = offsets_s(got.timestamp_ns) - offsets_s(truth.timestamp_ns) / speed
    _phase(res, "canplayer")
    player = candump_frames(vcan_run.results / "replay" / "canplayer.log")
    assert_same_frames(player, truth, "candump -L of canplayer")
    player_err = np.abs(offsets_s(player.timestamp_ns) - offsets_s(truth.timestamp_ns))
    mode = vcan_run.mode
    p99, median = np.percentile(np.abs(err), 99), np.median(np.abs(err))
    p99_tol = max(REPLAY_P99_TOL_S[mode], CANPLAYER_FACTOR * np.percentile(player_err, 99))
    median_tol = max(REPLAY_MEDIAN_TOL_S[mode], CANPLAYER_FACTOR * np.median(player_err))
    detail = (f"busmap replay: p99 {p99 * 1e3:.1f} ms, median {median * 1e3:.2f} ms, worst "
              f"{np.abs(err).max() * 1e3:.1f} ms; canplayer: p99 {np.percentile(player_err, 99) * 1e3:.1f} ms, "
              f"median {np.median(player_err) * 1e3:.2f} ms; first frames' errors, ms: {np.round(err[:6] * 1e3, 1)}")
    assert p99 <= p99_tol, f"{phase}: timing error p99 above {p99_tol * 1e3:.1f} ms: {detail}"
    assert median <= median_tol, f"{phase}: median timing error above {median_tol * 1e3:.2f} ms: {detail}"


# --- load ----------------------------------------------------------------------------------

LOAD_ID, FLOOD_ID, KILL_ID = 0x0CF00400, 0x18FEF100, 0x18FEE900  # as in vcan_scenarios.py


def _rate_fps(ts_ns: np.ndarray) -> float:
    return (len(ts_ns) - 1) / max((ts_ns[-1] - ts_ns[0]) / 1e9, 1e-9) if len(ts_ns) > 1 else 0.0


def load_figures(vcan_run) -> tuple[dict, dict]:
    """The load scenario's figures (also saved as bench/results/vcan_load.json) and arrays."""
    res = vcan_run.scenario("load")
    d = vcan_run.results / "load"
    rec = recording(vcan_run.results / "loggers" / "main")
    # the last steady attempt: the first at which candump itself lost nothing (if any did)
    steady_id = res["steady"]["can_id"]
    steady, flood = candump_frames(d / res["steady"]["file"]), candump_frames(d / "flood.log")
    c_dump, c_rec = counters(steady, steady_id), counters(rec, steady_id)
    f_dump, f_rec = counters(flood, FLOOD_ID), counters(rec, FLOOD_ID)
    # cangen -D i counts from 0: the highest counter anyone got + 1 is what was sent
    steady_sent = int(max(c_dump.astype(np.int64).max(initial=-1), c_rec.astype(np.int64).max(initial=-1))) + 1
    flood_sent = int(max(f_dump.astype(np.int64).max(initial=-1), f_rec.astype(np.int64).max(initial=-1))) + 1
    figures = {
        "mode": vcan_run.mode, "vm_boot_s": vcan_run.boot_s,
        "rate_search": vcan_run.scenario("search")["steps"], "gap_ms": res["gap_ms"],
        "steady_attempts": res["attempts"],
        "steady": {"seconds": res["steady"]["end_s"] - res["steady"]["begin_s"], "sent": steady_sent,
                   "candump": int(c_dump.size), "busmap": int(c_rec.size),
                   "rate_fps": _rate_fps(steady.timestamp_ns[steady.arbitration_id == steady_id]),
                   "candump_got_busmap_missed": int(np.setdiff1d(c_dump, c_rec).size)},
        "flood": {"seconds": res["flood"]["end_s"] - res["flood"]["begin_s"], "sent": flood_sent,
                  "candump": int(f_dump.size), "busmap": int(f_rec.size),
                  "candump_rate_fps": f_dump.size / max(res["flood"]["end_s"] - res["flood"]["begin_s"], 1e-9),
                  "busmap_over_candump": f_rec.size / f_dump.size if f_dump.size else None},
        "logger_start_s": vcan_run.scenario("roundtrip")["logger_start_s"],
        "logger_returncode": res["logger"]["returncode"],
    }
    both, i_rec, i_dump = np.intersect1d(f_rec, f_dump, return_indices=True)
    flood_ts = (rec.timestamp_ns[rec.arbitration_id == FLOOD_ID][i_rec],
                flood.timestamp_ns[flood.arbitration_id == FLOOD_ID][i_dump])
    return figures, {"c_dump": c_dump, "c_rec": c_rec, "f_dump": f_dump, "f_rec": f_rec,
                     "flood_ts": flood_ts, "res": res}


@pytest.fixture(scope="session")
def load_result(vcan_run):
    from bench.common import save

    figures, arrays = load_figures(vcan_run)
    save("vcan_load", figures)
    return figures, arrays


@pytest.mark.vcan
def test_load_busmap_gets_every_frame_candump_gets(load_result):
    figures, a = load_result
    # timeout(1) exits 124 when it stops cangen after the planned seconds: the intended end
    assert a["res"]["steady"]["returncode"] in (0, 124), a["res"]["steady"]["stderr"]
    # the premise of the check: a rate at which candump itself loses nothing
    assert figures["steady"]["candump"] == figures["steady"]["sent"], (
        f"candump lost frames at every steady rate tried: {figures['steady_attempts']}")
    missed = np.setdiff1d(a["c_dump"], a["c_rec"])
    assert missed.size == 0, (f"busmap missed {missed.size} of the {a['c_dump'].size} frames candump got "
                              f"at {figures['steady']['rate_fps']:.0f} frames/s: {figures}")
    assert np.unique(a["c_rec"]).size == a["c_rec"].size, "busmap recorded a frame twice"
    # in the kernel's order, which candump shows: under SMP vcan can deliver two frames of
    # one sender swapped (seen here), so "order" means candump's order, not the counter's
    common = np.intersect1d(a["c_dump"], a["c_rec"])
    assert np.array_equal(a["c_rec"][np.isin(a["c_rec"], common)], a["c_dump"][np.isin(a["c_dump"], common)]), \
        "busmap's frames are not in the kernel's (candump's) order"
    if figures["mode"] == "native":  # a saturated 500 kbit/s bus, no loss at all
        assert a["c_rec"].size == figures["steady"]["sent"], figures
        assert figures["steady"]["rate_fps"] >= 3000, figures


@pytest.mark.vcan
def test_flood_is_recorded_in_order_and_reported(load_result):
    figures, a = load_result
    assert figures["flood"]["candump"] > 0 and figures["flood"]["busmap"] > 0, figures
    f_rec, f_dump = a["f_rec"], a["f_dump"]
    assert np.unique(f_rec).size == f_rec.size, "busmap recorded a flood frame twice"
    common = np.intersect1d(f_dump, f_rec)  # in the kernel's order (see the load test)
    assert np.array_equal(f_rec[np.isin(f_rec, common)], f_dump[np.isin(f_dump, common)]), \
        "busmap's flood frames are not in the kernel's (candump's) order"
    # a frame both got is the same frame: same kernel receive time
    rec_ts, dump_ts = a["flood_ts"]
    assert rec_ts.size == dump_ts.size > 0
    assert np.abs(rec_ts - dump_ts).max() <= SAME_STAMP_NS, "busmap's flood timestamps are not the kernel's"
    assert figures["logger_returncode"] == 0, "busmap log did not stop cleanly after the flood"


# --- crash safety ----------------------------------------------------------------------------

def _crash(vcan_run, which: str) -> tuple[dict, FrameBatch, FrameBatch, ReadReport]:
    res = vcan_run.scenario("crash")
    d = vcan_run.results / "crash"
    report = ReadReport()
    return res, candump_frames(d / "candump.log"), recording(vcan_run.results / "loggers" / which, report), report


@pytest.mark.vcan
def test_sigkill_loses_at_most_the_last_second(vcan_run, tmp_path):
    res, dump, rec, report = _crash(vcan_run, "kill")
    assert res["traffic_returncode"] == 0
    c_dump, c_rec = counters(dump, KILL_ID), counters(rec, KILL_ID)
    ts_dump = dump.timestamp_ns[dump.arbitration_id == KILL_ID]
    kill_ns = int(res["sigkill_s"] * 1e9)
    missing = ~np.isin(c_dump, c_rec) & (ts_dump < kill_ns)
    lost_s = (kill_ns - ts_dump[missing].min()) / 1e9 if missing.any() else 0.0
    assert c_rec.size > 0, "nothing readable after SIGKILL"
    assert lost_s <= KILL_LOSS_S, (f"SIGKILL lost {missing.sum()} frames, the oldest {lost_s:.2f} s "
                                   f"before the kill (allowed {KILL_LOSS_S} s)")
    assert np.isin(c_rec, c_dump).all(), "the crashed file holds frames candump never saw"
    # busmap recover rewrites the cut file whole: the same frames, now with an index
    busmap = Path(sys.executable).with_name("busmap")
    for cut in report.truncated_files:
        out = tmp_path / (Path(cut).stem + ".recovered.mcap")
        proc = subprocess.run([str(busmap), "recover", cut, "-o", str(out)], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        again = ReadReport()
        direct = concat(list(iter_batches(cut)))
        assert_same_frames(concat(list(iter_batches(out, report=again))), direct, f"busmap recover {cut}")
        assert not again.truncated_files


@pytest.mark.vcan
def test_sigterm_mid_traffic_loses_nothing(vcan_run):
    res, dump, rec, report = _crash(vcan_run, "term")
    assert res["term_returncode"] == 0, console(vcan_run, "term")
    assert not report.truncated_files, f"SIGTERM left cut files: {report.truncated_files}"
    c_dump, c_rec = counters(dump, KILL_ID), counters(rec, KILL_ID)
    ts_dump = dump.timestamp_ns[dump.arbitration_id == KILL_ID]
    before = c_dump[ts_dump < int(res["sigterm_s"] * 1e9)]
    missed = np.setdiff1d(before, c_rec)
    assert before.size > 0 and missed.size == 0, (
        f"SIGTERM lost {missed.size} of the {before.size} frames received before it")
