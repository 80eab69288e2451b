"""Fuzzing the market node with messages the codec accepts (issue 8, hostile input): any
well-formed message from any sender, delivered to any node of a settled three-vehicle team,
followed by a few seconds of timers, raises nothing, and everything the node then sends
encodes. (Authentication, not this test, is what keeps a stranger's messages out.)"""

from __future__ import annotations

import copy
import dataclasses
import warnings

import msgspec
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


def _replace_key(obj: object, key: str, value: object) -> object:
    if isinstance(obj, dict):
        return {k: (value if k == key else _replace_key(v, key, value)) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_replace_key(v, key, value) for v in obj]
    return obj


def test_a_target_absurdly_far_away_is_rejected_before_any_node_sees_it() -> None:
    # Found by fuzzing: a pop-up 1e308 m away made the coordinator's own bid non-finite, and
    # the ValueError escaped handle_timer. Such a task now cannot exist, on the wire or off it.
    with pytest.raises(ValueError):
        TaskSpec(id="tx", lat=0.0, lon=0.0, north_m=1e308, east_m=1e308, reward=1.0)
    spec = TaskSpec(id="tx", lat=0.0, lon=0.0, north_m=100.0, east_m=100.0, reward=1.0)
    wire = msgspec.msgpack.decode(encode(AddTarget(version=PROTOCOL_VERSION, sender=OPERATOR,
                                                   epoch=0, round=0, phase="operator",
                                                   task=spec)))
    for key, bad in (("north_m", 1e308), ("east_m", -1e308), ("reward", 1e308)):
        forged = msgspec.msgpack.encode(_replace_key(wire, key, bad))
        with pytest.raises(CodecError):
            decode(forged)
    coordinator = FLEET.coordinator()
    assert coordinator is not None
    node = copy.deepcopy(coordinator)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        drive(node, decode(encode(AddTarget(version=PROTOCOL_VERSION, sender=OPERATOR, epoch=0,
                                            round=0, phase="operator", task=spec))), FLEET.now)
