"""Attack and anomaly traffic (issue 19): `busmap synth --attack` puts each class on the bus,
decode counts it (what, when, which SA) against what truth.json says was sent, align keeps
the genuine sender of a claimed-over address, and identification on an attacked recording
gives the clean recording's maps.

Per class a 2.5-minute drive, synthesised and decoded in process (the attacks start at 60 s);
one 12-minute drive with every class through `busmap run` beside the same drive clean (the
fuel map within 0.5 % median of the clean one's); `make test-long`: each class alone on a
40-minute drive through `busmap run`, the same bound.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import runcache

from acquisition.errors import BusmapError
from acquisition.settings import Settings
from identification.align import align
from identification.decode import decode_batches, write_summary
from identification.impostor import separate
from simulation import synth
from simulation.attacks import CLASSES, parse_attacks

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.accuracy import fuel_map_difference  # noqa: E402

DBC = REPO / "dbc" / "j1939.dbc"
MINUTES, SEED = 2.5, 11
SETTINGS = Settings.load(REPO / "pipeline.toml")
#: When decode's intervals may start and end beside the injected ones: its seconds are
#: counted from the first frame, and a TP session breaks T3 (1.25 s) after its RTS.
EDGE_S = 1.5


# ---- in process: one short drive, each class injected into it ------------------------------
@pytest.fixture(scope="module")
def drive():
    from simulation.bus import default_bus
    from simulation.vehicle import simulate

    cfg = synth.synth_config(SETTINGS)
    bus = default_bus()
    route = synth.make_route("route", MINUTES, SEED, cfg["route"])
    sim, *_ = synth.simulate_on_route(simulate, bus, route, mode=cfg["mode"], effects=None,
                                      seed=SEED, tolerance=cfg["grade_tolerance"], max_runs=1)
    return {"cfg": {**synth.bus_config(cfg, bus), "omit": []}, "bus": bus, "route": route,
            "sim": sim}


def _attacked(drive, classes, out_dir=None):
    cfg = {**drive["cfg"], "attacks": list(classes)}
    result = synth.synthesize(drive["sim"], drive["bus"], drive["route"], cfg, seed=SEED)
    summary, decoder = decode_batches([result.frames], DBC, out_dir, chunk_frames=1_000_000,
                                      compression="lz4",
                                      transport=SETTINGS.section("decode.transport"),
                                      anomalies=SETTINGS.section("decode.anomalies"))
    return result, summary


@pytest.fixture(scope="module")
def decoded(drive):
    """Each class alone on the drive, and the drive clean: (synthesis, decode summary)."""
    return {name: _attacked(drive, [] if name == "clean" else [name])
            for name in ("clean", *CLASSES)}


def test_parse_attacks_names_the_classes_and_refuses_unknown_ones():
    assert parse_attacks("hijack, flood") == ["flood", "hijack"]
    assert parse_attacks("all") == list(CLASSES)
    assert parse_attacks("none") == [] and parse_attacks(None) == []
    with pytest.raises(BusmapError, match="unknown class.*dos"):
        parse_attacks("flood,dos")


def test_a_class_the_drive_is_too_short_for_is_said_in_the_truth():
    from simulation.attacks import inject

    cfg = synth.synth_config(SETTINGS)
    frames = synth._Frames(cfg["start_ns"], cfg["timestamp_resolution_ns"])
    [entry] = inject(frames, ["flood"], cfg["attack_settings"], cfg, None, 30.0, SEED)
    assert entry["frames"] == 0 and "ends before" in entry["why"] and not frames.ts
    with pytest.raises(BusmapError, match=r"\[synth.attacks.flood\] has no setting 'rate_hz'"):
        settings = {"flood": {k: v for k, v in cfg["attack_settings"]["flood"].items()
                              if k != "rate_hz"}}
        inject(frames, ["flood"], settings, cfg, None, 300.0, SEED)


def test_a_clean_recording_has_no_attack_or_anomaly(decoded):
    _, summary = decoded["clean"]
    counts = {c: e["events"] for c, e in summary["anomalies"]["classes"].items()}
    assert counts == dict.fromkeys(CLASSES, 0)


#: What decode's count of a class is, in the truth's terms.
TRUTH_COUNT = {"hijack": "claims", "tp_exhaustion": "sessions", "bam_blocking": "blocked_broadcasts"}


@pytest.mark.parametrize("cls", CLASSES)
def test_decode_counts_each_class_as_injected(decoded, cls):
    result, summary = decoded[cls]
    [truth] = result.attacks
    classes = summary["anomalies"]["classes"]
    found = classes[cls]
    assert found["events"] == truth[TRUTH_COUNT.get(cls, "frames")], found
    # the others stay silent: a class is told from the rest
    assert {c: e["events"] for c, e in classes.items() if c != cls} == \
        {c: 0 for c in CLASSES if c != cls}
    t0 = synth.synth_config(SETTINGS)["start_ns"] / 1e9
    first, last = found["intervals"][0], found["intervals"][-1]
    assert abs(first["start_s"] - t0 - truth["start_s"]) <= EDGE_S, first
    if cls != "hijack":  # a claim is an instant; the rest last as long as they were sent
        assert abs(last["end_s"] - t0 - truth["end_s"]) <= EDGE_S + 5.0 * (cls == "bam_blocking")
    injected = {f"0x{sa:02X}" for sa in truth["source_addresses"]}
    for item in found["intervals"]:
        listed = {item["source_address"]} if "source_address" in item else set(item["source_addresses"])
        assert listed <= injected, item
        if cls != "fuzz":  # its random ids' addresses: some fall outside an interval's edge
            assert item.get("distinct_source_addresses", 1) == len(injected), item


def engine_name() -> int:
    """The synthetic engine's own NAME (its serial from the vehicle id, simulation/synth.py)."""
    return synth.bus_ecu_name(synth.synth_config(SETTINGS), "engine_sa")


