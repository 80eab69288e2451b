"""Whether a team is ready to be activated, judged from its vehicles' status answers.

Like an autopilot's pre-arm checks: before the operator starts a mission, every vehicle of it
must follow one coordinator's term and be counted in it (a vehicle outside the term holds
its own auction, or none), and the team should have traded to a settled allocation while
holding (SPEC 2.2: off-line planning before activation). The first is required, the second
is waited for: a market still trading is activated on its current allocation, with a note.
Pure: the caller asks, this module judges (the ground station, `ecops-sitl fly` and the
integration harness judge alike).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Readiness:
    problems: tuple[str, ...]  # what keeps the team from being formed (empty: formed)
    converged: bool  # the coordinator's market has settled its allocation
    coordinator: str | None = None

    @property
    def formed(self) -> bool:
        return not self.problems

    @property
    def ready(self) -> bool:
        return self.formed and self.converged

    def summary(self) -> str:
        if self.problems:
            return "; ".join(self.problems)
        return "formed, market converged" if self.converged else "formed, market still trading"


def _names(vs: Iterable[str]) -> str:
    return ", ".join(sorted(vs))


def judge(states: Mapping[str, Mapping[str, Any]], want: Iterable[str]) -> Readiness:
    """`states`: vehicle id -> its status `state` (those that answered); `want`: the vehicles
    of the mission."""
    want = set(want)
    problems: list[str] = []
    silent = want - set(states)
    if silent:
        problems.append(f"no answer from {_names(silent)}")
    heard = {v: states[v] for v in sorted(want & set(states))}
    if not heard:
        return Readiness(tuple(problems), False)
    leaderless = sorted(v for v, s in heard.items() if s.get("coordinator") is None)
    if leaderless:
        problems.append(f"{_names(leaderless)} follow no coordinator yet")
    terms = {(s["coordinator"], s.get("epoch")) for v, s in heard.items() if v not in leaderless}
    if len(terms) > 1:
        problems.append("vehicles follow different coordinators: " + ", ".join(
            f"{v} -> {s.get('coordinator')} (epoch {s.get('epoch')})" for v, s in heard.items()))
        return Readiness(tuple(problems), False)
    if not terms:
        return Readiness(tuple(problems), False)
    ((coordinator, _),) = terms
    term = _term(heard.get(str(coordinator)) or next(iter(heard.values())))
    outside = sorted(v for v, s in heard.items() if not _term(s).get("listed"))
    if outside:
        problems.append(f"{_names(outside)} not yet counted in {coordinator}'s term")
    members = set(term.get("members") or ())
    missing = want - members - set(outside) - silent
    if missing:
        problems.append(f"{coordinator}'s term does not count {_names(missing)} yet")
    return Readiness(tuple(problems), bool(term.get("converged")), str(coordinator))


def _term(state: Mapping[str, Any]) -> Mapping[str, Any]:
    term = state.get("term")
    return term if isinstance(term, Mapping) else {}


__all__ = ["Readiness", "judge"]
