#!/usr/bin/env python3
"""The vcan integration scenarios: run where a real vcan is (inside the test VM, or natively).

This script only drives processes and keeps the captures; the checks run on the host in
``tests/test_vcan.py``, which reads the captures with busmap's own readers. Standard
library only (``import can`` alone takes ~15 s under the VM's emulated CPU).

    python tests/vm/scenarios/vcan_scenarios.py --out DIR --inputs DIR [--mode vm|native] [SCENARIO ...]

For each scenario ``NAME`` it writes ``DIR/NAME.json`` (what happened: phase times on the
kernel's clock, counts, error if any) and the captures under ``DIR/NAME/``. The peers are
can-utils: ``cansend``, ``candump -L``, ``cangen``, ``canplayer``. Every time below is
``time.time()`` (CLOCK_REALTIME), the clock SocketCAN's receive timestamps are on.

Readiness: a peer (candump) is "listening" once the kernel lists one more CAN receiver on
the device (``/proc/net/can/rcvlist_*``); from then on the kernel queues its frames even if
the process has not read yet. ``busmap log`` is taken at its word: the traffic starts as
soon as it prints ``busmap log: listening on``, with no sleep, and the kernel's count at
that moment is recorded (it must already hold the logger's sockets).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "tests" / "vm"))
import vm  # noqa: E402  (the detection helper; stdlib only)

BUSMAP = str(Path(sys.executable).with_name("busmap"))
#: Seconds a busmap process may take from start to a bound socket (the VM's emulated CPU
#: needs ~15-20 s to import python-can; natively it is ~1 s).
START_TIMEOUT_S = 180.0
#: The line ``busmap log`` prints once every bus is open and read (acquisition/live_commands.py).
READY_LINE = "busmap log: listening on "
#: After the last frame, before stopping the logger: more than its 1 s flush interval.
DRAIN_S = 2.0

#: Load test, VM: candump-only rate steps (cangen gap in ms) and frames per step.
SEARCH_GAPS_MS = (2.0, 1.0, 0.5, 0.3, 0.2, 0.15, 0.1, 0.07, 0.05, 0.03, 0.02, 0.01)
SEARCH_FRAMES = 4000
#: The steady run sends at this many times the search's lossless gap: under TCG the 0.5 s
#: search steps run with candump alone, the 60 s run beside busmap's loggers and cangen, and
#: candump itself then lost ~15 % at the bare search rate (seen here).
STEADY_GAP_MARGIN = 2.0
#: If candump itself still loses frames in the steady run, the rate was not one "at which
#: candump loses nothing": run again at twice the gap (a new id per attempt), at most this often.
STEADY_ATTEMPTS = 3
#: Load test, native: a saturated 500 kbit/s J1939 bus, ~4,000 frames/s (29-bit id, 8 bytes:
#: ~125-bit frames with stuffing, 500e3/125 = 4,000 frames/s).
NATIVE_GAP_MS = 0.25

LOAD_ID = 0x0CF00400   # EEC1: the load phase's frames
FLOOD_ID = 0x18FEF100  # CCVS: the flood phase's frames
KILL_ID = 0x18FEE900   # the crash scenario's frames


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# --- kernel view ---------------------------------------------------------------------------

def receivers(dev: str) -> int:
    """CAN receivers the kernel has registered on ``dev`` (all filter lists)."""
    count = 0
    for path in Path("/proc/net/can").glob("rcvlist_*"):
        try:
            lines = path.read_text().splitlines()
        except OSError:
            continue
        count += sum(1 for ln in lines if ln.split()[:1] == [dev])
    return count


def wait_until(done, procs: list, what: str, timeout_s: float = START_TIMEOUT_S) -> float:
    """Poll ``done()`` until it is true; seconds waited. Raises if a process died first or
    after ``timeout_s``."""
    start = time.monotonic()
    while not done():
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{p.args[0]} exited with {p.returncode} before {what}")
        if time.monotonic() - start > timeout_s:
            raise RuntimeError(f"not {what} after {timeout_s:.0f} s")
        time.sleep(0.05)
    return time.monotonic() - start


def wait_ready_lines(consoles: list[Path], procs: list, timeout_s: float = START_TIMEOUT_S) -> float:
    """Wait until every console holds :data:`READY_LINE`; seconds waited."""
    said = lambda: all(c.exists() and READY_LINE in c.read_text(errors="replace")  # noqa: E731
                       for c in consoles)
    return wait_until(said, procs, "saying it listens", timeout_s)


def wait_receivers(dev: str, at_least: int, procs: list, timeout_s: float = START_TIMEOUT_S) -> float:
    """Wait until ``dev`` has ``at_least`` receivers; seconds waited. Raises if a process died."""
    return wait_until(lambda: receivers(dev) >= at_least, procs, f"listening on {dev}", timeout_s)


# --- processes -----------------------------------------------------------------------------

class Capture:
    """``candump -L DEV > path`` for the duration of a ``with`` block."""

    def __init__(self, path: Path, dev: str = "vcan0") -> None:
        self.path, self.dev = path, dev

    def __enter__(self) -> "Capture":
        before = receivers(self.dev)
        self.fh = open(self.path, "wb")
        self.proc = subprocess.Popen(["candump", "-L", self.dev], stdout=self.fh, stderr=subprocess.PIPE)
        wait_receivers(self.dev, before + 1, [self.proc], timeout_s=30)
        return self

    def __exit__(self, *exc) -> None:
        time.sleep(1.5)  # candump drops what is still queued when signalled: let it drain (TCG is slow)
        self.proc.send_signal(signal.SIGINT)  # candump flushes stdout on SIGINT/SIGTERM
        self.proc.wait(timeout=30)
        self.fh.close()


def start_logger(out: Path, name: str, dev: str = "vcan0", extra: tuple = ()) -> subprocess.Popen:
    """``busmap log`` into ``out/name/`` with its console in ``out/name.console``; not yet waited for."""
    (out / name).mkdir(parents=True, exist_ok=True)
    cmd = [BUSMAP, "log", "--interface", "socketcan", "--channel", dev, "-o", str(out / name),
           "--no-status", *extra]
    log(" ".join(cmd[1:]))
    return subprocess.Popen(cmd, stdout=open(out / f"{name}.console", "wb"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def stop(proc: subprocess.Popen, sig: int, timeout_s: float = 60.0) -> int:
    proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return -999  # did not stop within timeout_s: recorded, the host test fails on it


def run_timed(cmd: list[str], **kw) -> dict:
    """Run a sender to completion; its wall-clock window and exit code."""
    begin = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, **kw)
    end = time.time()
    return {"cmd": cmd, "begin_s": begin, "end_s": end, "returncode": proc.returncode,
            "stderr": proc.stderr[-2000:]}


def cangen(args: list[str], dev: str = "vcan0") -> dict:
    return run_timed(["cangen", dev, *args])


def save(out: Path, name: str, result: dict) -> None:
    (out / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")


# --- scenarios -----------------------------------------------------------------------------

def scenario_canutils(out: Path, inputs: Path, mode: str) -> dict:
    """cansend -> candump on both devices, a cangen counter burst, Python's own AF_CAN socket."""
    d = out / "canutils"
    d.mkdir(exist_ok=True)
    res: dict = {"native_vcan": vm.native_vcan(), "links": {}}
    for dev in ("vcan0", "vcan1"):
        res["links"][dev] = subprocess.run(["ip", "-d", "link", "show", dev], capture_output=True,
                                           text=True).stdout
    sent = json.loads((inputs / "cansend.json").read_text())
    for dev in ("vcan0", "vcan1"):
        with Capture(d / f"cansend_{dev}.log", dev):
            for frame in sent:
                subprocess.run(["cansend", dev, frame], check=True)
    with Capture(d / "cangen.log"):
        res["cangen"] = cangen(["-g", "1", "-n", "500", "-I", "123", "-L", "8", "-D", "i"])
    res["python_socket"] = python_socket_roundtrip()
    return res


