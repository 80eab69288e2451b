"""Fuzzing the market node with messages the codec accepts (issue 8, hostile input): any
well-formed message from any sender, delivered to any node of a settled three-vehicle team,
followed by a few seconds of timers, raises nothing, and everything the node then sends
encodes. (Authentication, not this test, is what keeps a stranger's messages out.)"""

from __future__ import annotations

import copy
import dataclasses
import warnings

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecops.market.codec import CodecError, decode, encode
from ecops.market.messages import OPERATOR, PROTOCOL_VERSION, AddTarget, Message, TaskSpec
from ecops.market.node import MarketNode
from tests.unit.fuzz_strategies import FUZZ_EXAMPLES, valid_messages
from tests.unit.market_helpers import make_fleet

FLEET, _ = make_fleet(3, 3, 5)
FLEET.run_until_quiet(120.0)
ROSTER = sorted(FLEET.nodes)


def drive(node: MarketNode, msg: Message, now: float) -> None:
    node.receive(msg, now)
    for k in range(1, 40):  # 4 s of timers: every phase deadline of a round passes
        node.handle_timer(now + 0.1 * k)
        for out in node.messages_to_send():
            try:
                assert decode(encode(out.msg)) == out.msg
            except CodecError as exc:
                assert "limit" in str(exc)  # only ever too big to send


@settings(max_examples=max(30, FUZZ_EXAMPLES // 2), deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(msg=valid_messages(st.floats(-1e5, 1e5)),
       sender=st.sampled_from([*ROSTER, OPERATOR, "stranger"]),
       target=st.sampled_from(ROSTER), dt_s=st.floats(0.0, 5.0))
def test_any_wellformed_message_at_any_node(msg: Message, sender: str, target: str,
                                            dt_s: float) -> None:
    node = copy.deepcopy(FLEET.nodes[target])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        drive(node, dataclasses.replace(msg, sender=sender), FLEET.now + dt_s)


@pytest.mark.xfail(strict=True, raises=ValueError,
                   reason="found by fuzzing, not fixed yet (ecops/market is wt/market's): a "
                   "pop-up target 1e308 m away makes the coordinator's own AuctionBid price "
                   "non-finite and its constructor raises out of handle_timer")
def test_a_target_absurdly_far_away_does_not_crash_the_coordinator() -> None:
    coordinator = FLEET.coordinator()
    assert coordinator is not None
    node = copy.deepcopy(coordinator)
    spec = TaskSpec(id="tx", lat=0.0, lon=0.0, north_m=1e308, east_m=1e308, reward=1.0)
    msg = decode(encode(AddTarget(version=PROTOCOL_VERSION, sender=OPERATOR, epoch=0, round=0,
                                  phase="operator", task=spec)))  # the codec accepts it
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        drive(node, msg, FLEET.now)
