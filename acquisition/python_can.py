"""python-can for the live commands (``busmap log``, ``busmap replay``), imported without
its MF4 stack.

python-can's ``can.io`` imports asammdf (and with it pandas) whenever it is installed, for
its MF4 reader and writer. That is most of ``import can``: ~1.2 s of a logger's start on a
PC, ~25 s on an emulated CPU (docs/vm.md), and a logger restarted by systemd on a small
in-vehicle computer misses the bus for that long. The live commands never read or write
MF4 unless the replayed recording is one, so they import python-can with asammdf hidden
(a ``None`` entry in :data:`sys.modules` makes ``import asammdf`` raise ImportError, which
python-can takes as "MF4 not available").
"""
from __future__ import annotations

import sys
from types import ModuleType


def import_can(*, mf4: bool = False) -> ModuleType:
    """``can``; without its MF4 support unless ``mf4`` (or python-can or asammdf is already
    imported in this process, when nothing changes)."""
    if mf4 or "can" in sys.modules or "asammdf" in sys.modules:
        import can
        return can
    sys.modules["asammdf"] = None  # type: ignore[assignment]
    try:
        import can
    finally:
        # asammdf stays importable for code that imports it directly later.
        del sys.modules["asammdf"]
    return can


def has_mf4(can: ModuleType) -> bool:
    """Whether this process's python-can can read and write MF4."""
    from can.io import mf4

    return getattr(mf4, "asammdf", None) is not None
