"""Scenario TOML (SPEC 5.2) -> validated `ecops.mission.Mission`, and back to TOML text.

`parse_scenario` takes the text (reading the file is the caller's job: `ecops` does no I/O) and
either returns a fully built, validated `Mission` or raises one `ScenarioError` naming the
source, the dotted key, the offending value and the problem, on a single line. Nothing is
half-built: the mission only exists once every check has passed.

Geometry is checked in the mission's local metric frame (origin at home), with shapely, so
areas and clearances are in metres and nothing depends on how lat/lon degrees are scaled.
`docs/scenario-format.md` documents every key.

| module | what |
|---|---|
| `reader.py` | `Reader` (every check, so every error names source and key), `ScenarioError` |
| `parse.py` | `parse_scenario`, `mission_from_document`; `[safety]` and the layers |
| `world.py` | polygons; a target against the field and no-fly areas (`target_from_document`) |
| `events.py` | `[[events]]`: `EVENT_KINDS` and their checks |
| `soft_checks.py` | `scenario_warnings`: valid, but probably not what the author meant |
| `writing.py` | `mission_to_document`, `dump_scenario` |
"""

from ecops.limits import MAX_FIELD_EXTENT_M
from ecops.scenario.events import EVENT_KINDS, EventKind
from ecops.scenario.parse import (
    DEFAULT_START_ALT_M,
    MAX_BANK_DEG,
    MAX_VEHICLES,
    MIN_HOLD_HEIGHT_M,
    layer_notes,
    mission_from_document,
    parse_scenario,
)
from ecops.scenario.reader import MISSING, ScenarioError
from ecops.scenario.soft_checks import scenario_warnings
from ecops.scenario.world import target_from_document
from ecops.scenario.writing import dump_scenario, mission_to_document

__all__ = [
    "DEFAULT_START_ALT_M",
    "EVENT_KINDS",
    "MAX_BANK_DEG",
    "MAX_FIELD_EXTENT_M",
    "MAX_VEHICLES",
    "MIN_HOLD_HEIGHT_M",
    "MISSING",
    "EventKind",
    "ScenarioError",
    "dump_scenario",
    "layer_notes",
    "mission_from_document",
    "mission_to_document",
    "parse_scenario",
    "scenario_warnings",
    "target_from_document",
]
