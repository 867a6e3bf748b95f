#!/usr/bin/env python3
"""Install what the test suite needs besides the venv, and only what is missing.

``make test`` runs this first (through the ``.cache/tools.stamp`` rule), so a fresh Debian
machine sets itself up; ``.ci/run`` needs nothing else. What the suite needs:

- the test VM (tests/vm/vm.py, docs/vm.md): ``qemu-system-x86_64`` (Debian package
  ``qemu-system-x86``), a static ``busybox`` (``busybox-static``), and Debian's kernel,
  fetched with ``apt-get download`` into ``.cache/vm/`` (so the apt lists must be current);
- the SocketCAN peers: ``cansend``, ``candump``, ``cangen``, ``canplayer`` (``can-utils``)
  and ``ip`` (``iproute2``);
- ``node`` and ``npm`` (``nodejs``, ``npm``) with the packages of ``tests/mcap_js/``
  (``npm ci`` when it has a lock file, else ``npm install``; rerun when its package.json or
  lock file is newer than its ``node_modules``).

Missing packages are installed with ``apt-get install --no-install-recommends``, as root or
through ``sudo``, after one ``apt-get update``; the lists are also updated when the kernel
download fails (stale lists give 404s). Where that is impossible (no apt-get, not root and
no sudo) it stops with one line naming the packages. Idempotent; with everything in place
it only looks (well under a second). Standard library only: it runs before the venv exists.

    python3 tests/setup_tools.py            # check and install
    python3 tests/setup_tools.py --dry-run  # say what it would do, change nothing
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MCAP_JS = REPO / "tests" / "mcap_js"
sys.path.insert(0, str(REPO / "tests" / "vm"))
import vm  # noqa: E402

#: (command, Debian package, what for): a missing command means its package is installed.
NEEDS = (
    ("qemu-system-x86_64", "qemu-system-x86", "the test VM"),
    ("cansend", "can-utils", "the vcan tests' peers"),
    ("candump", "can-utils", "the vcan tests' peers"),
    ("cangen", "can-utils", "the vcan tests' peers"),
    ("canplayer", "can-utils", "the vcan tests' peers"),
    ("ip", "iproute2", "setting up vcan0/vcan1"),
    ("node", "nodejs", "the MCAP check with @mcap/core (tests/mcap_js)"),
    ("npm", "npm", "installing tests/mcap_js's packages"),
)
BUSYBOX = ("busybox-static", "the test VM's initramfs")


class SetupError(RuntimeError):
    """What the suite needs cannot be installed here; the message names the packages."""


def say(msg: str) -> None:
    print(f"setup: {msg}", flush=True)


# --- what is missing ---------------------------------------------------------------------

def missing_packages(which=shutil.which, busybox_ok=None) -> dict[str, str]:
    """``{Debian package: why}`` for the commands not found on ``PATH`` (through ``which``)."""
    missing: dict[str, str] = {}
    for command, package, why in NEEDS:
        if which(command) is None:
            missing.setdefault(package, f"{why}: no {command}")
    if not (busybox_ok or _static_busybox)():
        missing[BUSYBOX[0]] = f"{BUSYBOX[1]}: no static busybox"
    return missing


def _static_busybox() -> bool:
    try:
        vm._busybox()
    except vm.VmError:
        return False
    return True


def npm_command(folder: Path = MCAP_JS) -> list[str] | None:
    """``npm ci`` / ``npm install`` if ``folder``'s packages are not installed or older than
    its package.json or package-lock.json; None if they are current (or there is no folder)."""
    manifest = folder / "package.json"
    if not manifest.exists():
        return None
    lock = folder / "package-lock.json"
    modules = folder / "node_modules"
    newest = max(p.stat().st_mtime for p in (manifest, lock) if p.exists())
    if modules.is_dir() and modules.stat().st_mtime >= newest:
        return None
    verb = "ci" if lock.exists() else "install"
    return ["npm", verb, "--no-audit", "--no-fund", "--loglevel=error"]


# --- how to install ----------------------------------------------------------------------

def root_prefix(euid: int | None = None, which=shutil.which, interactive: bool | None = None) -> list[str]:
    """``[]`` as root, ``["sudo"]`` (``sudo -n`` without a terminal, so it fails instead of
    waiting for a password), or :class:`SetupError` naming why neither works."""
    euid = os.geteuid() if euid is None else euid
    if euid == 0:
        return []
    if which("sudo") is None:
        raise SetupError("not root and no sudo")
    interactive = sys.stdin.isatty() if interactive is None else interactive
    return ["sudo"] if interactive else ["sudo", "-n"]


def apt_commands(packages, prefix: list[str], updated: bool) -> list[list[str]]:
    """The apt-get calls that install ``packages`` (an update first unless ``updated``)."""
    env = ["env", "DEBIAN_FRONTEND=noninteractive"]
    cmds = [] if updated else [[*prefix, "apt-get", "update", "-qq"]]
    cmds.append([*prefix, *env, "apt-get", "install", "-y", "-qq", "--no-install-recommends",
                 *sorted(packages)])
    return cmds


def cannot(packages, why: str) -> SetupError:
    names = " ".join(sorted(packages))
    return SetupError(f"cannot install what the tests need ({why}): install {names} "
                      f"(Debian: sudo apt-get install {names}), then run make test again")


# --- doing it ----------------------------------------------------------------------------

class Setup:
    """One set-up run; ``dry_run`` only prints the commands. Remembers whether the apt
    lists were updated, so they are updated at most once."""

    def __init__(self, dry_run: bool = False, mcap_js: Path = MCAP_JS):
        self.dry_run = dry_run
        self.mcap_js = mcap_js
        self.updated = False

    def run(self, cmd: list[str], cwd: Path | None = None) -> None:
        say(("would run: " if self.dry_run else "running: ") + " ".join(cmd)
            + (f"  (in {self._show(cwd)})" if cwd else ""))
        if self.dry_run:
            return
        # apt's and npm's progress is noise here; their output is shown when they fail
        proc = subprocess.run(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if proc.returncode:
            tail = "\n".join(proc.stdout.strip().splitlines()[-15:])
            raise SetupError(f"`{' '.join(cmd)}` failed with exit code {proc.returncode}:\n{tail}")

    @staticmethod
    def _show(path: Path) -> Path:
        return path.relative_to(REPO) if path.is_relative_to(REPO) else path

    def apt_update(self) -> None:
        self.run([*root_prefix(), "apt-get", "update", "-qq"])
        self.updated = True

    def packages(self) -> None:
        missing = missing_packages()
        if not missing:
            return
        if shutil.which("apt-get") is None:
            raise cannot(missing, "no apt-get here")
        try:
            prefix = root_prefix()
        except SetupError as exc:
            raise cannot(missing, str(exc)) from None
        for package, why in sorted(missing.items()):
            say(f"{'would install' if self.dry_run else 'installing'} {package} ({why})")
        try:
            for cmd in apt_commands(missing, prefix, self.updated):
                self.run(cmd)
        except SetupError as exc:  # e.g. sudo -n wants a password
            raise cannot(missing, _one_line(exc)) from None
        self.updated = True
        still = missing_packages()
        if still and not self.dry_run:
            raise cannot(still, "still missing after apt-get install")

    def kernel(self) -> None:
        """Fetch the VM's kernel now, where a stale apt list can still be updated."""
        if vm.cached_kernel() is not None:
            return
        if self.dry_run:
            say("would fetch the test VM's kernel (apt-get download linux-image-<version>-amd64)")
            return
        try:
            vm.kernel_dir()
        except vm.VmError as exc:
            if self.updated:
                raise SetupError(f"cannot fetch the test VM's kernel: {_one_line(exc)}") from None
            say(f"the kernel download failed ({_one_line(exc)}); updating the apt lists, trying again")
            try:
                self.apt_update()
            except SetupError as exc2:
                raise SetupError(f"cannot fetch the test VM's kernel ({_one_line(exc)}) nor update "
                                 f"the apt lists ({_one_line(exc2)})") from None
            try:
                vm.kernel_dir()
            except vm.VmError as exc2:
                raise SetupError(f"cannot fetch the test VM's kernel: {_one_line(exc2)}") from None

    def node_modules(self) -> None:
        cmd = npm_command(self.mcap_js)
        if cmd is None:
            return
        say(f"{'would install' if self.dry_run else 'installing'} the packages of {self._show(self.mcap_js)} "
            f"(npm {cmd[1]}: its package.json is newer than node_modules, or there is none)")
        self.run(cmd, cwd=self.mcap_js)
        if not self.dry_run:
            os.utime(self.mcap_js / "node_modules")  # npm install leaves the folder's mtime alone


def _one_line(exc: Exception) -> str:
    return "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dry-run", action="store_true", help="print what would be done, change nothing")
    args = parser.parse_args(argv)
    setup = Setup(dry_run=args.dry_run)
    try:
        setup.packages()
        setup.kernel()
        setup.node_modules()
    except SetupError as exc:
        print(f"setup: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
