"""`groundstation ...`: the operator's CLI (SPEC 5.1), talking to the team over zenoh.

Commands: `mission load SCENARIO`, `activate`, `target add ...`, `status`, `watch`,
`plan SCENARIO` (groundstation.plan), `report RUN_DIR`. See docs/groundstation.md.

Exit codes: 0 done (every vehicle acknowledged); 1 some vehicle did not answer in time or
refused (named on stderr); 2 bad command line or input (coordinates, ids, files) or the team
is unreachable. Errors are one line on stderr, never a traceback; a command that changes the
team is checked against every vehicle first, so it is applied to all of them or to none.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from companion.config import LEASE_RANGE_S
from groundstation.team import (
    EXIT_OK,
    EXIT_PARTIAL,
    EXIT_USAGE,
    READY_TIMEOUT_S,
    Answers,
    Team,
    TeamError,
)
from shared.argparsing import OneLineParser, write_error

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
DEFAULT_TEAM = "ecops"
_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")  # fullmatch: no "t1\n"


class UsageError(Exception):
    """Bad input found after parsing (files, cross-checks); exit 2."""


def _number(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return x


def _lat(text: str) -> float:
    x = _number(text)
    if not -90.0 <= x <= 90.0:
        raise argparse.ArgumentTypeError(f"latitude must be in [-90, 90], got {text!r}")
    return x


def _lon(text: str) -> float:
    x = _number(text)
    if not -180.0 <= x <= 180.0:
        raise argparse.ArgumentTypeError(f"longitude must be in [-180, 180], got {text!r}")
    return x


def _pair(text: str) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected two numbers A,B, got {text!r}")
    a, b = (_number(p) for p in parts)
    return a, b


def _ident(text: str) -> str:
    if not _ID_RE.fullmatch(text):
        raise argparse.ArgumentTypeError(
            f"bad id {text!r}: 1-64 letters, digits, '_', '-' or '.', starting with a letter or "
            "digit")
    return text


def _ids(text: str) -> list[str]:
    return [_ident(x.strip()) for x in text.split(",") if x.strip()]


def _positive(text: str) -> float:
    x = _number(text)
    if x <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return x


def _seconds(lo: float, hi: float, *, lo_open: bool = True) -> Callable[[str], float]:
    """An argparse type: seconds within (lo, hi] ([lo, hi] with lo_open=False). Beyond a
    bound a wait is no longer a wait (time.sleep overflows; zenoh cannot take the lease)."""
    def parse(text: str) -> float:
        x = _number(text)
        if x < lo or (lo_open and x <= lo) or x > hi:
            raise argparse.ArgumentTypeError(
                f"expected seconds in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {text!r}")
        return x

    parse.__name__ = "seconds"
    return parse


_WAIT_S = _seconds(0.0, 3600.0)


def _ready_timeout(text: str) -> float:
    x = _number(text)
    if not 0 <= x <= 3600:
        raise argparse.ArgumentTypeError(f"expected 0-3600 seconds, got {text!r}")
    return x


def _add_team_options(p: argparse.ArgumentParser) -> None:
    env_connect = [x for x in os.environ.get("ECOPS_CONNECT", "").split(",") if x.strip()]
    g = p.add_argument_group("team network")
    g.add_argument("--team", type=_ident, default=os.environ.get("ECOPS_TEAM", DEFAULT_TEAM),
                   help="team name, the zenoh key space ecops/TEAM/... (env ECOPS_TEAM; "
                        f"default {DEFAULT_TEAM})")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint of a vehicle, repeatable (env ECOPS_CONNECT, "
                        f"comma-separated; default {DEFAULT_CONNECT})")
    g.add_argument("--timeout", type=_WAIT_S, default=5.0, metavar="S",
                   help="wall seconds to wait for the vehicles' answers (at most 3600, "
                        "default 5)")
    g.add_argument("--lease-s", type=_seconds(*LEASE_RANGE_S, lo_open=False), default=3.0,
                   metavar="S", help="zenoh lease, as in the daemons' [zenoh] lease_s "
                                     "(0.5-60, default 3)")
    g.add_argument("--key-file", type=Path, default=None, metavar="FILE",
                   help="the team key that signs commands (env ECOPS_KEY_FILE, else the "
                        "systemd credential ecops-team-key; without one, commands go unsigned "
                        "and an authenticated team refuses them)")
    p.set_defaults(_env_connect=env_connect)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="groundstation", description="ECoPS ground station: the operator's "
                     "CLI for a team of companion daemons (docs/groundstation.md).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=OneLineParser)

    mission = sub.add_parser("mission", help="mission load SCENARIO: send a mission to the team")
    msub = mission.add_subparsers(dest="action", required=True, metavar="ACTION",
                                  parser_class=OneLineParser)
    load = msub.add_parser("load", help="send field, home, targets, obstacles and weights of "
                           "SCENARIO to every vehicle of it")
    load.add_argument("scenario", type=Path, metavar="SCENARIO")
    load.add_argument("--without-popups", action="store_true",
                      help="leave out targets with appears_at_s > 0 (the team learns of them "
                           "from `target add`)")
    _add_team_options(load)

    act = sub.add_parser("activate", help="start the mission; exit 0 once every vehicle acked")
    act.add_argument("--vehicles", type=_ids, default=None, metavar="ID,ID",
                     help="who must acknowledge (default: every vehicle of --scenario, else "
                          "every vehicle seen)")
    act.add_argument("--scenario", type=Path, default=None,
                     help="take the vehicle list from this scenario file")
    act.add_argument("--ready-timeout-s", type=_ready_timeout, default=READY_TIMEOUT_S,
                     metavar="S", help="wait this long (wall) for every vehicle to be counted "
                     "in one coordinator's term and the market to converge (default "
                     f"{READY_TIMEOUT_S:g})")
    act.add_argument("--force", action="store_true",
                     help="activate even if the team has not formed in that time")
    _add_team_options(act)

    target = sub.add_parser("target", help="target add ...: inject a pop-up target")
    tsub = target.add_subparsers(dest="action", required=True, metavar="ACTION",
                                 parser_class=OneLineParser)
    add = tsub.add_parser("add", help="tell the team of a new target")
    add.add_argument("--id", type=_ident, required=True)
    add.add_argument("--lat", type=_lat, required=True)
    add.add_argument("--lon", type=_lon, required=True)
    add.add_argument("--reward", type=_number, default=100.0)
    add.add_argument("--window", type=_pair, default=None, metavar="START_S,END_S",
                     help="when visiting counts, mission seconds from activation")
    add.add_argument("--velocity", type=_pair, default=None, metavar="NORTH_MPS,EAST_MPS",
                     help="a moving target's constant velocity")
    add.add_argument("--scenario", type=Path, default=None,
                     help="check the target against this mission's field and no-fly areas")
    add.add_argument("--vehicles", type=_ids, default=None, metavar="ID,ID")
    _add_team_options(add)

    status = sub.add_parser("status", help="one table of the team's state")
    status.add_argument("--json", action="store_true", help="one JSON object instead")
    status.add_argument("--vehicles", type=_ids, default=None, metavar="ID,ID",
                        help="who should answer (default: every vehicle seen)")
    _add_team_options(status)

    watch = sub.add_parser("watch", help="the status table, live, and a live map picture")
    watch.add_argument("--scenario", type=Path, default=None,
                       help="the mission (needed for the map)")
    watch.add_argument("--map", type=Path, default=None, metavar="PATH",
                       help="write a map picture (.png or .svg) here while running "
                            "(needs --scenario)")
    watch.add_argument("--map-every", type=_WAIT_S, default=5.0, metavar="S",
                       help="wall seconds between map refreshes (default 5)")
    watch.add_argument("--interval", type=_WAIT_S, default=1.0, metavar="S",
                       help="wall seconds between table refreshes (default 1)")
    watch.add_argument("--duration", type=_positive, default=None, metavar="S",
                       help="stop after this many wall seconds (default: until Ctrl-C)")
    watch.add_argument("--vehicles", type=_ids, default=None, metavar="ID,ID")
    _add_team_options(watch)

    plan = sub.add_parser("plan", help="preview the allocation and routes in memory "
                          "(plan SCENARIO --json)", add_help=False)
    plan.add_argument("args", nargs=argparse.REMAINDER)

    rep = sub.add_parser("report", help="pictures and a summary from a run record")
    rep.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    rep.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="write the pictures here (default RUN_DIR)")
    rep.add_argument("--json", action="store_true", help="print the judged summary as JSON")
    rep.add_argument("--no-pictures", action="store_true")
    return parser


# --- helpers ---------------------------------------------------------------------------------


def _err(message: str) -> None:
    write_error("groundstation", message)


def _out(text: str) -> None:
    sys.stdout.write(text + "\n")


def _console() -> Any:
    from rich.console import Console

    # Piped output (scripts, logs) gets the whole table, not an 80-column squeeze.
    return Console(width=None if sys.stdout.isatty() else 200)


def _connect(ns: argparse.Namespace) -> list[str]:
    from companion.config import _check_endpoint

    eps = ns.connect or ns._env_connect or [DEFAULT_CONNECT]
    for ep in eps:
        problem = _check_endpoint(ep)
        if problem:
            raise UsageError(f"--connect {ep!r}: {problem}")
    return list(eps)


def _key(ns: argparse.Namespace) -> Any:
    """The team key: --key-file, $ECOPS_KEY_FILE, the systemd credential, or none."""
    from companion.security import KEY_CREDENTIAL, KeyFileError, credential_path, read_key

    path = ns.key_file
    option = "--key-file"
    if path is None and os.environ.get("ECOPS_KEY_FILE"):
        path, option = Path(os.environ["ECOPS_KEY_FILE"]), "ECOPS_KEY_FILE"
    if path is None:
        cred = credential_path(KEY_CREDENTIAL, os.environ)
        if cred is None or not cred.exists():
            return None
        path, option = cred, "credential"
    try:
        return read_key(path)
    except KeyFileError as exc:
        raise UsageError(f"{option}: {exc}") from None


def _team(ns: argparse.Namespace) -> Team:
    return Team(ns.team, _connect(ns), lease_s=ns.lease_s, timeout_s=ns.timeout, key=_key(ns))


def _read_mission(path: Path) -> tuple[Any, str]:
    from ecops.scenario import ScenarioError
    from shared.files import read_scenario

    try:
        return read_scenario(path)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None


def without_popups(mission: Any) -> str:
    """The scenario text with pop-up targets left out (the team must not know them yet)."""
    from ecops.scenario import dump_scenario, mission_to_document

    doc = mission_to_document(mission)
    doc["targets"] = [t for t in doc["targets"] if not t.get("appears_at_s")]
    if not doc["targets"]:
        raise UsageError(f"{mission.source}: targets: every target is a pop-up; a mission "
                         "needs at least one known target")
    return dump_scenario(doc)


def _settle(answers: Answers, what: str) -> int:
    """Report each vehicle's answer; exit 0 only if everyone acknowledged genuinely (a refused
    answer — unsigned, forged, another vehicle's, a replay — is no acknowledgement)."""
    from groundstation.team import reasons_text

    refused = answers.refused()
    for vid, why in sorted(refused.items()):
        _err(f"{vid} refused {what}: {why}")
    silent = [v for v in answers.missing if v not in answers.forged]
    for vid in sorted(set(answers.missing) - set(silent)):
        reasons = answers.forged[vid]
        _err(f"no genuine answer to {what} from {vid}: refused {sum(reasons.values())} "
             f"answers claiming to be it ({reasons_text(reasons)})")
    if silent:
        _err(f"no answer to {what} from {', '.join(silent)}")
    if refused or answers.missing:
        return EXIT_PARTIAL
    return EXIT_OK


