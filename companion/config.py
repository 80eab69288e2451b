"""The daemon's TOML configuration: frozen dataclasses, validated once at start-up.

A bad file, key or value raises `ConfigError` with one line naming the file, the key and the
value; the CLI turns it into exit code 78 (EX_CONFIG) so systemd does not restart-loop on it
(`RestartPreventExitStatus=78`). Unknown keys are errors: a typo must not silently fall back to
a default on an aircraft. See docs/companion.md for the reference.
"""

from __future__ import annotations

import errno
import ipaddress
import math
import os
import re
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from ecops.limits import MAX_HEIGHT_M
from ecops.toml_input import TomlInputError, loads
from shared.files import InputFileError, read_input_file, regular_file_problem

EX_CONFIG = 78
MAX_CONFIG_BYTES = 256 * 1024  # a full config is ~1 kB

LOG_LEVELS = ("debug", "info", "warning", "error")
# zenoh's lease, seconds: every node of a team uses the same (daemons and ground station)
LEASE_RANGE_S = (0.5, 60.0)
ONBOARD_COMPONENT_IDS = range(191, 195)  # MAV_COMP_ID_ONBOARD_COMPUTER .. 4

# Every pattern here is used with fullmatch: `^...$` with match() let "adv\n" through ($ also
# matches before a final newline), and \d would take non-ASCII digits.
_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}")
_MAVLINK_URL_RE = re.compile(
    r"(?P<udp>udpin|udpout|tcpin|tcpout)://(?P<host>[^:/\s]+):(?P<port>[0-9]{1,5})"
    r"|serial://(?P<dev>/[^:\s\x00-\x1f\x7f]+)(?::(?P<baud>[0-9]{1,7}))?"
)
_CREDENTIAL_RE = re.compile(r"[A-Za-z0-9_.-]{1,255}")
# zenoh endpoints: <protocol>/<address>[?<metadata>][#<config>], metadata and config being
# `key=value` pairs joined by ';'. The address is HOST:PORT for the IP protocols, a path for
# unix sockets.
ZENOH_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
ZENOH_PROTOCOLS = (*ZENOH_IP_PROTOCOLS, "unixsock-stream")
_ZENOH_ENDPOINT_RE = re.compile(
    r"(?P<proto>[a-z-]+)/(?P<address>[^?#\s]+)"
    r"(?:\?(?P<meta>[A-Za-z0-9_]+=[^;?#\s]*(?:;[A-Za-z0-9_]+=[^;?#\s]*)*))?"
    r"(?:#(?P<config>[A-Za-z0-9_]+=[^;?#\s]*(?:;[A-Za-z0-9_]+=[^;?#\s]*)*))?"
)
_HOST_PORT_RE = re.compile(r"(?:\[(?P<v6>[^\[\]]+)\]|(?P<host>[^:\[\]]+)):(?P<port>[0-9]{1,5})")
_HOST_LABEL_RE = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?")
_BAUDS = {9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000,
          1500000, 2000000, 3000000}


class ConfigError(ValueError):
    """A configuration problem, already formatted as one line for the operator (control
    characters of a hostile key or value are escaped, so it stays one line)."""

    def __init__(self, message: str) -> None:
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in message))


@dataclass(frozen=True)
class VehicleConfig:
    id: str
    team: str
    scenario: Path | None = None  # mission file to load at start; else the ground station sends it
    altitude_m: float | None = None  # cruise altitude above home; default: the scenario start's
    # Set the autopilot's RTL altitude (ArduPlane RTL_ALTITUDE / ALT_HOLD_RTL, PX4
    # RTL_RETURN_ALT) to this vehicle's altitude layer at mission load, and read it back.
    set_rtl_altitude: bool = True


@dataclass(frozen=True)
class MavlinkConfig:
    url: str
    system_id: int  # the vehicle's MAVLink system id; the companion uses it too
    component_id: int = 191  # onboard computer 1..4 = 191..194
    connect_timeout_s: float = 30.0
    command_timeout_s: float = 5.0
    upload_timeout_s: float = 10.0
    acceptance_radius_m: float = 30.0


