"""SE(2) algebra for poses, trajectories and the pose chain (paper: motion-aware modulation, Eq. se2_warp, and
the appendix "Full-Sequence Pose Recovery").

A pose is an array ``[..., 3] = (x, y, yaw)``: the ego frame expressed in a parent frame, i.e. the map
``p_parent = R(yaw) @ p_local + (x, y)``. Every function is pure, broadcasts over leading axes, and works on
numpy arrays (numpy out, for the data pipeline) and on JAX arrays inside ``jit`` (JAX out).

**Stitching at a standstill.** Two clips are joined by the points they share. When the car stands still those
points all coincide, the rigid fit's rotation is noise, and so is every pose after the join, while the
alignment residual stays at the noise level: the residual cannot tell. A join therefore also estimates how
well its points determine the rotation (:class:`Join`: the spread of the shared points, the noise the residual
implies, the yaw's standard error) and mixes in the *carried heading*: a car does not turn in place, so its
heading changes by at most ``MAX_CURVATURE`` radians per metre travelled. At a standstill the carried heading
decides the yaw and the translation is solved alone; in motion the points decide; in between, the two are
weighted by their inverse variances (:func:`solve_join`).

The paper writes the relative transform as ``T_{j->i} = P_i P_j^{-1}`` with ``P`` mapping world coordinates into
the ego frame; our pose is the inverse of that ``P``, so the same transform is
``relative_transform(pose_i, pose_j) = inverse(pose_i) o pose_j``: it maps coordinates in frame j to frame i.
"""

from __future__ import annotations

import dataclasses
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


# A passenger car's tightest turn has a radius of about 5 m: its heading changes by at most 0.2 rad per metre
# travelled. This bounds how far the heading carried across a join can be off.
MAX_CURVATURE = 0.2
# The smallest position noise assumed (m): float32 storage of coordinates of ~100 m.
NOISE_FLOOR = 1e-5
# The smallest velocity noise assumed (m/s) where logged velocities join the yaw estimate.
VEL_NOISE_FLOOR = 1e-3
# Heading priors never claim to be better than this (rad).
_PRIOR_FLOOR = 1e-4


@dataclasses.dataclass(frozen=True)
class Join:
    """One solved join: ``pose`` [3] maps the source clip's frame into the destination's; ``residual`` the max
    alignment error (m); ``spread`` sqrt(sum |p_i - mean|^2) of the shared points (m), the rotation's lever
    arm (0 at a standstill); ``noise`` the per-coordinate noise the residual implies (m); ``yaw_sigma`` the
    standard error of the solved yaw (rad); ``carried`` the weight of the carried heading in it (0: the points
    decide, 1: the heading is carried and only the translation is fitted)."""

    pose: np.ndarray
    residual: float
    spread: float
    noise: float
    yaw_sigma: float
    carried: float


def _yaw_fit(a: np.ndarray, b: np.ndarray, floor: float) -> tuple[float, float, float]:
    """Yaw ``theta`` rotating vectors a [N, 2] onto b, its information (1 / variance) and the per-coordinate
    noise its residual implies (at least ``floor``)."""
    cross, dot = np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a * b)
    theta = float(np.arctan2(cross, dot))
    c, s = np.cos(theta), np.sin(theta)
    res = np.stack([c * a[:, 0] - s * a[:, 1], s * a[:, 0] + c * a[:, 1]], -1) - b
    noise2 = max(float(np.sum(res ** 2)) / max(2 * len(a) - 3, 1), floor ** 2)
    return theta, float(np.hypot(cross, dot)) / noise2, float(np.sqrt(noise2))


