"""Fuzzing every command payload: no crash, always a well-formed reply, and a refused
request changes nothing (the bus's own dispatch, with the rig's state machine)."""

from __future__ import annotations

import json

import anyio
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oetdm.daemon.bus import Bus, BusConfig
from oetdm.daemon.requests import VERBS
from oetdm.daemon.state import State, StateMachine

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**12), 10**12) | st.floats(allow_nan=False) | st.text(max_size=40),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=12), inner, max_size=5),
    max_leaves=20,
)
field_names = st.sampled_from(
    ["robots", "seed", "speed_um_s", "depots", "targets", "near", "reason", "set", "x", "", "robots ", "SPEED"]
) | st.text(max_size=12)
payload_objects = st.dictionaries(field_names, json_values, max_size=6)
raw_payloads = (
    payload_objects.map(lambda d: json.dumps(d).encode())
    | json_values.map(lambda v: json.dumps(v).encode())
    | st.binary(max_size=200)
)
verbs = st.sampled_from(VERBS) | st.text(max_size=15)
states = st.sampled_from([State.IDLE, State.RUNNING, State.PAUSED, State.HOLDING])


def machine_in(state: State) -> StateMachine:
    sm = StateMachine()
    path = {
        State.IDLE: [],
        State.RUNNING: [State.DETECTING, State.PLANNING, State.RUNNING],
        State.PAUSED: [State.DETECTING, State.PLANNING, State.RUNNING, State.PAUSED],
        State.HOLDING: [State.HOLDING],
    }[state]
    for n, s in enumerate(path):
        kw = {"run_id": "r1"} if n == 0 and s is not State.HOLDING else {}
        if s is State.RUNNING:
            kw["stage"] = "collect"
        sm.transition(s, "fuzz set-up", **kw)
    return sm


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(verb=verbs, payload=raw_payloads, state=states)
def test_any_payload_gets_a_reply_and_a_refusal_changes_nothing(verb, payload, state):
    sm = machine_in(state)
    bus = Bus(BusConfig(), state=sm)
    called: list[str] = []

    async def handler(request):
        called.append(request.verb)
        return {"echo": request.verb}

    for v in VERBS:
        bus.on(v, handler)
    seq = sm.seq
    reply = anyio.run(bus.dispatch, verb, payload)
    assert set(reply) >= {"ok", "error"}
    assert isinstance(reply["ok"], bool)
    json.dumps(reply)  # always serialisable
    if reply["ok"]:
        assert reply["error"] is None and called == [verb]
    else:
        assert isinstance(reply["error"], str) and reply["error"]
        assert called == []
        assert sm.seq == seq and sm.state is state


def test_the_fuzz_harness_accepts_good_requests():
    """The harness itself: valid requests in the right state reach their handler."""
    sm = machine_in(State.RUNNING)
    bus = Bus(BusConfig(), state=sm)
    seen = []

    async def handler(request):
        seen.append(request.verb)

    for v in VERBS:
        bus.on(v, handler)
    assert anyio.run(bus.dispatch, "pause", b"{}")["ok"]
    assert anyio.run(bus.dispatch, "status", b"")["ok"]
    assert not anyio.run(bus.dispatch, "swap", b"{}")["ok"]  # not while running
    assert seen == ["pause", "status"]
