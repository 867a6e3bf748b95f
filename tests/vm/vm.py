#!/usr/bin/env python3
"""A small Linux VM with a real SocketCAN ``vcan``, for the integration tests.

The test machines' kernels have no CAN (``socket(AF_CAN)`` fails with "address family not
supported"), so this tool boots Debian's stock kernel under qemu with a busybox initramfs
that loads the virtio, 9p and CAN modules, mounts the host's root file system read-only
over 9p (so the repository, its ``.venv`` and can-utils are at the same paths inside, also
under ``/tmp``: the VM's ``/tmp`` is the host's with a writable tmpfs layer on top),
brings up ``vcan0`` and ``vcan1``, and runs one shell command in the repository's folder.
A second, writable 9p share (the *out* folder) brings results back; it is mounted inside
the VM at the same path as on the host, and its path is in ``$VM_OUT``.

Standard library only, so it runs before the venv exists:

    python3 tests/vm/vm.py run -- ip -d link show vcan0
    python3 tests/vm/vm.py build            # fetch the kernel, build the initramfs

What it needs on the host (Debian): ``qemu-system-x86``, ``busybox-static``, ``dpkg`` and
``apt-get`` (the kernel comes from ``apt-get download linux-image-<ver>-amd64``; the version
is the one the ``linux-image-amd64`` meta package depends on). Everything it fetches or
builds is cached in ``<repo>/.cache/vm/``.

Acceleration: TCG (software emulation, ``-accel tcg,thread=multi -smp 2``) by default,
because nested KVM hangs in early kernel start on the machines this was built on; set
``BUSMAP_VM_ACCEL=kvm`` where KVM works.
"""
from __future__ import annotations

import argparse
import dataclasses
import gzip
import hashlib
import lzma
import os
import re
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CACHE = REPO / ".cache" / "vm"

#: Modules the guest needs; their dependencies (from each .ko's ``.modinfo``) are loaded
#: first. virtio_pci + 9pnet_virtio + 9p: the host shares; overlay: the VM's writable /tmp
#: over the host's; can_raw + vcan: SocketCAN.
MODULES = ("virtio_pci", "9pnet_virtio", "9p", "overlay", "can_raw", "can_dev", "vcan")

#: Host folders the VM replaces with its own (``/tmp`` is the host's with the VM's writes
#: layered on top, so it is not among them): a repository there is invisible inside.
HIDDEN = ("/proc", "/sys", "/dev", "/run")

#: Markers the guest's init prints on the console (the host strips them from the output).
READY = "@@busmap-vm-ready@@"
EXIT = "@@busmap-vm-exit"

DEFAULT_TIMEOUT_S = 900.0
MEMORY_MB = 1536

INIT = r"""#!/bin/busybox sh
# PID 1 of the busmap test VM (written by tests/vm/vm.py).
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
while read m; do
    insmod "/modules/$m" || echo "busmap-vm: insmod $m failed"
done < /modules/order
mkdir -p /host /out
mount -t 9p -o trans=virtio,version=9p2000.L,ro,cache=loose,msize=512000 hostroot /host || echo "busmap-vm: cannot mount the host root"
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 out /out || echo "busmap-vm: cannot mount the out share"
. /out/.vm/env
mount -t proc proc /host/proc
mount -t sysfs sys /host/sys
mount -t devtmpfs dev /host/dev
mkdir -p /host/dev/pts /host/dev/shm
mount -t devpts devpts /host/dev/pts
mount -t tmpfs shm /host/dev/shm
# /tmp: the host's /tmp (read-only, over 9p) under a writable tmpfs layer (overlayfs), so a
# repository or a pytest folder under the host's /tmp is seen at its path, while what the VM
# writes to /tmp stays in the VM.
mkdir -p /vmtmp
mount -t tmpfs vmtmp /vmtmp
mkdir -p /vmtmp/upper /vmtmp/work
chmod 1777 /vmtmp/upper
mount -t overlay overlay -o lowerdir=/host/tmp,upperdir=/vmtmp/upper,workdir=/vmtmp/work /host/tmp || { echo "busmap-vm: cannot overlay the host's /tmp: it is hidden"; mount -t tmpfs tmp /host/tmp; }
mount -t tmpfs run /host/run
# After /tmp: the out folder may live under the host's /tmp.
mkdir -p "/host$VM_OUT" 2>/dev/null
mount --bind /out "/host$VM_OUT" || echo "busmap-vm: cannot bind the out share to $VM_OUT"
ip link set lo up
for dev in vcan0 vcan1; do
    ip link add dev $dev type vcan && ip link set up $dev || echo "busmap-vm: cannot set up $dev"
done
echo "@@busmap-vm-ready@@"
chroot /host /bin/sh "$VM_OUT/.vm/cmd.sh" < /dev/null
rc=$?
echo $rc > /out/.vm/rc
echo "@@busmap-vm-exit $rc@@"
sync
poweroff -f
"""


