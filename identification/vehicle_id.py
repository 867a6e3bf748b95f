"""Which vehicle a recording is when its metadata does not say (an imported candump, ASC,
BLF or MF4 log, a logger without ``[vehicle] id``): ``busmap fleet`` names each file by
the first of :data:`SOURCES` that names it (docs/fleet.md, "Which vehicle a file is").

From the frames, read from the file's first ``[fleet] identify_window_s`` only (and no
further once a VIN and the engine's claim are found):

- the VIN: Vehicle Identification, PGN 65260, SPN 237 (J1939-71): ASCII, delimited by
  '*', up to 200 characters, so sent by the transport protocol (J1939-21 §5.10; a BAM, or
  RTS/CTS to whoever requested it, or one frame when it fits 8 bytes). A VIN is 17
  characters by ISO 3779, but J1939 allows others; :func:`parse_vin` accepts what is
  plausible and says why it rejected the rest.
- the engine's NAME: the 64-bit NAME of the Address Claimed (PGN 60928, J1939-81 §4.2.2)
  from ``[fleet] engine_address`` (0x00, engine #1, its preferred address), as
  ``name-<16 hex digits>``: the NAME holds the ECU's serial (identity) number and maker,
  so it is one engine controller, hence one vehicle until the controller is swapped.

From the file's place under the fleet's folder: ``--vehicle-from REGEX`` (``[fleet]
vehicle_from``) on its path, the folder (``DIR/<vehicle>/…``), the file stem.

Then :func:`link` names a bus's files alike where only some of them hold its claim or VI
(a logger's files rotated mid-drive): a file named by its place takes what its
place-mates' frames agree on, an engine NAME tied to one VIN takes the VIN.
"""
from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

from acquisition.errors import BusmapError

#: Where a file's vehicle comes from, first to last: the first that names one wins.
SOURCES = ("metadata", "vin", "regex", "engine name", "folder", "file name")
#: The sources a file's frames give, and the places whose files :func:`link` lends them to.
FRAME_SOURCES = ("vin", "engine name")
PLACE_SOURCES = ("regex", "folder")
#: SPN 237's delimiter and its longest length (J1939-71).
VIN_DELIMITER = b"*"
VIN_MAX_CHARS = 200
#: Bytes an ECU pads the field with: NUL, "not available" 0xFF, space.
VIN_PADDING = b"\x00\xff "


def parse_vin(data: bytes, min_chars: int) -> tuple[str | None, str | None]:
    """The VIN of a VI message's data (SPN 237: ASCII up to the '*' delimiter, J1939-71),
    or None and why it is not plausible: padding only, a byte that is not printable ASCII,
    fewer than ``min_chars`` or more than 200 characters, no letter or digit, or one
    character repeated (the placeholder of an ECU whose VIN was never programmed)."""
    text = bytes(data).split(VIN_DELIMITER, 1)[0].strip(VIN_PADDING)
    if not text:
        return None, "empty (only padding before the '*' delimiter)"
    bad = next((b for b in text if not 0x20 <= b <= 0x7E), None)
    if bad is not None:
        return None, f"byte 0x{bad:02X} is not printable ASCII"
    vin = text.decode("ascii")
    if len(vin) < min_chars:
        return None, f"{vin!r}: {len(vin)} characters, fewer than vin_min_chars = {min_chars}"
    if len(vin) > VIN_MAX_CHARS:
        return None, f"{len(vin)} characters, more than SPN 237's {VIN_MAX_CHARS}"
    if not any(c.isalnum() for c in vin):
        return None, f"{vin!r}: no letter or digit"
    if len(set(vin)) == 1:
        return None, f"{vin!r}: one character repeated (a VIN never programmed)"
    return vin, None


def engine_name_id(name: int) -> str:
    """A stable vehicle id of an engine controller's 64-bit NAME (J1939-81 §4.1.2)."""
    return f"name-{int(name):016X}"


def vi_payloads(batch, transport) -> list[bytes]:
    """The VI (PGN 65260) payloads of a batch in time order: single frames, and messages
    ``transport`` (a :class:`acquisition.transport.TransportReassembler` fed every batch
    in turn) completes in it."""
    import numpy as np

    from acquisition.frames import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE
    from acquisition.j1939 import MAX_PGN, PGN_VEHICLE_IDENTIFICATION

    good = (batch.flags & (FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR)) == FLAG_EXTENDED
    # VI is PDU2 (PF 0xFE), so its PGN is bits 8..25 of the id whole
    single = good & (((batch.arbitration_id >> 8) & MAX_PGN) == PGN_VEHICLE_IDENTIFICATION)
    found = [(int(t), bytes(d[:n])) for t, d, n in zip(batch.timestamp_ns[single],
                                                       batch.data[single], batch.length[single])]
    found += [(m.timestamp_ns, m.data) for m in transport.feed_batch(batch)
              if m.pgn == PGN_VEHICLE_IDENTIFICATION]
    return [data for _, data in sorted(found, key=lambda item: item[0])] if found else []


