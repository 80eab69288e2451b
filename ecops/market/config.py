"""Time limits and knobs of the trading protocol, in (scaled) seconds."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class MarketConfig:
    phase_limit_s: float = 1.0  # response time limit of every phase (sync, alloc, sell, ...)
    round_gap_s: float = 0.5  # pause between trading rounds once the market is quiet
    heartbeat_s: float = 1.0  # coordinator keep-alive when it has nothing else to send
    presence_timeout_s: float = 3.0  # how late the presence feed reports a silent peer gone
    claim_lease_s: float = 3.0  # claims lapse without coordinator contact (<= presence timeout)
    min_gain: float = 1e-6  # a trade must raise team J by more than this (no ping-pong)
    max_bundle: int = 2  # largest trade item (tasks per sell bid)
    quiet_rounds: int = 3  # rounds without a trade before the market counts as converged
    # Awards per initial-allocation round: 1 makes it exactly the sequential single-item
    # auction (the best bid of all wins); 0 awards every non-conflicting bid (fewer rounds).
    alloc_awards_per_round: int = 1
    # Candidates a vehicle values exactly per auction, sell or buy phase: with a valuer that
    # can estimate (`ScreeningValuer`) and a value k > 0, only the k candidates with the best
    # cheap estimates go to the (expensive) planner, and its bid is the best exact value
    # among them. 0 (the default) values every candidate exactly: the estimates model no
    # loitering for a time window, and with windows they rank badly (bench "medium,
    # windows" seed 0: J 67 screened against 172).
    value_shortlist: int = 0
    # With screening, an auction bid also names this many next-best tasks at their
    # estimated marginal values: the coordinator may award one of them to a vehicle outbid
    # on its best (only with more than one award per round).
    alloc_alternatives: int = 3

    def __post_init__(self) -> None:
        # Every knob finite: a NaN compares false everywhere and would silently disable the
        # deadline or the gain threshold it sets.
        for name in ("phase_limit_s", "round_gap_s", "heartbeat_s", "presence_timeout_s",
                     "claim_lease_s", "min_gain"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number")
        if self.claim_lease_s > self.presence_timeout_s:
            raise ValueError("claim_lease_s must not exceed presence_timeout_s")
        for name in ("phase_limit_s", "heartbeat_s", "presence_timeout_s", "claim_lease_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive")
        if self.round_gap_s < 0.0 or self.min_gain < 0.0:
            raise ValueError("round_gap_s and min_gain must be >= 0")
        if self.max_bundle < 1 or self.quiet_rounds < 1:
            raise ValueError("max_bundle and quiet_rounds must be >= 1")
        if min(self.alloc_awards_per_round, self.value_shortlist, self.alloc_alternatives) < 0:
            raise ValueError(
                "alloc_awards_per_round, value_shortlist and alloc_alternatives must be >= 0")

    @property
    def term_silence_s(self) -> float:
        """How long a follower hears nothing of its coordinator's term before it counts the
        term as lost (a coordinator restarted faster than the presence feed noticed, or hung
        with its transport alive). A silent process is the presence feed's to see, within
        `presence_timeout_s`; the term's own broadcasts come out of the coordinator's market
        steps, and a step may take up to a phase limit (the time every member is given to
        answer), so the term is silent only after both."""
        return self.presence_timeout_s + self.phase_limit_s

    def scaled(self, factor: float) -> MarketConfig:
        """Every time constant divided by `factor` (a simulation speed-up)."""
        if not factor > 0.0:
            raise ValueError("factor must be positive")
        return replace(
            self,
            phase_limit_s=self.phase_limit_s / factor,
            round_gap_s=self.round_gap_s / factor,
            heartbeat_s=self.heartbeat_s / factor,
            presence_timeout_s=self.presence_timeout_s / factor,
            claim_lease_s=self.claim_lease_s / factor,
        )
