"""The election rule: epochs partitioned by roster index; lowest visible index claims."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from ecops.market.election import epoch_owner, next_epoch, should_claim

ROSTER = ("uav1", "uav2", "uav3", "uav4")


@given(st.integers(0, 10_000), st.integers(0, 3))
def test_next_epoch_is_the_smallest_higher_epoch_of_that_vehicle(seen: int, index: int) -> None:
    e = next_epoch(seen, index, 4)
    assert e > seen and e % 4 == index and e - seen <= 4
    assert epoch_owner(e, ROSTER) == ROSTER[index]


@given(st.integers(0, 1000), st.integers(0, 1000), st.integers(0, 3), st.integers(0, 3))
def test_two_vehicles_never_share_an_epoch(a_seen: int, b_seen: int, a: int, b: int) -> None:
    if a != b:
        assert next_epoch(a_seen, a, 4) != next_epoch(b_seen, b, 4)


def test_should_claim() -> None:
    alive = {"uav2", "uav3"}
    assert should_claim("uav2", ROSTER, alive, None)
    assert not should_claim("uav3", ROSTER, alive, None)
    assert should_claim("uav2", ROSTER, alive, "uav1")  # the coordinator is gone
    assert not should_claim("uav2", ROSTER, alive, "uav3")  # keep a visible coordinator
    assert should_claim("uav4", ROSTER, set(), "uav1")  # alone
