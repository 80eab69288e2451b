"""The team key at the edges: loading it (file or systemd credential), signing what this process
sends, verifying what it hears, and counting what it refuses (by channel and reason).

The frame format and the replay rule are pure (`ecops.market.auth`); this module adds what needs
I/O: files, the wall clock (operator-command age), logging, a lock (zenoh calls back from its
own threads). The key itself is never logged, printed or put in an error: only its
fingerprint (a hash prefix) is, so two ends can be compared.

Key sources, in order: `[security] key_file`, else the systemd credential
`$CREDENTIALS_DIRECTORY/<key_credential>` (`LoadCredential=ecops-team-key:/etc/ecops/team.key`).
Without either, the daemon refuses to start (exit 78) unless `authenticate = false` says the
team runs unauthenticated on purpose.
"""

from __future__ import annotations

import json
import logging
import os
import stat
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from companion.config import DEFAULT_KEY_CREDENTIAL, ConfigError, SecurityConfig
from companion.state import load_json
from ecops.market import auth
from ecops.market.auth import AuthError, ReplayGuard, SenderRecord, TeamKey

log = logging.getLogger(__name__)

KEY_CREDENTIAL = DEFAULT_KEY_CREDENTIAL
READ_ONLY_COMMANDS = frozenset({"status", "ping"})  # answered without a key: they change nothing
# Market frames further than this from the receiver's clock are refused (`stale`): far above
# the skew of clocks kept by NTP or GPS, and above the 2 x 60 s two vehicles may be apart when
# each is within `command_max_age_s` of the ground station (which commands need anyway).
DEFAULT_MARKET_MAX_AGE_S = 300.0
MAX_SAVED_SENDERS = 1024  # senders kept in replay.json (the most recently heard)
MAX_SENDER_CHARS = 256
MAX_OFFSET_MS = 10**13  # 300 years: a clock offset beyond that is no clock
REPLAY_FILE_VERSION = 1


class KeyFileError(ValueError):
    """The key could not be loaded; one line naming where it was looked for (never its bytes)."""


