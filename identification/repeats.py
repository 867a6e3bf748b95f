"""Exact repeats of CAN frames: the same receive time, bus, identifier, flags, length and
payload a second time.

A bus carries one frame at a time, so two identical frames at one instant are the
logger's, not the bus's: some loggers write the tail of their last block twice (a public
heavy-truck log held 15 such stale records). decode leaves them out of every table and
counts them (``counts.repeated_frames``, the first examples under ``repeats``).

Frames are compared by a 64-bit hash of all their fields (splitmix64 mixing, Steele et
al. 2014): a false match needs a collision among the frames of one horizon (~10⁻⁸ for a
million). A repeat is looked for among the frames of the last ``horizon_s`` of recording
time (the block a logger rewrites is its last few seconds), so memory stays bounded on a
recording of any length.
"""
from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
EXAMPLES = 5


def _mix(z: np.ndarray) -> np.ndarray:
    z = z + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def frame_keys(timestamp_ns, bus, arbitration_id, flags, length, data) -> np.ndarray:
    """One 64-bit hash per frame of every field (``data`` the zero-padded payload matrix)."""
    with np.errstate(over="ignore"):
        h = _mix(np.asarray(timestamp_ns).astype(np.uint64))
        for column in (arbitration_id, bus, flags, length):
            h = _mix(h ^ np.asarray(column).astype(np.uint64))
        words = np.ascontiguousarray(data).view("<u8")
        for k in range(words.shape[1]):
            h = _mix(h ^ words[:, k])
    return h


class RepeatFilter:
    """Marks the exact repeats of a stream of frame chunks (in recording order)."""

    def __init__(self, horizon_s: float) -> None:
        self.horizon_ns = int(horizon_s * 1e9)
        self.count = 0
        self.examples: list[dict] = []
        self._keys = np.empty(0, np.uint64)
        self._ts = np.empty(0, np.int64)

    def keep(self, timestamp_ns, bus, arbitration_id, flags, length, data) -> np.ndarray:
        """True for each frame that is not a repeat of an earlier one."""
        ts = np.asarray(timestamp_ns, np.int64)
        if ts.size == 0:
            return np.ones(0, bool)
        keys = frame_keys(ts, bus, arbitration_id, flags, length, data)
        first = np.zeros(ts.size, bool)
        first[np.unique(keys, return_index=True)[1]] = True
        keep = first & ~np.isin(keys, self._keys)
        repeats = np.flatnonzero(~keep)
        if repeats.size:
            self.count += int(repeats.size)
            for i in repeats[:max(0, EXAMPLES - len(self.examples))]:
                self.examples.append({"timestamp_s": round(int(ts[i]) / 1e9, 6),
                                      "id": f"0x{int(arbitration_id[i]):X}",
                                      "bus": int(bus[i])})
        newest = max(int(ts.max()), int(self._ts.max()) if self._ts.size else int(ts.max()))
        held = self._ts >= newest - self.horizon_ns
        fresh = keep & (ts >= newest - self.horizon_ns)
        self._keys = np.concatenate([self._keys[held], keys[fresh]])
        self._ts = np.concatenate([self._ts[held], ts[fresh]])
        return keep