class VmError(RuntimeError):
    """The VM cannot be built or booted on this machine; the message says what is missing."""


@dataclasses.dataclass
class VmResult:
    """One command's run in the VM. Times in seconds (wall clock on the host)."""

    returncode: int
    output: str          # the command's stdout and stderr (console), without the boot log
    boot_log: str        # kernel and init messages before the command started
    boot_s: float        # qemu start to the command's start (vcan up, shares mounted)
    elapsed_s: float     # qemu start to qemu exit
    out_dir: Path        # the writable share, same path inside the VM


# --- native vcan -------------------------------------------------------------------------

def native_vcan(devices=("vcan0", "vcan1"), *, create: bool = True) -> str | None:
    """None if this kernel has SocketCAN and ``devices`` are up vcan links (with ``create``:
    created and set up if missing, which needs root); otherwise why not, in one line."""
    import socket

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return f"this kernel has no SocketCAN (socket(AF_CAN): {exc})"
    for dev in devices:
        if not Path(f"/sys/class/net/{dev}").exists():
            if not create:
                return f"no {dev} (the tests would create it: `ip link add dev {dev} type vcan`, as root)"
            made = subprocess.run(["ip", "link", "add", "dev", dev, "type", "vcan"],
                                  capture_output=True, text=True)
            if made.returncode:
                return f"no {dev}, and `ip link add dev {dev} type vcan` failed: {made.stderr.strip()}"
        if Path(f"/sys/class/net/{dev}/type").read_text().strip() != "280":  # ARPHRD_CAN
            return f"{dev} is not a CAN device"
        if "UP" not in subprocess.run(["ip", "link", "show", dev], capture_output=True, text=True).stdout.split(">")[0]:
            if not create:
                return f"{dev} is down"
            up = subprocess.run(["ip", "link", "set", "up", dev], capture_output=True, text=True)
            if up.returncode:
                return f"{dev} is down, and `ip link set up {dev}` failed: {up.stderr.strip()}"
    return None


# --- kernel ------------------------------------------------------------------------------

def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(cmd, check=True, capture_output=True, text=True, **kw)
    except FileNotFoundError as exc:
        raise VmError(f"{cmd[0]} not found: the VM needs Debian's apt-get and dpkg") from exc
    except subprocess.CalledProcessError as exc:
        raise VmError(f"`{shlex.join(cmd)}` failed: {exc.stderr.strip()[-400:]}") from exc


def current_kernel_package() -> str:
    """``linux-image-<ver>-amd64``: what Debian's ``linux-image-amd64`` depends on now."""
    out = _run(["apt-cache", "depends", "linux-image-amd64"]).stdout
    found = re.findall(r"Depends:\s*(linux-image-\S+)", out)
    if not found:
        raise VmError("apt-cache knows no linux-image-amd64: run `apt-get update` first")
    return found[0]


def _complete(kdir: Path) -> bool:
    """Whether an unpacked kernel has its image and every module of :data:`MODULES` (a
    cache pruned for an older, shorter list has not)."""
    if not (kdir / "boot").is_dir():
        return False
    try:
        resolve_modules(kdir)
    except VmError:
        return False
    return True


def cached_kernel(cache: Path = CACHE) -> Path | None:
    """The unpacked kernel :func:`kernel_dir` would use without the network, or None."""
    wanted = os.environ.get("BUSMAP_VM_KERNEL")
    if wanted:
        return cache / wanted if _complete(cache / wanted) else None
    have = sorted(p for p in cache.glob("linux-image-*") if _complete(p))
    return have[-1] if have else None