def read_key(path: Path) -> TeamKey:
    """The team key in `path`: its bytes, surrounding whitespace stripped, at least 32 of them.
    Refused when others may read the file (the key is the team's whole security)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise KeyFileError(f"{path}: no such key file") from None
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read key file: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{path}: not a regular file")
    if st.st_mode & stat.S_IROTH:
        raise KeyFileError(f"{path}: key file is readable by others (chmod o-r, e.g. 0600)")
    try:
        secret = path.read_bytes().strip()
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read key file: {exc.strerror or exc}") from None
    if len(secret) < auth.MIN_KEY_BYTES:
        raise KeyFileError(f"{path}: key is {len(secret)} bytes, at least {auth.MIN_KEY_BYTES} "
                        "needed (make one with: openssl rand -hex 32)")
    return TeamKey(secret)


def credential_path(name: str, env: Mapping[str, str]) -> Path | None:
    """`$CREDENTIALS_DIRECTORY/<name>` if systemd gave this process credentials."""
    directory = env.get("CREDENTIALS_DIRECTORY", "")
    return Path(directory) / name if directory else None


def load_team_key(sec: SecurityConfig, source: str,
                  env: Mapping[str, str] | None = None) -> TeamKey | None:
    """The daemon's key per its config; None only with `authenticate = false`. Raises
    `ConfigError` (exit 78) naming the key setting and file."""
    env = os.environ if env is None else env
    if not sec.authenticate:
        return None
    if sec.key_file is not None:
        path, setting = sec.key_file, f"security.key_file = '{sec.key_file}'"
    else:
        cred = credential_path(sec.key_credential, env)
        if cred is None:
            raise ConfigError(
                f"{source}: security: no team key: set security.key_file, or pass the systemd "
                f"credential {sec.key_credential!r} (LoadCredential=), or set "
                "security.authenticate = false for an unauthenticated team")
        path, setting = cred, f"security.key_credential = {sec.key_credential!r}"
    try:
        return read_key(path)
    except KeyFileError as exc:
        raise ConfigError(f"{source}: {setting}: {exc}") from None


def wall_ms() -> int:
    return time.time_ns() // 1_000_000


class Guard:
    """One process's signer and verifier. Thread-safe (zenoh threads and the event loop).

    Ages: operator frames (commands, missions, sensor reports: short-lived senders) must be
    within `command_max_age_s` of this clock, market frames within `market_max_age_s` (0: not
    bounded). The replay windows survive a restart through `replay_records` /
    `restore_replay` (the daemon keeps them in its state directory)."""

    def __init__(self, key: TeamKey | None, sender: str, incarnation: int, *,
                 command_max_age_s: float = 60.0,
                 market_max_age_s: float = DEFAULT_MARKET_MAX_AGE_S,
                 clock_ms: Callable[[], int] | None = None) -> None:
        self.key = key
        self.sender = sender
        self.incarnation = incarnation
        self.command_max_age_ms = round(command_max_age_s * 1000)
        self.market_max_age_ms = round(market_max_age_s * 1000) if market_max_age_s > 0 else None
        self._clock_ms = clock_ms or wall_ms
        self._counter = 0
        self._replay = ReplayGuard()
        self._lock = threading.Lock()
        self._counts: Counter[tuple[str, str]] = Counter()

    @property
    def authenticated(self) -> bool:
        return self.key is not None

    # --- sending -------------------------------------------------------------------------------

    def seal(self, channel: str, payload: bytes) -> bytes:
        """`payload` as sent on `channel` (the zenoh key expression): signed if keyed."""
        if self.key is None:
            return payload
        with self._lock:
            self._counter += 1
            counter = self._counter
        return auth.seal(self.key, channel, self.sender, self.incarnation, counter,
                         self._clock_ms(), payload)

    # --- receiving -----------------------------------------------------------------------------

    def verify(self, kind: str, data: bytes, *, channels: frozenset[str],
               sender: str | None = None, operator: bool = False,
               origin: str = "?") -> bytes | None:
        """The payload of a fresh genuine frame, or None (refused: counted and logged)."""
        return self.check(kind, data, channels=channels, sender=sender, operator=operator,
                          origin=origin)[0]

    def check(self, kind: str, data: bytes, *, channels: frozenset[str],
              sender: str | None = None, operator: bool = False,
              origin: str = "?") -> tuple[bytes | None, str | None]:
        """(payload, None) for a fresh genuine frame, else (None, reason), counted and logged.
        `kind` names the subscriber (market, cmd, mission) for the counters; `operator`
        frames (from short-lived ground-station processes) must also be recent."""
        if self.key is None:
            if auth.is_sealed(data):
                self.reject(kind, auth.SIGNED_NOT_EXPECTED,
                            "a signed frame, but this vehicle has no team key", origin)
                return None, auth.SIGNED_NOT_EXPECTED
            return bytes(data), None
        try:
            with self._lock:  # the replay window is shared by zenoh's threads
                frame = auth.open_frame(
                    self.key, self._replay, data, channels=channels, sender=sender,
                    now_ms=self._clock_ms(),
                    max_age_ms=self.command_max_age_ms if operator else self.market_max_age_ms)
        except AuthError as exc:
            self.reject(kind, exc.reason, str(exc), origin)
            return None, exc.reason
        return frame.payload, None

    def check_operator(self, frame: bytes, channels: frozenset[str]) -> tuple[bytes | None,
                                                                               str | None]:
        """(payload, None) if `frame` is a genuine operator frame for one of `channels`, no
        older (or newer) than `command_max_age_s`; else (None, reason). For operator commands
        relayed inside a vehicle's market frames: the vehicle's frame is replay-checked, the
        operator's inside it is checked for age only (several vehicles relay it, again and
        again until the team takes it). Not counted here: the caller counts what it drops."""
        if self.key is None:
            return None, auth.SIGNED_NOT_EXPECTED
        try:
            f = auth.unseal(self.key, frame)
        except AuthError as exc:
            return None, exc.reason
        if f.channel not in channels:
            return None, auth.WRONG_CHANNEL
        if abs(self._clock_ms() - f.time_ms) > self.command_max_age_ms:
            return None, auth.STALE
        return f.payload, None

    # --- replay protection across restarts -----------------------------------------------------

    def replay_records(self) -> list[SenderRecord]:
        """What the replay windows need to survive a restart (the most recent senders)."""
        with self._lock:
            return self._replay.export(MAX_SAVED_SENDERS)

    def replay_changes(self) -> tuple[int, int]:
        """(accepted frames, senders first heard) so far: a saved copy lags when they grow."""
        with self._lock:
            return self._replay.changes, self._replay.senders_added

    def restore_replay(self, records: list[SenderRecord]) -> None:
        """What a former life saved; call before the first frame is heard (this life's start
        is now: frames senders stamped before it are refused)."""
        with self._lock:
            self._replay.restore(records, self._clock_ms())

    def reject(self, kind: str, reason: str, detail: str, origin: str = "?") -> None:
        """Count one refused message and log it (every one of the first 20 per subscriber and
        reason, then at powers of two, so a flood cannot flood the journal)."""
        with self._lock:
            self._counts[(kind, reason)] += 1
            n = self._counts[(kind, reason)]
        if n <= 20 or n & (n - 1) == 0:
            log.warning("refused %s message from %s: %s: %s (%d %s so far)", kind, origin,
                        reason, detail[:160], n, reason)

    def items(self) -> list[tuple[tuple[str, str], int]]:
        """((subscriber, reason), count) of every refusal so far."""
        with self._lock:
            return list(self._counts.items())

    def counts(self) -> dict[str, Any]:
        """For the state: {"total", "by_reason", "by_channel"}."""
        return summarise(self.items())


def replay_json(records: list[SenderRecord]) -> bytes:
    """`replay.json`: per sender [sender, incarnation, counter, clock offset ms or null]."""
    return json.dumps({"version": REPLAY_FILE_VERSION, "senders": [
        [r.sender, r.incarnation, r.counter, r.offset_ms] for r in records]},
        separators=(",", ":")).encode()


def parse_replay(data: bytes) -> list[SenderRecord]:
    """Read `replay.json` back, checking every field (`ValueError` naming what is wrong)."""
    doc = load_json(data)
    if not isinstance(doc, dict) or set(doc) != {"version", "senders"}:
        raise ValueError("not a replay state object {version, senders}")
    if doc["version"] != REPLAY_FILE_VERSION:
        raise ValueError(f"version = {str(doc['version'])[:20]!r}: not {REPLAY_FILE_VERSION}")
    senders = doc["senders"]
    if not isinstance(senders, list) or len(senders) > MAX_SAVED_SENDERS:
        raise ValueError(f"senders: not a list of at most {MAX_SAVED_SENDERS}")
    out: list[SenderRecord] = []
    seen: set[str] = set()
    for i, rec in enumerate(senders):
        if not (isinstance(rec, list) and len(rec) == 4):
            raise ValueError(f"senders[{i}]: not [sender, incarnation, counter, offset_ms]")
        sender, inc, ctr, off = rec
        if not isinstance(sender, str) or not 0 < len(sender) <= MAX_SENDER_CHARS:
            raise ValueError(f"senders[{i}]: sender not a string of 1 to {MAX_SENDER_CHARS}")
        if sender in seen:
            raise ValueError(f"senders[{i}]: {sender[:64]!r} listed twice")
        seen.add(sender)
        for name, v in (("incarnation", inc), ("counter", ctr)):
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 2**53:
                raise ValueError(f"senders[{i}].{name} = {str(v)[:20]!r}: not in [0, 2**53]")
        if off is not None and (isinstance(off, bool) or not isinstance(off, int)
                                or abs(off) > MAX_OFFSET_MS):
            raise ValueError(f"senders[{i}].offset_ms = {str(off)[:20]!r}: not an integer "
                             f"within {MAX_OFFSET_MS} or null")
        out.append(SenderRecord(sender, inc, ctr, off))
    return out


def summarise(items: list[tuple[tuple[str, str], int]]) -> dict[str, Any]:
    by_reason: Counter[str] = Counter()
    by_channel: Counter[str] = Counter()
    for (kind, reason), n in items:
        by_reason[reason] += n
        by_channel[kind] += n
    return {"total": sum(by_reason.values()), "by_reason": dict(sorted(by_reason.items())),
            "by_channel": dict(sorted(by_channel.items()))}