@dataclass(frozen=True)
class ZenohConfig:
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_s: float = 3.0  # transport/link/tx/lease: a silent peer is seen gone after this
    # scouting/gossip/enabled. Off (with each vehicle dialling only the ones before it in the
    # roster) keeps one TCP link per pair, so a cut-off peer is seen gone after one lease on
    # both sides (docs/reliability.md); on, a partial `connect` list still forms a mesh.
    gossip: bool = True
    open_timeout_ms: int | None = None  # transport/unicast/open_timeout (zenoh: 10000)
    connect_retry_ms: int | None = None  # connect/retry, a flat period (zenoh: 1000 -> 4000)
    # Mutual TLS on the links (tls/ endpoints), under the message signatures: confidentiality,
    # and strangers get no session at all (so cannot even declare a liveliness token).
    tls_root_ca: Path | None = None  # the team CA that signed every member's certificate
    tls_certificate: Path | None = None  # this node's certificate (PEM), for both directions
    tls_private_key: Path | None = None  # and its key


DEFAULT_KEY_CREDENTIAL = "ecops-team-key"


@dataclass(frozen=True)
class SecurityConfig:
    """Where the team key comes from (companion.security loads it; never logged).

    `authenticate = false` is the only way to run without a key: an unauthenticated team is an
    explicit choice, never a fallback."""

    authenticate: bool = True
    key_file: Path | None = None  # else the systemd credential `key_credential`
    key_credential: str = DEFAULT_KEY_CREDENTIAL  # in $CREDENTIALS_DIRECTORY (LoadCredential=)
    command_max_age_s: float = 60.0  # operator commands older (or newer) than this: refused
    market_max_age_s: float = 300.0  # market frames this far from this clock: refused (0: off)


@dataclass(frozen=True)
class RuntimeConfig:
    speedup: float = 1.0  # sim seconds per wall second; 1 on real aircraft
    log_level: str = "info"
    state_dir: Path = Path("/var/lib/ecops-companion")
    watchdog_s: float | None = None  # None: take it from systemd's WATCHDOG_USEC


@dataclass(frozen=True)
class TimingConfig:
    """Behaviour periods and waypoint-generation constants (SPEC 2.1, 2.2), in sim time."""

    coordination_hz: float = 10.0
    offline_planning_hz: float = 5.0
    waypoint_hz: float = 1.0
    recommit_ticks: int = 40
    standard_waypoints: int = 24  # waypoints across the field's diagonal
    commit_horizon_s: float = 50.0  # flight time committed ahead (> the 40 s re-commit period)
    near_waypoint_m: float = 40.0  # "near the next waypoint": advance Current
    planning_cpu_fraction: float = 0.35  # share of each planning tick's wall time for the planner


@dataclass(frozen=True)
class CompanionConfig:
    vehicle: VehicleConfig
    mavlink: MavlinkConfig
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)
    source: str = "<string>"


T = TypeVar("T")