def kernel_dir(cache: Path = CACHE) -> Path:
    """An unpacked Debian kernel package in the cache, fetched on first use.

    ``BUSMAP_VM_KERNEL=linux-image-<ver>-amd64`` picks one; otherwise a kernel already in
    the cache is used (no network), else the current one is downloaded. A cached kernel
    that lacks a module of :data:`MODULES` is fetched again.
    """
    have = cached_kernel(cache)
    if have is not None:
        return have
    wanted = os.environ.get("BUSMAP_VM_KERNEL") or current_kernel_package()
    target = cache / wanted
    if target.exists():
        print(f"busmap-vm: {target} lacks modules the VM now loads: fetching it again", file=sys.stderr)
        shutil.rmtree(target)
    cache.mkdir(parents=True, exist_ok=True)
    print(f"busmap-vm: downloading {wanted} (apt-get download) into {cache}", file=sys.stderr)
    for old in cache.glob(f"{wanted}_*.deb"):
        old.unlink()
    try:
        _run(["apt-get", "download", wanted], cwd=cache)
    except VmError as exc:
        raise VmError(f"{exc} (are the apt lists stale? `apt-get update` as root, or `make tools`)") from None
    debs = sorted(cache.glob(f"{wanted}_*.deb"))
    if not debs:
        raise VmError(f"apt-get download {wanted} left no .deb in {cache}")
    tmp = Path(tempfile.mkdtemp(prefix=wanted + ".", dir=cache))
    _run(["dpkg", "-x", str(debs[-1]), str(tmp)])
    _prune(tmp)
    tmp.rename(target)
    debs[-1].unlink()
    return target


def _prune(kdir: Path) -> None:
    """Keep the kernel image and the modules the VM loads (~2 MB of the package's ~400 MB).
    Changing :data:`MODULES` later needs a fresh unpack: delete the folder."""
    keep = {name.split(".ko")[0] for name, _ in resolve_modules(kdir)}
    for path in (kdir / "lib" / "modules").glob("*/kernel/**/*.ko*"):
        if path.name.split(".ko")[0].replace("-", "_") not in keep:
            path.unlink()


def _vmlinuz(kdir: Path) -> Path:
    found = sorted((kdir / "boot").glob("vmlinuz-*"))
    if not found:
        raise VmError(f"no boot/vmlinuz-* in {kdir}")
    return found[-1]


# --- modules -----------------------------------------------------------------------------

def _modinfo_depends(data: bytes) -> list[str]:
    """The ``depends=`` field of a kernel module's ``.modinfo`` ELF section."""
    if data[:4] != b"\x7fELF" or data[4] != 2:
        raise VmError("not a 64-bit ELF kernel module")
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQ", data, shoff + i * shentsize) for i in range(shnum)]
    names_off = sections[shstrndx][4]
    for name, _type, _flags, _addr, off, size in sections:
        end = data.index(b"\0", names_off + name)
        if data[names_off + name:end] == b".modinfo":
            for field in data[off:off + size].split(b"\0"):
                if field.startswith(b"depends="):
                    return [d for d in field[8:].decode().split(",") if d]
            return []
    return []


def _module_bytes(path: Path) -> bytes:
    """A module file's content, decompressed (busybox insmod loads plain ``.ko`` only)."""
    raw = path.read_bytes()
    if path.name.endswith(".ko.xz"):
        return lzma.decompress(raw)
    if path.name.endswith(".ko.zst"):
        return _run_bytes(["zstd", "-dc", str(path)])
    if path.name.endswith(".ko.gz"):
        return gzip.decompress(raw)
    return raw


def _run_bytes(cmd: list[str]) -> bytes:
    try:
        return subprocess.run(cmd, check=True, capture_output=True).stdout
    except (FileNotFoundError, subprocess.CalledProcessError) as exc:
        raise VmError(f"`{shlex.join(cmd)}` failed (install zstd)") from exc


def resolve_modules(kdir: Path, wanted=MODULES) -> list[tuple[str, bytes]]:
    """``(file name, content)`` of the wanted modules and their dependencies, in load order."""
    index = {}
    for path in (kdir / "lib" / "modules").glob("*/kernel/**/*.ko*"):
        index[path.name.split(".ko")[0].replace("-", "_")] = path
    builtin_file = next((kdir / "lib" / "modules").glob("*/modules.builtin"), None)
    builtin = set()
    if builtin_file is not None:
        builtin = {Path(x).name.split(".ko")[0].replace("-", "_")
                   for x in builtin_file.read_text().split()}
    order: list[tuple[str, bytes]] = []
    seen: set[str] = set()

    def visit(name: str) -> None:
        name = name.replace("-", "_")
        if name in seen or name in builtin:
            return
        seen.add(name)
        if name not in index:
            raise VmError(f"kernel module {name} is neither in {kdir} nor built in "
                          f"(the cache keeps only the modules it needed: delete {kdir} to fetch it again)")
        content = _module_bytes(index[name])
        for dep in _modinfo_depends(content):
            visit(dep)
        order.append((name + ".ko", content))

    for name in wanted:
        visit(name)
    return order


# --- initramfs ---------------------------------------------------------------------------