def python_socket_roundtrip() -> dict:
    """A frame sent on one raw AF_CAN socket arrives on another (both bound to vcan0)."""
    fmt = "=IB3x8s"  # struct can_frame
    rx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    rx.settimeout(10)
    rx.bind(("vcan0",))
    tx.bind(("vcan0",))
    tx.send(struct.pack(fmt, 0x18FEF100 | socket.CAN_EFF_FLAG, 8, bytes(range(8))))
    can_id, dlc, data = struct.unpack(fmt, rx.recv(16))
    rx.close()
    tx.close()
    return {"can_id": can_id, "dlc": dlc, "data": data.hex()}


class Loggers:
    """The ``busmap log`` processes of a session, started together (in the VM each start
    costs ~30 s of emulated CPU, so they start once): ``main`` records the round trip and
    the load; ``term`` and ``kill`` record the crash traffic and are stopped by signals."""

    NAMES = ("main", "term", "kill")

    def __init__(self, out: Path) -> None:
        self.out = out
        self.procs: dict = {}
        self.error: str | None = None
        self.start_s: float | None = None
        self.receivers_at_ready: int | None = None

    def start(self) -> None:
        log("starting busmap log x3")
        before = receivers("vcan0")
        try:
            for name in self.NAMES:
                self.procs[name] = start_logger(self.out, f"loggers/{name}")
            consoles = [self.out / f"loggers/{name}.console" for name in self.NAMES]
            self.start_s = wait_ready_lines(consoles, list(self.procs.values()))
            self.receivers_at_ready = receivers("vcan0") - before  # no sleep: traffic next
            log(f"busmap log x3 said listening after {self.start_s:.1f} s "
                f"({self.receivers_at_ready} new receivers on vcan0)")
        except Exception as exc:  # the scenarios without a logger still run
            self.error = f"{type(exc).__name__}: {exc}"
            log(f"busmap log did not start: {self.error}")
            self.kill_all()

    def kill_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()

    def require(self) -> None:
        if self.error:
            console = self.out / "loggers" / "main.console"
            tail = console.read_text(errors="replace")[-1500:] if console.exists() else ""
            raise RuntimeError(f"busmap log did not start: {self.error}\n{tail}")


