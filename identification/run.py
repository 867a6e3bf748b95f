"""``busmap run REC -o OUT``: every identification stage in order, through its own command.

Each stage is called exactly as ``busmap <stage> ...`` would call it (the parser the stage
registers, then its ``func``), reading the files of the stages before it
(docs/identification.md).  One progress line per stage with its time; a stage's printed
output goes to ``OUT/logs/<stage>.txt``.  A stage that fails (a :class:`BusmapError`, or
anything else: then the traceback goes to its log, never to the terminal) is recorded
and the run goes on with the stages whose inputs exist; ``OUT/run_log.json`` holds what
ran, how long, and what went wrong, and the report stage turns it into ``run.json``.
"""
from __future__ import annotations

import contextlib
import io
import json
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from acquisition.errors import BusmapError, InputError
from identification.report import RUN_LOG


@dataclass(frozen=True)
class Stage:
    """A stage: its command line (from the recording and the run folder) and the files it
    needs (relative to OUT) before it can run."""

    name: str
    argv: Callable[[Path, Path], list[str]]
    needs: tuple[str, ...]
    writes: str
    doc: str | None = None  # the stage's JSON (docs/identification.md) when not ``writes``

    @property
    def json(self) -> str:
        return self.doc or self.writes


STAGES = {s.name: s for s in (
    Stage("decode", lambda rec, out: ["decode", str(rec), "-o", str(out / "decoded")], (),
          "decoded/summary.json"),
    Stage("align", lambda rec, out: ["align", str(out / "decoded"), "-o",
                                     str(out / "aligned.parquet")],
          ("decoded/summary.json",), "aligned.parquet", "aligned.json"),
    Stage("points", lambda rec, out: ["points", str(out / "aligned.parquet"), "-o",
                                      str(out / "points")],
          ("aligned.parquet",), "points/points.json"),
    Stage("outliers", lambda rec, out: ["outliers", str(out / "points"), "-o",
                                        str(out / "outliers")],
          ("points/points.json",), "outliers/outliers.json"),
    Stage("torque", lambda rec, out: ["torque", str(out / "aligned.parquet"), "-o",
                                      str(out / "torque")],
          ("aligned.parquet",), "torque/torque.json"),
    Stage("fuelmap", lambda rec, out: ["fuelmap", str(out / "outliers"), "--torque",
                                       str(out / "torque"), "-o", str(out / "fuelmap")],
          ("outliers/outliers.json", "torque/torque.json"), "fuelmap/fuelmap.json"),
    Stage("driveline", lambda rec, out: ["driveline", str(out / "aligned.parquet"), "-o",
                                         str(out / "driveline")],
          ("aligned.parquet",), "driveline/driveline.json"),
    Stage("converter", lambda rec, out: ["converter", str(out / "aligned.parquet"),
                                         "--driveline", str(out / "driveline"), "-o",
                                         str(out / "converter")],
          ("aligned.parquet", "driveline/driveline.json"), "converter/converter.json"),
    Stage("maps", lambda rec, out: ["maps", str(out)], (), "maps/maps.json"),
    # road: --dem (busmap run --dem) and the recording's NMEA are added by run_stage
    Stage("road", lambda rec, out: ["road", str(out / "aligned.parquet"), "-o",
                                    str(out / "road")],
          ("aligned.parquet",), "road/road.json"),
    Stage("roadload", lambda rec, out: ["roadload", str(out)],
          ("aligned.parquet",), "roadload/roadload.json"),
    # the grade when the road stage wrote it (else fuelmodel says it assumed a level road)
    Stage("fuelmodel", lambda rec, out: ["fuelmodel", str(out / "aligned.parquet"), "-o",
                                         str(out / "fuelmodel")]
          + (["--road", str(out / "road.parquet")] if (out / "road.parquet").is_file() else []),
          ("aligned.parquet",), "fuelmodel/fuelmodel.json"),
    Stage("report", lambda rec, out: ["report", str(out)], (), "report.html"),
)}


def _road_options(recording: Path, dem: Path | None) -> list[str]:
    """The road stage's elevation model and, from an MCAP recording, its /gps/nmea."""
    extra = ["--dem", str(dem)] if dem is not None else []
    if Path(recording).suffix == ".mcap" and Path(recording).is_file():
        extra += ["--recording", str(recording)]
    return extra


def _parser(log: io.StringIO):
    from acquisition.cli import build_parser

    # A stage module that fails to import is reported per stage, not as noise at start.
    with contextlib.redirect_stderr(log):
        return build_parser()