def _busybox() -> Path:
    path = shutil.which("busybox") or "/bin/busybox"
    if not Path(path).exists():
        raise VmError("busybox not found: apt-get install busybox-static")
    data = Path(path).read_bytes()[:4096]
    phoff, = struct.unpack_from("<Q", data, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", data, 0x36)
    for i in range(phnum):
        p_type, = struct.unpack_from("<I", data, phoff + i * phentsize)
        if p_type == 3:  # PT_INTERP: dynamically linked, useless without a libc in the initramfs
            raise VmError(f"{path} is dynamically linked: apt-get install busybox-static")
    return Path(path)


def _cpio_newc(entries: list[tuple[str, int, bytes]]) -> bytes:
    """A cpio archive in the kernel's initramfs format (``newc``): ``(name, mode, data)``."""
    out = bytearray()

    def pad4() -> None:
        out.extend(b"\0" * (-len(out) % 4))

    for ino, (name, mode, data) in enumerate([*entries, ("TRAILER!!!", 0, b"")], start=1):
        raw = name.encode() + b"\0"
        fields = (ino, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(raw), 0)
        out.extend(b"070701" + b"".join(b"%08X" % f for f in fields) + raw)
        pad4()
        out.extend(data)
        pad4()
    return bytes(out)


def initramfs(kdir: Path, cache: Path = CACHE) -> Path:
    """The gzipped initramfs for kernel ``kdir`` (rebuilt when the init or modules change)."""
    modules = resolve_modules(kdir)
    busybox = _busybox().read_bytes()
    order = "".join(name + "\n" for name, _ in modules).encode()
    digest = hashlib.sha256(INIT.encode() + order + busybox).hexdigest()[:12]
    path = cache / f"initramfs-{kdir.name}-{digest}.cpio.gz"
    if path.exists():
        return path
    dirs = ("bin", "dev", "proc", "sys", "modules", "host", "out", "tmp")
    entries = [(d, 0o40755, b"") for d in dirs]
    entries += [("init", 0o100755, INIT.encode()), ("bin/busybox", 0o100755, busybox),
                ("modules/order", 0o100644, order)]
    entries += [(f"modules/{name}", 0o100644, data) for name, data in modules]
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(gzip.compress(_cpio_newc(entries), compresslevel=6, mtime=0))
    tmp.rename(path)
    for old in cache.glob(f"initramfs-{kdir.name}-*.cpio.gz"):
        if old != path:
            old.unlink()
    return path


def build(cache: Path = CACHE) -> tuple[Path, Path]:
    """Kernel image and initramfs, fetched/built into ``cache`` if needed."""
    kdir = kernel_dir(cache)
    return _vmlinuz(kdir), initramfs(kdir, cache)


# --- running -----------------------------------------------------------------------------

def qemu_binary() -> str:
    path = shutil.which("qemu-system-x86_64")
    if path is None:
        raise VmError("qemu-system-x86_64 not found: apt-get install qemu-system-x86")
    return path


def qemu_command(kernel: Path, initrd: Path, out_dir: Path) -> list[str]:
    accel = os.environ.get("BUSMAP_VM_ACCEL", "tcg")
    accel_opts = ["-accel", "tcg,thread=multi"] if accel == "tcg" else ["-accel", accel]
    return [
        qemu_binary(), *accel_opts, "-smp", os.environ.get("BUSMAP_VM_SMP", "2"),
        "-m", str(MEMORY_MB), "-cpu", "max", "-nographic", "-no-reboot", "-nic", "none",
        "-kernel", str(kernel), "-initrd", str(initrd),
        "-append", "console=ttyS0 quiet loglevel=3 panic=-1 rdinit=/init",
        "-virtfs", "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap",
        "-virtfs", f"local,path={str(out_dir).replace(',', ',,')},mount_tag=out,security_model=none,multidevs=remap",
    ]


def _write_command(out_dir: Path, command: str, cwd: Path, env: dict[str, str]) -> None:
    meta = out_dir / ".vm"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "env").write_text(f"VM_OUT={shlex.quote(str(out_dir))}\n")
    variables = {"HOME": "/tmp", "TERM": "dumb", "LANG": "C.UTF-8",
                 "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
                 "PYTHONDONTWRITEBYTECODE": "1", "PYTHONUNBUFFERED": "1",
                 "VM_OUT": str(out_dir), "BUSMAP_IN_VM": "1", **env}
    lines = [f"cd {shlex.quote(str(cwd))} || exit 125"]
    lines += [f"export {k}={shlex.quote(v)}" for k, v in variables.items()]
    lines.append(command)
    (meta / "cmd.sh").write_text("\n".join(lines) + "\n")
    (meta / "rc").unlink(missing_ok=True)