def solve_join(src, dst, prior_yaw: float = 0.0, prior_sigma: float = np.inf, *, src_vel=None, dst_vel=None,
               noise_floor: float = NOISE_FLOOR, vel_noise_floor: float = VEL_NOISE_FLOOR) -> Join:
    """Rigid 2-D transform ``T`` with ``apply(T, src) ~= dst``, its yaw combined with other evidence.

    src, dst [N, 2] corresponding points. The points alone give yaw ``theta_pts`` (2-D Kabsch) with variance
    ``noise^2 / M``, where ``M ~ spread^2`` and ``noise`` is estimated from the fit residual (at least
    ``noise_floor``). Optional ``src_vel`` / ``dst_vel`` [N, 2] (NaN where unknown): the velocities at the same
    points, a rotation of free vectors that needs no spread (the car need only move). The prior
    ``prior_yaw +- prior_sigma`` is the carried heading. The yaw is the inverse-variance mean of all three;
    the translation is then solved for that yaw. With no prior (``inf``) and no velocities this is
    :func:`fit_rigid`; with coincident points and no motion it is the prior's yaw and a translation-only fit.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or not len(src):
        raise ValueError(f"solve_join: src {src.shape} and dst {dst.shape} must both be [N, 2], N >= 1")
    cs, cd = src.mean(0), dst.mean(0)
    a, b = src - cs, dst - cd
    theta_pts, w_pts, noise = _yaw_fit(a, b, noise_floor)
    evidence = [(theta_pts, w_pts)]
    if src_vel is not None and dst_vel is not None:
        u, v = np.asarray(src_vel, np.float64), np.asarray(dst_vel, np.float64)
        ok = np.all(np.isfinite(u), -1) & np.all(np.isfinite(v), -1)
        if ok.sum() >= 2:
            evidence.append(_yaw_fit(u[ok], v[ok], vel_noise_floor)[:2])
    if np.isfinite(prior_sigma):
        evidence.append((float(prior_yaw), 1.0 / max(float(prior_sigma), _PRIOR_FLOOR) ** 2))
    total = sum(w for _, w in evidence)
    if total == 0.0:
        theta, carried, sigma = theta_pts, 0.0, np.inf
    else:
        ref = max(evidence, key=lambda e: e[1])[0]
        theta = float(wrap_angle(ref + sum(w * wrap_angle(t - ref) for t, w in evidence) / total))
        carried = evidence[-1][1] / total if np.isfinite(prior_sigma) else 0.0
        sigma = float(1.0 / np.sqrt(total))
    t = cd - rotation(theta) @ cs
    pose = np.array([t[0], t[1], theta])
    residual = float(np.max(np.linalg.norm(apply(pose, src) - dst, axis=-1)))
    return Join(pose, residual, float(np.sqrt(np.sum(a * a))), noise, sigma, carried)


def _witnesses(clip: np.ndarray, edge: int, step: int, noise: float, max_curvature: float):
    """Points of a clip where the car's heading (in the clip's own frame) is known: ``(index, heading, sigma)``.

    * The clip point nearest the origin: the clip's frame is the car's own frame at some instant, when the
      car stood at the origin heading along +x; a point d away is off by at most ``max_curvature * d``.
    * The point ``edge`` of the shared points, with the direction of travel into it (``step = -1``) or out of
      it (``step = +1``) from the path beside it (:func:`_end_tangent`). Assumes the car drives forwards."""
    dist = np.linalg.norm(clip, axis=-1)
    k = int(np.argmin(dist))
    out = [(k, 0.0, max_curvature * float(dist[k]))]
    tangent = _end_tangent(clip, edge, step, noise)
    return out + ([(edge, *tangent)] if tangent is not None else [])


def _end_tangent(clip: np.ndarray, edge: int, step: int, noise: float, max_points: int = 16):
    """Direction of travel at ``clip[edge]`` (into it for ``step = -1``, out of it for ``+1``) and its standard
    error, from a quadratic fitted to the path beside it: y = a + b x + c x^2 in the frame of the chord, so
    the road's curvature is fitted rather than bounded. The longest stretch whose fit stays at the noise
    level (residual <= 3 x noise: the quadratic still describes it) and gives the smallest error wins."""
    e = clip[edge]
    best = None
    idx = [edge + step * m for m in range(max_points) if 0 <= edge + step * m < len(clip)]
    for n in range(4, len(idx) + 1):
        pts = clip[idx[:n]] - e
        far = pts[-1] * -step if step < 0 else pts[-1]
        chord = float(np.hypot(*far))
        if chord < 1e-9:
            continue
        u = (-pts[-1] if step < 0 else pts[-1]) / chord  # the direction of travel along the chord
        nrm = np.array([-u[1], u[0]])
        x, y = pts @ u, pts @ nrm
        design = np.stack([np.ones(n), x, x * x], -1)
        gram = design.T @ design
        if np.linalg.cond(gram) > 1e12:
            continue  # the points do not spread along the chord yet
        cov = np.linalg.inv(gram)
        coef = cov @ (design.T @ y)
        rms = float(np.sqrt(np.sum((design @ coef - y) ** 2) / max(n - 3, 1)))
        sigma_pt = max(noise, rms)
        if rms > 3 * max(noise, NOISE_FLOOR) and n > 4:
            break  # the quadratic no longer fits: longer stretches only get worse
        se = sigma_pt * float(np.sqrt(max(cov[1, 1], 0.0))) / (1 + coef[1] ** 2)
        if best is None or se < best[1]:
            best = (float(np.arctan2(u[1], u[0]) + np.arctan(coef[1])), se)
    return best


def carried_heading(dst: np.ndarray, src: np.ndarray, overlap: int, noise: float,
                    max_curvature: float = MAX_CURVATURE) -> tuple[float, float]:
    """The yaw of clip ``src``'s frame in clip ``dst``'s frame that carrying the heading gives, and its
    standard error: the last ``overlap`` points of ``dst`` are the first of ``src``.

    A car does not turn in place: between two points of its path its heading changes by at most
    ``max_curvature`` times the path length between them. So a heading known at a point A of ``dst``
    (:func:`_witnesses`) and one known at a point B of ``src`` give the yaw ``h_A - h_B``, uncertain by
    ``sigma_A + sigma_B + max_curvature * path(A, B)``, the path measured along both clips through the shared
    points (segment lengths corrected for the noise, which alone would make a standing car travel). The best
    pair wins. At a standstill A and B coincide in space and the yaw is pinned; in motion the bound is loose
    and the shared points decide (:func:`solve_join`)."""
    s = len(dst) - overlap

    def seg(c):
        d2 = np.sum(np.diff(c, axis=0) ** 2, -1) - 4.0 * noise ** 2
        return np.sqrt(np.maximum(d2, 0.0))

    segs = np.concatenate([seg(dst), seg(src)[overlap - 1:]])  # the path, in the combined index of both clips
    cum = np.concatenate([[0.0], np.cumsum(segs)])
    wa = np.asarray(_witnesses(dst, s, -1, noise, max_curvature))
    wb = np.asarray(_witnesses(src, overlap - 1, +1, noise, max_curvature))
    ia, ib = wa[:, 0].astype(int)[:, None], wb[:, 0].astype(int)[None, :] + s
    sigma = wa[:, 2:3] + wb[None, :, 2] + max_curvature * np.abs(cum[ia] - cum[ib])
    i, j = np.unravel_index(int(np.argmin(sigma)), sigma.shape)
    return float(wrap_angle(wa[i, 1] - wb[j, 1])), float(sigma[i, j])


def recover_pose_chain(clip_trajectories: Sequence[np.ndarray], overlap: int, *, details: bool = False,
                       max_curvature: float = MAX_CURVATURE, velocities: Sequence[np.ndarray] | None = None):
    """Stitch clips, each in its own local ego frame, into the first clip's frame.

    ``clip_trajectories``: list of [T_j, 2] position arrays; the last ``overlap`` points of clip j are the same
    physical points as the first ``overlap`` points of clip j+1. Each join gives ``T_{(j+1)->j}`` by
    :func:`solve_join`; composing along the chain gives every clip's pose in clip 0's frame. Where the shared
    points do not pin the rotation down (a standstill that outlasts the overlap: they all coincide) the
    heading is carried across the join (:func:`carried_heading`: the car does not turn in place)
    and only the translation is fitted.

    Returns ``(poses [J, 3], residuals [J-1])``: (x, y, yaw) of each clip's frame in clip 0's frame, and the max
    alignment error of each join in metres (large when the overlap assumption is wrong). With
    ``details=True`` also the list of J-1 :class:`Join` records, whose ``yaw_sigma`` says how well each
    join's rotation is determined (the residual cannot: at a standstill it stays small whatever the yaw).
    ``velocities``: optional [T_j, 2] per clip (NaN where unknown), the velocity at each point, used as
    rotation evidence of its own (:func:`solve_join`).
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
    joins = []
    for j in range(len(clips) - 1):
        src, dst = clips[j + 1][:overlap], clips[j][-overlap:]     # frame j+1 -> frame j
        vel = {} if velocities is None else {"src_vel": np.asarray(velocities[j + 1], np.float64)[:overlap],
                                             "dst_vel": np.asarray(velocities[j], np.float64)[-overlap:]}
        join = solve_join(src, dst, **vel)
        if join.yaw_sigma > 1e-3:  # the points leave the yaw loose: bring in the carried heading
            yaw, sigma = carried_heading(clips[j], clips[j + 1], overlap, join.noise, max_curvature)
            join = solve_join(src, dst, yaw, sigma, **vel)
        poses.append(compose(poses[-1], join.pose))
        joins.append(join)
    out = np.stack(poses), np.asarray([jn.residual for jn in joins], np.float64)
    return (*out, joins) if details else out