class _Section:
    """Typed, tracked access to one TOML table, so leftovers can be reported as unknown."""

    def __init__(self, source: str, prefix: str, table: Mapping[str, Any]) -> None:
        self.source = source
        self.prefix = prefix
        self.table = dict(table)
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def fail(self, name: str, value: object, problem: str) -> ConfigError:
        return ConfigError(f"{self.source}: {self.key(name)} = {_show(value)}: {problem}")

    def get(
        self, name: str, kind: type[T] | tuple[type, ...], default: T | None = None,
        *, required: bool = False,
    ) -> T | None:
        self.used.add(name)
        if name not in self.table:
            if required:
                raise ConfigError(f"{self.source}: {self.key(name)}: required key is missing")
            return default
        value = self.table[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        # bool is an int in Python; never accept true/false for a number.
        if isinstance(value, bool) and bool not in kinds:
            raise self.fail(name, value, f"expected {_kind_name(kinds)}")
        if not isinstance(value, kinds):
            raise self.fail(name, value, f"expected {_kind_name(kinds)}")
        if float in kinds and isinstance(value, int):
            value = float(value)
        return value  # type: ignore[no-any-return]

    def number(
        self, name: str, default: float | None, *, lo: float | None = None,
        hi: float | None = None, lo_open: bool = False, required: bool = False,
    ) -> float | None:
        value = self.get(name, (int, float), default, required=required)
        if value is None:
            return None
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(name, value, "expected a finite number")
        if lo is not None and (x < lo or (lo_open and x <= lo)):
            raise self.fail(name, value, f"must be {'>' if lo_open else '>='} {lo:g}")
        if hi is not None and x > hi:
            raise self.fail(name, value, f"must be <= {hi:g}")
        return x

    def integer(
        self, name: str, default: int | None, *, allowed: range, required: bool = False
    ) -> int | None:
        value = self.get(name, int, default, required=required)
        if value is None:
            return None
        if value not in allowed:
            raise self.fail(name, value, f"must be in {allowed.start}..{allowed.stop - 1}")
        return int(value)

    def string(
        self, name: str, default: str | None = None, *, check: Callable[[str], str | None]
        | None = None, required: bool = False,
    ) -> str | None:
        value = self.get(name, str, default, required=required)
        if value is not None and check is not None:
            problem = check(value)
            if problem:
                raise self.fail(name, value, problem)
        return value

    def strings(self, name: str, check: Callable[[str], str | None]) -> tuple[str, ...]:
        value = self.get(name, list, [])
        assert value is not None
        for item in value:
            if not isinstance(item, str):
                raise self.fail(name, value, "expected a list of strings")
            problem = check(item)
            if problem:
                raise self.fail(name, item, problem)
        if len(set(value)) != len(value):
            raise self.fail(name, value, "duplicate endpoints")
        return tuple(value)

    def table_of(self, name: str) -> _Section:
        self.used.add(name)
        value = self.table.get(name, {})
        if not isinstance(value, dict):
            raise self.fail(name, value, "expected a table")
        return _Section(self.source, self.key(name), value)

    def finish(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise ConfigError(f"{self.source}: {self.key(unknown[0])}: unknown key")


def _show(value: object) -> str:
    try:
        text = repr(value)
    except (ValueError, RecursionError):  # a huge int, a deeply nested list
        return f"<{type(value).__name__}>"
    return text if len(text) <= 160 else text[:157] + "..."  # room for a file path


def _kind_name(kinds: tuple[type, ...]) -> str:
    names = {int: "an integer", float: "a number", str: "a string", list: "a list",
             bool: "true or false", dict: "a table"}
    if set(kinds) == {int, float}:
        return "a number"
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _check_id(value: str) -> str | None:
    if _ID_RE.fullmatch(value):
        return None
    return "expected 1-32 letters, digits, '-' or '_' (it is used in zenoh keys and unit names)"


def host_problem(host: str) -> str | None:
    """Why `host` is neither an IPv4 address nor a DNS name (RFC 1123), or None."""
    if re.fullmatch(r"[0-9.]+", host):  # looks like an address: must be one
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            return f"{host!r} is not an IPv4 address"
        return None
    labels = host.removesuffix(".").split(".")
    if len(host) > 253 or not all(_HOST_LABEL_RE.fullmatch(x) for x in labels):
        return f"{host!r} is not a host name or IPv4 address"
    return None


def check_mavlink_url(value: str) -> str | None:
    m = _MAVLINK_URL_RE.fullmatch(value)
    if not m:
        return ("expected udpin://HOST:PORT, udpout://HOST:PORT, tcpin://HOST:PORT, "
                "tcpout://HOST:PORT or serial:///dev/DEVICE:BAUD")
    if m.group("port") is not None and not 0 < int(m.group("port")) < 65536:
        return "port must be in 1..65535"
    if m.group("host") is not None:
        problem = host_problem(m.group("host"))
        if problem:
            return problem
    if m.group("baud") is not None and int(m.group("baud")) not in _BAUDS:
        return f"unsupported baud rate {m.group('baud')}"
    return None


def check_zenoh_endpoint(value: str, *, listen: bool = False) -> str | None:
    """Why `value` is not a zenoh endpoint we use (None: it is one). What zenoh would refuse
    only when the session opens (a bad address or port; `listen` fails the daemon's start)
    is found here, for `--check`; port 0 means "any free port" and only a listener has one."""
    example = "such as tcp/0.0.0.0:7447 or tcp/192.168.1.10:7447"
    m = _ZENOH_ENDPOINT_RE.fullmatch(value)
    if not m:
        return f"expected a zenoh endpoint {example}"
    proto, address = m.group("proto"), m.group("address")
    if proto not in ZENOH_PROTOCOLS:
        return f"unknown zenoh protocol {proto!r} (one of {', '.join(ZENOH_PROTOCOLS)})"
    if proto == "unixsock-stream":
        if not address.startswith("/") or any(not c.isprintable() for c in address):
            return "expected unixsock-stream/ABSOLUTE_PATH"
        return None
    hp = _HOST_PORT_RE.fullmatch(address)
    if not hp:
        return f"expected {proto}/HOST:PORT (IPv6 in brackets: {proto}/[::1]:7447), {example}"
    port = int(hp.group("port"))
    lo = 0 if listen else 1
    if not lo <= port <= 65535:
        return f"port must be in {lo}..65535"
    if hp.group("v6") is not None:
        try:
            ipaddress.IPv6Address(hp.group("v6"))
        except ValueError:
            return f"{hp.group('v6')!r} is not an IPv6 address"
        return None
    return host_problem(hp.group("host"))


def _check_endpoint(value: str) -> str | None:
    """A zenoh endpoint to connect to (the ground station's --connect too)."""
    return check_zenoh_endpoint(value, listen=False)


def _check_listen_endpoint(value: str) -> str | None:
    return check_zenoh_endpoint(value, listen=True)


def _check_credential(value: str) -> str | None:
    # systemd credential names are file names in $CREDENTIALS_DIRECTORY
    if _CREDENTIAL_RE.fullmatch(value) and value not in (".", ".."):
        return None
    return "expected a systemd credential name (letters, digits, '_', '-', '.')"


def _check_level(value: str) -> str | None:
    return None if value.lower() in LOG_LEVELS else f"expected one of {', '.join(LOG_LEVELS)}"


def parse_config(text: str, source: str = "<string>", *, base_dir: Path | None = None,
                 env: Mapping[str, str] | None = None) -> CompanionConfig:
    """Parse and validate the daemon config text. Raises `ConfigError` (one line)."""
    try:
        data = loads(text, max_chars=MAX_CONFIG_BYTES)
    except TomlInputError as exc:
        if exc.value is None:
            raise ConfigError(f"{source}: {exc}") from None
        raise ConfigError(f"{source}: {exc.key} = {_show(exc.value)}: {exc.problem}") from None
    env = os.environ if env is None else env
    root = _Section(source, "", data)

    v = root.table_of("vehicle")
    vid = v.string("id", required=True, check=_check_id)
    team = v.string("team", required=True, check=_check_id)
    scenario_text = v.string("scenario", check=_check_path)
    scenario: Path | None = None
    if scenario_text is not None:
        scenario = Path(scenario_text)
        if not scenario.is_absolute() and base_dir is not None:
            scenario = base_dir / scenario
        problem = regular_file_problem(scenario)
        if problem:
            raise v.fail("scenario", scenario_text,
                         "no such file" if not os.path.lexists(scenario) else problem)
    altitude_m = v.number("altitude_m", None, lo=10.0, hi=MAX_HEIGHT_M)  # as a scenario start
    set_rtl = bool(v.get("set_rtl_altitude", bool, True))
    v.finish()
    assert vid is not None and team is not None
    vehicle = VehicleConfig(id=vid, team=team, scenario=scenario, altitude_m=altitude_m,
                            set_rtl_altitude=set_rtl)

    m = root.table_of("mavlink")
    url = m.string("url", required=True, check=check_mavlink_url)
    sysid = m.integer("system_id", None, allowed=range(1, 256), required=True)
    compid = m.integer("component_id", 191, allowed=ONBOARD_COMPONENT_IDS)
    mav = MavlinkConfig(
        url=str(url), system_id=int(sysid or 0), component_id=int(compid or 191),
        connect_timeout_s=_f(m.number("connect_timeout_s", 30.0, lo=0.0, lo_open=True)),
        command_timeout_s=_f(m.number("command_timeout_s", 5.0, lo=0.0, lo_open=True)),
        upload_timeout_s=_f(m.number("upload_timeout_s", 10.0, lo=0.0, lo_open=True)),
        acceptance_radius_m=_f(m.number("acceptance_radius_m", 30.0, lo=1.0, hi=1000.0)),
    )
    m.finish()

    z = root.table_of("zenoh")
    zen = ZenohConfig(
        listen=z.strings("listen", _check_listen_endpoint),
        connect=z.strings("connect", _check_endpoint),
        lease_s=_f(z.number("lease_s", 3.0, lo=LEASE_RANGE_S[0], hi=LEASE_RANGE_S[1])),
        gossip=bool(z.get("gossip", bool, True)),
        open_timeout_ms=z.integer("open_timeout_ms", None, allowed=range(100, 600_001)),
        connect_retry_ms=z.integer("connect_retry_ms", None, allowed=range(10, 600_001)),
        **_tls_files(z, base_dir),
    )
    z.finish()

    sec = root.table_of("security")
    authenticate = bool(sec.get("authenticate", bool, True))
    key_text = sec.string("key_file", check=_check_path)
    key_file: Path | None = None
    if key_text is not None:
        if not key_text:
            raise sec.fail("key_file", key_text, "expected a file name")
        key_file = Path(key_text)
        if not key_file.is_absolute() and base_dir is not None:
            key_file = base_dir / key_file
    credential = str(sec.string("key_credential", DEFAULT_KEY_CREDENTIAL,
                                check=_check_credential))
    security = SecurityConfig(
        authenticate=authenticate, key_file=key_file, key_credential=credential,
        command_max_age_s=_f(sec.number("command_max_age_s", 60.0, lo=1.0, hi=86400.0)),
        market_max_age_s=_f(sec.number("market_max_age_s", 300.0, lo=0.0, hi=86400.0)))
    sec.finish()

    r = root.table_of("runtime")
    default_state = env.get("STATE_DIRECTORY", "").split(":")[0] or "/var/lib/ecops-companion"
    state_text = r.string("state_dir", default_state, check=_check_path)
    state_dir = Path(str(state_text))
    if not state_dir.is_absolute() and base_dir is not None:
        state_dir = base_dir / state_dir
    run = RuntimeConfig(
        speedup=_f(r.number("speedup", 1.0, lo=0.0, lo_open=True, hi=1000.0)),
        log_level=str(r.string("log_level", "info", check=_check_level)).lower(),
        state_dir=state_dir,
        watchdog_s=r.number("watchdog_s", None, lo=0.0, lo_open=True),
    )
    r.finish()

    t = root.table_of("timing")
    tim = TimingConfig(
        coordination_hz=_f(t.number("coordination_hz", 10.0, lo=0.0, lo_open=True, hi=100.0)),
        offline_planning_hz=_f(t.number("offline_planning_hz", 5.0, lo=0.0, lo_open=True,
                                        hi=100.0)),
        waypoint_hz=_f(t.number("waypoint_hz", 1.0, lo=0.0, lo_open=True, hi=50.0)),
        recommit_ticks=int(t.integer("recommit_ticks", 40, allowed=range(1, 10001)) or 40),
        standard_waypoints=int(t.integer("standard_waypoints", 24, allowed=range(2, 1001))
                               or 24),
        commit_horizon_s=_f(t.number("commit_horizon_s", 50.0, lo=0.0, hi=3600.0)),
        near_waypoint_m=_f(t.number("near_waypoint_m", 40.0, lo=1.0, hi=10000.0)),
        planning_cpu_fraction=_f(t.number("planning_cpu_fraction", 0.35, lo=0.0, lo_open=True,
                                          hi=1.0)),
    )
    t.finish()
    root.finish()
    return CompanionConfig(vehicle=vehicle, mavlink=mav, zenoh=zen, runtime=run, timing=tim,
                           security=security, source=source)


def _check_path(value: str) -> str | None:
    # No file name can hold a NUL (the OS calls refuse it with ValueError, not OSError).
    return "a path cannot hold a NUL character" if "\x00" in value else None


def _tls_files(z: _Section, base_dir: Path | None) -> dict[str, Path | None]:
    """[zenoh] tls_root_ca, tls_certificate, tls_private_key: all three or none, existing
    files; with them every listen/connect endpoint must be tls/ (mutual TLS)."""
    names = ("tls_root_ca", "tls_certificate", "tls_private_key")
    out: dict[str, Path | None] = {}
    for name in names:
        text = z.string(name, check=_check_path)
        if text is None:
            out[name] = None
            continue
        path = Path(text)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        problem = regular_file_problem(path)
        if problem:
            raise z.fail(name, text, "no such file" if not os.path.lexists(path) else problem)
        out[name] = path
    given = [n for n in names if out[n] is not None]
    if given and len(given) != len(names):
        missing = next(n for n in names if out[n] is None)
        raise ConfigError(f"{z.source}: zenoh.{missing}: required with zenoh.{given[0]} "
                          "(mutual TLS needs the CA, a certificate and its key)")
    if given:
        for name in ("listen", "connect"):
            for ep in z.table.get(name, []):
                if isinstance(ep, str) and not ep.startswith("tls/"):
                    raise z.fail(name, ep, "with zenoh.tls_* every endpoint must be tls/...")
    else:
        # zenoh opens no TLS or QUIC listener without a certificate and key (the session
        # would fail at start, after a passing --check).
        for ep in z.table.get("listen", []):
            if isinstance(ep, str) and ep.startswith(("tls/", "quic/")):
                raise z.fail("listen", ep, "a tls/ or quic/ listener needs zenoh.tls_root_ca, "
                             "tls_certificate and tls_private_key")
    return out


def _f(x: float | None) -> float:
    assert x is not None
    return x


def check_state_dir(cfg: CompanionConfig) -> None:
    """Raise `ConfigError` unless the daemon can use `runtime.state_dir`: create it if it is
    missing (as the daemon does at start; systemd's StateDirectory= usually has) and write a
    file in it. What `--check` can know before a start; a full disk can still come later."""
    path = cfg.runtime.state_dir
    where = f"{cfg.source}: runtime.state_dir = {_show(str(path))}"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError(f"{where}: exists and is not a directory") from None
    except OSError as exc:
        raise ConfigError(f"{where}: cannot create it: {exc.strerror or exc}") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".ecops-check.", dir=path)
        try:
            os.write(fd, b"ok\n")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot write in it: {exc.strerror or exc}") from None


def load_config(path: str | Path, env: Mapping[str, str] | None = None) -> CompanionConfig:
    """Read and validate a config file. Raises `ConfigError` (one line, names the file)."""
    p = Path(path)
    try:
        raw = read_input_file(p, limit=MAX_CONFIG_BYTES)
    except InputFileError as exc:
        if exc.errno == errno.ENOENT:
            raise ConfigError(f"{p}: no such config file") from None
        raise ConfigError(f"{p}: cannot read config: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}): a TOML file must be "
                          "UTF-8") from None
    return parse_config(text, str(p), base_dir=p.parent, env=env)
