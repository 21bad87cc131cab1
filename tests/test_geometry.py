"""Property tests for the SE(2) algebra and pose-chain recovery."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mindvla_jax import geometry as G

coord = st.floats(-50, 50, allow_nan=False)
angle = st.floats(-10, 10, allow_nan=False)
pose_st = st.tuples(coord, coord, angle).map(lambda p: np.array(p, np.float64))


def close_pose(a, b, tol=1e-8):
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=tol)
    np.testing.assert_allclose(np.cos(a[..., 2] - b[..., 2]), 1.0, atol=tol)


@settings(max_examples=60, deadline=None)
@given(pose_st, pose_st, pose_st)
def test_compose_is_associative(a, b, c):
    close_pose(G.compose(G.compose(a, b), c), G.compose(a, G.compose(b, c)))


@settings(max_examples=60, deadline=None)
@given(pose_st, st.lists(st.tuples(coord, coord), min_size=1, max_size=5))
def test_inverse_round_trips(a, pts):
    pts = np.array(pts)
    close_pose(G.compose(a, G.inverse(a)), np.zeros(3))
    np.testing.assert_allclose(G.apply_inverse(a, G.apply(a, pts)), pts, atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(st.lists(pose_st, min_size=3, max_size=6))
def test_relative_transforms_of_chain_compose(poses):
    poses = np.stack(poses)
    chained = np.zeros(3)
    chained = G.relative_transform(poses[0], poses[0])
    for k in range(1, len(poses)):
        chained = G.compose(chained, G.relative_transform(poses[k - 1], poses[k]))
    close_pose(chained, G.relative_transform(poses[0], poses[-1]), tol=1e-7)


@settings(max_examples=60, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle(a):
    w = G.wrap_angle(a)
    assert -np.pi <= w < np.pi
    assert abs(np.sin(w) - np.sin(a)) < 1e-6 and abs(np.cos(w) - np.cos(a)) < 1e-6


def test_numpy_and_jit_agree():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    pts = rng.normal(size=(4, 7, 2))
    f = jax.jit(lambda a, b, p: (G.relative_transform(a, b), G.apply(a, p)))
    r, q = f(jnp.asarray(a), jnp.asarray(b), jnp.asarray(pts))
    np.testing.assert_allclose(np.asarray(r), G.relative_transform(a, b), atol=1e-5)
    np.testing.assert_allclose(np.asarray(q), G.apply(a, pts), atol=1e-5)
    assert isinstance(G.compose(a, b), np.ndarray)


def _drive(n=120, seed=0):
    """A smooth curving drive in world coordinates with headings."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(0.03 * np.sin(np.linspace(0, 6, n)) + 0.01 * rng.normal(size=n))
    speed = 8 + np.sin(np.linspace(0, 3, n))
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[:, None] * 0.25, axis=0)
    return xy, yaw


@pytest.mark.parametrize("seed", [0, 1])
def test_recover_pose_chain_recovers_known_poses(seed):
    xy, yaw = _drive(seed=seed)
    clip_len, overlap, step = 30, 10, 20
    starts = list(range(0, len(xy) - clip_len + 1, step))
    world_poses = np.stack([[xy[s, 0], xy[s, 1], yaw[s]] for s in starts])
    clips = [G.apply_inverse(world_poses[k], xy[s:s + clip_len]) for k, s in enumerate(starts)]
    poses, residuals = G.recover_pose_chain(clips, overlap)
    expected = G.relative_transform(world_poses[0], world_poses)
    np.testing.assert_allclose(poses[:, :2], expected[:, :2], atol=1e-6)
    np.testing.assert_allclose(np.cos(poses[:, 2] - expected[:, 2]), 1.0, atol=1e-9)
    assert residuals.shape == (len(clips) - 1,) and residuals.max() < 1e-6


def test_recover_pose_chain_flags_wrong_overlap():
    # A stop-and-go turn: sliding the overlap by two points cannot be explained by a rigid motion.
    n = 80
    speed = 1.0 + 9.0 * np.abs(np.sin(np.linspace(0, 4, n)))
    yaw = np.cumsum(np.full(n, 0.06))
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[:, None] * 0.25, axis=0)
    starts = [0, 20, 40]
    world_poses = np.stack([[xy[s, 0], xy[s, 1], yaw[s]] for s in starts])
    clips = [G.apply_inverse(world_poses[k], xy[s:s + 30]) for k, s in enumerate(starts)]
    _, residuals = G.recover_pose_chain(clips, overlap=8)  # the true overlap is 10
    assert residuals.min() > 0.2  # metres, against < 1e-6 with the right overlap


def test_recover_pose_chain_rejects_bad_input():
    with pytest.raises(ValueError, match="clip 1 has shape"):
        G.recover_pose_chain([np.zeros((5, 2)), np.zeros((5, 3))], 2)
    with pytest.raises(ValueError, match="overlap"):
        G.recover_pose_chain([np.zeros((5, 2))], 1)
