"""Local metric frame around the mission origin (WGS-84 lat/lon <-> north/east metres).

Planning works in metres; positions enter and leave the system as lat/lon. Arrays of local
positions are shaped (..., 2) with columns [north_m, east_m]; headings are compass headings in
radians (0 = north, pi/2 = east), so velocity = speed * [cos(h), sin(h)].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from pyproj import Transformer

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class GeoPoint:
    lat: float
    lon: float
    alt_m: float = 0.0


@dataclass(frozen=True)
class LocalFrame:
    """Azimuthal equidistant projection centred on `origin` (metre-accurate over a field)."""

    origin: GeoPoint
    _fwd: Transformer = field(init=False, repr=False, compare=False)
    _inv: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        proj = (
            f"+proj=aeqd +lat_0={self.origin.lat!r} +lon_0={self.origin.lon!r} "
            "+datum=WGS84 +units=m +no_defs"
        )
        object.__setattr__(self, "_fwd", Transformer.from_crs("EPSG:4326", proj, always_xy=True))
        object.__setattr__(self, "_inv", Transformer.from_crs(proj, "EPSG:4326", always_xy=True))

    def to_local(self, lat: npt.ArrayLike, lon: npt.ArrayLike) -> FloatArray:
        """lat/lon degrees -> (..., 2) array of [north_m, east_m]."""
        east, north = self._fwd.transform(np.asarray(lon, float), np.asarray(lat, float))
        return np.stack([np.asarray(north, float), np.asarray(east, float)], axis=-1)

    def to_geo(self, ne: npt.ArrayLike) -> FloatArray:
        """(..., 2) array of [north_m, east_m] -> (..., 2) array of [lat, lon] degrees."""
        arr = np.asarray(ne, float)
        lon, lat = self._inv.transform(arr[..., 1], arr[..., 0])
        return np.stack([np.asarray(lat, float), np.asarray(lon, float)], axis=-1)

    def point(self, p: GeoPoint) -> FloatArray:
        return self.to_local(p.lat, p.lon)