def phases(d: Path, res: dict, steps: list) -> dict:
    """Run each sender to completion with its own ``candump -L`` capture ``d/NAME.log``."""
    d.mkdir(exist_ok=True)
    res.setdefault("phases", {})
    for name, cmd in steps:
        log(f"{d.name}: {name}")
        with Capture(d / f"{name}.log"):
            res["phases"][name] = run_timed(cmd, timeout=600)
    return res


def scenario_replay(out: Path, inputs: Path, mode: str) -> dict:
    """``busmap replay`` of an MCAP at 1x and of a candump log at 2x, each captured by
    candump; before any logger runs, so that the timing is the replayer's own."""
    replay = [BUSMAP, "replay", "--interface", "socketcan", "--channel", "vcan0"]
    return phases(out / "replay", {}, [
        ("canplayer", ["canplayer", "-I", str(inputs / "truth.log")]),  # the yardstick
        ("replay_mcap", [*replay, str(inputs / "truth.mcap")]),
        ("replay_log_x2", [*replay, str(inputs / "truth.log"), "--speed", "2"]),
    ])


def scenario_roundtrip(out: Path, inputs: Path, mode: str, loggers: Loggers) -> dict:
    """canplayer (a known file) and cangen (random 29- and 11-bit frames) send; candump
    records each phase, ``busmap log`` all of them."""
    loggers.require()
    return phases(out / "roundtrip", {"logger_start_s": loggers.start_s,
                                      "receivers_at_ready": loggers.receivers_at_ready,
                                      "loggers": len(loggers.NAMES)}, [
        ("canplayer", ["canplayer", "-I", str(inputs / "truth.log")]),
        ("cangen", ["cangen", "vcan0", "-g", "2", "-n", "400", "-e"]),
        ("cangen_std", ["cangen", "vcan0", "-g", "2", "-n", "200", "-L", "r"]),
    ])


