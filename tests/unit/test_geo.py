"""The local frame (ecops.geo) in every hemisphere: north is north and east is east whatever
the signs of latitude and longitude, and the azimuthal equidistant projection keeps the
geodesic distance and azimuth from the origin (checked against pyproj's Geod, an independent
geodesic solver). The SITL's flat-earth frame agrees with it over a field."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from pyproj import Geod

from ecops.geo import GeoPoint, LocalFrame
from sitl.vehicle import LocalTangent

WGS84 = Geod(ellps="WGS84")
SITES = {
    "canberra": (-35.3632, 149.1652),
    "santiago": (-33.4556, -70.5472),
    "missouri": (37.7405, -92.1402),
    "tokyo": (35.68, 139.77),
    "null-island": (0.0, 0.0),
    "ushuaia": (-54.8, -68.3),
}


@pytest.mark.parametrize("site", sorted(SITES))
def test_north_is_north_and_east_is_east(site: str) -> None:
    lat, lon = SITES[site]
    f = LocalFrame(GeoPoint(lat, lon))
    assert np.allclose(f.to_local(lat, lon), (0.0, 0.0), atol=1e-6)
    n, e = f.to_local(lat + 0.01, lon)  # towards the north pole, from either side
    assert 1100.0 < n < 1120.0 and abs(e) < 1e-6
    n, e = f.to_local(lat, lon + 0.01)  # towards the east, west of Greenwich too
    assert e > 0 and abs(n) < 1.0
    n, e = f.to_local(lat - 0.01, lon - 0.01)
    assert n < 0 and e < 0


@pytest.mark.parametrize("site", sorted(SITES))
def test_the_sitl_frame_agrees_with_the_planners_over_a_field(site: str) -> None:
    lat, lon = SITES[site]
    f = LocalFrame(GeoPoint(lat, lon))
    sitl = LocalTangent(lat, lon)
    for n, e in ((2000.0, 0.0), (0.0, -2000.0), (-1500.0, 1500.0), (1200.0, 1800.0)):
        la, lo = f.to_geo((n, e))
        sn, se = sitl.to_ne(float(la), float(lo))
        assert math.hypot(sn - n, se - e) < 2.0, (n, e, sn, se)


@settings(max_examples=100, deadline=None)
@given(lat=st.floats(-80.0, 80.0), lon=st.floats(-180.0, 180.0),
       az=st.floats(-180.0, 180.0), dist=st.floats(1.0, 5000.0))
@example(lat=0.0, lon=1e-9, az=0.0, dist=1.0)  # an origin PROJ places 0.1 mm off
def test_distance_and_azimuth_from_the_origin_are_the_geodesic_ones(
        lat: float, lon: float, az: float, dist: float) -> None:
    f = LocalFrame(GeoPoint(lat, lon))
    lon2, lat2, _ = WGS84.fwd(lon, lat, az, dist)
    n, e = f.to_local(lat2, lon2)
    assert math.hypot(n, e) == pytest.approx(dist, abs=1e-3)
    got = math.degrees(math.atan2(e, n))
    # the bearing to within a millimetre across the track, as the distance is along it (PROJ
    # places the origin to about 1e-9 degree: 0.1 mm, 0.006 degree of bearing at 1 m)
    off_deg = (got - az + 180.0) % 360.0 - 180.0
    assert dist * abs(math.radians(off_deg)) < 1e-3
    back = f.to_geo((n, e))
    assert abs(back[0] - lat2) < 1e-9
    assert abs((back[1] - lon2 + 180.0) % 360.0 - 180.0) < 1e-9
