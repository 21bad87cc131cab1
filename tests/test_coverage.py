"""Generator 4's coverage levers: aligned approaches, the first box's option dealt by the sequence index, and
stop-at-red starts (docs/synthetic.md, "Coverage")."""

from __future__ import annotations

import collections
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mindvla_jax.data.synthetic.frames import CLUSTERS, FIRST_CHOICES, command, scenario_of, sequence_plan
from mindvla_jax.data.synthetic.labels import interaction_intent
from mindvla_jax.data.synthetic.planner import EGO_FRONT
from mindvla_jax.data.synthetic.road import ALIGN, KINDS, MAX_DRIFT, _TURN, RoadStyle, build_world
from mindvla_jax.data.synthetic.simulate import WARMUP, frame_step, simulate
from mindvla_jax.intents import MINDLABEL_INTENTS


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), lanes=st.integers(1, 2), choice=st.sampled_from(FIRST_CHOICES))
def test_every_approach_is_aligned_and_the_first_box_takes_the_dealt_option(seed, lanes, choice):
    """Each box is entered within ALIGN of the heading its stretch started with (0 for the first), so every
    option of the first box's kind is within MAX_DRIFT, and the route takes the dealt option there."""
    rng = np.random.default_rng(seed)
    world = build_world(rng, lanes, 700.0, RoadStyle(n_intersections=(2, 3)), [50, 30, 60], 120.0, 80.0,
                        first_choice=choice)
    h0 = 0.0
    for it in world.intersections:
        assert abs(math.remainder(it.heading_in - h0, 2 * math.pi)) <= ALIGN + 1e-9, (it.index, it.heading_in, h0)
        h0 = it.heading_in + _TURN[it.choice]
        assert abs(h0) <= MAX_DRIFT + 1e-9
    first = world.intersections[0]
    assert first.choice == choice and choice in first.options
    assert all(abs(first.heading_in + _TURN[o]) <= MAX_DRIFT for o in KINDS[first.kind])


def test_the_first_option_is_dealt_evenly_and_scenarios_follow_the_plan():
    plans = [sequence_plan(0, "train", i) for i in range(36)]
    for k in range(0, 36, 6):      # every six consecutive sequences: two of each option
        assert collections.Counter(p.first_choice for p in plans[k:k + 6]) == {c: 2 for c in FIRST_CHOICES}
    by_cluster = collections.defaultdict(list)
    for p in plans:
        by_cluster[p.cluster].append(p)
    assert set(by_cluster) == set(CLUSTERS)
    for cluster, ps in by_cluster.items():
        assert {p.first_choice for p in ps[:3]} == set(FIRST_CHOICES), cluster
        assert [p.red_start for p in ps] == [cluster == "intersection" and j % 2 == 1 for j in range(len(ps))]
    for i in range(12):
        plan, sc = sequence_plan(0, "val", i), scenario_of(0, "val", i, 20)
        assert sc.cluster == plan.cluster and sc.world.intersections[0].choice == plan.first_choice


def test_a_red_start_waits_at_the_stop_line_with_the_cue_shown_then_starts():
    i = next(i for i in range(60) if sequence_plan(0, "val", i).red_start)
    sc = scenario_of(0, "val", i, 100)
    it = sc.world.intersections[0]
    assert sc.world.lanes == 1 and sc.ego.v == 0.0
    assert 0.0 < it.s_stop - (sc.ego.s + EGO_FRONT) < 2.0
    log = simulate(sc)
    k0 = frame_step(0)
    # red from the start of the warm-up to the first frame, and for 6-10 s after it
    assert all(it.light.state(k * log.dt) == 2 for k in range(0, k0 + 1))
    green_at = next(k for k in range(k0, log.steps) if it.light.state(k * log.dt) == 0)
    assert 6.0 - 0.05 <= (green_at - k0) * log.dt <= 10.0 + 0.05
    assert np.abs(log.ego[:green_at, 3]).max() < 0.05             # standing (from the warm-up) until green
    assert log.ego[-1, 5] + EGO_FRONT > it.s_exit                   # then through the box
    labels = [MINDLABEL_INTENTS[interaction_intent(log, frame_step(f), sc.world)] for f in range(100)]
    assert labels[0] == "waiting" and "starting" in labels, collections.Counter(labels)
    # the cue is on screen while it waits (it started inside the range where it would have gone)
    for f in (0, 20):
        intent, box, cue = command(sc.world, float(log.ego[frame_step(f), 5]) + EGO_FRONT)
        assert box is it and cue and intent == it.choice
    assert WARMUP == k0 * log.dt