def search_rate(d: Path) -> list[dict]:
    """candump alone: frames received of ``SEARCH_FRAMES`` sent, per cangen gap, until one
    loses. The rate is the capture's own (kernel timestamps of its first and last frame)."""
    steps = []
    for gap in SEARCH_GAPS_MS:
        path = d / f"search_{gap}.log"
        with Capture(path):
            cangen(["-g", str(gap), "-n", str(SEARCH_FRAMES), "-I", "100", "-L", "8", "-D", "i"])
        text = path.read_text().splitlines()
        got = len(text)
        span = float(text[-1].split(")")[0][1:]) - float(text[0].split(")")[0][1:]) if got > 1 else 0.0
        steps.append({"gap_ms": gap, "sent": SEARCH_FRAMES, "candump": got,
                      "rate_fps": (got - 1) / span if span > 0 else 0.0})
        path.unlink()
        log(f"search: gap {gap} ms -> {steps[-1]['rate_fps']:.0f} frames/s, candump got {got}/{SEARCH_FRAMES}")
        if got < SEARCH_FRAMES:
            break
    return steps


def scenario_search(out: Path, inputs: Path, mode: str) -> dict:
    """VM: the smallest cangen gap at which candump alone loses nothing. Native: the gap of
    a saturated 500 kbit/s bus."""
    if mode == "native":
        return {"gap_ms": NATIVE_GAP_MS, "steps": None}
    d = out / "load"
    d.mkdir(exist_ok=True)
    steps = search_rate(d)
    lossless = [s for s in steps if s["candump"] == s["sent"]]
    if not lossless:
        raise RuntimeError("candump loses frames even at the slowest step")
    return {"gap_ms": lossless[-1]["gap_ms"] * STEADY_GAP_MARGIN,
            "lossless_search_gap_ms": lossless[-1]["gap_ms"], "steps": steps}


def scenario_crash(out: Path, inputs: Path, mode: str, loggers: Loggers) -> dict:
    """Counter frames every 2 ms; logger ``term`` gets SIGTERM 3 s in, ``kill`` SIGKILL 5 s
    in; candump records all of it."""
    loggers.require()
    d = out / "crash"
    d.mkdir(exist_ok=True)
    term, kill = loggers.procs["term"], loggers.procs["kill"]
    res: dict = {"sent": 4000}
    with Capture(d / "candump.log"):
        sender = subprocess.Popen(["cangen", "vcan0", "-g", "2", "-n", str(res["sent"]), "-e",
                                   "-I", f"{KILL_ID:X}", "-L", "8", "-D", "i"])
        res["traffic_begin_s"] = time.time()
        time.sleep(3.0)
        res["sigterm_s"] = time.time()
        res["term_returncode"] = stop(term, signal.SIGTERM)
        time.sleep(max(0.0, res["traffic_begin_s"] + 5.0 - time.time()))
        res["sigkill_s"] = time.time()
        os.killpg(kill.pid, signal.SIGKILL)  # the whole session: no helper survives to flush
        res["kill_returncode"] = kill.wait()
        res["traffic_returncode"] = sender.wait(timeout=600)
        res["traffic_end_s"] = time.time()
    return res