def read_frame_ids(path, start_ns: int, cfg: dict, transport: dict) -> dict:
    """The VIN and the engine's NAME id in a recording's first ``cfg["identify_window_s"]``
    (``[fleet]``; ``transport`` = ``[decode.transport]``): {"vin", "engine_name",
    "vin_rejected" [reasons], "frames_read"}. Reading stops at the window's end, or
    before it at the end of a batch of the reader (~262k frames) that completed both."""
    from acquisition.j1939 import AddressClaimTable
    from acquisition.mcap_format import iter_batches
    from acquisition.transport import TransportReassembler

    tp = TransportReassembler(**transport)
    claims = AddressClaimTable()
    out = {"vin": None, "engine_name": None, "vin_rejected": [], "frames_read": 0}
    end_ns = int(start_ns + cfg["identify_window_s"] * 1e9)
    for batch in iter_batches(path, end_ns=end_ns):
        out["frames_read"] += len(batch)
        if out["vin"] is None:
            for data in vi_payloads(batch, tp):
                out["vin"], why = parse_vin(data, int(cfg["vin_min_chars"]))
                if out["vin"] is not None:
                    break
                out["vin_rejected"].append(why)
        if out["engine_name"] is None:
            out["engine_name"] = _engine_claim(claims, batch, int(cfg["engine_address"]))
        if out["vin"] is not None and out["engine_name"] is not None:
            break
    return out


def _engine_claim(claims, batch, address: int) -> str | None:
    claims.update(batch)
    table = claims.to_polars()
    rows = table.filter(table["source_address"] == address)["name"].to_list()
    return engine_name_id(rows[0]) if rows else None


def compile_vehicle_from(text: str | None) -> re.Pattern | None:
    """``--vehicle-from REGEX``: its named group ``vehicle``, else its first group, is the
    vehicle; a regex that does not compile or has no group is a usage error."""
    if not text:
        return None
    try:
        pattern = re.compile(text)
    except re.error as err:
        raise BusmapError(f"--vehicle-from {text!r}: not a regular expression ({err})") from None
    if not pattern.groups:
        raise BusmapError(f"--vehicle-from {text!r}: needs a group, e.g. "
                          "'(?P<vehicle>bus-[0-9]+)', whose text is the vehicle")
    return pattern


def place_names(root: Path, path: Path, pattern: re.Pattern | None) -> dict[str, str]:
    """What a file's place names: ``regex`` (``pattern`` searched in its path under
    ``root``, '/'-separated; its group ``vehicle`` or first group, when it matched and the
    group is not empty), ``folder`` (the first folder under ``root``), ``file name``."""
    rel = Path(path).relative_to(root)
    names = {"file name": rel.stem}
    if len(rel.parts) > 1:
        names["folder"] = rel.parts[0]
    hit = pattern.search(rel.as_posix()) if pattern is not None else None
    if hit is not None:
        value = hit.group("vehicle") if "vehicle" in pattern.groupindex else hit.group(1)
        if value:
            names["regex"] = value
    return names


def choose(found: dict[str, str | None]) -> tuple[str, str]:
    """(vehicle, source): the first of :data:`SOURCES` that ``found`` names."""
    return next((found[s], s) for s in SOURCES if found.get(s))


def place_of(places: dict[str, str]) -> list[str] | None:
    """[source, name] of the place a file shares with its place-mates (:func:`link`): the
    regex's match, else the folder; None for a file directly under the fleet's folder."""
    return next(([s, places[s]] for s in PLACE_SOURCES if places.get(s)), None)


def link(files: list[dict]) -> None:
    """Name the files of a bus that its frames name only in some of them (a file rotated
    mid-drive, after the power-on address claims and between two VIs) as the rest: an
    engine NAME that files with a VIN tie to exactly one VIN is that VIN; a file named by
    its place (:data:`PLACE_SOURCES`) whose place-mates' frames name exactly one vehicle
    is that vehicle. From each scanned file's own naming (``vehicle_own`` [vehicle,
    source], ``vehicle_place``, ``vehicle_ids``) sets ``vehicle``, ``vehicle_source`` and
    ``vehicle_via`` (the source that lent it, or None), so a new file can change it."""
    files = [f for f in files if f.get("vehicle_own")]
    for f in files:
        (f["vehicle"], f["vehicle_source"]), f["vehicle_via"] = f["vehicle_own"], None
    vins = defaultdict(set)
    for f in files:
        ids = f.get("vehicle_ids") or {}
        if ids.get("vin") and ids.get("engine_name"):
            vins[ids["engine_name"]].add(ids["vin"])
    for f in files:
        if f["vehicle_source"] == "engine name" and len(vins.get(f["vehicle"], ())) == 1:
            _lend(f, next(iter(vins[f["vehicle"]])), "vin")
    mates = defaultdict(dict)
    for f in files:
        if f["vehicle_source"] in FRAME_SOURCES and f.get("vehicle_place"):
            mates[tuple(f["vehicle_place"])][f["vehicle"]] = f["vehicle_source"]
    for f in files:
        named = mates.get(tuple(f.get("vehicle_place") or ()), {})
        if f["vehicle_source"] in PLACE_SOURCES and len(named) == 1:
            _lend(f, *next(iter(named.items())))


def _lend(f: dict, vehicle: str, source: str) -> None:
    f["vehicle_via"] = f["vehicle_source"]
    f["vehicle"], f["vehicle_source"] = vehicle, source