# --- commands --------------------------------------------------------------------------------


def cmd_mission_load(ns: argparse.Namespace) -> int:
    mission, text = _read_mission(ns.scenario)
    if ns.without_popups:
        text = without_popups(mission)
    vehicles = [v.id for v in mission.vehicles]
    _print_notes(mission)
    with _team(ns) as team:
        answers = team.load_mission(text, vehicles)
    rc = _settle(answers, f"mission {mission.name}")
    if rc == EXIT_OK:
        _out(f"mission {mission.name} loaded on {', '.join(sorted(answers.replies))}")
    return rc


def _print_notes(mission: Any) -> None:
    """What the operator should know about a valid scenario: the soft warnings and which
    vehicles were given another altitude layer than they asked for (stderr, one line each)."""
    from ecops.scenario import layer_notes, scenario_warnings

    for line in (*layer_notes(mission), *scenario_warnings(mission)):
        sys.stderr.write(f"groundstation: note: {line}\n")


def _expected(ns: argparse.Namespace) -> list[str]:
    if ns.vehicles:
        if getattr(ns, "scenario", None) is not None:
            mission, _ = _read_mission(ns.scenario)
            known = {v.id for v in mission.vehicles}
            unknown = sorted(set(ns.vehicles) - known)
            if unknown:
                raise UsageError(f"--vehicles: {', '.join(unknown)} not in {ns.scenario}")
        return list(ns.vehicles)
    if getattr(ns, "scenario", None) is not None:
        mission, _ = _read_mission(ns.scenario)
        return [v.id for v in mission.vehicles]
    return []