def run(command: str, *, cwd: str | os.PathLike | None = None, out_dir: str | os.PathLike | None = None,
        env: dict[str, str] | None = None, timeout_s: float = DEFAULT_TIMEOUT_S,
        echo: bool = False) -> VmResult:
    """Boot the VM, run ``command`` (``sh`` syntax) in ``cwd`` (default: the repository), power off.

    ``out_dir`` is the writable share (created if needed; a fresh folder under the cache
    if not given). ``echo`` streams the command's output to stdout as it comes. A run
    longer than ``timeout_s`` is killed and returns code 124.
    """
    cwd = Path(cwd or REPO).resolve()
    for path in {REPO, cwd}:
        hidden = next((h for h in HIDDEN if path.is_relative_to(h)), None)
        if hidden:
            raise VmError(f"{path} is under {hidden}, which the VM replaces with its own: "
                          f"clone or run from anywhere else (/tmp is fine)")
    kernel, initrd = build()
    if out_dir is None:
        (CACHE / "runs").mkdir(parents=True, exist_ok=True)
        out_dir = tempfile.mkdtemp(prefix=time.strftime("%Y%m%d-%H%M%S-"), dir=CACHE / "runs")
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    _write_command(out, command, cwd, env or {})
    start = time.monotonic()
    proc = subprocess.Popen(qemu_command(kernel, initrd, out), stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    timer = threading.Timer(timeout_s, proc.kill)
    timer.start()
    boot, output, boot_s, marker_rc = [], [], None, None
    try:
        for raw in proc.stdout:
            line = raw.decode("utf-8", "replace").replace("\r", "")
            if boot_s is None:
                if READY in line:
                    boot_s = time.monotonic() - start
                else:
                    boot.append(line)
                continue
            if marker_rc is not None:
                boot.append(line)  # the kernel's power-off messages
                continue
            if line.startswith(EXIT):
                marker_rc = int(re.sub(r"\D", "", line) or 125)
                continue
            output.append(line)
            if echo:
                sys.stdout.write(line)
                sys.stdout.flush()
        proc.wait()
    finally:
        timer.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    elapsed = time.monotonic() - start
    rc_file = out / ".vm" / "rc"
    if rc_file.exists():
        rc = int(rc_file.read_text().strip() or 125)
    elif marker_rc is not None:
        rc = marker_rc
    elif elapsed >= timeout_s:
        rc = 124
    else:
        rc = 125
    return VmResult(rc, "".join(output), "".join(boot), boot_s or float("nan"), elapsed, out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="action", required=True)
    p_run = sub.add_parser("run", help="run a command inside the VM (vcan0, vcan1 up)")
    p_run.add_argument("--cwd", default=None, help="folder to run in (default: the repository)")
    p_run.add_argument("--out", default=None, help="writable share, $VM_OUT inside (default: a new folder under .cache/vm/runs)")
    p_run.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds (default %(default)s)")
    p_run.add_argument("--boot-log", action="store_true", help="also print the kernel/init messages")
    p_run.add_argument("command", nargs=argparse.REMAINDER, help="the command (after --)")
    sub.add_parser("build", help="fetch the kernel and build the initramfs (cached)")
    args = parser.parse_args(argv)
    try:
        if args.action == "build":
            kernel, initrd = build()
            print(f"kernel:    {kernel}\ninitramfs: {initrd}")
            return 0
        words = args.command[1:] if args.command[:1] == ["--"] else args.command
        if not words:
            parser.error("run: no command given")
        command = words[0] if len(words) == 1 else shlex.join(words)
        result = run(command, cwd=args.cwd, out_dir=args.out, timeout_s=args.timeout, echo=True)
    except VmError as exc:
        print(f"busmap-vm: {exc}", file=sys.stderr)
        return 2
    if result.output and not result.output.endswith("\n"):
        print()
    if args.boot_log or result.boot_s != result.boot_s:  # NaN: the command never started
        sys.stderr.write(result.boot_log)
    print(f"busmap-vm: exit code {result.returncode} (boot {result.boot_s:.1f} s, "
          f"total {result.elapsed_s:.1f} s, out: {result.out_dir})", file=sys.stderr)
    _remove_if_empty(result.out_dir)
    return result.returncode


def _remove_if_empty(out: Path) -> None:
    """Drop an out folder that holds nothing but the VM's own bookkeeping."""
    if out.parent == CACHE / "runs" and not [p for p in out.iterdir() if p.name != ".vm"]:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
