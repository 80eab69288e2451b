"""Build `Mission` objects directly (no scenario file): for planner tests and benchmarks."""

from __future__ import annotations

from collections.abc import Sequence

from ecops.geo import GeoPoint, LocalFrame
from ecops.mission import (
    DEFAULT_NO_FLY_MARGIN_M,
    NE,
    Mission,
    NoFlyZone,
    ObjectiveWeights,
    Target,
    Threat,
    VehicleSpec,
)

ORIGIN = GeoPoint(37.7405, -92.1402, 0.0)
FRAME = LocalFrame(ORIGIN)


def _geo(ne: NE) -> GeoPoint:
    lat, lon = FRAME.to_geo(ne)
    return GeoPoint(float(lat), float(lon))


def target(tid: str, ne: NE, reward: float = 100.0, window_s: tuple[float, float] | None = None,
           velocity_mps: NE = (0.0, 0.0), appears_at_s: float = 0.0) -> Target:
    return Target(tid, _geo(ne), ne, reward, window_s, velocity_mps, appears_at_s)


def no_fly(zid: str, polygon_ne: Sequence[NE]) -> NoFlyZone:
    return NoFlyZone(zid, tuple(_geo(p) for p in polygon_ne), tuple(polygon_ne))


def box(zid: str, n0: float, e0: float, n1: float, e1: float) -> NoFlyZone:
    return no_fly(zid, [(n0, e0), (n0, e1), (n1, e1), (n1, e0)])


def threat(tid: str, ne: NE, radius_m: float, sigma_m: float, lethality: float) -> Threat:
    return Threat(tid, _geo(ne), ne, radius_m, sigma_m, lethality)


def make_mission(
    *,
    field_ne: Sequence[NE] = ((-2000.0, -2000.0), (-2000.0, 2000.0), (2000.0, 2000.0),
                              (2000.0, -2000.0)),
    targets: Sequence[Target] = (),
    no_fly_zones: Sequence[NoFlyZone] = (),
    threats: Sequence[Threat] = (),
    start_ne: NE = (0.0, 0.0),
    speed_mps: float = 18.0,
    radius_m: float = 60.0,
    endurance_s: float = 3600.0,
    visit_radius_m: float = 50.0,
    weights: ObjectiveWeights = ObjectiveWeights(),  # noqa: B008
    n_vehicles: int = 1,
    no_fly_margin_m: float = DEFAULT_NO_FLY_MARGIN_M,
) -> Mission:
    vehicles = tuple(
        VehicleSpec(f"uav{i + 1}", i, _geo(start_ne), start_ne, speed_mps, radius_m, endurance_s)
        for i in range(n_vehicles)
    )
    return Mission(
        name="test",
        time_limit_s=3600.0,
        visit_radius_m=visit_radius_m,
        home=ORIGIN,
        frame=FRAME,
        field_polygon=tuple(_geo(p) for p in field_ne),
        field_ne=tuple(field_ne),
        objective=weights,
        vehicles=vehicles,
        targets=tuple(targets),
        no_fly=tuple(no_fly_zones),
        threats=tuple(threats),
        no_fly_margin_m=no_fly_margin_m,
    )


def paper_like(n_vehicles: int = 1) -> Mission:
    """The paper's case in local metres (SPEC 2.6 Fig. 11): a 2.2 x 1.7 km field, three targets,
    three no-fly areas, home at the origin and a vehicle starting near it."""
    return make_mission(
        field_ne=((-600.0, -900.0), (-600.0, 1300.0), (1050.0, 1300.0), (1050.0, -900.0)),
        targets=(
            target("t1", (720.0, -420.0)),
            target("t2", (300.0, 950.0)),
            target("t3", (850.0, 500.0)),
        ),
        no_fly_zones=(
            box("o1", 170.0, -260.0, 390.0, 20.0),
            box("o2", 450.0, 150.0, 650.0, 450.0),
            box("o3", -250.0, 500.0, 0.0, 800.0),
        ),
        start_ne=(60.0, 100.0),
        n_vehicles=n_vehicles,
    )
