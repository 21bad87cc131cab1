"""The two intent vocabularies: sizes, unique names, and index lookups that fail loudly."""

import pytest

import numpy as np

from mindvla_jax.intents import (MINDLABEL_INTENTS, VOCABULARIES, WOD_INTENTS, intent_index,
                                  mindlabel_from_trajectory)
from mindvla_jax.data.prompt import wod_intent_to_class


def test_vocabularies_have_the_papers_sizes_and_unique_names():
    assert len(WOD_INTENTS) == 3 and len(MINDLABEL_INTENTS) == 20
    assert len(set(MINDLABEL_INTENTS)) == 20 and set(VOCABULARIES) == {"wod", "mindlabel"}
    # the WOD class order is the one the WOD EgoIntent mapping produces
    assert [WOD_INTENTS[wod_intent_to_class(i)] for i in (1, 2, 3)] == ["straight", "left", "right"]


def test_intent_index_names_the_vocabulary_on_error():
    assert intent_index("mindlabel", "u_turn") == MINDLABEL_INTENTS.index("u_turn")
    with pytest.raises(ValueError, match="not a wod intent"):
        intent_index("wod", "u_turn")
    with pytest.raises(ValueError, match="unknown intent vocabulary"):
        intent_index("mind", "left")


def _traj(speeds, yaw_rate=None, lateral=None, dt=0.25):
    """A 4 Hz future from per-step speeds and yaw rates (rad/s), plus an optional lateral offset."""
    speeds = np.asarray(speeds, np.float64)
    yaw = np.cumsum(np.zeros_like(speeds) if yaw_rate is None else np.asarray(yaw_rate, np.float64) * dt)
    xy = np.cumsum(np.stack([speeds * np.cos(yaw), speeds * np.sin(yaw)], -1) * dt, axis=0)
    if lateral is not None:
        xy[:, 1] += lateral
    return xy


def test_trajectory_labeller_reads_the_manoeuvre_from_geometry():
    name = lambda t, v: MINDLABEL_INTENTS[int(mindlabel_from_trajectory(t[None], [v])[0])]
    assert name(np.zeros((20, 2)), 0.0) == "waiting"
    assert name(_traj([10.0] * 20), 10.0) == "cruising"
    assert name(_traj(np.linspace(9.5, 0.0, 20)), 10.0) == "stopping"
    assert name(_traj(np.linspace(1.0, 8.0, 20)), 0.0) == "starting"
    assert name(_traj([8.0] * 20, [0.4] * 20), 8.0) == "turning_left"
    assert name(_traj([8.0] * 20, [-0.4] * 20), 8.0) == "turning_right"
    assert name(_traj([6.0] * 20, [0.7] * 20), 6.0) == "u_turn"
    assert name(_traj([8.0] * 20, [-0.15] * 20), 8.0) == "curve_right"
    change = -3.5 * (1 - np.cos(np.pi * np.arange(1, 21) / 20)) / 2
    assert name(_traj([10.0] * 20, lateral=change), 10.0) == "lane_change_right"
    assert name(_traj([10.0] * 20, lateral=-change), 10.0) == "lane_change_left"
    assert name(_traj(np.concatenate([[12.0, 6.0, 1.0], np.zeros(17)])), 14.0) == "braking"
    assert name(_traj([-1.0] * 20), 0.0) == "reversing"
    assert name(_traj([2.0] * 20), 2.0) == "creeping"
    with pytest.raises(ValueError, match=r"\[B, T, 2\]"):
        mindlabel_from_trajectory(np.zeros((20, 2)), [0.0])
