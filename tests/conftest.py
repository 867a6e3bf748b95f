"""pytest hooks: where the vcan tests (``-m vcan``) run on this machine, and the suite's
cache of synthetic drives (tests/runcache.py), checked at the end for writes by tests."""
from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from acquisition.threads import limit_blas_threads  # noqa: E402

# As the command line does, and for the same reason (acquisition/threads.py): the tests run
# two workers on two cores, each with busmap subprocesses beside it.
limit_blas_threads()

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent / "vm"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import runcache  # noqa: E402

#: Hypothesis profiles (HYPOTHESIS_PROFILE): ``ci`` in `make test`, derandomized so that
#: every run draws the same examples (CI is reproducible; a failure prints its example and
#: the blob that replays it); ``nightly`` in `make test-nightly`, new examples every night and
#: ten times as many per stage (tests/strategies.py STAGE_EXAMPLES).
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("nightly", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

#: One cache per process (each pytest-xdist worker has its own; they share the folder).
CACHE = runcache.RunCache()


def pytest_report_header(config):
    import vm

    why_not = vm.native_vcan(create=False)  # a header must not change the machine
    where = ("vcan tests: native SocketCAN (vcan0, vcan1)" if why_not is None else
             f"vcan tests: in the test VM (tests/vm/vm.py, qemu), because {why_not}")
    return [where, f"cached drives: {CACHE.root}"]


@pytest.fixture(scope="session")
def run_cache() -> runcache.RunCache:
    """The suite's cache of synthetic recordings and run folders (read-only entries)."""
    return CACHE


def pytest_sessionfinish(session, exitstatus):
    """A test that wrote into a cached entry fails the run (every reader would see it)."""
    changed = CACHE.changed()
    if changed:
        lines = [f"  {name}: {', '.join(files[:8])}" for name, files in changed.items()]
        sys.stderr.write("tests changed cached drives (tests/runcache.py; write to a "
                         "runcache.copy):\n" + "\n".join(lines) + "\n")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


#: Test files that boot the qemu VM (tests/vm/vm.py): one pytest-xdist worker runs them all,
#: one VM at a time, sharing the kernel and initramfs it builds in .cache/vm.
VM_FILES = {"test_vcan.py", "test_vm_paths.py"}

#: Test files that measure timing (the VM's frame rates and losses under qemu's emulation,
#: replay's send-time jitter): marked ``serial``, and `make test` runs them after the
#: parallel run, alone on the machine, as the whole suite ran before it was parallel.
SERIAL_FILES = VM_FILES | {"test_replay.py"}

#: The files that take longest (`make test`'s durations report), started first so that the
#: two workers finish together (longest-processing-time-first scheduling).
LONGEST_FIRST = ("test_gap.py", "test_properties.py", "test_identification_e2e.py",
                 "test_roadload.py",
                 "test_converter.py", "test_torque.py", "test_fleet.py", "test_attacks.py",
                 "test_road.py",
                 "test_vcan.py", "test_hybrid.py")


def _group(item) -> str:
    name = item.path.name
    return "vm" if name in VM_FILES else name


def pytest_addoption(parser):
    parser.addoption("--run-long", action="store_true",
                     help="also run the tests marked long (make test-long)")


def _leave_out_long(config, items) -> None:
    """Tests marked ``long`` run only with --run-long: left out (deselected, and counted so
    by pytest), never skipped as if they had passed."""
    if config.getoption("--run-long"):
        return
    long = [item for item in items if item.get_closest_marker("long")]
    if long:
        config.hook.pytest_deselected(items=long)
        items[:] = [item for item in items if not item.get_closest_marker("long")]


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``--dist loadgroup``) every test file is one group, so a file's
    session and module fixtures are built on one worker (the cached drives are shared by
    all, tests/runcache.py), and the longest files go first."""
    _leave_out_long(config, items)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
        if item.path.name in SERIAL_FILES:
            item.add_marker(pytest.mark.serial)
