"""SRTM ``.hgt`` elevation tiles: read, write, and look up elevations at latitude/longitude.

The format (NASA/USGS SRTM documentation, "SRTM Topography", 2003, §"DEM File (.HGT)
Format"; the same layout in the SRTMGL1/SRTMGL3 v3 products):

* one tile covers 1° × 1°; its file name gives its **south-west corner**, e.g.
  ``N44E020.hgt`` spans 44–45° N, 20–21° E (``S``/``W`` for negative latitude/longitude);
* samples are signed 16-bit **big-endian** integers, metres above the geoid (EGM96);
* SRTM3 tiles are 1201 × 1201 samples (3 arc-seconds), SRTM1 3601 × 3601 (1 arc-second);
  rows run from north to south, columns from west to east; the first and last rows and
  columns overlap the neighbouring tiles (sample centres lie on the tile edges);
* −32768 marks a void (no data).

NASA distributes tiles zipped (``N44E020.SRTMGL3.hgt.zip``, ``N44E020.hgt.zip``): a
``.zip`` holding one ``.hgt`` is read the same way, and can be written (a smooth
synthetic terrain zips from 2.9 MB to a few kB).

Lookups are bilinear between the four surrounding samples; a lookup that touches a void
or falls outside the tile gives NaN (counted by the caller, never guessed).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np

from acquisition.errors import InputError

#: The void marker of SRTM (no elevation measured).
VOID = -32768
#: Samples per side of the SRTM tile sizes, by arc-seconds of resolution.
SAMPLES_BY_ARCSEC = {3: 1201, 1: 3601}
_NAME = re.compile(r"^([NS])(\d{2})([EW])(\d{3})(\.SRTMGL[13])?\.hgt(\.zip)?$", re.IGNORECASE)


def tile_name(lat_deg: float, lon_deg: float) -> str:
    """Name of the tile that holds a point: its south-west corner, e.g. ``N44E020.hgt``."""
    lat0, lon0 = math.floor(lat_deg), math.floor(lon_deg)
    return (f"{'N' if lat0 >= 0 else 'S'}{abs(lat0):02d}"
            f"{'E' if lon0 >= 0 else 'W'}{abs(lon0):03d}.hgt")


def parse_tile_name(name: str) -> tuple[int, int]:
    """South-west corner (latitude, longitude) in whole degrees from a tile's file name."""
    m = _NAME.match(Path(name).name)
    if not m:
        raise InputError("not an SRTM tile name (like N44E020.hgt)", path=name)
    lat = int(m.group(2)) * (1 if m.group(1).upper() == "N" else -1)
    lon = int(m.group(4)) * (1 if m.group(3).upper() == "E" else -1)
    return lat, lon


