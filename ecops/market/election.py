"""The election rule: who becomes coordinator and with which epoch.

Rule: when a vehicle cannot see the coordinator it follows (or follows none), the vehicle with
the lowest roster index among those it can see claims the next epoch. Epoch numbers are
partitioned by roster index (`epoch % team_size == index`), so two vehicles can never claim the
same epoch, even on two sides of a network partition: at most one coordinator per epoch.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence


def next_epoch(max_seen: int, index: int, team_size: int) -> int:
    """Smallest epoch > `max_seen` that belongs to roster position `index`."""
    if not 0 <= index < team_size:
        raise ValueError("index outside the roster")
    e = max_seen + 1
    return e + (index - e) % team_size


def epoch_owner(epoch: int, roster: Sequence[str]) -> str:
    """The only vehicle allowed to coordinate `epoch` (epoch 0 means: no term yet)."""
    return roster[epoch % len(roster)]


def should_claim(
    me: str, roster: Sequence[str], alive: Iterable[str], coordinator: str | None
) -> bool:
    """Whether `me` starts a new term now, given who it can see and whom it follows."""
    visible = [v for v in roster if v in set(alive) or v == me]
    if coordinator is not None and coordinator in visible:
        return False
    return bool(visible) and visible[0] == me
