"""Fuzzing the companion's config loader (issue 8, malformed config): mutated lines and
documents of a full config either load or raise `ConfigError` with one line naming the
source — never another exception (the daemon turns ConfigError into exit 78)."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import CompanionConfig, ConfigError, parse_config
from tests.unit.fuzz_strategies import (
    FUZZ_EXAMPLES,
    HOSTILE_TOML_VALUES,
    mutated_document,
    mutated_toml,
)

FULL = """\
[vehicle]
id = "uav1"
team = "alpha"
altitude_m = 120.0
scenario = "SCENARIO"

[mavlink]
url = "udpin://127.0.0.1:14601"
system_id = 1
component_id = 191
connect_timeout_s = 30.0
command_timeout_s = 5.0
upload_timeout_s = 10.0
acceptance_radius_m = 30.0

[zenoh]
listen = ["tcp/0.0.0.0:7447"]
connect = ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
lease_s = 3.0

[security]
key_file = "/etc/ecops/team.key"

[runtime]
speedup = 1.0
log_level = "info"
state_dir = "/var/lib/ecops-companion/uav1"
watchdog_s = 10.0

[timing]
coordination_hz = 10.0
offline_planning_hz = 5.0
waypoint_hz = 1.0
recommit_ticks = 40
standard_waypoints = 24
commit_horizon_s = 30.0
near_waypoint_m = 40.0
planning_cpu_fraction = 0.35
"""
FULL = FULL.replace("SCENARIO", str(Path(__file__).resolve().parents[2] / "scenarios"
                                    / "paper-fig11.toml"))
MINIMAL = """\
[vehicle]
id = "uav2"
team = "alpha"

[mavlink]
url = "serial:///dev/ttyAMA0:921600"
system_id = 2
"""
TEXTS = [FULL, MINIMAL]
DOCS = [tomllib.loads(t) for t in TEXTS]

FUZZ = settings(max_examples=max(30, FUZZ_EXAMPLES), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def loads_or_config_error(text: str) -> str:
    try:
        cfg = parse_config(text, "fuzz.toml", env={})
    except ConfigError as exc:
        message = str(exc)
        assert message.startswith("fuzz.toml"), message
        assert "\n" not in message, message
        return "rejected"
    except Exception as exc:  # the finding this harness exists for
        raise AssertionError(f"parse_config raised {type(exc).__name__}: {exc!r}") from exc
    assert isinstance(cfg, CompanionConfig)
    # every path it gives is one the OS can be asked about (a NUL made os.stat, mkdir and
    # open raise ValueError: a traceback at --check, issue 13)
    for path in _paths_of(cfg):
        assert "\x00" not in str(path), path
    return "ok"


def _paths_of(node: Any) -> list[Path]:
    if isinstance(node, Path):
        return [node]
    if dataclasses.is_dataclass(node) and not isinstance(node, type):
        return [p for f in dataclasses.fields(node) for p in _paths_of(getattr(node, f.name))]
    if isinstance(node, dict):
        return [p for v in node.values() for p in _paths_of(v)]
    return []


def test_the_seed_configs_load() -> None:
    assert [loads_or_config_error(t) for t in TEXTS] == ["ok", "ok"]


@FUZZ
@given(mutated_toml(TEXTS))
def test_mutated_config_files(text: str) -> None:
    loads_or_config_error(text)


@FUZZ
@given(mutated_document(DOCS))
def test_mutated_config_documents(doc: dict[str, Any]) -> None:
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):
        return  # not expressible in TOML: no file can hold it
    loads_or_config_error(text)


@FUZZ
@given(st.text(max_size=300))
def test_random_text(text: str) -> None:
    assert loads_or_config_error(text) == "rejected"


@pytest.mark.parametrize("value", HOSTILE_TOML_VALUES, ids=range(len(HOSTILE_TOML_VALUES)))
def test_hostile_values_in_every_key(value: str) -> None:
    """Each hostile value in place of every key of the full config: one line naming the file,
    never RecursionError (nesting >= 3000), ValueError (> 4300 digits) or OverflowError."""
    lines = FULL.splitlines()
    for i, line in enumerate(lines):
        if "=" in line:
            key = line.split("=", 1)[0]
            loads_or_config_error("\n".join([*lines[:i], f"{key}= {value}", *lines[i + 1:]]))


@pytest.mark.parametrize("key", ["scenario", "key_file", "state_dir"])
def test_a_nul_in_a_path_is_named_not_raised(key: str) -> None:
    """`state_dir = "/tmp/a\\u0000b"` (legal TOML) passed the parser and then raised
    ValueError ('embedded null byte') in --check; so did scenario, key_file and the TLS files."""
    lines = [f'{key} = "/tmp/a\\u0000b"' if line.startswith(f"{key} =") else line
             for line in FULL.splitlines()]
    with pytest.raises(ConfigError, match=f"{key} = '/tmp/a\\\\x00b': a path cannot hold a NUL"):
        parse_config("\n".join(lines), "fuzz.toml", env={})


def test_control_characters_in_keys_and_values_stay_on_one_line() -> None:
    for text in (FULL.replace("[vehicle]", '[vehicle]\n"a\\nb" = 1', 1),
                 FULL.replace('team = "alpha"', 'team = "al\\npha"', 1),
                 FULL + "\n" + "x" * 300_000):
        assert loads_or_config_error(text) == "rejected"
