"""J1939 identifiers, NAMEs and address claims, vectorised over whole batches.

The 29-bit CAN identifier of SAE J1939-21 §5.2 is, from the most significant bit::

    priority (3) | EDP (1) | DP (1) | PDU format PF (8) | PDU specific PS (8) | source address (8)

The parameter group number (PGN, 18 bits) is EDP, DP, PF and PS — but for a PDU1 message
(PF < 240, J1939-21 §5.2.1.5) PS is the destination address and the PGN's low byte is zero;
for a PDU2 message (PF >= 240) PS is the group extension, part of the PGN, and the message is
broadcast (destination global, 0xFF).

Everything here works on numpy arrays: per-frame Python (``cantools.j1939.pgn_from_frame_id``
costs about 96 µs a call) would dominate decoding a week of bus traffic.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .frames import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, FrameBatch

#: Request PGN (J1939-21 §5.4.2), 0xEA00.
PGN_REQUEST = 59904
#: Address Claimed / Cannot Claim Address PGN (J1939-81 §4.2.2, §4.2.3), 0xEE00.
PGN_ADDRESS_CLAIMED = 60928
#: Transport protocol connection management, TP.CM (J1939-21 §5.10.3), 0xEC00.
PGN_TP_CM = 60416
#: Transport protocol data transfer, TP.DT (J1939-21 §5.10.4), 0xEB00.
PGN_TP_DT = 60160
#: Vehicle Identification, VI (J1939-71 §5.3, PGN 65260, 0xFEEC): SPN 237, the VIN in ASCII
#: delimited by '*', up to 200 characters, so usually sent by the transport protocol.
PGN_VEHICLE_IDENTIFICATION = 65260
#: Global (broadcast) destination address (J1939-21 §5.2.1.6).
GLOBAL_ADDRESS = 0xFF
#: Null address, source of "Cannot Claim Address" (J1939-81 §4.2.3).
NULL_ADDRESS = 0xFE

#: First PDU format of PDU2 (broadcast) PGNs (J1939-21 §5.2.1.5).
PDU2_FIRST_PF = 240
MAX_ID = 0x1FFFFFFF
MAX_PGN = 0x3FFFF


class J1939Ids(NamedTuple):
    """Fields of 29-bit J1939 identifiers (J1939-21 §5.2), one array element per frame."""

    priority: np.ndarray             #: uint8, 0 (highest) … 7
    pgn: np.ndarray                  #: uint32, 18-bit PGN incl. EDP and DP
    source_address: np.ndarray       #: uint8
    destination_address: np.ndarray  #: uint8, PS for PDU1, 0xFF (global) for PDU2
    pdu_format: np.ndarray           #: uint8, PF


def split_ids(arbitration_id: np.ndarray) -> J1939Ids:
    """Split 29-bit identifiers into priority, PGN, source and destination (J1939-21 §5.2).

    ``arbitration_id`` is any integer array of extended (29-bit) identifiers; select the
    extended frames first (``FrameBatch.is_extended``): an 11-bit id has no J1939 meaning.
    Raises ValueError for a value that is no 29-bit identifier at all.
    """
    ids = np.asarray(arbitration_id)
    if ids.size and (int(ids.min()) < 0 or int(ids.max()) > MAX_ID):
        bad = int(np.flatnonzero((ids < 0) | (ids > MAX_ID))[0])
        raise ValueError(f"arbitration id {int(ids.flat[bad]):#x} (element {bad}) is not a 29-bit identifier")
    ids = ids.astype(np.uint32, copy=False)
    pf = ((ids >> 16) & 0xFF).astype(np.uint8)
    ps = ((ids >> 8) & 0xFF).astype(np.uint8)
    pdu1 = pf < PDU2_FIRST_PF
    pgn = (ids >> 8) & MAX_PGN
    pgn = np.where(pdu1, pgn & ~np.uint32(0xFF), pgn).astype(np.uint32)
    return J1939Ids(
        priority=((ids >> 26) & 0x7).astype(np.uint8),
        pgn=pgn,
        source_address=(ids & 0xFF).astype(np.uint8),
        destination_address=np.where(pdu1, ps, np.uint8(GLOBAL_ADDRESS)).astype(np.uint8),
        pdu_format=pf,
    )


def pgn_of(arbitration_id: int) -> int:
    """PGN of one 29-bit identifier (J1939-21 §5.2); for scalars outside hot paths."""
    arbitration_id = int(arbitration_id)
    if not 0 <= arbitration_id <= MAX_ID:
        raise ValueError(f"arbitration id {arbitration_id:#x} is not a 29-bit identifier")
    pgn = (arbitration_id >> 8) & MAX_PGN
    if ((pgn >> 8) & 0xFF) < PDU2_FIRST_PF:
        pgn &= ~0xFF
    return pgn


def make_ids(priority, pgn, source_address, destination_address=GLOBAL_ADDRESS) -> np.ndarray:
    """29-bit identifiers from their fields (inverse of :func:`split_ids`), broadcasting.

    For a PDU1 PGN (PF < 240) the destination goes into PS; the PGN's own PS byte must be
    zero. A PDU2 PGN is always broadcast (J1939-21 §5.2.1.5), so a destination other than
    0xFF conflicts with it and raises ValueError, as do out-of-range fields.
    """
    prio, pgn, sa, da = np.broadcast_arrays(*(np.asarray(v, dtype=np.int64) for v in
                                              (priority, pgn, source_address, destination_address)))
    _check_range("priority", prio, 7)
    _check_range("pgn", pgn, MAX_PGN)
    _check_range("source_address", sa, 0xFF)
    _check_range("destination_address", da, 0xFF)
    pdu1 = ((pgn >> 8) & 0xFF) < PDU2_FIRST_PF
    bad = pdu1 & ((pgn & 0xFF) != 0)
    if bad.any():
        raise ValueError(f"PDU1 PGN {int(pgn[bad].flat[0])} has a non-zero PDU specific byte; "
                         "the destination address belongs in destination_address")
    bad = ~pdu1 & (da != GLOBAL_ADDRESS)
    if bad.any():
        raise ValueError(f"PDU2 PGN {int(pgn[bad].flat[0])} is broadcast only, "
                         f"but destination address {int(da[bad].flat[0])} was given")
    ids = (prio << 26) | (np.where(pdu1, pgn | da, pgn) << 8) | sa
    return ids.astype(np.uint32)


def _check_range(name: str, values: np.ndarray, maximum: int) -> None:
    bad = (values < 0) | (values > maximum)
    if bad.any():
        raise ValueError(f"{name} {int(values[bad].flat[0])} is outside 0..{maximum}")


# --- NAME (J1939-81 §4.1.2) ---------------------------------------------------------------

#: NAME fields as (name, first bit, bit count, dtype) in the 64-bit little-endian NAME.
NAME_FIELDS = (
    ("identity_number", 0, 21, np.uint32),
    ("manufacturer_code", 21, 11, np.uint16),
    ("ecu_instance", 32, 3, np.uint8),
    ("function_instance", 35, 5, np.uint8),
    ("function", 40, 8, np.uint8),
    ("reserved", 48, 1, np.uint8),
    ("vehicle_system", 49, 7, np.uint8),
    ("vehicle_system_instance", 56, 4, np.uint8),
    ("industry_group", 60, 3, np.uint8),
    ("arbitrary_address_capable", 63, 1, np.bool_),
)


def parse_names(data: np.ndarray) -> dict[str, np.ndarray]:
    """Fields of J1939-81 §4.1.2 NAMEs, one per row of ``data`` (n, >= 8) uint8.

    The NAME is the 8 data bytes of Address Claimed read as one little-endian 64-bit
    integer, returned as ``name`` (uint64) alongside its fields (see :data:`NAME_FIELDS`).
    """
    data = np.asarray(data, dtype=np.uint8)
    if data.ndim != 2 or data.shape[1] < 8:
        raise ValueError(f"NAME data must have shape (n, >=8), got {data.shape}")
    name = np.ascontiguousarray(data[:, :8]).view("<u8").reshape(-1).astype(np.uint64)
    out: dict[str, np.ndarray] = {"name": name}
    for field, first, bits, dtype in NAME_FIELDS:
        out[field] = ((name >> np.uint64(first)) & np.uint64((1 << bits) - 1)).astype(dtype)
    return out


# --- Address claims (J1939-81 §4.2) -------------------------------------------------------

def address_claim_mask(batch: FrameBatch) -> np.ndarray:
    """Frames of ``batch`` that are Address Claimed / Cannot Claim (PGN 60928, data frames)."""
    good = (batch.flags & (FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR)) == FLAG_EXTENDED
    if not good.any():
        return good
    ids = batch.arbitration_id
    # PF 0xEE with EDP = DP = 0; PS is the destination (PDU1), so it is not compared.
    return good & (((ids >> 16) & 0x3FF) == (PGN_ADDRESS_CLAIMED >> 8))


class AddressClaimTable:
    """Address claims accumulated over many batches (a recording streams in batches).

    One entry per (bus, source address) holding the LAST claim seen (J1939-81 §4.2.2: the
    latest claim wins an address); "Cannot Claim Address" messages (source 254, §4.2.3)
    are kept one entry per (bus, NAME), since several ECUs may fail to claim.

    ``rejected`` counts Address Claimed frames that were not used, by reason:
    ``short`` (fewer than 8 data bytes) and ``global_source`` (source 0xFF, which no ECU
    may use).
    """

    def __init__(self) -> None:
        import polars as pl

        self._pl = pl
        self._claims = pl.DataFrame(schema=_state_schema())
        self._names = pl.DataFrame(schema={"bus": pl.Utf8, "source_address": pl.UInt8,
                                           "group_name": pl.UInt64, "name": pl.UInt64})
        self.rejected = {"short": 0, "global_source": 0}

    def update(self, batch: FrameBatch) -> None:
        """Add the claims of one batch (batches in time order; frames within it in any order)."""
        pl = self._pl
        mask = address_claim_mask(batch)
        if not mask.any():
            return
        short = mask & (batch.length < 8)
        sa = (batch.arbitration_id & 0xFF).astype(np.uint8)
        global_sa = mask & ~short & (sa == GLOBAL_ADDRESS)
        self.rejected["short"] += int(short.sum())
        self.rejected["global_source"] += int(global_sa.sum())
        keep = mask & ~short & ~global_sa
        if not keep.any():
            return
        name = parse_names(batch.data[keep])["name"]
        sa = sa[keep]
        new = pl.DataFrame({
            "bus": pl.Series(np.asarray(batch.buses, dtype=str)[batch.bus[keep]], dtype=pl.Utf8),
            "source_address": pl.Series(sa, dtype=pl.UInt8),
            # Cannot Claim entries are told apart by NAME; claims of an address are not.
            "group_name": pl.Series(np.where(sa == NULL_ADDRESS, name, np.uint64(0)), dtype=pl.UInt64),
            "timestamp_ns": pl.Series(batch.timestamp_ns[keep], dtype=pl.Int64),
            "name": pl.Series(name, dtype=pl.UInt64),
            "claims": pl.Series(np.ones(len(sa), np.int64), dtype=pl.Int64),
        })
        keys = ["bus", "source_address", "group_name"]
        # Stable sort: the stored state goes before this batch's claims at equal times.
        self._claims = (pl.concat([self._claims, new])
                        .sort("timestamp_ns", maintain_order=True)
                        .group_by(keys, maintain_order=True)
                        .agg(pl.col("timestamp_ns").last(), pl.col("name").last(), pl.col("claims").sum()))
        self._names = pl.concat([self._names, new.select(*keys, "name")]).unique()

    def to_polars(self):
        """One row per claimed address (and per Cannot-Claim NAME), sorted by bus and address.

        Columns: bus, source_address, timestamp_s (of the last claim, s), claims (number
        seen), name_hex (16 hex digits, most significant first), cannot_claim, distinct_names
        (NAMEs seen claiming this address: more than one means a contest or a swapped ECU),
        name (uint64) and the NAME fields of :data:`NAME_FIELDS` (J1939-81 §4.1.2).
        """
        pl = self._pl
        keys = ["bus", "source_address", "group_name"]
        claims = self._claims.sort(keys)
        distinct = self._names.group_by(keys).agg(pl.len().cast(pl.Int64).alias("distinct_names"))
        claims = claims.join(distinct, on=keys, how="left", maintain_order="left")
        name = claims["name"].to_numpy().astype(np.uint64)
        fields = parse_names(name.astype("<u8").view(np.uint8).reshape(-1, 8))
        out = claims.select(
            "bus", "source_address",
            (pl.col("timestamp_ns").cast(pl.Float64) / 1e9).alias("timestamp_s"),
            "claims",
            pl.Series("name_hex", [f"{int(v):016X}" for v in name], dtype=pl.Utf8),
            (pl.col("source_address") == NULL_ADDRESS).alias("cannot_claim"),
            "distinct_names", "name",
        )
        return out.with_columns(pl.Series(f, fields[f]) for f, *_ in NAME_FIELDS)


def _state_schema():
    import polars as pl

    return {"bus": pl.Utf8, "source_address": pl.UInt8, "group_name": pl.UInt64,
            "timestamp_ns": pl.Int64, "name": pl.UInt64, "claims": pl.Int64}


def address_claims(batch: FrameBatch):
    """Address claims of one batch as a polars DataFrame (see :meth:`AddressClaimTable.to_polars`)."""
    table = AddressClaimTable()
    table.update(batch)
    return table.to_polars()
