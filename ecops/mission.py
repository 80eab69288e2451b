"""Mission model: the world one scenario describes, in lat/lon and in the local metric frame.

These frozen dataclasses are what every part of the system shares (planner, market, daemon,
SITL, ground station). They are built by `ecops.scenario.parse_scenario` from the scenario TOML
of SPEC 5.2, already validated. Coordinates are kept twice: as given (WGS-84) and in the
mission's `LocalFrame` ([north_m, east_m], origin at home) where planning happens. Tuples, not
arrays, so the objects stay hashable and comparable.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

from ecops.geo import GeoPoint, LocalFrame

if TYPE_CHECKING:  # ecops.separation imports this module (tracks -> waypoints -> mission)
    from ecops.separation.standard import SeparationStandard

NE = tuple[float, float]
"""A local position or vector: (north_m, east_m)."""

DEFAULT_MIN_HEIGHT_M = 30.0
"""`[safety] min_height_m` default: the lowest layer a vehicle is given, metres above home."""
DEFAULT_MAX_HEIGHT_M = 400.0
"""`[safety] max_height_m` default (raised to the highest requested start height above home
when one is higher): the highest layer, metres above home."""

DEFAULT_NO_FLY_MARGIN_M = 40.0
"""Clearance the planner keeps from no-fly areas and the field edge when a scenario names none.