@dataclass(frozen=True)
class SrtmTile:
    """One tile: ``elevation_m`` (rows north → south, int16, VOID where no data) and its
    south-west corner in whole degrees."""

    lat0_deg: int
    lon0_deg: int
    elevation_m: np.ndarray

    @property
    def samples(self) -> int:
        return int(self.elevation_m.shape[0])

    @property
    def void_count(self) -> int:
        return int(np.count_nonzero(self.elevation_m == VOID))

    def sample_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Latitudes (north → south) and longitudes (west → east) of the rows and columns, °."""
        step = np.linspace(0.0, 1.0, self.samples)
        return self.lat0_deg + 1.0 - step, self.lon0_deg + step

    def elevation_at(self, lat_deg, lon_deg) -> np.ndarray:
        """Bilinear elevation at points, m (float64); NaN outside the tile or next to a void."""
        lat = np.asarray(lat_deg, dtype=float)
        lon = np.asarray(lon_deg, dtype=float)
        n = self.samples - 1
        row = (self.lat0_deg + 1.0 - lat) * n   # fractional row, 0 at the north edge
        col = (lon - self.lon0_deg) * n
        inside = (row >= 0) & (row <= n) & (col >= 0) & (col <= n)
        r0 = np.clip(np.floor(np.where(inside, row, 0)).astype(np.int64), 0, n - 1)
        c0 = np.clip(np.floor(np.where(inside, col, 0)).astype(np.int64), 0, n - 1)
        fr, fc = np.where(inside, row, 0) - r0, np.where(inside, col, 0) - c0
        z = self.elevation_m
        corners = np.stack([z[r0, c0], z[r0, c0 + 1], z[r0 + 1, c0], z[r0 + 1, c0 + 1]])
        value = ((1 - fr) * ((1 - fc) * corners[0] + fc * corners[1])
                 + fr * ((1 - fc) * corners[2] + fc * corners[3]))
        bad = ~inside | (corners == VOID).any(axis=0)
        return np.where(bad, np.nan, value)


def read_hgt(path: str | PathLike) -> SrtmTile:
    """Read an ``.hgt`` (or ``.hgt.zip``) tile; its corner comes from the file name, its
    size from its length."""
    path = Path(path)
    lat0, lon0 = parse_tile_name(path.name)
    try:
        raw = _zip_member(path) if path.suffix.lower() == ".zip" else path.read_bytes()
    except FileNotFoundError:
        raise InputError("no such SRTM tile", path=path) from None
    sizes = {2 * s * s: s for s in SAMPLES_BY_ARCSEC.values()}
    if len(raw) not in sizes:
        raise InputError(f"{len(raw)} bytes is neither an SRTM3 ({2 * 1201 ** 2}) nor an "
                         f"SRTM1 ({2 * 3601 ** 2}) tile", path=path)
    s = sizes[len(raw)]
    elevation = np.frombuffer(raw, dtype=">i2").reshape(s, s).astype(np.int16)
    return SrtmTile(lat0, lon0, elevation)


def _zip_member(path: Path) -> bytes:
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            names = [n for n in zf.namelist() if n.lower().endswith(".hgt")]
            if len(names) != 1:
                raise InputError(f"a zipped tile holds one .hgt, this one {len(names)}", path=path)
            return zf.read(names[0])
    except zipfile.BadZipFile:
        raise InputError("not a zip file", path=path) from None


def write_hgt(folder: str | PathLike, tile: SrtmTile, *, zipped: bool = False) -> Path:
    """Write ``tile`` as ``folder/<name>.hgt`` (big-endian int16), or ``<name>.hgt.zip``
    holding it; returns the path."""
    import zipfile

    s = tile.samples
    if tile.elevation_m.shape != (s, s) or s not in SAMPLES_BY_ARCSEC.values():
        raise ValueError(f"an SRTM tile is 1201x1201 or 3601x3601, not {tile.elevation_m.shape}")
    name = tile_name(tile.lat0_deg + 0.5, tile.lon0_deg + 0.5)
    data = np.asarray(tile.elevation_m, dtype=">i2").tobytes()
    if not zipped:
        path = Path(folder) / name
        path.write_bytes(data)
        return path
    path = Path(folder) / f"{name}.zip"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        info = zipfile.ZipInfo(name, date_time=(2000, 2, 11, 0, 0, 0))  # fixed: reproducible
        info.compress_type = zipfile.ZIP_DEFLATED
        zf.writestr(info, data)
    return path


def tile_from_function(lat0_deg: int, lon0_deg: int, elevation_fn, *, arcsec: int = 3,
                       rows_per_block: int = 200) -> SrtmTile:
    """A tile sampled from ``elevation_fn(lat_deg, lon_deg) -> m`` at its grid, rounded to
    whole metres as SRTM stores them (values outside int16 are an error)."""
    s = SAMPLES_BY_ARCSEC[arcsec]
    out = np.empty((s, s), np.int16)
    lats, lons = SrtmTile(lat0_deg, lon0_deg, out).sample_grid()
    for r in range(0, s, rows_per_block):  # blocks bound the temporary float arrays
        la = lats[r:r + rows_per_block, None]
        z = np.rint(elevation_fn(np.broadcast_to(la, (la.shape[0], s)),
                                 np.broadcast_to(lons[None, :], (la.shape[0], s))))
        if np.any(z <= VOID) or np.any(z > 32767):
            raise ValueError("elevation outside the int16 range of SRTM")
        out[r:r + rows_per_block] = z
    return SrtmTile(lat0_deg, lon0_deg, out)


class Dem:
    """A digital elevation model made of the SRTM tiles in one folder (``--dem DIR``).

    Tiles are found by name (``N44E020.hgt``, ``N44E020.hgt.zip``, ``N44E020.SRTMGL1.hgt.zip``,
    in any case), read on first use and kept; 1 and 3 arc-second tiles may be mixed. A
    lookup picks each point's tile by its south-west corner (:func:`tile_name`), so a
    route that crosses a tile edge reads both tiles; a point on a shared edge is read from
    the tile whose interior it borders, which gives the same value (edge samples overlap).
    A point whose tile is not in the folder is an :class:`InputError` naming that tile;
    a void gives NaN (``elevation_at`` returns them, callers count them).
    """

    def __init__(self, folder: str | PathLike) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError("no such folder of SRTM tiles (--dem)", path=self.folder)
        self.files: dict[tuple[int, int], Path] = {}
        for path in sorted(self.folder.iterdir()):
            if _NAME.match(path.name) and path.is_file():
                # an unzipped tile beside its zip is the same tile: the first one sorted wins
                self.files.setdefault(parse_tile_name(path.name), path)
        self._tiles: dict[tuple[int, int], SrtmTile] = {}

    def tile(self, lat0_deg: int, lon0_deg: int) -> SrtmTile:
        """The tile with this south-west corner (read once)."""
        key = (int(lat0_deg), int(lon0_deg))
        if key not in self._tiles:
            if key not in self.files:
                need = tile_name(key[0] + 0.5, key[1] + 0.5)
                have = ", ".join(p.name for p in self.files.values()) or "no tiles"
                raise InputError(f"the route needs SRTM tile {need} (or {need}.zip), which is "
                                 f"not in this folder (it has {have})", path=self.folder)
            self._tiles[key] = read_hgt(self.files[key])
        return self._tiles[key]

    def tiles_needed(self, lat_deg, lon_deg) -> list[str]:
        """Names of the tiles the finite points fall in."""
        lat, lon = _finite_points(lat_deg, lon_deg)
        keys = sorted(set(zip(np.floor(lat).astype(int).tolist(), np.floor(lon).astype(int).tolist())))
        return [tile_name(a + 0.5, b + 0.5) for a, b in keys]

    def elevation_at(self, lat_deg, lon_deg) -> np.ndarray:
        """Bilinear elevation, m, at each point; NaN where a position is NaN or next to a void."""
        lat = np.asarray(lat_deg, dtype=float)
        lon = np.asarray(lon_deg, dtype=float)
        out = np.full(np.broadcast(lat, lon).shape, np.nan)
        lat, lon = np.broadcast_arrays(lat, lon)
        ok = np.isfinite(lat) & np.isfinite(lon)
        klat = np.floor(np.where(ok, lat, 0)).astype(int)
        klon = np.floor(np.where(ok, lon, 0)).astype(int)
        for a, b in sorted(set(zip(klat[ok].tolist(), klon[ok].tolist()))):
            sel = ok & (klat == a) & (klon == b)
            out[sel] = self.tile(a, b).elevation_at(lat[sel], lon[sel])
        return out


    # -- smoothed lookups ---------------------------------------------------------------
    def samples_per_degree(self, lat_deg, lon_deg) -> int:
        """Sample spacing of the tiles the points need (1200 or 3600 per degree); tiles of
        mixed resolution are an error (resample them to one first)."""
        lat, lon = _finite_points(lat_deg, lon_deg)
        keys = set(zip(np.floor(lat).astype(int).tolist(), np.floor(lon).astype(int).tolist()))
        sizes = {self.tile(a, b).samples - 1 for a, b in keys}
        if len(sizes) != 1:
            raise InputError(f"the route's tiles mix resolutions ({sorted(sizes)} samples per "
                             "degree): give tiles of one resolution", path=self.folder)
        return sizes.pop()

    def block(self, i0: int, i1: int, j0: int, j1: int, n: int) -> np.ndarray:
        """Samples at global indices i = lat·n (south → north) in [i0, i1), j = lon·n in
        [j0, j1), float, NaN at voids and where no tile is in the folder."""
        out = np.full((i1 - i0, j1 - j0), np.nan)
        for a in range(math.floor(i0 / n), math.floor((i1 - 1) / n) + 1):
            for b in range(math.floor(j0 / n), math.floor((j1 - 1) / n) + 1):
                if (a, b) not in self.files:
                    continue
                z = self.tile(a, b).elevation_m
                ia, ib = max(i0, a * n), min(i1, (a + 1) * n + 1)
                ja, jb = max(j0, b * n), min(j1, (b + 1) * n + 1)
                rows = n - (np.arange(ia, ib) - a * n)      # row 0 is the north edge
                sub = z[np.ix_(rows, np.arange(ja, jb) - b * n)].astype(float)
                out[ia - i0:ib - i0, ja - j0:jb - j0] = np.where(sub == VOID, np.nan, sub)
        return out

    def smoothed_elevation_at(self, lat_deg, lon_deg, noise_m: float, *,
                              block: int = 128, margin: int = 8) -> np.ndarray:
        """Elevation, m, from a bicubic smoothing spline of the DEM samples around the points
        (FITPACK ``regrid``: Σ residual² ≤ s with s = samples × ``noise_m``², Dierckx,
        "Curve and Surface Fitting with Splines", 1993, §5), NaN where the bilinear lookup
        is NaN (voids are filled from their nearest sample for the fit only).

        ``noise_m`` is the DEM's own noise: at least the 1/√12 m quantisation of SRTM's
        whole-metre samples. Interpolating the rounded samples (bilinear or bicubic) turns
        that rounding into a grade noise of ~0.5 % at 3″ spacing; the smoothing spline
        removes it where the terrain is smoother than the sample spacing. The area is fitted
        in blocks of ``block`` samples with ``margin`` samples of overlap. ``noise_m`` = 0
        gives the plain bilinear lookup.
        """
        from scipy.interpolate import RectBivariateSpline
        from scipy.ndimage import distance_transform_edt

        plain = self.elevation_at(lat_deg, lon_deg)
        if noise_m <= 0:
            return plain
        lat, lon = np.broadcast_arrays(np.asarray(lat_deg, float), np.asarray(lon_deg, float))
        ok = np.isfinite(plain)
        out = np.full(plain.shape, np.nan)
        if not ok.any():
            return out
        n = self.samples_per_degree(lat[ok], lon[ok])
        fi, fj = lat * n, lon * n
        ki = np.floor(np.where(ok, fi, 0) / block).astype(np.int64)
        kj = np.floor(np.where(ok, fj, 0) / block).astype(np.int64)
        for bi, bj in sorted(set(zip(ki[ok].tolist(), kj[ok].tolist()))):
            sel = ok & (ki == bi) & (kj == bj)
            i0, j0 = bi * block - margin, bj * block - margin
            z = self.block(i0, i0 + block + 2 * margin + 1, j0, j0 + block + 2 * margin + 1, n)
            void = ~np.isfinite(z)
            if void.all():
                continue
            if void.any():
                idx = distance_transform_edt(void, return_distances=False, return_indices=True)
                z = z[tuple(idx)]
            ii = np.arange(z.shape[0]) + i0
            jj = np.arange(z.shape[1]) + j0
            spline = RectBivariateSpline(ii, jj, z, kx=3, ky=3, s=z.size * noise_m ** 2)
            out[sel] = spline.ev(fi[sel], fj[sel])
        return out


def _finite_points(lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray]:
    lat, lon = np.broadcast_arrays(np.asarray(lat_deg, float), np.asarray(lon_deg, float))
    ok = np.isfinite(lat) & np.isfinite(lon)
    return lat[ok], lon[ok]

