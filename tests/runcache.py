"""The suite's cache of synthetic drives: each recording and run folder is built once.

Many tests read the same drive: ``busmap synth`` of a truth bus, then some stages or the
whole ``busmap run``. Built per test file, the suite synthesised and identified the same
40-minute drive several times. Here an artefact is a :class:`Recipe` (files to write, then
busmap commands to run in its folder) and is built once per code version, however many
tests, files or pytest-xdist workers ask for it:

- **Key.** sha256 of the recipe (commands and files, with ``{out}`` for the entry's folder and
  ``{repo}`` for the checkout, so no machine path is in it) and of busmap's code version:
  every file of acquisition/, identification/, simulation/ and dbc/, pipeline.toml,
  pyproject.toml and constraints.txt, and the Python version. A change to busmap's synth, the
  DBC or any stage gives new keys; a change to a test's assertions does not.
- **Where.** ``.cache/test-runs/<code version>/<name>-<key>/`` in the checkout, or under
  ``$BUSMAP_TEST_CACHE``. Entries of other code versions are removed on first use, so the
  folder holds one version's drives.
- **Once.** The first process that needs an entry builds it in a scratch folder under an
  exclusive lock (``fcntl.flock``) and renames it into place; the others wait for the lock
  and read it. A failed build leaves nothing behind and fails each test that needs it.
- **Read-only.** A built entry's files are made read-only and fingerprinted (the file list,
  sizes, modification times, and the sha256 of files under 1 MiB) in ``.entry.json``. At the
  end of the session (tests/conftest.py) every entry that was read is checked against its
  fingerprint; a test that wrote into a cached entry fails the run, naming the files. A test
  that must write works on :func:`copy`.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CODE = ("acquisition", "identification", "simulation", "dbc")
CODE_FILES = ("pipeline.toml", "pyproject.toml", "constraints.txt")
ENTRY_FILE = ".entry.json"
SMALL_FILE_BYTES = 1 << 20
STALE_S = 3600.0  # an older code version's entries unread this long are removed
BUSMAP = (sys.executable, "-m", "acquisition.cli")


class CacheError(AssertionError):
    """A cached artefact could not be built, or a test changed one."""


@dataclass(frozen=True)
class Recipe:
    """An artefact: ``files`` (relative path, text) written first, then each of ``commands``
    (busmap's arguments) run in the checkout. ``{out}`` in either is the entry's folder and
    ``{repo}`` the checkout."""

    name: str
    commands: tuple[tuple[str, ...], ...]
    files: tuple[tuple[str, str], ...] = field(default=())

    def key(self, code: str) -> str:
        text = json.dumps([code, self.name, self.commands, self.files])
        return hashlib.sha256(text.encode()).hexdigest()[:20]


def recipe(name: str, *commands, files: dict[str, str] | None = None) -> Recipe:
    """A :class:`Recipe` from busmap argument lists (any values; converted to text)."""
    return Recipe(name, tuple(tuple(map(str, c)) for c in commands),
                  tuple(sorted((files or {}).items())))


def code_version(root: Path = REPO) -> str:
    """sha256 over busmap's source, DBC, settings and pinned versions (path and content)."""
    h = hashlib.sha256(sys.version.encode())
    paths = [p for d in CODE for p in (root / d).rglob("*")
             if p.is_file() and "__pycache__" not in p.parts]
    paths += [root / f for f in CODE_FILES if (root / f).is_file()]
    for p in sorted(paths):
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _expand(text: str, out: Path) -> str:
    return text.replace("{out}", str(out)).replace("{repo}", str(REPO))


def _run_recipe(rec: Recipe, out: Path) -> None:
    for rel, text in rec.files:
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(_expand(text, out), encoding="utf-8")
    env = {**os.environ, "MPLBACKEND": "Agg"}
    for command in rec.commands:
        argv = [*BUSMAP, *(_expand(a, out) for a in command)]
        res = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, env=env)
        if res.returncode != 0:
            raise CacheError(f"building the cached {rec.name!r}: busmap {' '.join(command)} "
                             f"exited {res.returncode}\n{res.stderr[-3000:]}")
        logs = out / ".logs"
        logs.mkdir(exist_ok=True)
        n = len(list(logs.glob("*.stdout")))
        (logs / f"{n:02d}-{command[0]}.stdout").write_text(res.stdout)
        (logs / f"{n:02d}-{command[0]}.stderr").write_text(res.stderr)


