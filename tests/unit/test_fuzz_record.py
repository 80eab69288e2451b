"""Fuzzing the run-record reader (issue 13, malformed records): a real run directory (tlogs in
the SITL's format, scenario, summary.json) with its files cut, flipped, replaced by junk or by
JSON of the wrong shape is either judged or refused with one `RecordError` line naming the
file, never another exception; and a judged record without evidence (no track, no upload) is
never a pass.

`ECOPS_FUZZ_EXAMPLES` raises the budget (see tests/unit/fuzz_strategies.py).
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from groundstation.record import RecordError, _latest_plans, plan_problem, read_jsonl, read_plans
from groundstation.report import report
from tests.unit.fuzz_strategies import FUZZ_EXAMPLES, deep_list, mutated_toml
from tests.unit.test_record import fig11_run

FUZZ = settings(max_examples=max(25, FUZZ_EXAMPLES // 4), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])

# Any JSON value, including the shapes that broke the reader: wrong types, huge integers,
# NaN (json takes it; it once came through `run` into `report --json`), deep nesting, keys
# with control characters (they once split the one-line error).
json_values: st.SearchStrategy[Any] = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12)
    | st.sampled_from([10**400, -(10**30), math.nan, math.inf, deep_list(80), "uav1", []]),
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.sampled_from(["run", "vehicles", "uav1", "uav2", "activation_sim_s",
                                       "mission_time_s", "wall_s", "speedup", "t", "vehicle",
                                       "waypoints", "a\nb", "\r", "uav1\n"])
                      | st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)


@pytest.fixture(scope="module")
def base_run() -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as d:
        _, run = fig11_run(Path(d))
        yield run


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


@st.composite
def mutations(draw: st.DrawFn) -> list[tuple[str, Any]]:
    """1-3 edits of the record: (what, how)."""
    out = []
    for _ in range(draw(st.integers(1, 3))):
        target = draw(st.sampled_from(["uav1.tlog", "uav2.tlog", "summary.json",
                                       "scenario.toml"]))
        if target.endswith(".tlog"):
            op = draw(st.sampled_from(["cut", "flip", "append", "junk", "empty", "dir",
                                       "delete"]))
            out.append((target, (op, draw(st.integers(0, 2**32)), draw(st.binary(max_size=64)))))
        elif target == "summary.json":
            op = draw(st.sampled_from(["value", "replace", "bytes"]))
            out.append((target, (op, draw(st.integers(0, 2**32)), draw(json_values),
                                 draw(st.binary(max_size=64)))))
        else:
            out.append((target, draw(mutated_toml([(Path(__file__).resolve().parents[2]
                                                    / "scenarios/paper-fig11.toml").read_text()]))))
    return out


def _apply(run: Path, what: str, how: Any) -> None:
    path = run / what
    if what.endswith(".tlog"):
        op, n, junk = how
        if path.is_dir() or not path.exists():
            return
        data = bytearray(path.read_bytes())
        if op == "cut":
            data = data[: n % (len(data) + 1)]
        elif op == "flip" and data:
            for k in range(8):
                data[(n + 977 * k) % len(data)] ^= 0xFF
        elif op == "append":
            data += junk
        elif op == "junk":
            data = bytearray(junk)
        elif op == "empty":
            data = bytearray()
        if op == "dir":
            path.unlink()
            path.mkdir()
        elif op == "delete":
            path.unlink()
        else:
            path.write_bytes(bytes(data))
    elif what == "summary.json":
        op, n, value, junk = how
        if op == "bytes":
            path.write_bytes(junk)
            return
        if op == "replace":
            path.write_text(json.dumps(value))
            return
        try:
            doc = json.loads(path.read_bytes())
        except ValueError:  # an earlier edit left no JSON there
            doc = {}
        paths = _paths(doc)
        where = paths[n % len(paths)]
        if not where:
            doc = value
        else:
            parent = doc
            for step in where[:-1]:
                parent = parent[step]
            parent[where[-1]] = value
        path.write_text(json.dumps(doc))
    else:
        path.write_text(how)


@FUZZ
@given(edits=mutations())
def test_a_mangled_record_is_judged_or_refused_in_one_line(base_run: Path,
                                                           edits: list[tuple[str, Any]]) -> None:
    with tempfile.TemporaryDirectory() as d:
        run = Path(d) / "run"
        shutil.copytree(base_run, run)
        for what, how in edits:
            _apply(run, what, how)
        try:
            summary, _ = report(run, pictures=False)
        except RecordError as exc:
            message = str(exc)
            assert message and "\n" not in message, message
            return
        except Exception as exc:  # the finding this harness exists for
            raise AssertionError(f"report raised {type(exc).__name__}: {exc!r}") from exc
        json.dumps(summary, allow_nan=False)  # what `report --json` prints
        team = summary["team"]
        assert isinstance(team["verdict"], str)
        for vid, v in summary["vehicles"].items():
            if v["uploads"] == 0 or v["max_alt_m"] is None:  # no evidence: never a pass
                assert team["verdict"] != "ok" and team["all_uploads_four_item"] is False, vid


@FUZZ
@given(lines=st.lists(st.one_of(json_values.map(json.dumps), st.binary(max_size=40),
                                st.text(max_size=40)), max_size=6))
def test_jsonl_and_plans_are_read_or_refused_in_one_line(lines: list[Any]) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "plans.jsonl"
        path.write_bytes(b"\n".join(x if isinstance(x, bytes) else
                                    x.encode("utf-8", "surrogatepass") for x in lines))
        for reader in (read_jsonl, read_plans):
            try:
                got = reader(path)
            except RecordError as exc:
                assert str(exc) and "\n" not in str(exc), str(exc)
                continue
            assert all(isinstance(x, dict) for x in got)
        try:
            plans = read_plans(path)
        except RecordError:
            return
        latest = _latest_plans(plans, 1e9)
        assert all(a.ndim == 2 and a.shape[1] == 2 and np.isfinite(a).all()
                   for a in latest.values())


@FUZZ
@given(plan=st.dictionaries(st.sampled_from(["vehicle", "t", "waypoints"]), json_values,
                            max_size=3)
       | st.fixed_dictionaries({"vehicle": st.text(max_size=5), "t": json_values,
                                "waypoints": st.lists(st.lists(json_values, max_size=3),
                                                      max_size=3)}))
def test_a_plan_that_passes_the_check_can_be_drawn(plan: dict[str, Any]) -> None:
    if plan_problem(plan) is None:
        pts = np.asarray(plan["waypoints"], float).reshape(-1, 2)
        assert np.isfinite(pts).all() and float(plan["t"]) == float(plan["t"])
    assert list(_latest_plans([plan], math.inf)) in ([], [plan.get("vehicle")])
