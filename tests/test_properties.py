"""No internal errors from data (issue 19): every identification stage, ``busmap run`` and
``busmap gap`` on degenerate input drawn by Hypothesis (tests/strategies.py).

A stage either succeeds or ends ``not_identified`` with a reason (its JSON and the run log
say why); an exception other than busmap's own errors is a bug, and ``busmap run`` then
exits non-zero naming the stage. The stages run through ``busmap run``'s own stage runner
(identification.run.run_all: the same parser and commands), in a fresh folder per example.

Cost (the suite's wall time is a tracked goal): the stages draw their plots on nearly every
example, and drawing is most of a stage's time on a short table, so under the ``ci``
profile the figures are built (every plotting call of the stage runs) but not rasterised
(:func:`figures_not_rendered`); the nightly profile renders them.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import runcache
from hypothesis import HealthCheck, given, settings, strategies as st
from strategies import STAGE_EXAMPLES, aligned_cases, diagnostic_frames, frame_streams

from acquisition.mcap_format import McapFrameWriter, iter_batches
from acquisition.settings import Settings
from identification.run import EXIT_INTERNAL, STAGES, exit_status, run_all

REPO = Path(__file__).resolve().parents[1]
BUS = REPO / "simulation" / "buses" / "city12.toml"

#: The property tests' pipeline.toml: the shipped one with fewer bootstrap draws (the
#: converter's and roadload's intervals: what is tested here is that a stage ends well,
#: not how wide its interval is; the draws are most of roadload's time).
DRAWS = {"bootstrap_draws = 200": "bootstrap_draws = 20",
         "bootstrap_draws = 100": "bootstrap_draws = 10"}

#: A 4-minute drive of the shipped 12 m bus: the base the strategies cut and spoil.
DRIVE = runcache.synth_recipe("props-drive", "--minutes", 4, "--seed", 7,
                              stages=("decode", "align"))

#: The stages after align, in busmap run's order.
AFTER_ALIGN = [s for s in STAGES if s not in ("decode", "align")]

#: What a stage may end as on data: done, done in part, or not identified with its reason.
#: ``skipped``: an earlier stage wrote no input for it (run_all says which).
DATA_STATUSES = {"ok", "partial", "not_identified", "skipped"}

#: Seconds per example are seconds per stage chain: the too_slow health check measures the
#: data generation, which here writes and reads no files, so it is not suppressed.
PROPERTY = settings(max_examples=STAGE_EXAMPLES, deadline=None,
                    suppress_health_check=[HealthCheck.data_too_large])

#: A 1 x 1 PNG: what a figure writes when it is not rendered.
PNG_1X1 = bytes.fromhex("89504e470d0a1a0a0000000d4948445200000001000000010806000000"
                        "1f15c4890000000d49444154789c6360000002000154a24f5d0000000049"
                        "454e44ae426082")


@pytest.fixture(scope="module")
def figures_not_rendered():
    """matplotlib's figures built as each stage builds them, written as a 1 x 1 PNG instead
    of rasterised (and tight_layout, which lays out every text, not run): the plotting code
    runs on every example, the Agg renderer does not (it is ~60 % of a stage's time on
    a short drive). The nightly profile renders them."""
    if os.environ.get("HYPOTHESIS_PROFILE") == "nightly":
        yield
        return
    from matplotlib.figure import Figure

    def savefig(self, fname, *args, **kwargs):
        Path(fname).write_bytes(PNG_1X1)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Figure, "savefig", savefig)
        mp.setattr(Figure, "tight_layout", lambda self, *a, **k: None)
        yield


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> str:
    """pipeline.toml with :data:`DRAWS`, in a folder where its relative paths (the DBC, the
    assumed converter, the buses) lead where the shipped file's lead."""
    folder = tmp_path_factory.mktemp("config")
    text = (REPO / "pipeline.toml").read_text(encoding="utf-8")
    for old, new in DRAWS.items():
        assert old in text, old
        text = text.replace(old, new)
    (folder / "pipeline.toml").write_text(text, encoding="utf-8")
    for name in ("dbc", "simulation", "recordings"):
        (folder / name).symlink_to(REPO / name)
    return str(folder / "pipeline.toml")


@pytest.fixture(scope="module")
def drive(run_cache):
    return run_cache.get(DRIVE)


@pytest.fixture(scope="module")
def base_aligned(drive):
    table = pl.read_parquet(drive / "aligned.parquet")
    meta = json.loads((drive / "aligned.json").read_text())
    settings_ = Settings.load(REPO / "pipeline.toml")
    return (table, meta, settings_.section("identification.assumed"),
            settings_.section("identification.align"))


@pytest.fixture(scope="module")
def base_frames(drive):
    batches = list(iter_batches(drive / "recording.mcap"))
    from acquisition.frames import concat

    return concat(batches)


def with_bus_file(out: Path) -> None:
    """A bus file beside the run (the shipped 12 m bus and its maps), so that roadload and
    fuelmodel's bus model run on the drawn table instead of stopping at 'no bus.toml'."""
    shutil.copy(BUS, out / "bus.toml")
    shutil.copytree(BUS.parent / BUS.stem, out / BUS.stem)