def _available(parser) -> set[str]:
    import argparse

    for action in parser._actions:  # argparse offers no public accessor for subcommands
        if isinstance(action, argparse._SubParsersAction):
            return set(action.choices)
    return set()


def _status_of(out: Path, stage: Stage) -> str:
    """The status the stage wrote into its JSON (decode and report: ok when written)."""
    if not (out / stage.writes).is_file():
        return "missing_output"
    path = out / stage.json
    if path.suffix != ".json" or stage.name == "decode":
        return "ok"
    try:
        return str(json.loads(path.read_text(encoding="utf-8")).get("status", "ok"))
    except (OSError, ValueError):
        return "unreadable_output"


def _not_identified(out: Path, stage: Stage, why: str) -> str:
    """Write the stage's JSON as ``not_identified`` with ``why`` when it wrote none."""
    path = out / stage.json
    if path.suffix != ".json" or path.exists() or stage.name == "decode":
        return "error"
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"stage": stage.name, "version": 1, "inputs": [], "settings": {},
           "status": "not_identified", "identified": {},
           "not_identified": [{"what": f"everything of {stage.name}", "why": why}],
           "counts": {}, "plots": [], "elapsed_s": 0.0}
    path.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return "not_identified"


def run_stage(parser, stage: Stage, recording: Path, out: Path, config: str | None,
              dem: Path | None = None) -> dict:
    """Run one stage through its command; its output goes to OUT/logs/<stage>.txt."""
    argv = (["--config", config] if config else []) + stage.argv(recording, out)
    if stage.name == "road" or (stage.name == "converter" and dem is not None):
        argv += _road_options(recording, dem)  # converter: the DEM grade for its force balance
    log_file = out / "logs" / f"{stage.name}.txt"
    buffer = io.StringIO()
    start = time.perf_counter()
    entry = {"stage": stage.name, "argv": ["busmap", *argv], "log": f"logs/{log_file.name}"}
    try:
        with contextlib.redirect_stdout(buffer):
            args = parser.parse_args(argv)
            code = int(args.func(args) or 0)
        entry["status"] = _status_of(out, stage) if code == 0 else "error"
        if code:
            entry["error"] = f"exit status {code}"
    except InputError as exc:
        # The stage's input lacks what it needs (a message, a file): as the contract of
        # docs/identification.md asks, the run folder gets its JSON saying so.
        entry.update(status=_not_identified(out, stage, str(exc)))
        entry["error"] = str(exc)
    except BusmapError as exc:
        entry.update(status="error", error=str(exc))
    except SystemExit as exc:  # argparse refused the arguments
        entry.update(status="error", error=f"bad arguments (exit {exc.code})")
    except Exception as exc:  # noqa: BLE001 - a bug in a stage must not end the run
        entry.update(status="error", internal=True,
                     error=f"internal error: {type(exc).__name__}: {exc} "
                           f"(traceback in {entry['log']})")
        buffer.write(traceback.format_exc())
    entry["elapsed_s"] = round(time.perf_counter() - start, 3)
    log_file.write_text(buffer.getvalue(), encoding="utf-8")
    return entry