def cmd_activate(ns: argparse.Namespace) -> int:
    want = _expected(ns)
    with _team(ns) as team:
        vehicles = sorted(team.expected(want))
        answers = team.activate(vehicles, ready_timeout_s=ns.ready_timeout_s, force=ns.force)
        for line in team.notes:
            sys.stderr.write(f"groundstation: note: {line}\n")
    rc = _settle(answers, "activate")
    if rc == EXIT_OK:
        _out(f"activated: {', '.join(sorted(answers.replies))} acknowledged")
    return rc


def target_body(ns: argparse.Namespace) -> dict[str, Any]:
    from ecops.limits import SCENARIO_RANGES, target_speed_problem

    # A scenario's bounds (ecops.limits), checked here too: with or without --scenario, a
    # value every daemon would refuse is named before the team is asked.
    body: dict[str, Any] = {"id": ns.id, "lat": ns.lat, "lon": ns.lon, "reward": ns.reward}
    problem = SCENARIO_RANGES["targets.reward"].problem(ns.reward)
    if problem:
        raise UsageError(f"--reward {ns.reward:g}: {problem}")
    if ns.window is not None:
        a, b = ns.window
        if not 0 <= a <= b:
            raise UsageError(f"--window {a:g},{b:g}: need 0 <= START_S <= END_S")
        problem = SCENARIO_RANGES["targets.window_s[]"].problem(b)
        if problem:
            raise UsageError(f"--window {a:g},{b:g}: END_S {problem}")
        body["window_s"] = [a, b]
    if ns.velocity is not None:
        problem = target_speed_problem(ns.velocity)
        if problem:
            raise UsageError(f"--velocity {ns.velocity[0]:g},{ns.velocity[1]:g}: {problem}")
        body["velocity_mps"] = list(ns.velocity)
    if ns.scenario is not None:
        from ecops.scenario import ScenarioError, target_from_document

        mission, _ = _read_mission(ns.scenario)
        try:
            target_from_document(mission, body, "target add", "target")
        except ScenarioError as exc:
            raise UsageError(str(exc)) from None
    return body