def scenario_load(out: Path, inputs: Path, mode: str, loggers: Loggers, gap_ms: float,
                  seconds: float, flood_s: float) -> dict:
    """candump and busmap record ``seconds`` of counter frames at ``gap_ms``; then a
    ``cangen -g 0`` flood of ``flood_s``; then busmap gets SIGTERM."""
    loggers.require()
    d = out / "load"
    d.mkdir(exist_ok=True)
    res: dict = {"mode": mode, "attempts": []}
    for k in range(STEADY_ATTEMPTS):
        can_id, name = LOAD_ID + k, f"steady_{k}.log"
        with Capture(d / name):
            log(f"load: gap {gap_ms} ms for {seconds:.0f} s (id {can_id:X})")
            res["steady"] = run_timed(["timeout", "-s", "INT", str(seconds), "cangen", "vcan0", "-g",
                                       str(gap_ms), "-e", "-I", f"{can_id:X}", "-L", "8", "-D", "i"])
        got, sent = candump_counts(d / name)
        res["steady"].update(file=name, can_id=can_id, gap_ms=gap_ms)
        res["attempts"].append({"gap_ms": gap_ms, "can_id": can_id, "candump": got, "sent": sent})
        res["gap_ms"] = gap_ms
        if got == sent:
            break
        gap_ms *= 2
    with Capture(d / "flood.log"):
        log(f"load: flood (cangen -g 0) for {flood_s:.0f} s")
        res["flood"] = run_timed(["timeout", "-s", "INT", str(flood_s), "cangen", "vcan0", "-g", "0",
                                  "-p", "10", "-e", "-I", f"{FLOOD_ID:X}", "-L", "8", "-D", "i"])
    time.sleep(DRAIN_S)
    t = time.time()
    res["logger"] = {"sigterm_s": t, "returncode": stop(loggers.procs["main"], signal.SIGTERM, timeout_s=300),
                     "stop_s": time.time() - t}
    return res


def candump_counts(path: Path) -> tuple[int, int]:
    """Frames in a candump -L capture of ``cangen -D i`` traffic, and how many were sent
    (the highest little-endian counter + 1)."""
    lines = path.read_text().split()
    frames = [w for w in lines if "#" in w]
    top = max((int.from_bytes(bytes.fromhex(w.split("#", 1)[1]), "little") for w in frames), default=-1)
    return len(frames), top + 1


def run_scenario(out: Path, name: str, fn, *args) -> dict:
    log(f"scenario {name}")
    start = time.monotonic()
    try:
        res = fn(*args)
        res["error"] = None
    except Exception as exc:
        res = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
        log(f"scenario {name} failed: {res['error']}")
    res["elapsed_s"] = time.monotonic() - start
    save(out, name, res)
    log(f"scenario {name} done in {res['elapsed_s']:.1f} s")
    return res


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="where results and captures go")
    parser.add_argument("--inputs", type=Path, required=True, help="truth.log, truth.mcap, cansend.json")
    parser.add_argument("--mode", choices=("vm", "native"), default="vm")
    parser.add_argument("--load-seconds", type=float, default=60.0)
    parser.add_argument("--flood-seconds", type=float, default=10.0)
    args = parser.parse_args(argv)
    out, inputs, mode = args.out, args.inputs, args.mode
    out.mkdir(parents=True, exist_ok=True)
    for tool in ("candump", "cangen", "canplayer", "cansend"):
        if shutil.which(tool) is None:
            print(f"{tool} not found: apt-get install can-utils", file=sys.stderr)
            return 2
    run_scenario(out, "canutils", scenario_canutils, out, inputs, mode)
    search = run_scenario(out, "search", scenario_search, out, inputs, mode)
    run_scenario(out, "replay", scenario_replay, out, inputs, mode)
    loggers = Loggers(out)
    loggers.start()
    try:
        run_scenario(out, "roundtrip", scenario_roundtrip, out, inputs, mode, loggers)
        run_scenario(out, "crash", scenario_crash, out, inputs, mode, loggers)
        if search["error"]:
            save(out, "load", {"error": f"no rate: the search failed: {search['error']}"})
        else:
            run_scenario(out, "load", scenario_load, out, inputs, mode, loggers, search["gap_ms"],
                         args.load_seconds, args.flood_seconds)
    finally:
        loggers.kill_all()
    return 0


if __name__ == "__main__":
    sys.exit(main())
