"""Keeping the aircraft apart (SPEC 5.5 `[safety]`; docs/separation.md).

* `standard`: the separation standard (`SeparationStandard`, `in_conflict`).
* `layers`: one holding/cruise/return height per vehicle at mission load (`assign_layers`).
* `tracks`: predicted paths (`PeerTrack`, `TimedPath`, `LastMission`, `autopilot_path`).
* `kinematics`, `encounter`: exact conflict intervals and closest approach of two predictions.
* `penalty`: peers' committed plans as moving obstacles for the planner (`plan_separation`).
* `monitor`: the in-flight resolution rule (`SeparationMonitor`).

Pure and deterministic like the rest of `ecops`: time comes in as `now`.
"""

from ecops.separation.encounter import (
    CpaArrays,
    Encounter,
    closest_approach,
    merged_pieces,
    path_encounter,
)
from ecops.separation.layers import LayerAssignment, LayerError, assign_layers
from ecops.separation.monitor import (
    Action,
    AltitudeOffset,
    MonitorConfig,
    ResumeLayer,
    SeparationEvent,
    SeparationMonitor,
)
from ecops.separation.penalty import PlanSeparation, plan_separation
from ecops.separation.standard import (
    DEFAULT_HORIZONTAL_M,
    DEFAULT_VERTICAL_M,
    HORIZONTAL_KEY,
    VERTICAL_KEY,
    SeparationStandard,
    horizontal_problem,
    vertical_problem,
)
from ecops.separation.tracks import (
    Failsafe,
    Hold,
    LastMission,
    PeerTrack,
    TimedPath,
    autopilot_path,
)

__all__ = [
    "DEFAULT_HORIZONTAL_M",
    "DEFAULT_VERTICAL_M",
    "HORIZONTAL_KEY",
    "VERTICAL_KEY",
    "Action",
    "AltitudeOffset",
    "CpaArrays",
    "Encounter",
    "Failsafe",
    "Hold",
    "LastMission",
    "LayerAssignment",
    "LayerError",
    "MonitorConfig",
    "PeerTrack",
    "PlanSeparation",
    "ResumeLayer",
    "SeparationEvent",
    "SeparationMonitor",
    "SeparationStandard",
    "TimedPath",
    "assign_layers",
    "autopilot_path",
    "closest_approach",
    "horizontal_problem",
    "merged_pieces",
    "path_encounter",
    "plan_separation",
    "vertical_problem",
]
