"""The ground station's side of the team's zenoh key space (docs/companion.md).

`Team` is one zenoh client session (peer mode, explicit endpoints, same lease as the daemons)
and the acknowledged operations the operator needs: find who is there, load a mission, activate,
add a pop-up target, read each vehicle's state. Every operation that changes the team checks
first that every expected vehicle answers and can take it, so a command is either applied to the
whole team or to none of it (`TeamError` names who is missing and why).

Answers come from `ecops/<team>/cmd/<vehicle>` (`companion.network.query`): with the team key
only an answer signed by the vehicle its key names, for this very request (its nonce), counts;
anything else is refused, counted (`Team.rejected`) and never taken for an acknowledgement.
Who the team is: the vehicles named (`--vehicles`, the scenario), else the vehicles that
answered genuinely and the rosters of the missions they fly. Presence tokens are not asked:
they cannot be signed, so anyone can declare hundreds.
"""

from __future__ import annotations

import json
import secrets
import time
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from companion.config import ZenohConfig
from companion.network import Reply, key, open_client, query
from companion.security import Guard, wall_ms
from ecops.market.auth import BAD_SIGNATURE, TeamKey
from groundstation.readiness import Readiness, judge

EXIT_OK = 0
EXIT_PARTIAL = 1  # some vehicles did not answer or refused
EXIT_USAGE = 2  # bad input, unknown id, unreachable team
READY_TIMEOUT_S = 30.0  # wall seconds `activate` waits for the team to form and settle
READY_POLL_S = 0.2
SETTLE_S = 1.0  # wall seconds a fresh session waits for peers when nobody is named
MAX_NAMED = 64  # vehicle names whose refused answers are told apart; the rest are lumped


class TeamError(Exception):
    """A command the team could not take; one line for the operator and the exit status."""

    def __init__(self, message: str, code: int = EXIT_USAGE) -> None:
        super().__init__(message)
        self.code = code


@dataclass
class Answers:
    """Each vehicle's genuine answer to one command, who gave none (`missing`, also those
    whose only answers were refused), and the reasons of the refused answers per vehicle."""

    replies: dict[str, dict[str, Any]] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    forged: dict[str, Counter[str]] = field(default_factory=dict)

    def refused(self) -> dict[str, str]:
        return {v: str(r.get("error", "refused")) for v, r in self.replies.items()
                if not r.get("ok")}


def _names(ids: Iterable[str]) -> str:
    return ", ".join(sorted(ids))


def reasons_text(reasons: Mapping[str, int]) -> str:
    """`unsigned 3, bad_signature 1`: commonest first."""
    return ", ".join(f"{r} {n}" for r, n in sorted(reasons.items(), key=lambda kv: (-kv[1],
                                                                                  kv[0])))


def rosters(states: Mapping[str, Mapping[str, Any]]) -> set[str]:
    """The vehicles of the missions the (genuinely answering) vehicles fly."""
    out: set[str] = set()
    for st in states.values():
        out |= {str(v) for v in st.get("roster") or ()}
    return out


