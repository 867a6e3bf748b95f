"""The test VM sees the repository wherever it is cloned, and pytest's temporary folders.

Issue 12: the VM used to mount its own empty tmpfs on /tmp, so a clone under /tmp was
invisible inside (``cd: can't cd to /tmp/<name>/busmap``). Now the VM's /tmp is the host's
with a writable layer on top (tests/vm/vm.py, docs/vm.md). One VM boot, started from a git
clone under /tmp the way ``make vm-run`` starts it there, reads the clone's files and a file
in pytest's temporary folder (outside the out share), and writes to both /tmp and the out
share; the tests check what came back and that the host's /tmp was not changed.
"""
from __future__ import annotations

import secrets
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "vm"))
import vm  # noqa: E402

VM_TIMEOUT_S = 300.0


def _need_qemu() -> None:
    try:
        vm.qemu_binary()
        vm._busybox()
    except vm.VmError as exc:
        if vm.native_vcan(create=False) is None:
            pytest.skip(f"native vcan here, the VM is not used ({exc})")
        pytest.fail(f"{exc} (make test installs it: tests/setup_tools.py)")


def _clone(into: Path) -> None:
    """``git clone`` of this repository, with this work tree's VM tool (the code under test:
    a clone holds only what was committed) and its kernel cache (no second download)."""
    if (REPO / ".git").exists():
        subprocess.run(["git", "clone", "--quiet", "--no-hardlinks", str(REPO), str(into)],
                       check=True, capture_output=True)
    else:  # an exported tree: the files the VM command reads
        (into / "tests").mkdir(parents=True)
        shutil.copy2(REPO / "Makefile", into / "Makefile")
        shutil.copytree(REPO / "tests" / "vm", into / "tests" / "vm")
    shutil.copy2(REPO / "tests" / "vm" / "vm.py", into / "tests" / "vm" / "vm.py")
    (REPO / ".cache" / "vm").mkdir(parents=True, exist_ok=True)
    (into / ".cache").mkdir(exist_ok=True)
    (into / ".cache" / "vm").symlink_to(REPO / ".cache" / "vm")


@pytest.fixture(scope="session")
def tmp_clone_run(tmp_path_factory):
    """One VM boot from a clone under /tmp: ``python3 <clone>/tests/vm/vm.py run -- CMD``,
    which is what ``make vm-run CMD=...`` runs there."""
    _need_qemu()
    top = Path(tempfile.mkdtemp(prefix="busmap-vm-paths-", dir="/tmp"))
    try:
        clone = top / "busmap"
        _clone(clone)
        token = secrets.token_hex(8)
        (clone / "token.txt").write_text(token)  # not committed: the clone's live files are read
        seen = tmp_path_factory.mktemp("seen")   # pytest's folder, not the out share
        (seen / "host.txt").write_text(token[::-1])
        out = tmp_path_factory.mktemp("out")
        command = (f'echo "pwd=$(pwd)"; test -f Makefile && echo has-makefile; '
                   f'echo "token=$(cat token.txt)"; echo "seen=$(cat {seen}/host.txt)"; '
                   f'echo vm > {seen}/from-vm.txt && echo "wrote=$(cat {seen}/from-vm.txt)"; '
                   f'echo "$VM_OUT" > "$VM_OUT/where.txt"')
        proc = subprocess.run([sys.executable, str(clone / "tests" / "vm" / "vm.py"), "run",
                               "--out", str(out), "--timeout", str(VM_TIMEOUT_S), "--", command],
                              capture_output=True, text=True, cwd=clone, timeout=VM_TIMEOUT_S + 60)
        yield {"clone": clone, "token": token, "seen": seen, "out": out, "proc": proc,
               "lines": dict(line.split("=", 1) for line in proc.stdout.splitlines() if "=" in line)}
    finally:
        shutil.rmtree(top, ignore_errors=True)


@pytest.mark.vcan
def test_vm_runs_in_a_clone_under_tmp(tmp_clone_run):
    proc, clone = tmp_clone_run["proc"], tmp_clone_run["clone"]
    assert str(clone).startswith("/tmp/")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert tmp_clone_run["lines"]["pwd"] == str(clone)
    assert "has-makefile" in proc.stdout


@pytest.mark.vcan
def test_vm_reads_the_clones_files(tmp_clone_run):
    assert tmp_clone_run["lines"].get("token") == tmp_clone_run["token"], tmp_clone_run["proc"].stderr[-3000:]


@pytest.mark.vcan
def test_vm_reads_pytests_temporary_folder(tmp_clone_run):
    assert tmp_clone_run["lines"].get("seen") == tmp_clone_run["token"][::-1], tmp_clone_run["proc"].stderr[-3000:]


@pytest.mark.vcan
def test_vm_writes_to_tmp_stay_in_the_vm(tmp_clone_run):
    """/tmp is writable inside, on the VM's own layer: the host's folder is unchanged."""
    assert tmp_clone_run["lines"].get("wrote") == "vm", tmp_clone_run["proc"].stderr[-3000:]
    assert not (tmp_clone_run["seen"] / "from-vm.txt").exists()


@pytest.mark.vcan
def test_vm_out_share_under_tmp_reaches_the_host(tmp_clone_run):
    out = tmp_clone_run["out"]
    assert (out / "where.txt").read_text().strip() == str(out.resolve())


@pytest.mark.parametrize(("cwd", "hidden"), [("/run", "/run"), ("/dev/shm", "/dev"), ("/proc/self", "/proc")])
def test_a_folder_the_vm_replaces_is_refused_before_booting(cwd, hidden):
    with pytest.raises(vm.VmError, match=f"is under {hidden}, which the VM replaces"):
        vm.run("true", cwd=cwd)