def check_run(out: Path, log: dict) -> None:
    """No internal error; every stage ended with a data status, and whatever it could not
    identify has a reason, in its JSON and in run.json."""
    internal = [(s["stage"], s["error"], (out / s["log"]).read_text()[-2500:])
                for s in log["stages"] if s.get("internal")]
    assert not internal, internal
    statuses = {s["stage"]: s["status"] for s in log["stages"]}
    assert set(statuses.values()) <= DATA_STATUSES, statuses
    assert exit_status(log) == 0
    for s in log["stages"]:
        path = out / STAGES[s["stage"]].json
        if s["status"] == "skipped" or path.suffix != ".json" or s["stage"] == "decode":
            continue
        doc = json.loads(path.read_text())
        assert doc["status"] == s["status"]
        if doc["status"] != "ok":
            assert doc["not_identified"], (s["stage"], doc)
        assert all(str(m.get("why") or "").strip() for m in doc["not_identified"]), doc
    if statuses.get("report") not in (None, "skipped"):
        run = json.loads((out / "run.json").read_text())
        assert all(str(m["why"]).strip() for m in run["not_identified"])


def run_stages(recording: Path, out: Path, stages: list[str], config: str) -> dict:
    log = run_all(recording, out, stages, config=config, progress=lambda line: None)
    saved = json.loads((out / "run_log.json").read_text())
    assert [s["stage"] for s in saved["stages"]] == stages
    return log


@PROPERTY
@given(data=st.data())
def test_every_stage_after_align_on_degenerate_aligned_tables(data, base_aligned, config,
                                                             figures_not_rendered):
    """points ... report through busmap run's runner on a drawn aligned table: each stage
    ok, partial or not_identified with its reason; never an internal error."""
    case = data.draw(aligned_cases(*base_aligned), label="aligned")
    bus = data.draw(st.integers(0, 2), label="bus.toml beside the run (when 0)") == 0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        case.write(out)
        if bus:
            with_bus_file(out)
        log = run_stages(out / "no-recording.mcap", out, AFTER_ALIGN, config)
        check_run(out, log)


def write_recording(batch, path: Path) -> None:
    with McapFrameWriter(path, metadata={"vehicle": "property-test"}) as writer:
        writer.write(batch)


@PROPERTY
@given(data=st.data())
def test_decode_and_align_on_degenerate_frame_streams(data, base_frames, config):
    """A drawn frame stream through a real MCAP file into decode and align: decode ok (every
    frame counted), align ok, partial or not_identified with its reason."""
    case = data.draw(frame_streams(base_frames), label="frames")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        write_recording(case.batch, out / "rec.mcap")
        log = run_stages(out / "rec.mcap", out, ["decode", "align"], config)
        check_run(out, log)
        assert log["stages"][0]["status"] == "ok", log["stages"][0]
        summary = json.loads((out / "decoded" / "summary.json").read_text())
        assert summary["frames"] == len(case.batch), summary  # every frame read


@settings(max_examples=max(10, STAGE_EXAMPLES // 10), deadline=None)
@given(data=st.data())
def test_busmap_run_on_degenerate_frame_streams(data, base_frames, config, figures_not_rendered):
    """Every stage of busmap run on a drawn recording: exit status 0 (data problems are not
    errors), run_log.json with every stage and its reason."""
    from acquisition.cli import main

    case = data.draw(frame_streams(base_frames), label="frames")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        write_recording(case.batch, out / "rec.mcap")
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(["--config", config, "run", str(out / "rec.mcap"), "-o", str(out / "run")])
        log = json.loads((out / "run" / "run_log.json").read_text())
        assert code == 0, err.getvalue()[-3000:]
        assert [s["stage"] for s in log["stages"]] == list(STAGES)
        check_run(out / "run", log)


def test_an_internal_error_is_not_a_data_status(drive, monkeypatch, tmp_path, config,
                                               figures_not_rendered):
    """The check above can fail: a stage that raises a plain exception (here outliers, made
    to raise numpy's LinAlgError) is an internal error in run_log.json, and busmap run's
    exit status is EXIT_INTERNAL."""
    from identification import outliers

    def broken(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(outliers, "reject", broken)
    for name in ("aligned.parquet", "aligned.json"):
        shutil.copyfile(drive / name, tmp_path / name)
    log = run_stages(tmp_path / "no-recording.mcap", tmp_path, AFTER_ALIGN, config)
    with pytest.raises(AssertionError, match="LinAlgError"):
        check_run(tmp_path, log)
    assert exit_status(log) == EXIT_INTERNAL


def ten_seconds(batch):
    t = batch.timestamp_ns
    return batch.take((t >= t[0] + 60_000_000_000) & (t < t[0] + 70_000_000_000))


def only_diagnostics(batch):
    return diagnostic_frames(np.random.default_rng(19), int(batch.timestamp_ns[0]), 60.0,
                             [0x00, 0x03, 0x0B, 0x21])


@pytest.mark.parametrize("make", [ten_seconds, only_diagnostics])
def test_busmap_gap_on_a_degenerate_recording(make, base_frames, config, tmp_path,
                                              figures_not_rendered):
    """busmap gap (identification first, then the gap) on a 10-second log and on a log of
    only diagnostics: it ends with exit status 0, or 2 and one line saying what the
    recording lacks; never an exception of its own, and the run folder's stages say why."""
    from acquisition.cli import main

    write_recording(make(base_frames), tmp_path / "rec.mcap")
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["--config", config, "gap", str(tmp_path / "rec.mcap"), "-o",
                     str(tmp_path / "out"), "--quiet"])
    lines = err.getvalue().strip().splitlines()
    assert code in (0, 2), err.getvalue()[-3000:]
    if code == 2:
        assert lines[-1].startswith("busmap: error:") and len(lines[-1]) > 30, lines[-3:]
    log = json.loads((tmp_path / "out" / "run_log.json").read_text())
    check_run(tmp_path / "out", log)
