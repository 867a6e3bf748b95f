"""tests/setup_tools.py, what ``make test`` runs first: it finds what is missing, says what it
installs, and stops with one line naming the packages where it cannot install them.

The machine's own state is hidden by a fake ``PATH`` (a folder of links to the real tools,
minus the ones a test takes away) and ``--dry-run``, so nothing is installed here.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "tests" / "setup_tools.py"
sys.path.insert(0, str(REPO / "tests"))
import setup_tools  # noqa: E402

COMMANDS = sorted({c for c, _, _ in setup_tools.NEEDS} | {"apt-get", "sudo", "busybox"})


def fake_path(tmp_path: Path, without: set[str]) -> str:
    """A PATH with links to every tool the script looks for, except ``without``."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name in COMMANDS:
        real = shutil.which(name)
        if name not in without and real:
            (bin_dir / name).symlink_to(real)
    return str(bin_dir)


def dry_run(path: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": path}
    return subprocess.run([sys.executable, str(SCRIPT), "--dry-run"], capture_output=True,
                          text=True, env=env, timeout=60)


def test_only_the_missing_commands_packages_are_listed():
    present = {c for c, _, _ in setup_tools.NEEDS} - {"qemu-system-x86_64", "candump"}
    which = lambda c: f"/usr/bin/{c}" if c in present else None  # noqa: E731
    missing = setup_tools.missing_packages(which=which, busybox_ok=lambda: True)
    assert set(missing) == {"qemu-system-x86", "can-utils"}
    assert "no candump" in missing["can-utils"]


def test_a_dynamic_busybox_asks_for_busybox_static():
    missing = setup_tools.missing_packages(which=lambda c: "/usr/bin/x", busybox_ok=lambda: False)
    assert list(missing) == ["busybox-static"]


def test_nothing_missing_lists_nothing():
    assert setup_tools.missing_packages(which=lambda c: "/usr/bin/x", busybox_ok=lambda: True) == {}


def test_root_needs_no_sudo_and_a_user_without_sudo_is_refused():
    assert setup_tools.root_prefix(euid=0, which=lambda c: None) == []
    assert setup_tools.root_prefix(euid=1000, which=lambda c: "/usr/bin/sudo", interactive=True) == ["sudo"]
    # without a terminal sudo must fail rather than wait for a password
    assert setup_tools.root_prefix(euid=1000, which=lambda c: "/usr/bin/sudo", interactive=False) == ["sudo", "-n"]
    with pytest.raises(setup_tools.SetupError, match="not root and no sudo"):
        setup_tools.root_prefix(euid=1000, which=lambda c: None)


def test_apt_lists_are_updated_once():
    first = setup_tools.apt_commands({"can-utils"}, ["sudo"], updated=False)
    assert first[0] == ["sudo", "apt-get", "update", "-qq"]
    assert first[1][0] == "sudo" and first[1][-1] == "can-utils"
    again = setup_tools.apt_commands({"npm", "nodejs"}, [], updated=True)
    assert len(again) == 1 and again[0][-2:] == ["nodejs", "npm"]


def test_npm_runs_when_package_json_is_newer_than_node_modules(tmp_path):
    assert setup_tools.npm_command(tmp_path) is None  # no package.json: nothing to do
    (tmp_path / "package.json").write_text("{}")
    assert setup_tools.npm_command(tmp_path)[:2] == ["npm", "install"]
    (tmp_path / "node_modules").mkdir()
    os.utime(tmp_path / "package.json", (1e9, 1e9))
    assert setup_tools.npm_command(tmp_path) is None
    (tmp_path / "package-lock.json").write_text("{}")  # newer than node_modules, and a lock: ci
    os.utime(tmp_path / "node_modules", (1e9 + 1, 1e9 + 1))
    assert setup_tools.npm_command(tmp_path)[:2] == ["npm", "ci"]


def test_dry_run_without_qemu_says_it_installs_it(tmp_path):
    proc = dry_run(fake_path(tmp_path, without={"qemu-system-x86_64", "node"}))
    assert proc.returncode == 0, proc.stderr
    assert "would install qemu-system-x86 (the test VM: no qemu-system-x86_64)" in proc.stdout
    assert "would install nodejs" in proc.stdout
    installs = [line for line in proc.stdout.splitlines() if " apt-get install " in line]
    assert len(installs) == 1 and installs[0].endswith("--no-install-recommends nodejs qemu-system-x86")
    assert proc.stdout.count("apt-get update") == 1


def test_without_apt_get_it_stops_with_one_line_naming_the_packages(tmp_path):
    proc = dry_run(fake_path(tmp_path, without={"qemu-system-x86_64", "cangen", "apt-get"}))
    assert proc.returncode == 1
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1, proc.stderr
    assert "no apt-get here" in err[0] and "can-utils qemu-system-x86" in err[0]
    assert "Traceback" not in proc.stderr


def test_with_everything_present_it_installs_nothing(tmp_path):
    if setup_tools.missing_packages():
        pytest.fail(f"this machine lacks {sorted(setup_tools.missing_packages())}: run make tools")
    proc = dry_run(fake_path(tmp_path, without=set()))
    assert proc.returncode == 0, proc.stderr
    assert "apt-get" not in proc.stdout and "would install" not in proc.stdout.replace(
        "would install the packages of tests/mcap_js", "")
