"""SE(2) algebra for poses, trajectories and the pose chain (paper: motion-aware modulation, Eq. se2_warp, and
the appendix "Full-Sequence Pose Recovery").

A pose is an array ``[..., 3] = (x, y, yaw)``: the ego frame expressed in a parent frame, i.e. the map
``p_parent = R(yaw) @ p_local + (x, y)``. Every function is pure, broadcasts over leading axes, and works on
numpy arrays (numpy out, for the data pipeline) and on JAX arrays inside ``jit`` (JAX out).

The paper writes the relative transform as ``T_{j->i} = P_i P_j^{-1}`` with ``P`` mapping world coordinates into
the ego frame; our pose is the inverse of that ``P``, so the same transform is
``relative_transform(pose_i, pose_j) = inverse(pose_i) o pose_j``: it maps coordinates in frame j to frame i.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np


def _xp(*arrays):
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    xp = _xp(a)
    return (a + xp.pi) % (2 * xp.pi) - xp.pi


def rotation(yaw):
    """[..., 2, 2] rotation matrices."""
    xp = _xp(yaw)
    c, s = xp.cos(yaw), xp.sin(yaw)
    return xp.stack([xp.stack([c, -s], -1), xp.stack([s, c], -1)], -2)


def compose(a, b):
    """``a o b``: the pose b (given in frame a) expressed in a's parent frame."""
    xp = _xp(a, b)
    c, s = xp.cos(a[..., 2]), xp.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return xp.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], -1)


def inverse(a):
    xp = _xp(a)
    c, s = xp.cos(a[..., 2]), xp.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = -(-s * a[..., 0] + c * a[..., 1])
    return xp.stack([x, y, wrap_angle(-a[..., 2])], -1)


def apply(pose, points):
    """Map points ``[..., N, 2]`` from the pose's local frame to its parent frame."""
    xp = _xp(pose, points)
    c, s = xp.cos(pose[..., 2])[..., None], xp.sin(pose[..., 2])[..., None]
    px, py = points[..., 0], points[..., 1]
    return xp.stack([c * px - s * py + pose[..., 0:1], s * px + c * py + pose[..., 1:2]], -1)


def apply_inverse(pose, points):
    """Map points ``[..., N, 2]`` from the parent frame into the pose's local frame."""
    return apply(inverse(pose), points)


def relative_transform(pose_i, pose_j):
    """``T_{j->i}``: maps coordinates in frame j into frame i (both poses in one common frame)."""
    return compose(inverse(pose_i), pose_j)


def rotate_vectors(yaw, vectors):
    """Rotate free vectors ``[..., N, 2]`` (velocities, accelerations) by ``yaw`` (no translation)."""
    xp = _xp(yaw, vectors)
    c, s = xp.cos(yaw)[..., None], xp.sin(yaw)[..., None]
    return xp.stack([c * vectors[..., 0] - s * vectors[..., 1], s * vectors[..., 0] + c * vectors[..., 1]], -1)


def fit_rigid(src, dst):
    """Least-squares rigid 2-D transform ``T`` with ``apply(T, src) ~= dst`` (2-D Kabsch, numpy).

    src, dst: [N, 2] corresponding points (N >= 2 for a defined rotation). Returns (pose [3], max residual m).
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2:
        raise ValueError(f"fit_rigid: src {src.shape} and dst {dst.shape} must both be [N, 2]")
    cs, cd = src.mean(0), dst.mean(0)
    a, b = src - cs, dst - cd
    # maximise sum b . R(theta) a  ->  theta = atan2(sum(a_x b_y - a_y b_x), sum(a . b))
    theta = np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a * b))
    r = rotation(theta)
    t = cd - r @ cs
    pose = np.array([t[0], t[1], wrap_angle(theta)])
    residual = float(np.max(np.linalg.norm(apply(pose, src) - dst, axis=-1))) if len(src) else 0.0
    return pose, residual


def recover_pose_chain(clip_trajectories: Sequence[np.ndarray], overlap: int):
    """Stitch clips, each in its own local ego frame, into the first clip's frame.

    ``clip_trajectories``: list of [T_j, 2] position arrays; the last ``overlap`` points of clip j are the same
    physical points as the first ``overlap`` points of clip j+1. Each join is solved by rigid 2-D least squares,
    giving ``T_{(j+1)->j}``; composing along the chain gives every clip's pose in clip 0's frame.

    Returns ``(poses [J, 3], residuals [J-1])``: (x, y, yaw) of each clip's frame in clip 0's frame, and the max
    alignment error of each join in metres (large when the overlap assumption is wrong).
    """
    clips = [np.asarray(c, np.float64) for c in clip_trajectories]
    if not clips:
        raise ValueError("recover_pose_chain: no clips given")
    if overlap < 2:
        raise ValueError(f"recover_pose_chain: overlap must be >= 2 points to fix a rotation, got {overlap}")
    for j, c in enumerate(clips):
        if c.ndim != 2 or c.shape[1] != 2:
            raise ValueError(f"recover_pose_chain: clip {j} has shape {c.shape}, expected [T, 2]")
        if len(c) < overlap:
            raise ValueError(f"recover_pose_chain: clip {j} has {len(c)} points, fewer than overlap={overlap}")
    poses = [np.zeros(3)]
    residuals = []
    for j in range(len(clips) - 1):
        rel, res = fit_rigid(clips[j + 1][:overlap], clips[j][-overlap:])  # frame j+1 -> frame j
        poses.append(compose(poses[-1], rel))
        residuals.append(res)
    return np.stack(poses), np.asarray(residuals, np.float64)