def test_the_hijack_names_both_names_and_the_winner(decoded):
    result, summary = decoded["hijack"]
    [item] = summary["anomalies"]["classes"]["hijack"]["intervals"]
    engine = engine_name()
    assert item["source_address"] == "0x00"
    assert item["holder_name"] == f"{engine:016X}"
    assert item["claimant_name"] == result.attacks[0]["impostor_name"]
    assert item["arbitration_winner"] == result.attacks[0]["impostor_name"]  # the lower NAME
    assert item["holder_claimed_again_at_s"] > item["start_s"]


# ---- align keeps the genuine sender --------------------------------------------------------
@pytest.fixture(scope="module")
def hijacked(drive, tmp_path_factory):
    folder = tmp_path_factory.mktemp("hijack")
    result, summary = _attacked(drive, ["hijack"], folder)
    write_summary(summary, folder / "summary.json")
    aligned = align(folder, SETTINGS.section("identification.align"),
                    SETTINGS.section("identification.assumed"))
    return result, aligned


def test_align_keeps_the_genuine_sender_when_an_impostor_claims_its_address(hijacked):
    result, aligned = hijacked
    [entry] = aligned.report["identified"]["contested_addresses"]
    injected = result.attacks[0]
    assert entry["message"] == "EEC1" and entry["source_address"] == "0x00"
    assert entry["genuine_name"] == f"{engine_name():016X}"
    assert entry["impostor_name"] == injected["impostor_name"]
    assert "claimed 0x00" in entry["why"] and "Kept the first claimant's" in entry["why"]
    # every impostor frame rejected; of the genuine ones at most 0.1 % dropped with them
    genuine = len(result.truth["EEC1"]["time_s"])
    assert injected["frames"] <= entry["rejected_frames"] <= injected["frames"] + 0.001 * genuine
    assert entry["kept_frames"] >= 0.999 * genuine
    assert entry["impostor_period_s"] == pytest.approx(injected["period_s"], rel=0.01)
    assert entry["left_out_s"] == []


def test_the_aligned_engine_speed_after_the_claim_is_the_genuine_one(hijacked):
    """Within the noise (1.5 rpm) and the signal's faults: the impostor's values (uniform in
    600-2400 rpm) would put the median error at hundreds of rpm."""
    result, aligned = hijacked
    truth = result.truth["EEC1"]
    t0 = synth.synth_config(SETTINGS)["start_ns"] / 1e9
    t = aligned.table["time_s"].to_numpy() - t0
    speed = aligned.table["engine_speed_rpm"].to_numpy()
    after = (t > result.attacks[0]["start_s"] + 1.0) & np.isfinite(speed)
    error = np.abs(speed[after] - np.interp(t[after], truth["time_s"], truth["engine_speed_rpm"]))
    assert after.sum() > 500
    assert np.median(error) < 3.0 and np.percentile(error, 99) < 60.0, np.percentile(error, [50, 99])


