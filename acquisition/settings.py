"""pipeline.toml: every setting of every stage, in one file.

Code holds no defaults for what pipeline.toml configures; a missing key is an error that
names the key and the file.
"""
from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

from acquisition.errors import BusmapError, InputError

FILENAME = "pipeline.toml"


#: busmap's own pipeline.toml, beside the packages: the defaults when a project has none.
SHIPPED = Path(__file__).resolve().parents[1] / FILENAME


def find_config(start: Path | None = None) -> Path:
    """The nearest pipeline.toml in ``start`` (default: the working folder) or above;
    else the one busmap ships."""
    here = (start or Path.cwd()).resolve()
    for folder in (here, *here.parents):
        candidate = folder / FILENAME
        if candidate.is_file():
            return candidate
    if SHIPPED.is_file():
        return SHIPPED
    raise BusmapError(f"no {FILENAME} in {here} or any folder above it; pass --config")


#: pipeline.toml parsed, by (path, size, mtime): busmap run's stages each load the same file
#: (10 ms a parse; a copy costs 1 ms), and a file edited between two loads is read again.
_PARSED: dict[tuple, dict] = {}


def _parsed(path: Path) -> dict:
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _PARSED:
        with open(path, "rb") as fh:
            _PARSED.clear()
            _PARSED[key] = tomllib.load(fh)
    return _PARSED[key]


class Settings:
    """Read-only view of pipeline.toml with located errors."""

    def __init__(self, data: dict[str, Any], path: Path) -> None:
        self.data = data
        self.path = Path(path)

    @classmethod
    def load(cls, path: str | Path | None = None) -> "Settings":
        path = Path(path) if path else find_config()
        try:
            return cls(copy.deepcopy(_parsed(path)), path)
        except FileNotFoundError:
            raise BusmapError(f"{path}: no such settings file") from None
        except tomllib.TOMLDecodeError as err:
            raise InputError(f"not valid TOML: {err}", path=path) from None

    def section(self, name: str) -> dict[str, Any]:
        node: Any = self.data
        for part in name.split("."):
            if not isinstance(node, dict) or part not in node:
                raise BusmapError(f"{self.path}: missing section [{name}]")
            node = node[part]
        return node

    def get(self, dotted: str) -> Any:
        section, _, key = dotted.rpartition(".")
        table = self.section(section) if section else self.data
        if key not in table:
            raise BusmapError(f"{self.path}: missing setting '{key}' in [{section}]")
        return table[key]

    def resolve(self, value: str | Path) -> Path:
        """A path setting, relative to the folder of pipeline.toml."""
        p = Path(value)
        return p if p.is_absolute() else (self.path.parent / p)