def run_all(recording: Path, out: Path, stages: list[str], config: str | None = None,
            dem: Path | None = None, progress=print) -> dict:
    """Run ``stages`` in order on ``recording`` into ``out``; return the run log."""
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise BusmapError(f"[identification] stages: unknown stage(s) {', '.join(unknown)}; "
                          f"known: {', '.join(STAGES)}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    noise = io.StringIO()
    parser = _parser(noise)
    available = _available(parser)
    log = {"recording": str(recording), "dem": str(dem) if dem else None, "config": config,
           "stages": []}
    total = time.perf_counter()
    for k, name in enumerate(stages, start=1):
        stage = STAGES[name]
        label = f"[{k}/{len(stages)}] {name:10}"
        lacking = [n for n in stage.needs if not (out / n).exists()]
        if name not in available:
            entry = {"stage": name, "status": "unavailable",
                     "error": f"the '{name}' command is not installed ({_import_note(noise, name)})"}
        elif lacking:
            entry = {"stage": name, "status": "skipped",
                     "error": f"needs {', '.join(lacking)}, which an earlier stage did not write"}
        else:
            if name == "report":  # the report reads the log: give it everything so far
                _write_log(out, log, time.perf_counter() - total)
            entry = run_stage(parser, stage, recording, out, config, dem)
        log["stages"].append(entry)
        _write_log(out, log, time.perf_counter() - total)
        progress(f"{label} {entry['status']:15} {entry.get('elapsed_s', 0.0):7.2f} s"
                 + (f"  {entry['error']}" if entry.get("error") else ""))
    return log


def _import_note(noise: io.StringIO, name: str) -> str:
    for line in noise.getvalue().splitlines():
        if f"'{name}'" in line:
            return line.split(": ", 2)[-1]
    return "no entry point"


def _write_log(out: Path, log: dict, elapsed_s: float) -> None:
    log["elapsed_s"] = round(elapsed_s, 3)
    (out / RUN_LOG).write_text(json.dumps(log, indent=1) + "\n", encoding="utf-8")


#: busmap run's exit status when a stage failed by a bug of busmap's (not by its data).
EXIT_INTERNAL = 3


def internal_errors(log: dict) -> list[dict]:
    """The stages that ended in an internal error: a bug, never a data problem (a data
    problem is a stage's not_identified with its reason)."""
    return [s for s in log["stages"] if s.get("internal")]


def exit_status(log: dict) -> int:
    """0 when anything could be done: the recording was decoded and no stage failed by a
    bug; 2 when decode failed; :data:`EXIT_INTERNAL` when a stage had an internal error."""
    decode = next((s for s in log["stages"] if s["stage"] == "decode"), None)
    if decode is not None and decode.get("status") != "ok":
        return 2
    if internal_errors(log):
        return EXIT_INTERNAL
    return 0


def print_where(out: Path, log: dict, stream=sys.stdout) -> None:
    """Where the maps, the bus file and the report are."""
    for label, rel in (("maps", "maps"), ("bus file", "bus.toml"), ("report", "report.html"),
                       ("figures", "run.json")):
        if (out / rel).exists():
            print(f"{label:9} {out / rel}", file=stream)
    failed = [s for s in log["stages"] if s.get("status") in ("error", "unavailable", "skipped")]
    for s in failed:
        print(f"{s['stage']}: {s['status']}: {s.get('error', '')}", file=stream)


# ---- make: one settings stamp per stage -------------------------------------------------------
#: The pipeline.toml sections each stage reads (its own, and the assumptions it uses).
STAGE_SETTINGS = {
    "decode": ("decode",),
    "align": ("identification.align", "identification.assumed"),
    "points": ("identification.points", "identification.align.friction"),
    "outliers": ("identification.outliers",),
    "torque": ("identification.torque", "identification.assumed"),
    "fuelmap": ("identification.fuelmap",),
    "driveline": ("identification.driveline", "identification.assumed"),
    "converter": ("identification.converter", "identification.assumed", "identification.road"),
    "maps": ("identification.maps", "identification.assumed"),
    "road": ("identification.road",),
    "roadload": ("identification.roadload", "identification.assumed"),
    "fuelmodel": ("identification.fuelmodel", "identification.assumed"),
    "report": ("identification.report", "identification"),
}


def settings_of(settings, stage: str) -> dict:
    """The settings a stage reads, as one JSON-ready dict (for the make stamp)."""
    if stage not in STAGE_SETTINGS:
        raise BusmapError(f"unknown stage {stage!r}; known: {', '.join(STAGE_SETTINGS)}")
    out = {}
    for name in STAGE_SETTINGS[stage]:
        section = settings.section(name)
        # [identification] itself: only its own keys, not the stage subtables
        out[name] = {k: v for k, v in section.items()
                     if name != "identification" or not isinstance(v, dict)}
    return out


def write_stamp(settings, stage: str, path: Path) -> bool:
    """Write the stage's settings to ``path`` only when they differ from what is there, so
    that make reruns a stage (and what depends on it) only when its settings changed."""
    text = json.dumps(settings_of(settings, stage), indent=1, sort_keys=True, default=str) + "\n"
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return True


def main(argv: list[str] | None = None) -> int:
    """``python -m identification.run stamp STAGE FILE [--config pipeline.toml]``."""
    import argparse

    from acquisition.settings import Settings

    parser = argparse.ArgumentParser(prog="python -m identification.run")
    parser.add_argument("command", choices=["stamp"])
    parser.add_argument("stage")
    parser.add_argument("file", type=Path)
    parser.add_argument("--config", default=None)
    args = parser.parse_args(argv)
    try:
        write_stamp(Settings.load(args.config), args.stage, args.file)
    except BusmapError as exc:
        print(f"busmap: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