def cmd_target_add(ns: argparse.Namespace) -> int:
    body = target_body(ns)
    want = _expected(ns)
    with _team(ns) as team:
        vehicles = sorted(team.expected(want))
        answers = team.add_target(body, vehicles)
    rc = _settle(answers, f"target {ns.id}")
    if rc == EXIT_OK:
        known = sorted(v for v, r in answers.replies.items() if r.get("known"))
        note = f" (already known to {', '.join(known)})" if known else ""
        _out(f"target {ns.id} added on {', '.join(sorted(answers.replies))}{note}")
    return rc


def cmd_status(ns: argparse.Namespace) -> int:
    from groundstation.status import groundstation_note, status_document, status_table

    with _team(ns) as team:
        states, missing = team.states(ns.vehicles or ())
        here = {"sender": team.guard.sender, "authenticated": team.guard.authenticated,
                "rejected": team.rejected()}
    if ns.json:
        _out(json.dumps(status_document(ns.team, states, missing, groundstation=here),
                        sort_keys=False))
    else:
        _console().print(status_table(ns.team, states, missing,
                                      note=groundstation_note(here)))
    if missing:
        _err(f"no answer from {', '.join(missing)}")
        return EXIT_PARTIAL
    return EXIT_OK


def cmd_watch(ns: argparse.Namespace) -> int:
    from groundstation.watch import watch

    mission = None
    if ns.map is not None and ns.scenario is None:
        raise UsageError("--map needs --scenario (the map is drawn on the mission)")
    if ns.scenario is not None:
        mission, _ = _read_mission(ns.scenario)
    if ns.map is not None and ns.map.suffix.lower() not in (".png", ".svg", ".pdf"):
        raise UsageError(f"--map {ns.map}: expected a .png, .svg or .pdf file name")
    with _team(ns) as team:
        return watch(team, mission=mission, map_path=ns.map, map_every_s=ns.map_every,
                     interval_s=ns.interval, duration_s=ns.duration,
                     vehicles=ns.vehicles or ())