def _streams(impostor_offset_s: float, impostor_values):
    """A 50 Hz genuine stream (a slow speed ramp) and from 10 s an impostor at 50 Hz too."""
    t_g = 0.02 * np.arange(1500) + np.random.default_rng(1).normal(0, 2e-4, 1500)
    v_g = 800.0 + 20.0 * t_g
    t_i = 10.0 + impostor_offset_s + 0.02 * np.arange(1000)
    t = np.concatenate([t_g, t_i])
    v = np.concatenate([v_g, impostor_values(t_i)])
    order = np.argsort(t, kind="stable")
    genuine = np.concatenate([np.ones(len(t_g), bool), np.zeros(len(t_i), bool)])[order]
    return t[order], v[order, None], genuine


def test_separate_keeps_the_genuine_schedule_against_an_impostor_in_its_slots():
    """The impostor in the genuine slots (0.3 ms after) with jumping values: no impostor
    frame kept; of the genuine ones only those of a slot where the impostor's random value
    happened to continue the genuine one as well (dropped with it: ~0.1 % of slots)."""
    rng = np.random.default_rng(2)
    t, v, genuine = _streams(3e-4, lambda t: rng.uniform(600, 2400, len(t)))
    sep = separate(t, v, 10.0, SETTINGS.section("identification.align.contest"))
    assert not (sep.keep & ~genuine).any()
    assert (genuine & ~sep.keep).sum() == sep.ambiguous_slots <= 3
    assert sep.left_out == []


def test_separate_leaves_out_frames_it_cannot_tell_apart():
    """The impostor in the genuine slots with the genuine values: no way to tell, so the
    interval is left out (and said), never guessed."""
    t, v, genuine = _streams(3e-4, lambda t: 800.0 + 20.0 * t + 0.01)
    sep = separate(t, v, 10.0, SETTINGS.section("identification.align.contest"))
    [(lo, hi)] = sep.left_out
    assert lo == pytest.approx(10.0, abs=0.05) and hi == pytest.approx(29.98, abs=0.05)
    assert sep.ambiguous_slots >= 0.9 * 1000  # the impostor's 1000 frames share the slots


# ---- busmap run: every class at once, 12 minutes, beside the clean drive --------------------
def _recipe(name: str, minutes: float, seed: int, *extra) -> runcache.Recipe:
    return runcache.synth_recipe(name, "--bus", runcache.bus_file("city12"), "--minutes",
                                 minutes, "--seed", seed, *extra, run="run")


@pytest.fixture(scope="module")
def runs12(run_cache):
    from concurrent.futures import ThreadPoolExecutor

    recipes = [_recipe("attacks-clean12", 12, 5), _recipe("attacks-all12", 12, 5, "--attack", "all")]
    with ThreadPoolExecutor(2) as pool:
        return list(pool.map(run_cache.get, recipes))


@pytest.mark.slow
def test_busmap_run_over_every_attack_class_exits_0_and_counts_them(runs12):
    clean, attacked = runs12
    log = runcache.output(attacked, "run") + runcache.output(attacked, "run", "stdout")
    assert "Traceback" not in log and "internal error" not in log
    stages = json.loads((attacked / "run" / "run.json").read_text())["stages"]
    assert not [s for s, d in stages.items() if d["status"] == "error"]
    truth = json.loads((attacked / "truth.json").read_text())["injected"]["attacks"]
    assert [c["class"] for c in truth["classes"]] == list(CLASSES)
    found = json.loads((attacked / "run" / "decoded" / "summary.json").read_text())["anomalies"]
    for c in truth["classes"]:
        assert found["classes"][c["class"]]["events"] == c[TRUTH_COUNT.get(c["class"], "frames")]
    html = (attacked / "run" / "report.html").read_text()
    assert "attack or anomaly" in html and "tp_exhaustion" in html


@pytest.mark.slow
def test_every_attack_class_at_once_leaves_the_fuel_map_within_half_a_percent(runs12):
    clean, attacked = runs12
    diff = fuel_map_difference(attacked / "run", clean / "run", clean)
    assert diff["points"] > 500, diff
    assert diff["median_abs_pct"] <= 0.5, diff


# ---- make test-long: each class alone on 40 minutes ----------------------------------------
@pytest.mark.long
@pytest.mark.parametrize("cls", CLASSES)
def test_each_attack_class_on_40_minutes_leaves_the_fuel_map_within_half_a_percent(run_cache, cls):
    clean = run_cache.get(_recipe("e2e-city12-5", 40, 5))  # tests/test_identification_e2e.py's
    attacked = run_cache.get(_recipe(f"attack-{cls}40", 40, 5, "--attack", cls))
    assert "Traceback" not in runcache.output(attacked, "run")
    diff = fuel_map_difference(attacked / "run", clean / "run", clean)
    assert diff["points"] > 1000, diff
    assert diff["median_abs_pct"] <= 0.5, diff
