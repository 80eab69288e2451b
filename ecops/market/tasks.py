"""Conversions between the mission's `Target` and the wire's `TaskSpec`."""

from __future__ import annotations

from ecops.geo import GeoPoint
from ecops.market.messages import TaskSpec
from ecops.mission import Target


def spec_of(target: Target) -> TaskSpec:
    return TaskSpec(
        id=target.id,
        lat=target.position.lat,
        lon=target.position.lon,
        north_m=float(target.position_ne[0]),
        east_m=float(target.position_ne[1]),
        reward=float(target.reward),
        window_s=target.window_s,
        velocity_mps=target.velocity_mps,
    )


def target_of(spec: TaskSpec) -> Target:
    return Target(
        id=spec.id,
        position=GeoPoint(spec.lat, spec.lon),
        position_ne=(spec.north_m, spec.east_m),
        reward=spec.reward,
        window_s=spec.window_s,
        velocity_mps=spec.velocity_mps,
    )