class Team:
    """A zenoh client of team `team`, dialling `connect` endpoints."""

    def __init__(self, team: str, connect: Sequence[str], *, lease_s: float = 3.0,
                 timeout_s: float = 5.0, key: TeamKey | None = None,
                 zenoh: ZenohConfig | None = None) -> None:
        self.team = team
        self.connect = tuple(connect)
        self.timeout_s = timeout_s
        self._cfg = zenoh or ZenohConfig(connect=self.connect, lease_s=lease_s)
        # Commands are signed with the team key (if given) as a sender of their own: one per
        # ground-station process, so two of them never share a replay window.
        self.guard = Guard(key, f"gs-{secrets.token_hex(4)}", wall_ms())
        self.refused_by: dict[str, Counter[str]] = {}  # claimed vehicle -> refused answers
        self.session: Any = None
        self.activate_sent_at: float | None = None  # time.monotonic() of the last activation
        self.readiness: Readiness | None = None  # judged by the last activation
        self.notes: list[str] = []  # what the operator should know of what was done
        self._opened_at = 0.0

    def __enter__(self) -> Team:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        self._opened_at = time.monotonic()
        try:
            self.session = open_client(self._cfg)
        except Exception as exc:  # zenoh raises its own ZError for bad endpoints
            raise TeamError(f"cannot open a zenoh session to {', '.join(self.connect)}: "
                            f"{exc}") from None

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None

    def _query(self, vehicle: str, body: dict[str, Any], timeout_s: float) -> list[Reply]:
        replies = query(self.session, self.team, vehicle, body, guard=self.guard,
                        timeout_s=timeout_s)
        for r in replies:
            if r.refused is not None:
                # (`r.vehicle` is a plain id or "?": see `read_answer`)
                name = r.vehicle if (r.vehicle in self.refused_by
                                     or len(self.refused_by) < MAX_NAMED) else "..."
                self.refused_by.setdefault(name, Counter())[r.refused] += 1
        return replies

    def ask_all(self, body: dict[str, Any], *, timeout_s: float | None = None
                ) -> dict[str, dict[str, Any]]:
        """One `get` on cmd/*: vehicle id -> its genuine answer."""
        out: dict[str, dict[str, Any]] = {}
        for r in self._query("*", body, self.timeout_s if timeout_s is None else timeout_s):
            if r.answer is not None:
                out.setdefault(r.vehicle, r.answer)
        return out

    def ask_each(self, vehicles: Iterable[str], body: dict[str, Any], *,
                 timeout_s: float | None = None) -> Answers:
        """Send `body` to each vehicle in turn; collect the genuine answers, note who gave none
        and what was refused."""
        result = Answers()
        wait = self.timeout_s if timeout_s is None else timeout_s
        for vid in sorted(set(vehicles)):
            replies = self._query(vid, body, wait)
            genuine = [r.answer for r in replies if r.answer is not None and r.vehicle == vid]
            refused = Counter(r.refused for r in replies if r.refused is not None)
            if refused:
                result.forged[vid] = refused
            if genuine:
                result.replies[vid] = genuine[0]
            else:
                result.missing.append(vid)
        return result

    def rejected(self) -> dict[str, Any]:
        """What this ground station refused (answers, and what `watch` reads), by reason."""
        return self.guard.counts()

    def refusal_note(self, vehicles: Iterable[str]) -> str:
        """` (refused 3 answers claiming to be uav2: unsigned 3)`, or '' if none were."""
        parts = []
        for vid in sorted(set(vehicles)):
            reasons = self.refused_by.get(vid)
            if reasons:
                parts.append(f"refused {sum(reasons.values())} answers claiming to be {vid}: "
                             f"{reasons_text(reasons)}")
        return f" ({'; '.join(parts)})" if parts else ""

    def discover(self, expected: Iterable[str] = ()) -> dict[str, dict[str, Any]]:
        """Ask every vehicle for its state until the expected ones have answered or time is up.

        Returns vehicle id -> state, from genuine answers only. With nobody named, the team is
        whoever answers and the rosters of the missions they fly. Raises `TeamError` when no
        vehicle answered genuinely: exit 2 when nobody answered at all, 1 when answers came
        and were refused (named, with the reasons). A freshly opened session needs a moment to
        meet its peers, hence the retries.
        """
        want = set(expected)
        guess = not want
        states: dict[str, dict[str, Any]] = {}
        start = time.monotonic()
        deadline = start + self.timeout_s
        while True:
            left = deadline - time.monotonic()
            for vid, r in self.ask_all({"cmd": "status"}, timeout_s=max(0.5, min(1.5, left))
                                       ).items():
                if r.get("ok") and isinstance(r.get("state"), dict):
                    states[vid] = r["state"]
            if guess:
                # Peers are dialled one by one after the session opens (gossip); give them a
                # moment to show up before deciding who the team is.
                want |= rosters(states)
                settled = time.monotonic() - start >= min(SETTLE_S, self.timeout_s / 2)
            else:
                settled = True
            if states and want <= set(states) and settled:
                return states
            if time.monotonic() >= deadline:
                break
            time.sleep(0.2)
        if not states:
            if self.refused_by:
                total = sum(sum(c.values()) for c in self.refused_by.values())
                reasons: Counter[str] = Counter()
                for c in self.refused_by.values():
                    reasons.update(c)
                hint = ""
                if self.guard.authenticated and reasons.get(BAD_SIGNATURE):
                    assert self.guard.key is not None
                    hint = ("; is --key-file the team's key (fingerprint "
                            f"{self.guard.key.fingerprint})?")
                raise TeamError(f"team {self.team!r}: no genuine answer within "
                                f"{self.timeout_s:g} s; refused {total} answers claiming to be "
                                f"{_names(self.refused_by)} ({reasons_text(reasons)}){hint}",
                                EXIT_PARTIAL)
            raise TeamError(f"team {self.team!r} unreachable: no vehicle answered within "
                            f"{self.timeout_s:g} s via {', '.join(self.connect)}")
        return states

    def expected(self, given: Iterable[str] = ()) -> set[str]:
        """Who should answer: the given ids, else every vehicle that answered genuinely and
        the rosters of the missions they fly."""
        want = set(given)
        if want:
            return want
        states = self.discover()
        return set(states) | rosters(states)

    # --- operations --------------------------------------------------------------------------

    def _require(self, states: dict[str, dict[str, Any]], want: set[str]) -> None:
        missing = want - set(states)
        if missing:
            raise TeamError(f"no answer from {_names(missing)} within {self.timeout_s:g} s"
                            f"{self.refusal_note(missing)}; nothing was changed", EXIT_PARTIAL)

    def load_mission(self, text: str, vehicles: Sequence[str]) -> Answers:
        """Send the scenario to every vehicle of it; refuse before sending if one is
        missing or already flying a mission."""
        want = set(vehicles)
        states = self.discover(want)
        self._require(states, want)
        active = sorted(v for v in want if states[v].get("active"))
        if active:
            raise TeamError(f"{_names(active)} already flying a mission (restart the daemon "
                            "to load another); nothing was changed", EXIT_PARTIAL)
        # discover() stops once the scenario's vehicles answered; once the session has had a
        # moment to meet every peer, ask who else answers (genuinely: a stranger's presence
        # token or forged answer must not block a mission).
        time.sleep(max(0.0, self._opened_at + min(SETTLE_S, self.timeout_s / 2)
                       - time.monotonic()))
        others = self.ask_all({"cmd": "status"}, timeout_s=min(1.5, self.timeout_s))
        strangers = sorted((set(states) | set(others)) - want)
        if strangers:
            raise TeamError(f"{_names(strangers)} answered but are not vehicles of this "
                            "scenario; nothing was changed")
        answers = self.ask_each(want, {"cmd": "mission_load", "scenario": text})
        return answers

    def activate(self, vehicles: Iterable[str], *, ready_timeout_s: float = READY_TIMEOUT_S,
                 force: bool = False) -> Answers:
        """Activate `vehicles` once the team is ready (`groundstation.readiness`): refused,
        with what is missing, when it has not formed within `ready_timeout_s` (unless
        `force`); a market still trading then is activated as it stands (`self.notes` says
        so)."""
        want = set(vehicles)
        states = self.discover(want)
        self._require(states, want)
        no_mission = sorted(v for v in want if not states[v].get("mission"))
        if no_mission:
            raise TeamError(f"{_names(no_mission)} have no mission loaded (run "
                            "`groundstation mission load SCENARIO` first); nothing was changed",
                            EXIT_PARTIAL)
        names = {str(states[v]["mission"]) for v in want}
        if len(names) > 1:
            raise TeamError("vehicles have different missions loaded: " + ", ".join(
                f"{v}={states[v]['mission']}" for v in sorted(want)) + "; nothing was changed",
                EXIT_PARTIAL)
        self.readiness = self.wait_ready(want, states, ready_timeout_s)
        if not self.readiness.formed:
            if not force:
                raise TeamError(f"team not formed after {ready_timeout_s:g} s: "
                                f"{self.readiness.summary()}; nothing was changed "
                                "(--force activates it as it is)", EXIT_PARTIAL)
            self.notes.append(f"activating a team that has not formed "
                              f"({self.readiness.summary()}): --force")
        elif not self.readiness.converged:
            self.notes.append(f"the market had not converged after {ready_timeout_s:g} s: "
                              "activating on the allocation as it stands")
        self.activate_sent_at = time.monotonic()
        return self.ask_each(want, {"cmd": "activate"})

    def wait_ready(self, want: set[str], states: dict[str, dict[str, Any]],
                   timeout_s: float) -> Readiness:
        """Ask until the team is formed and its market converged, or `timeout_s` passed."""
        end = time.monotonic() + timeout_s
        while True:
            verdict = judge(states, want)
            if verdict.ready or time.monotonic() >= end:
                return verdict
            time.sleep(READY_POLL_S)
            fresh = self.ask_all({"cmd": "status"}, timeout_s=min(1.5, self.timeout_s))
            states = {v: r["state"] for v, r in fresh.items()
                      if r.get("ok") and isinstance(r.get("state"), dict)}

    def add_target(self, target: dict[str, Any], vehicles: Iterable[str]) -> Answers:
        want = set(vehicles)
        states = self.discover(want)
        self._require(states, want)
        no_mission = sorted(v for v in want if not states[v].get("mission"))
        if no_mission:
            raise TeamError(f"{_names(no_mission)} have no mission loaded; nothing was changed",
                            EXIT_PARTIAL)
        return self.ask_each(want, {"cmd": "target_add", **target})

    def states(self, vehicles: Iterable[str] = ()) -> tuple[dict[str, dict[str, Any]], list[str]]:
        """Current state of each vehicle, and the expected ones that did not answer."""
        want = set(vehicles)
        states = self.discover(want)
        if not want:
            want = set(states) | rosters(states)
        missing = sorted(want - set(states))
        return states, missing

    def publish(self, what: str, name: str, payload: dict[str, Any]) -> None:
        """Put JSON on `ecops/<team>/<what>/<name>` (e.g. sensor reports of moving targets),
        signed with the team key when there is one."""
        channel = key(self.team, what, name)
        self.session.put(channel, self.guard.seal(channel, json.dumps(payload).encode()))
