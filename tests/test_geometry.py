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


# ------------------------------------------------------------------------------------------------ standstill


def _stop_clips(noise: float, seed: int, stop_s: float = 14.0, stop_at: float = 8.0, first: float = 0.0):
    """Clips as the release's frames are (16 past + 20 future points at 4 Hz, origin at the 16th), one every
    5 s (overlap 16 points = 4 s), over a drive that stands still for ``stop_s`` seconds: longer than the
    overlap, so some joins share only coincident points."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from _wod_fixtures import StopDrive

    drive = StopDrive(stop_at, stop_s)
    rng = np.random.default_rng(seed)
    refs = np.arange(first, first + 40.0, 5.0)
    truth = drive.pose(refs)
    clips = [G.apply_inverse(p, drive.xy(t + np.arange(-15, 21) * 0.25)) + noise * rng.normal(size=(36, 2))
             for p, t in zip(truth, refs)]
    return clips, G.relative_transform(truth[0], truth)


def _errors(poses, expected):
    return (float(np.linalg.norm(poses[:, :2] - expected[:, :2], axis=-1).max()),
            float(np.abs(G.wrap_angle(poses[:, 2] - expected[:, 2])).max()))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recover_pose_chain_across_a_stop_longer_than_the_overlap(seed):
    clips, expected = _stop_clips(1e-3, seed)
    poses, residuals, joins = G.recover_pose_chain(clips, 16, details=True)
    dxy, dyaw = _errors(poses, expected)
    assert dxy <= 0.1 and dyaw <= 0.01, (dxy, dyaw)
    # The joins inside the stop carried the heading and say so; the residual alone would not have told.
    assert sum(j.carried > 0.99 for j in joins) >= 2 and residuals.max() < 0.01
    # The plain rigid fit on the same clips (what the chain did before) is off by metres and radians.
    naive = [np.zeros(3)]
    for a, b in zip(clips, clips[1:]):
        naive.append(G.compose(naive[-1], G.fit_rigid(b[:16], a[-16:])[0]))
    assert _errors(np.stack(naive), expected)[1] > 0.5


def test_degenerate_rotation_is_detectable():
    """Coincident shared points: the yaw's standard error says the rotation is undetermined, whatever the
    (small) residual; a moving join is tight."""
    rng = np.random.default_rng(0)
    still = 1e-3 * rng.normal(size=(16, 2))
    j = G.solve_join(still, 1e-3 * rng.normal(size=(16, 2)) + [3.0, 1.0])
    assert j.residual < 0.01 and j.yaw_sigma > 0.1 and j.spread < 0.01
    moving = np.stack([np.linspace(0, 20, 16), np.zeros(16)], -1)
    j = G.solve_join(moving, G.apply(np.array([1.0, 2.0, 0.3]), moving) + 1e-3 * rng.normal(size=(16, 2)))
    assert j.yaw_sigma < 1e-3 and abs(j.pose[2] - 0.3) < 1e-3


@settings(max_examples=40, deadline=None)
@given(pose_st, st.floats(-3, 3), st.floats(0.05, 1.0))
def test_solve_join_carries_the_heading_at_a_standstill(rel, prior, prior_sigma):
    """All shared points coincide: the yaw is the prior's, and the translation still maps the point exactly."""
    src = np.tile([[0.7, -0.2]], (8, 1))
    dst = G.apply(rel, src)
    j = G.solve_join(src, dst, prior, prior_sigma)
    assert abs(G.wrap_angle(j.pose[2] - prior)) < 1e-9 and j.carried > 0.999
    np.testing.assert_allclose(G.apply(j.pose, src), dst, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(pose_st, st.integers(0, 2**31 - 1))
def test_solve_join_without_evidence_beyond_points_is_the_rigid_fit(rel, seed):
    """With spread points and no prior the blend is exactly fit_rigid, and exact data are recovered."""
    src = np.random.default_rng(seed).uniform(-30, 30, size=(10, 2))
    dst = G.apply(rel, src)
    j = G.solve_join(src, dst)
    pose, res = G.fit_rigid(src, dst)
    np.testing.assert_allclose(j.pose, pose, atol=1e-9)
    close_pose(j.pose, np.array([rel[0], rel[1], G.wrap_angle(rel[2])]), tol=1e-7)
    # A (wrong) loose prior does not move a well-determined yaw.
    j2 = G.solve_join(src, dst, rel[2] + 0.5, 1.0)
    assert abs(G.wrap_angle(j2.pose[2] - rel[2])) < 1e-6


@settings(max_examples=25, deadline=None)
@given(st.floats(3.0, 14.0), st.floats(2.0, 16.0), st.floats(0.0, 5.0))
def test_recover_pose_chain_through_any_stop(stop_at, stop_s, first):
    """Wherever the stop falls relative to the clips and however long it is, the chain carries the heading
    through it: float32-level data, errors far below the metres and radians of the plain rigid fit."""
    clips, expected = _stop_clips(0.0, 0, stop_s, stop_at, first)
    poses, _ = G.recover_pose_chain(clips, 16)
    dxy, dyaw = _errors(poses, expected)
    assert dxy <= 0.25 and dyaw <= 0.005, (dxy, dyaw)