def cmd_plan(ns: argparse.Namespace) -> int:
    from groundstation import plan as plan_module

    return int(plan_module.main(list(ns.args), started_s=getattr(ns, "started_s", None)) or 0)


def cmd_report(ns: argparse.Namespace) -> int:
    from groundstation.record import RecordError
    from groundstation.report import detail_table, report, summary_table, vehicle_table

    try:
        summary, paths = report(ns.run_dir, ns.out, pictures=not ns.no_pictures)
    except RecordError as exc:
        raise UsageError(str(exc)) from None
    if ns.json:
        _out(json.dumps(summary, indent=2))
        return _separation_rc(summary)
    con = _console()
    con.print(summary_table([summary], title=f"run {ns.run_dir}"))
    con.print(detail_table(summary))
    con.print(vehicle_table(summary))
    for p in paths:
        _out(f"picture: {p}")
    return _separation_rc(summary)


EXIT_SEPARATION_LOST = 1  # the run failed: two aircraft lost separation (as ecops-sitl fly)


def _separation_rc(summary: dict[str, Any]) -> int:
    """A run in which two aircraft lost separation fails: one line naming the worst pair."""
    from groundstation.record import separation_text

    line = separation_text(summary["team"])
    if line is None:
        return EXIT_OK
    _err(line)
    return EXIT_SEPARATION_LOST


def main(argv: Sequence[str] | None = None) -> int:
    # Run as the command, `plan --budget-s` counts the process's start-up too.
    started_s = None
    if argv is None:
        from groundstation.plan import process_age_s

        started_s = time.monotonic() - process_age_s()
    argv = list(sys.argv[1:] if argv is None else argv)
    # What the ground station refuses (answers, states) it counts and reports in its own
    # output (stderr lines, the status caption); the library's per-refusal log lines would
    # garble that output (and the live table of `watch`).
    quiet = logging.getLogger("companion")
    if not quiet.handlers:
        quiet.addHandler(logging.NullHandler())
    if argv[:1] == ["plan"]:  # its options belong to groundstation.plan, passed through as is
        return cmd_plan(argparse.Namespace(args=argv[1:], started_s=started_s))
    ns = build_parser().parse_args(argv)
    handlers = {
        ("mission", "load"): cmd_mission_load,
        ("activate", None): cmd_activate,
        ("target", "add"): cmd_target_add,
        ("status", None): cmd_status,
        ("watch", None): cmd_watch,
        ("plan", None): cmd_plan,
        ("report", None): cmd_report,
    }
    handler = handlers[(ns.command, getattr(ns, "action", None))]
    try:
        return handler(ns)
    except UsageError as exc:
        _err(str(exc))
        return EXIT_USAGE
    except TeamError as exc:
        _err(str(exc))
        return exc.code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
