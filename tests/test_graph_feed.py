"""The pose graph as SLAM sends it (shared/graph_feed.py): whole now and then, patches in
between, and every follower holding the graph a whole message would give."""

from __future__ import annotations

import pytest

from vmnav.shared import graph_feed, topics
from vmnav.shared.bus import Envelope
from vmnav.shared.messages import Factor, MessageError, PoseGraph

COV = (0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.01)


def _odometry(k: int) -> Factor:
    return Factor(kind="odometry", keys=(k - 1, k), measurement=(3.0, 0.0, 0.0), covariance=COV)


PRIOR = Factor(kind="prior", keys=(0,), measurement=(0.0, 0.0, 0.0), covariance=COV)
LOOP = Factor(kind="loop", keys=(0, 6), measurement=(18.0, 0.5, 0.0), covariance=COV)


def _graph(n: int, moved: dict[int, float] | None = None, loop: bool = False,
           cov_scale: dict[int, float] | None = None) -> PoseGraph:
    """n keyframes along x; `moved`: keys shifted by that much in y; `cov_scale`: keys whose
    marginal is scaled; odometry between neighbours, and with `loop` a loop factor from
    keyframe 6 to 0 after the odometry that reaches 6."""
    moved, cov_scale = moved or {}, cov_scale or {}
    factors = [PRIOR] + [_odometry(k) for k in range(1, min(n, 7))]
    factors += ([LOOP] if loop else []) + [_odometry(k) for k in range(7, n)]
    return PoseGraph(keys=tuple(range(n)), stamps_ns=tuple(1000 * k for k in range(n)),
                     poses=tuple((3.0 * k, moved.get(k, 0.0), 0.0) for k in range(n)),
                     covariances=tuple(tuple(v * cov_scale.get(k, 1.0) for v in COV)
                                       for k in range(n)),
                     factors=tuple(factors), loops_rejected=int(loop))


def test_followers_hold_the_whole_graph_at_every_keyframe():
    # a run: keyframes added, recent marginals changed, one keyframe moved, a loop closure
    # that moves most keyframes, and a keyframe where nothing old changed
    sent = [_graph(1), _graph(2), _graph(3, cov_scale={1: 1.5}), _graph(4, cov_scale={2: 1.2}),
            _graph(5, moved={1: 0.2}), _graph(6, moved={1: 0.2})]
    moved = {k: 0.5 for k in range(7)}
    sent.append(_graph(7, moved=moved, loop=True))  # a loop closure moves them all
    sent += [_graph(n, moved=moved, loop=True, cov_scale={n - 2: 1.1}) for n in range(8, 30)]
    sender, held, topics_sent = graph_feed.Sender(whole_every=10), None, []
    for k, graph in enumerate(sent):
        topic, message = sender.message(graph)
        topics_sent.append(topic)
        env = Envelope(topic, graph.stamps_ns[-1], message.encode(), "slam", k)
        held = graph_feed.follow(held, env)
        assert held == graph and held.encode() == graph.encode()
    whole = [k for k, t in enumerate(topics_sent) if t == topics.SLAM_GRAPH]
    # the first; while the graph is small, a keyframe changes half of it; the loop closure
    # that moved them all; every 10th after it
    assert whole == [0, 1, 2, 3, 4, 6, 16, 26]


def test_a_patch_carries_only_what_changed():
    before, after = _graph(10), _graph(11, cov_scale={8: 2.0, 9: 2.0})
    patch = after.patch_since(before)
    assert patch.keys == (8, 9, 10) and patch.first_factor == len(before.factors)
    assert patch.factors == after.factors[len(before.factors):]
    assert len(patch.encode()) < 0.3 * len(after.encode())


def test_a_patch_that_does_not_follow_is_refused():
    g = [_graph(n) for n in (3, 4, 5)]
    skipped = g[2].patch_since(g[1])
    with pytest.raises(MessageError, match="lost"):
        g[0].patched(skipped)
    bad = PoseGraph(keys=(1,), stamps_ns=(0,), poses=((0.0, 0.0, 0.0),), covariances=(COV,),
                    factors=(), first_factor=len(g[0].factors))
    g0 = PoseGraph(keys=(0, 2), stamps_ns=(0, 1), poses=((0.0, 0.0, 0.0),) * 2,
                   covariances=(COV,) * 2, factors=g[0].factors)
    with pytest.raises(MessageError, match="not after the last"):
        g0.patched(bad)


def test_a_patch_before_any_whole_graph_leaves_the_graph_unknown():
    patch = _graph(4).patch_since(_graph(3))
    env = Envelope(topics.SLAM_GRAPH_PATCH, 0, patch.encode())
    assert graph_feed.follow(None, env) is None
    whole = Envelope(topics.SLAM_GRAPH, 1, _graph(4).encode())
    assert graph_feed.last([env, whole]) == (_graph(4), 1)


def test_factors_that_do_not_extend_the_previous_ones_go_out_whole():
    sender = graph_feed.Sender(whole_every=100)
    sender.message(_graph(20))
    rewritten = _graph(21)
    rewritten = rewritten.model_copy(update={"factors": rewritten.factors[1:]})
    assert sender.message(rewritten)[0] == topics.SLAM_GRAPH
    assert sender.message(_graph(22))[0] == topics.SLAM_GRAPH  # factors shrank then grew


def test_the_views_wait_for_the_next_whole_graph_after_a_gap():
    # the live view drops the oldest messages when it falls behind: a patch that does not
    # follow must not stop it, and the next whole graph brings the views back
    from vmnav.shared.viz import Viz

    viz = Viz(None, 100_000_000, 0)
    first = viz.feed([Envelope(topics.SLAM_GRAPH, 1, _graph(10).encode())])
    assert any(e.topic == topics.VIZ_KEYFRAMES for e in first)
    skipped = _graph(12).patch_since(_graph(11))  # the patch to 11 was lost
    assert viz.feed([Envelope(topics.SLAM_GRAPH_PATCH, 2, skipped.encode())]) == []
    again = viz.feed([Envelope(topics.SLAM_GRAPH, 3, _graph(13).encode())])
    assert any(e.topic == topics.VIZ_KEYFRAMES for e in again)
