"""The barrier's inbox: what a subscriber takes never depends on the order things arrived in."""

from __future__ import annotations

import random

from vmnav.shared.bus import Envelope, Inbox, Sequencer, decode_batch, encode_batch


def _published():
    a, b = Sequencer("sim"), Sequencer("ctrl")
    sim = a.stamp([Envelope("sim/truth", t, f"truth{t}".encode()) for t in (20, 40, 60)]
                  + [Envelope("clock", 60, b"c")])
    ctrl = b.stamp([Envelope("control/thrust", 50, b"thrust")])
    return sim + ctrl, {**{("sim", k): v for k, v in a.counts.items()},
                        **{("ctrl", k): v for k, v in b.counts.items()}}


def test_take_is_independent_of_arrival_order():
    envs, counts = _published()
    takes = []
    for seed in range(20):
        shuffled = envs[:]
        random.Random(seed).shuffle(shuffled)
        inbox = Inbox("observer", ("**",))
        for env in shuffled:
            inbox.put(env)
        assert inbox.missing(counts) == {}
        takes.append(inbox.take(counts))
    assert all(t == takes[0] for t in takes)
    assert [e.stamp_ns for e in takes[0]] == sorted(e.stamp_ns for e in envs)


def test_messages_beyond_the_barrier_wait_for_the_next_tick():
    envs, counts = _published()
    inbox = Inbox("observer", ("sim/truth",))
    for env in envs:
        inbox.put(env)
    first = inbox.take({("sim", "sim/truth"): 2})
    assert [e.payload for e in first] == [b"truth20", b"truth40"]
    assert [e.payload for e in inbox.take(counts)] == [b"truth60"]
    assert inbox.take(counts) == []


def test_missing_counts_what_the_barrier_announced_but_has_not_arrived():
    envs, counts = _published()
    inbox = Inbox("observer", ("**",))
    late = [e for e in envs if e.topic == "sim/truth" and e.seq == 1]
    for env in envs:
        if env not in late:
            inbox.put(env)
    assert inbox.missing(counts) == {("sim", "sim/truth"): 1}
    inbox.put(late[0])
    assert inbox.missing(counts) == {}


def test_a_service_never_receives_its_own_messages_or_unsubscribed_topics():
    envs, counts = _published()
    inbox = Inbox("ctrl", ("control/*",))
    for env in envs:
        if inbox.accepts(env.topic, env.publisher):
            inbox.put(env)
    assert inbox.take(counts) == []


def test_wire_batch_round_trips():
    envs, _ = _published()
    sim_truth = [e for e in envs if e.topic == "sim/truth"]
    payload, attachment = encode_batch(sim_truth)
    assert decode_batch("sim/truth", payload, attachment) == sim_truth