def _fingerprint(folder: Path) -> dict[str, list]:
    prints = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != ENTRY_FILE:
            st = p.stat()
            digest = (hashlib.sha256(p.read_bytes()).hexdigest()
                      if st.st_size < SMALL_FILE_BYTES else None)
            prints[p.relative_to(folder).as_posix()] = [st.st_size, st.st_mtime_ns, digest]
    return prints


def _make_read_only(folder: Path) -> None:
    for p in folder.rglob("*"):
        mode = p.stat().st_mode
        p.chmod(mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    folder.chmod(folder.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


def _writable(func, path, _exc) -> None:
    parent = Path(path).parent
    parent.chmod(parent.stat().st_mode | stat.S_IWUSR)
    Path(path).chmod(Path(path).stat().st_mode | stat.S_IWUSR)
    func(path)


def remove(folder: Path) -> None:
    """Remove a (read-only) cache folder."""
    if folder.exists():
        folder.chmod(folder.stat().st_mode | stat.S_IWUSR)
        shutil.rmtree(folder, onerror=_writable)


@contextmanager
def _locked(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


class RunCache:
    """Entries of one code version under ``root``; :meth:`get` builds or returns one."""

    def __init__(self, root: Path | None = None, code: str | None = None):
        base = Path(os.environ.get("BUSMAP_TEST_CACHE") or REPO / ".cache" / "test-runs")
        self.code = code or code_version()
        self.base = Path(root) if root is not None else base
        self.root = self.base / self.code
        self.used: set[Path] = set()  # the entries this process read
        self._pruned = False

    def _prune(self) -> None:
        """Remove the entries of other code versions (once per process) that no run has
        read for ``STALE_S``: a suite still running on the code before an edit keeps its
        entries."""
        if self._pruned:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        with _locked(self.base / ".prune.lock"):
            os.utime(self.root)
            for other in self.base.iterdir():
                if (other.is_dir() and other.name != self.code
                        and time.time() - other.stat().st_mtime > STALE_S):
                    remove(other)
        self._pruned = True

    def get(self, rec: Recipe) -> Path:
        """The entry's folder, built first if no process has built it yet."""
        self._prune()
        entry = self.root / f"{rec.name}-{rec.key(self.code)}"
        if not (entry / ENTRY_FILE).is_file():
            with _locked(entry.with_suffix(".lock")):
                if not (entry / ENTRY_FILE).is_file():
                    self._build(rec, entry)
        self.used.add(entry)
        return entry

    def _build(self, rec: Recipe, entry: Path) -> None:
        scratch = entry.with_name(entry.name + f".building-{os.getpid()}")
        remove(scratch)
        scratch.mkdir(parents=True)
        try:
            _run_recipe(rec, scratch)
            doc = {"recipe": {"name": rec.name, "commands": rec.commands},
                   "files": _fingerprint(scratch)}
            (scratch / ENTRY_FILE).write_text(json.dumps(doc, indent=1))
            _make_read_only(scratch)
            remove(entry)
            scratch.rename(entry)
        except BaseException:
            remove(scratch)
            raise

    def changed(self) -> dict[str, list[str]]:
        """Entries read by this process whose files differ from their fingerprint:
        entry name -> changed, added or removed files."""
        bad = {}
        for entry in self.used:
            doc = json.loads((entry / ENTRY_FILE).read_text())
            now = _fingerprint(entry)
            diff = sorted(set(doc["files"]) ^ set(now))
            diff += sorted(k for k in set(doc["files"]) & set(now) if doc["files"][k] != now[k])
            if diff:
                bad[entry.name] = diff
        return bad


def output(entry: Path, command: str, stream: str = "stderr") -> str:
    """What the first ``busmap COMMAND`` of an entry's recipe printed (stdout or stderr)."""
    files = sorted((entry / ".logs").glob(f"*-{command}.{stream}"))
    if not files:
        raise CacheError(f"{entry.name}: no busmap {command} in its recipe")
    return files[0].read_text()


def copy(entry: Path, dest: Path, ignore=None) -> Path:
    """A writable copy of a cached entry (without its fingerprint) at ``dest``."""
    patterns = shutil.ignore_patterns(ENTRY_FILE, ".logs", *(ignore or ()))
    shutil.copytree(entry, dest, ignore=patterns, copy_function=shutil.copyfile,
                    dirs_exist_ok=True)
    for p in [dest, *dest.rglob("*")]:
        p.chmod(p.stat().st_mode | stat.S_IWUSR)
    return dest


# ---- the drives several test files read -----------------------------------------------------
def bus_file(name: str) -> str:
    """A shipped truth bus's file, as a recipe argument."""
    return f"{{repo}}/simulation/buses/{name}.toml"


def synth_recipe(name: str, *synth_args, stages: tuple[str, ...] = (), run: str | None = None,
                 run_args: tuple = (), files: dict[str, str] | None = None, rec: str = "",
                 work: str = "") -> Recipe:
    """``busmap synth -o {out}/REC --no-log SYNTH_ARGS``, then ``stages`` (decode, align,
    torque, driveline, converter) into ``{out}/WORK`` as the stage commands lay them out
    (``decoded/``, ``aligned.parquet``, ``torque/``, ...), then with ``run``
    ``busmap run {out}/REC/recording.mcap -o {out}/RUN RUN_ARGS``."""
    r = "{out}/" + rec if rec else "{out}"
    commands = [("synth", "-o", r, "--no-log", *synth_args)]
    w = "{out}/" + work if work else "{out}"
    steps = {
        "decode": ("decode", f"{r}/recording.mcap", "-o", f"{w}/decoded", "--quiet"),
        "align": ("align", f"{w}/decoded", "-o", f"{w}/aligned.parquet", "--quiet"),
        "torque": ("torque", f"{w}/aligned.parquet", "-o", f"{w}/torque", "--quiet"),
        "driveline": ("driveline", f"{w}/aligned.parquet", "-o", f"{w}/driveline", "--quiet"),
        "converter": ("converter", f"{w}/aligned.parquet", "--driveline", f"{w}/driveline",
                      "-o", f"{w}/converter", "--quiet"),
    }
    commands += [steps[s] for s in stages]
    if run:
        commands.append(("run", f"{r}/recording.mcap", "-o", "{out}/" + run, *run_args))
    return recipe(name, *commands, files=files)


def drive40(bus: str, omit: str = "") -> Recipe:
    """A shipped truth bus on 40 minutes of the city route, seed 11, the bus file's own
    ``known`` (and ``busmap synth --omit OMIT``): decoded, aligned, torque and driveline
    stages (tests/test_torque.py, tests/test_driveline.py)."""
    extra = ("--omit", omit) if omit else ()
    stages = ("decode", "align", "torque") if omit else ("decode", "align", "torque", "driveline")
    return synth_recipe(f"drive40-{bus}" + (f"-no-{omit}" if omit else ""), "--minutes", 40,
                        "--seed", 11, "--bus", bus_file(bus), *extra, stages=stages)


def known_all40(bus: str) -> Recipe:
    """The same drive with every auxiliary known to the engine controller (``--known all``):
    the recording in ``{out}``; for city12 the whole ``busmap run`` in ``{out}/run``, for
    artic18 its decode, align, driveline and converter stages there
    (tests/test_converter.py, tests/test_run.py)."""
    args = ("--minutes", 40, "--seed", 11, "--known", "all", "--bus", bus_file(bus))
    if bus == "city12":
        return synth_recipe(f"known-all40-{bus}", *args, run="run")
    return synth_recipe(f"known-all40-{bus}", *args, work="run",
                        stages=("decode", "align", "driveline", "converter"))