An aircraft does not fly its plan exactly: waypoints are straight legs through a curved path,
the autopilot turns in before a waypoint and overshoots after a sharp turn (our SITL: 30-70 m
after a 90 degree turn at 30 degrees of bank), and GPS wanders. A plan that grazes a no-fly
area is flown through it; this much room keeps the flown track out.
"""


@dataclass(frozen=True)
class ObjectiveWeights:
    """Weights of eqs. (10)-(17), SPEC 2.4."""

    vehicle_value: float = 500.0  # alpha_V: cost of losing a vehicle
    fuel_value: float = 50.0  # alpha_Q: cost of burning all the fuel
    loss_scale: float = 1.0  # alpha_L in eq. (11)
    out_of_window_fraction: float = 0.0  # alpha_F outside a window, fraction of reward


@dataclass(frozen=True)
class VehicleSpec:
    id: str
    index: int  # position in the scenario; MAVLink system id = index + 1
    start: GeoPoint  # airborne, holding here at the start
    start_ne: NE
    cruise_speed_mps: float
    min_turn_radius_m: float
    endurance_s: float  # full fuel lasts this long at cruise

    @property
    def system_id(self) -> int:
        return self.index + 1


@dataclass(frozen=True)
class Target:
    id: str
    position: GeoPoint
    position_ne: NE  # where it is at t = 0 (activation)
    reward: float
    window_s: tuple[float, float] | None = None  # when visiting counts, from activation
    velocity_mps: NE = (0.0, 0.0)  # moving target: (north, east)
    appears_at_s: float = 0.0  # > 0: a pop-up, unknown to the team until then

    @property
    def is_popup(self) -> bool:
        return self.appears_at_s > 0.0

    def position_at(self, t_s: float) -> NE:
        """Predicted local position at time `t_s` after activation (constant velocity)."""
        return (
            self.position_ne[0] + self.velocity_mps[0] * t_s,
            self.position_ne[1] + self.velocity_mps[1] * t_s,
        )

    def observed(self, t_s: float, position_ne: NE, velocity_mps: NE, frame: LocalFrame) -> Target:
        """This target as a report taken at mission time `t_s` saw it: at `position_ne`, moving
        with `velocity_mps` (SPEC 2.4: reports update what is predicted). The prediction is
        re-anchored so that `position_at(t_s)` is the reported position; id, reward, window and
        `appears_at_s` are kept."""
        n0 = float(position_ne[0]) - float(velocity_mps[0]) * t_s
        e0 = float(position_ne[1]) - float(velocity_mps[1]) * t_s
        lat, lon = (float(x) for x in frame.to_geo((n0, e0)))
        return replace(self, position=GeoPoint(lat, lon), position_ne=(n0, e0),
                       velocity_mps=(float(velocity_mps[0]), float(velocity_mps[1])))


@dataclass(frozen=True)
class NoFlyZone:
    """Designated area: must never be entered (a hard constraint)."""

    id: str
    polygon: tuple[GeoPoint, ...]
    polygon_ne: tuple[NE, ...]


@dataclass(frozen=True)
class Threat:
    """Uncertain threat: lowers survival probability, may be crossed."""

    id: str
    center: GeoPoint
    center_ne: NE
    radius_m: float
    sigma_m: float  # 1-sigma uncertainty of the centre position
    lethality: float  # probability of loss when crossing the centre


@dataclass(frozen=True)
class Event:
    """A scripted simulation event (SPEC 5.2 `[[events]]`); the planner ignores these."""

    at_s: float
    kind: str
    vehicle: str | None = None
    duration_s: float | None = None
    params: Mapping[str, object] = field(default_factory=dict, hash=False, compare=False)


@dataclass(frozen=True)
class Mission:
    name: str
    time_limit_s: float
    visit_radius_m: float
    home: GeoPoint
    frame: LocalFrame  # origin at home
    field_polygon: tuple[GeoPoint, ...]
    field_ne: tuple[NE, ...]
    objective: ObjectiveWeights
    vehicles: tuple[VehicleSpec, ...]
    targets: tuple[Target, ...]
    no_fly: tuple[NoFlyZone, ...] = ()
    threats: tuple[Threat, ...] = ()
    events: tuple[Event, ...] = ()
    source: str = "<string>"  # file name the mission came from, for messages
    description: str = ""  # free text from the scenario's optional `description`
    no_fly_margin_m: float = DEFAULT_NO_FLY_MARGIN_M  # planned paths keep this far from no-fly
    # areas and inside the field edge by as much
    # `[safety]`: the separation standard (`safety`, the defaults of ecops.separation.standard)
    min_horizontal_separation_m: float = 100.0
    min_vertical_separation_m: float = 30.0
    min_height_m: float = DEFAULT_MIN_HEIGHT_M  # altitude limits of the layers, above home
    max_height_m: float = DEFAULT_MAX_HEIGHT_M
    layers_m: tuple[float, ...] = ()  # per vehicle (scenario order): the height above home it
    # holds, flies, returns and circles home at (`ecops.separation.assign_layers` at parse time;
    # empty for a Mission built by hand: then each vehicle's start height)

    @property
    def home_ne(self) -> NE:
        return (0.0, 0.0)

    @property
    def safety(self) -> SeparationStandard:
        """Two aircraft of this mission are in conflict when closer than both minima at once."""
        from ecops.separation.standard import SeparationStandard

        return SeparationStandard(self.min_horizontal_separation_m,
                                  self.min_vertical_separation_m)

    def layer_height_m(self, vehicle_id: str) -> float:
        """The vehicle's altitude layer: metres above home it holds, flies its missions,
        returns and circles home at (also its autopilot's RTL altitude)."""
        v = self.vehicle(vehicle_id)
        if len(self.layers_m) == len(self.vehicles):
            return self.layers_m[v.index]
        return max(self.min_height_m, v.start.alt_m - self.home.alt_m)

    def vehicle(self, vehicle_id: str) -> VehicleSpec:
        for v in self.vehicles:
            if v.id == vehicle_id:
                return v
        raise KeyError(vehicle_id)

    def target(self, target_id: str) -> Target:
        for t in self.targets:
            if t.id == target_id:
                return t
        raise KeyError(target_id)

    def known_targets(self, t_s: float) -> tuple[Target, ...]:
        """Targets the team knows about at time `t_s` (pop-ups appear at `appears_at_s`)."""
        return tuple(t for t in self.targets if t.appears_at_s <= t_s)
