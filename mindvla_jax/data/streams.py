"""Frames grouped into sequences, their global poses, and windows of consecutive frames for streaming training.

**Sequences.** Frames are grouped by the sequence id of ``context.name = "<sequence id>-<frame index>"`` across
all shards and ordered by frame index; timestamps must increase with the index.

**Poses.** Each frame gets a global pose ``(x, y, yaw)`` in the ego frame of its sequence's first frame, and a
time in seconds since that frame. The poses are recovered by stitching the frames' own state trajectories
(paper appendix "Full-Sequence Pose Recovery") with :func:`mindvla_jax.geometry.recover_pose_chain`. If every
frame of a sequence carries ``Frame.pose`` (a vehicle -> world 4x4), the poses are read from it, after each join
of the stitching has been checked against it (:class:`PoseMismatchError` beyond ``POSE_TOL``):

* A join links frame j to an earlier *partner* frame p. The shared points are frame j's 16 past states
  (observed on every frame, test frames included) at absolute times ``t_j + tau``, ``tau = -3.75 .. 0``, that
  fall inside frame p's trajectory span (its past, plus its future when present: ``[t_p - 3.75, t_p + 5]``).
  Frame p's positions at those times come from a cubic Hermite interpolant of its trajectory (tangents: its
  logged velocities on the past, finite differences on the future). When ``t_j - t_p`` is a multiple of the
  0.25 s state period the query times are knots and the interpolant returns the logged points exactly; off
  the grid, only points inside p's past (logged velocities: accurate tangents) are used while at least
  ``min_overlap`` of them remain.
* The partner is chosen to make joins exact where possible: among earlier frames with at least ``min_overlap``
  shared points, prefer those on the 0.25 s grid relative to frame j (within 1 ms), then the smallest
  off-grid offset, then the most recent. At 10 Hz, frame j joins frame j-5 (0.5 s earlier): the frames of one
  residue class form an exact chain, so the relative pose between any two window frames that are a multiple
  of 0.25 s apart (frame step 5, 10, ...) is exact, and only the links between classes are interpolated.
* Each join is solved as a two-clip chain by ``recover_pose_chain`` and composed along the partner tree. The
  join's alignment residual is kept; a residual above ``max_residual`` metres means the frames are
  inconsistent (wrong order, mixed sequences) and raises :class:`PoseRecoveryError`.
* At a standstill the shared points coincide and do not fix the rotation, whatever the residual says. Each
  join therefore weighs three pieces of evidence by their variances (:func:`mindvla_jax.geometry.solve_join`):
  the points, the logged velocities both frames have at the shared times, and the heading carried across the
  join (a car does not turn in place: :func:`mindvla_jax.geometry.carried_heading`); a stopped car's join is
  a translation-only fit. The yaw's standard error of every join is kept (``SequenceInfo.yaw_sigma``); the
  partner tree prefers, among exact candidates, the smallest accumulated yaw variance when the preferred
  partner's path is loose, and a join still undetermined beyond ``MAX_YAW_SIGMA`` raises.

**Windows.** A window is ``W`` frames ``s, s + k, ..., s + (W - 1) k`` of one sequence (``k`` = frame step, in
positions of the sorted sequence, or ``frame_step_s`` seconds converted with the data's frame period), starting
every ``stride`` positions, within one gap-free run of the sequence (:func:`contiguous_runs`: a frame-index
jump or a time step over ``GAP_FACTOR`` median steps ends a run), so a window never bridges missing frames. A
run shorter than one window gives one window padded with invalid frames when ``pad_short`` is set (otherwise
none).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from mindvla_jax import geometry
from mindvla_jax.data.schema import NUM_FUTURE, NUM_PAST, STATE_HZ
from mindvla_jax.data.skips import (CORRUPT_RECORD, INCONSISTENT_SEQUENCE, INVALID_FRAME, POSE_MISMATCH, Skip,
                                    count_skips)
from mindvla_jax.data.tfrecord import CorruptRecordError, RecordIndex, RecordReader, load_index
from mindvla_jax.data.wod import FrameFormatError, decode_frame, parse_frame_name, shard_paths

PERIOD = 1.0 / STATE_HZ  # 0.25 s
PAST_TAU = np.arange(-(NUM_PAST - 1), 1) * PERIOD      # [16] -3.75 .. 0
FUTURE_TAU = np.arange(1, NUM_FUTURE + 1) * PERIOD     # [20] 0.25 .. 5
GRID_TOL = 1e-3  # seconds: offsets this close to the 0.25 s grid count as aligned
TABLE_SUFFIX = ".frames.npz"
GAP_FACTOR = 1.5  # a time step this many median steps long is a gap (frames are missing)
_TABLE_VERSION = 2


# A join's yaw may be this uncertain (rad) before the sequence counts as unstitchable.
MAX_YAW_SIGMA = 0.05
# Frame.pose and the stitched pose of a join may differ by this much (metres, radians) before it is an error.
# A join spans 0.5 s; stitching on clean float32 states agrees to ~1e-5 m, 1 mm of position noise gives
# ~1e-3 m and ~1e-3 rad, an offset between the pose's and the trajectories' reference point of ~1 m adds up
# to ~0.1 m in a sharp turn. Mixed-up frames or a pose in another convention are off by metres or tenths of
# a radian.
POSE_TOL = (0.25, 0.05)


class PoseRecoveryError(ValueError):
    """Consecutive frames of a sequence cannot be stitched into one pose chain."""


class PoseMismatchError(PoseRecoveryError):
    """``Frame.pose`` disagrees with the poses stitched from the frames' own state trajectories."""


# ------------------------------------------------------------------------------------------------- frame table


@dataclasses.dataclass
class FrameTable:
    """The small per-frame fields of one shard that grouping, pose recovery and ``mindvla data stats`` need (no
    images), and what a skip-policy scan dropped.

    Row i describes record ``record[i]`` of the shard's :class:`RecordIndex`. ``skip_*`` [K]: the records left
    out (byte offset, reason of :mod:`mindvla_jax.data.skips`, the message that "raise" would have raised).
    """

    record: np.ndarray        # [N] int64
    name: np.ndarray          # [N] str
    timestamp: np.ndarray     # [N] int64 micros
    past: np.ndarray          # [N, 16, 6] float64
    future: np.ndarray        # [N, 20, 2] float64 (zeros where has_future is False)
    has_future: np.ndarray    # [N] bool
    world: np.ndarray         # [N, 4, 4] float64 Frame.pose (identity where has_world is False)
    has_world: np.ndarray     # [N] bool
    future_vel: np.ndarray    # [N, 20, 2] float64 logged future velocities (zeros where has_future_vel is False)
    has_future_vel: np.ndarray  # [N] bool
    rated: np.ndarray         # [N] bool: at least one preference trajectory with a score >= 0
    cameras: np.ndarray       # [N] int64 bit mask: bit c set when camera c has an image
    skip_offset: np.ndarray   # [K] int64
    skip_reason: np.ndarray   # [K] str
    skip_message: np.ndarray  # [K] str

    def __len__(self) -> int:
        return len(self.record)


def _table_path(path: Path) -> Path:
    return path.with_name(path.name + TABLE_SUFFIX)


def build_frame_table(reader: RecordReader, on_corrupt: str = "raise", skipped: list | None = None) -> FrameTable:
    """Decode and validate every record of a shard once. Under ``"skip"`` invalid frames are left out and
    recorded in the table's ``skip_*`` fields (and ``(offset, message)`` appended to ``skipped``)."""
    rows, skips = [], []
    for i in range(len(reader)):
        src = f"{reader.path}:{reader.offset(i)}"
        try:
            f = decode_frame(reader[i], src)
        except (FrameFormatError, CorruptRecordError) as e:
            if on_corrupt == "raise":
                raise
            reason = CORRUPT_RECORD if isinstance(e, CorruptRecordError) else INVALID_FRAME
            skips.append((reader.offset(i), reason, str(e)))
            if skipped is not None:
                skipped.append((reader.offset(i), str(e)))
            continue
        rows.append((i, f))
    n = len(rows)
    future, future_vel = np.zeros((n, NUM_FUTURE, 2)), np.zeros((n, NUM_FUTURE, 2))
    world = np.tile(np.eye(4), (n, 1, 1))
    for k, (_, f) in enumerate(rows):
        if f.future_states is not None:
            future[k] = f.future_states
        if f.future_vel is not None:
            future_vel[k] = f.future_vel
        if f.pose is not None:
            world[k] = f.pose
    return FrameTable(
        record=np.asarray([i for i, _ in rows], np.int64),
        name=np.asarray([f.name for _, f in rows], dtype=str),
        timestamp=np.asarray([f.timestamp_micros for _, f in rows], np.int64),
        past=np.asarray([f.past_states for _, f in rows], np.float64).reshape(n, NUM_PAST, 6),
        future=future,
        has_future=np.asarray([f.future_states is not None for _, f in rows], bool),
        world=world,
        has_world=np.asarray([f.pose is not None for _, f in rows], bool),
        future_vel=future_vel,
        has_future_vel=np.asarray([f.future_vel is not None for _, f in rows], bool),
        rated=np.asarray([any(sc >= 0 for _, sc in f.preference_trajectories) for _, f in rows], bool),
        cameras=np.asarray([sum(1 << int(c) for c in f.images) for _, f in rows], np.int64),
        skip_offset=np.asarray([o for o, _, _ in skips], np.int64),
        skip_reason=np.asarray([r for _, r, _ in skips], dtype=str),
        skip_message=np.asarray([m for _, _, m in skips], dtype=str),
    )


def load_frame_table(reader: RecordReader, on_corrupt: str = "raise") -> FrameTable:
    """The shard's :class:`FrameTable`, cached as ``<shard>.frames.npz`` and stamped like the record index.

    The cache keeps the skipped records with their reasons, so a cached reopen reports the same skips; a
    table built under "skip" that dropped records is never reused under "raise" (the rebuild raises)."""
    index: RecordIndex = reader.index
    cache = _table_path(reader.path)
    try:
        with np.load(cache, allow_pickle=False) as z:
            if (int(z["version"]), int(z["size"]), int(z["mtime_ns"]), int(z["num_records"])) == (
                    _TABLE_VERSION, index.size, index.mtime_ns, len(index)) and (
                    on_corrupt == "skip" or not len(z["skip_offset"])):
                return FrameTable(**{f.name: z[f.name] for f in dataclasses.fields(FrameTable)})
    except (OSError, KeyError, ValueError):
        pass
    table = build_frame_table(reader, on_corrupt)
    buf = io.BytesIO()
    np.savez(buf, version=_TABLE_VERSION, size=index.size, mtime_ns=index.mtime_ns, num_records=len(index),
             **dataclasses.asdict(table))
    tmp = cache.with_name(cache.name + f".tmp{os.getpid()}")
    try:
        tmp.write_bytes(buf.getvalue())
        os.replace(tmp, cache)
    except OSError:
        pass  # read-only data directory: the table stays in memory
    return table


# ------------------------------------------------------------------------------------------------------ poses


def _hermite(knots: np.ndarray, xy: np.ndarray, tangent: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of points ``xy`` [T, 2] with tangents [T, 2] at ``knots`` [T]; exact at knots."""
    k = np.clip(np.searchsorted(knots, tq, side="right") - 1, 0, len(knots) - 2)
    h = knots[k + 1] - knots[k]
    s = ((tq - knots[k]) / h)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * xy[k] + h10 * h[:, None] * tangent[k] + h01 * xy[k + 1] + h11 * h[:, None] * tangent[k + 1]


def _trajectory(past: np.ndarray, future: np.ndarray | None):
    """Knot times (relative to the frame), positions and tangents of one frame's past (+ future) states."""
    if future is None:
        return PAST_TAU, past[:, :2], past[:, 2:4]
    xy = np.concatenate([past[:, :2], future])
    fd = np.gradient(xy, PERIOD, axis=0, edge_order=2)
    return np.concatenate([PAST_TAU, FUTURE_TAU]), xy, np.concatenate([past[:, 2:4], fd[NUM_PAST:]])


def _off_grid(dt: float) -> float:
    return abs(dt - round(dt / PERIOD) * PERIOD)


def _se2_from_matrix(m: np.ndarray) -> np.ndarray:
    return np.array([m[0, 3], m[1, 3], np.arctan2(m[1, 0], m[0, 0])])


def _match_world(poses, partners, world_se2, has_world, tol, name, names):
    """Raise :class:`PoseMismatchError` at the first join whose stitched relative pose disagrees with the
    one ``Frame.pose`` gives (both ends logged) by more than ``tol = (metres, radians)``."""
    for j in np.flatnonzero(partners >= 0):
        p = int(partners[j])
        if not (has_world[j] and has_world[p]):
            continue
        want = geometry.relative_transform(world_se2[p], world_se2[j])
        got = geometry.relative_transform(poses[p], poses[j])
        dxy = float(np.hypot(*(got[:2] - want[:2])))
        dyaw = float(abs(geometry.wrap_angle(got[2] - want[2])))
        if dxy > tol[0] or dyaw > tol[1]:
            fj, fp = (names[j], names[p]) if names is not None else (f"frame {j}", f"frame {p}")
            raise PoseMismatchError(
                f"{name}: Frame.pose disagrees with the stitched pose of {fj} relative to {fp}: "
                f"{dxy:.3f} m and {dyaw:.4f} rad apart (tolerance {tol[0]} m, {tol[1]} rad); the frames' "
                f"states and poses describe different motions")


def sequence_poses(times: np.ndarray, past: np.ndarray, future: Sequence[np.ndarray | None],
                   world: np.ndarray | None = None, *, min_overlap: int = 4, max_residual: float = 0.25,
                   max_candidates: int = 64, name: str = "sequence", has_world: np.ndarray | None = None,
                   max_yaw_sigma: float = MAX_YAW_SIGMA, pose_tol: tuple[float, float] = POSE_TOL,
                   names: Sequence[str] | None = None, details: bool = False):
    """Global poses of one time-ordered sequence.

    times [N] seconds (increasing); past [N, 16, 6]; future: N arrays [20, 2] or None; world [N, 4, 4] or None
    (``Frame.pose``; ``has_world`` [N] says which rows are logged, default all). The frames are stitched
    (module docstring). Where ``Frame.pose`` is logged on both frames of a join it is checked against the
    stitched relative pose (:class:`PoseMismatchError` beyond ``pose_tol``); when every frame has it, the
    poses are read from it (and used unchecked if the states cannot be stitched at all). A join whose
    rotation is determined neither by its shared points nor by the carried heading (yaw standard error
    above ``max_yaw_sigma`` rad) raises :class:`PoseRecoveryError`.

    Returns ``(poses [N, 3], residuals [N], partners [N])``: poses in frame 0's ego frame, the alignment
    residual (m) of each frame's join and the partner index (-1 for frame 0, and for every frame when the
    poses come from ``world``). ``details=True`` adds a dict: ``yaw_sigma`` [N] (rad), ``carried`` [N] (the
    carried heading's weight in each join's yaw), ``source`` ("frame.pose" or "stitched").
    """
    n = len(times)
    times = np.asarray(times, np.float64)
    if n and np.any(np.diff(times) <= 0):
        raise PoseRecoveryError(f"{name}: timestamps must increase with the frame index")
    if world is not None:
        has_world = np.ones(n, bool) if has_world is None else np.asarray(has_world, bool)
        world_se2 = np.stack([_se2_from_matrix(m) for m in world])
    all_world = world is not None and bool(has_world.all())
    try:
        poses, residuals, partners, sig, car = _stitch(times, past, future, min_overlap, max_residual,
                                                        max_candidates, max_yaw_sigma, name, names)
    except PoseRecoveryError:
        if not all_world:
            raise
        poses = None  # unstitchable (a gap) but every frame is logged: the poses stand on their own
    if world is not None and poses is not None:
        _match_world(poses, partners, world_se2, has_world, pose_tol, name, names)
    if all_world:
        out = (geometry.relative_transform(world_se2[:1], world_se2), np.zeros(n), np.full(n, -1))
        info = {"yaw_sigma": np.zeros(n), "carried": np.zeros(n), "source": "frame.pose"}
    else:
        out = (poses, residuals, partners)
        info = {"yaw_sigma": sig, "carried": car, "source": "stitched"}
    return (*out, info) if details else out


_LOOSE_YAW = 1e-3  # rad: a join this uncertain makes the stitcher look for a better partner


def _join(j: int, p: int, tq: np.ndarray, shared: np.ndarray, past: np.ndarray, trajectories: list):
    """Solve the join of frame j to its partner p over the shared points (``recover_pose_chain`` on two clips)."""
    knots, xy, tan = trajectories[p]
    i0 = int(np.flatnonzero(shared)[0])
    tq = np.clip(tq[shared], knots[0], knots[-1])
    # Two clips: frame p's trajectory up to the shared points, then the shared points (frame j's past,
    # interpolated in frame p); frame j's past from the shared points on, which ends at its own origin. The
    # points around the shared ones are what carries the heading across a standstill
    # (geometry.carried_heading); logged velocities, where both frames have them (frame p's past knots hit
    # exactly), are rotation evidence of their own.
    before = knots < tq[0] - 1e-9
    clip_p = np.concatenate([xy[before], _hermite(knots, xy, tan, tq)])
    k = np.clip(np.searchsorted(PAST_TAU, tq), 0, NUM_PAST - 1)
    vel_p = np.where((np.abs(PAST_TAU[k] - tq) < GRID_TOL)[:, None], past[p][k, 2:4], np.nan)
    vel_p = np.concatenate([np.full((int(before.sum()), 2), np.nan), vel_p])
    chain, res, joins = geometry.recover_pose_chain([clip_p, past[j][i0:, :2]], overlap=len(tq), details=True,
                                                    velocities=[vel_p, past[j][i0:, 2:4]])
    return chain[1], joins[0]


def _stitch(times, past, future, min_overlap, max_residual, max_candidates, max_yaw_sigma, name, names):
    """The partner tree (module docstring). Each frame's yaw variance is accumulated along the tree. When the
    preferred partner's path is loose (a weak join on it: slow motion out of or into a standstill), the other
    exact (on-grid) candidates with a smaller accumulated variance are solved too and the smallest total
    wins, so one weak join does not tilt every later frame of the sequence."""
    n = len(times)
    poses = np.zeros((n, 3))
    residuals, yaw_sigma, carried, yaw_var = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    partners = np.full(n, -1)
    label = (lambda k: names[k]) if names is not None else (lambda k: f"frame {k}")
    trajectories = [_trajectory(past[i], future[i]) for i in range(n)]
    span_end = np.asarray([tr[0][-1] for tr in trajectories])  # every trajectory starts at PAST_TAU[0]
    for j in range(1, n):
        ps = np.arange(j - 1, max(-1, j - 1 - max_candidates), -1)
        dts = times[j] - times[ps]
        tqs = dts[:, None] + PAST_TAU[None, :]                                  # [P, 16]
        shared = (tqs >= PAST_TAU[0] - 1e-9) & (tqs <= span_end[ps, None] + 1e-9)
        offs = np.round(np.abs(dts - np.round(dts / PERIOD) * PERIOD), 6)
        off_grid = offs > GRID_TOL
        # Off the grid: interpolate only where logged velocities exist (frame p's past), while enough remain.
        past_only = shared & (tqs <= 0)
        narrow = off_grid & (past_only.sum(1) >= min_overlap)
        shared = np.where(narrow[:, None], past_only, shared)
        ok = np.flatnonzero(shared.sum(1) >= min_overlap)
        if not len(ok):
            raise PoseRecoveryError(
                f"{name}: {label(j)} (t = {times[j] - times[0]:.3f} s) shares fewer than {min_overlap} state "
                f"points with every earlier frame; the sequence has a gap that cannot be stitched")
        # Preferred: on the grid, then the smallest offset, then the most recent. After it, the exact
        # candidates with the smallest accumulated yaw variance.
        first = ok[np.lexsort((dts[ok], np.where(off_grid[ok], offs[ok], 0.0), off_grid[ok]))[0]]
        exact = [c for c in ok[~off_grid[ok]] if c != first]
        exact = sorted(exact, key=lambda c: yaw_var[ps[c]])[:8]
        best = None
        for rank, c in enumerate([first] + exact):
            p = int(ps[c])
            if rank and yaw_var[best[0]] + best[2].yaw_sigma ** 2 <= yaw_var[p] + _LOOSE_YAW ** 2:
                break  # no candidate left can beat the best so far by more than a tight join's variance
            rel, jn = _join(j, p, tqs[c], shared[c], past, trajectories)
            if jn.residual > max_residual:
                if rank == 0:
                    raise PoseRecoveryError(
                        f"{name}: joining {label(j)} to {label(p)} leaves an alignment residual of "
                        f"{jn.residual:.3f} m (> max_residual = {max_residual} m); the frames' trajectories are "
                        f"inconsistent")
                continue
            if best is None or yaw_var[p] + jn.yaw_sigma ** 2 < yaw_var[best[0]] + best[2].yaw_sigma ** 2:
                best = (p, rel, jn)
        p, rel, jn = best
        if jn.yaw_sigma > max_yaw_sigma:
            raise PoseRecoveryError(
                f"{name}: joining {label(j)} to {label(p)}: the rotation is undetermined (shared points spread "
                f"{jn.spread:.3f} m, yaw standard error {jn.yaw_sigma:.3f} rad > {max_yaw_sigma}) and no "
                f"heading can be carried across it")
        poses[j] = geometry.compose(poses[p], rel)
        residuals[j], yaw_sigma[j], carried[j] = jn.residual, jn.yaw_sigma, jn.carried
        yaw_var[j] = yaw_var[p] + jn.yaw_sigma ** 2
        partners[j] = p
    return poses, residuals, partners, yaw_sigma, carried


# ---------------------------------------------------------------------------------------------------- windows


def window_starts(n: int, window: int, stride: int, frame_step: int, pad_short: bool) -> list[np.ndarray]:
    """Position arrays [W] (-1 = padding) of every window of an n-frame sequence."""
    if window < 1 or stride < 1 or frame_step < 1:
        raise ValueError(f"window={window}, stride={stride}, frame_step={frame_step} must all be >= 1")
    span = (window - 1) * frame_step
    if n == 0:
        return []
    if n <= span:
        if not pad_short:
            return []
        pos = np.arange(window) * frame_step
        return [np.where(pos < n, pos, -1)]
    return [s + np.arange(window) * frame_step for s in range(0, n - span, stride)]


def contiguous_runs(frame_index: np.ndarray, time: np.ndarray, max_gap: float = GAP_FACTOR) -> np.ndarray:
    """``[R, 2]`` (start, stop) positions of the gap-free runs of a sorted sequence.

    A gap is a jump of the frame index by more than 1 (a frame is missing), or a time step longer than
    ``max_gap`` times the sequence's median step (frames dropped without renumbering)."""
    n = len(frame_index)
    if n < 2:
        return np.asarray([[0, n]], np.int64)
    dt = np.diff(np.asarray(time, np.float64))
    period = float(np.median(dt))
    cut = (np.diff(np.asarray(frame_index)) > 1) | (dt > max_gap * period)
    edges = np.concatenate([[0], np.flatnonzero(cut) + 1, [n]])
    return np.stack([edges[:-1], edges[1:]], -1).astype(np.int64)


@dataclasses.dataclass
class SequenceInfo:
    """One sequence, frames sorted by index: where each frame lives and its pose and time.

    ``runs`` [R, 2]: (start, stop) positions of the gap-free stretches (:func:`contiguous_runs`); windows
    never cross from one run to the next. ``yaw_sigma`` / ``carried`` [N]: each frame's join yaw standard
    error (rad) and the weight the carried heading had in it (1 at a standstill). ``has_future``, ``rated``
    [N] bool and ``cameras`` [N] bit masks are what ``mindvla data stats`` counts."""

    sequence_id: str
    shard: np.ndarray          # [N] int, index into WindowIndex.readers
    record: np.ndarray         # [N] int, record index within that shard
    names: np.ndarray          # [N] str
    frame_index: np.ndarray    # [N] int
    time: np.ndarray           # [N] float64 seconds since the first frame
    pose: np.ndarray           # [N, 3] in the first frame's ego frame
    residual: np.ndarray       # [N] join residual (m)
    pose_source: str           # "frame.pose" or "stitched"
    runs: np.ndarray = None            # [R, 2]
    yaw_sigma: np.ndarray = None       # [N]
    carried: np.ndarray = None         # [N]
    has_future: np.ndarray = None      # [N]
    rated: np.ndarray = None           # [N]
    cameras: np.ndarray = None         # [N]

    def __post_init__(self):
        n = len(self.names)
        if self.runs is None:
            self.runs = np.asarray([[0, n]], np.int64)
        for f, dtype in (("yaw_sigma", float), ("carried", float), ("has_future", bool), ("rated", bool),
                         ("cameras", np.int64)):
            if getattr(self, f) is None:
                setattr(self, f, np.zeros(n, dtype))


class WindowIndex:
    """All sequences of a set of shards and their windows.

    ``index.windows[i] = (sequence number, positions [W])``, read with ``get_window(i)``; ``index.readers[s]``
    reads shard s. Picklable.

    Under ``on_corrupt="skip"`` a corrupt record, an invalid or duplicated frame, and a sequence that cannot
    be stitched (or whose ``Frame.pose`` disagrees with the stitching) are left out, each recorded as a
    :class:`~mindvla_jax.data.skips.Skip` in ``index.skips`` and counted in ``summary()["skips"]``; under
    ``"raise"`` the same failures raise with the same message. Windows are cut within the gap-free runs of
    each sequence (``SequenceInfo.runs``): a window never bridges missing frames.
    """

    def __init__(self, data: str | os.PathLike | Sequence[str | os.PathLike], *, window: int = 1,
                 stride: int = 1, frame_step: int = 1, pad_short: bool = True, on_corrupt: str = "raise",
                 min_overlap: int = 4, max_residual: float = 0.25, frame_step_s: float = 0.0):
        self.paths = shard_paths(data)
        self.window, self.stride = window, stride
        self.on_corrupt = on_corrupt
        self.skips: list[Skip] = []
        self.readers = [RecordReader(p, on_corrupt, load_index(p, on_corrupt)) for p in self.paths]
        tables = [load_frame_table(r, on_corrupt) for r in self.readers]
        for path, reader, t in zip(self.paths, self.readers, tables):
            for off, reason in zip(reader.index.corrupt_offsets, reader.index.corrupt_reasons):
                self.skips.append(Skip(str(path), CORRUPT_RECORD, f"{path}:{int(off)}",
                                       f"{path}: corrupt TFRecord record at byte offset {int(off)}: {reason}"))
            for off, reason, msg in zip(t.skip_offset, t.skip_reason, t.skip_message):
                self.skips.append(Skip(str(path), str(reason), f"{path}:{int(off)}", str(msg)))
        groups: dict[str, list[tuple[int, int, int, int, str]]] = {}
        for s, t in enumerate(tables):
            for row in range(len(t)):
                name = str(t.name[row])
                seq, idx = parse_frame_name(name, f"{self.paths[s]}:{self.readers[s].offset(int(t.record[row]))}")
                groups.setdefault(seq, []).append((idx, s, row, int(t.record[row]), name))
        self.sequences: list[SequenceInfo] = []
        for seq in sorted(groups):
            rows = self._unique(seq, sorted(groups[seq]))
            idxs = [r[0] for r in rows]
            ts = np.asarray([tables[s].timestamp[row] for _, s, row, _, _ in rows], np.int64)
            times = (ts - ts[0]) / 1e6
            past = np.stack([tables[s].past[row] for _, s, row, _, _ in rows])
            future = [tables[s].future[row] if tables[s].has_future[row] else None for _, s, row, _, _ in rows]
            has_world = np.asarray([bool(tables[s].has_world[row]) for _, s, row, _, _ in rows])
            world = np.stack([tables[s].world[row] for _, s, row, _, _ in rows]) if has_world.any() else None
            names = [r[4] for r in rows]
            try:
                pose, residual, _, info = sequence_poses(
                    times, past, future, world, has_world=has_world, min_overlap=min_overlap,
                    max_residual=max_residual, name=f"sequence {seq!r}", names=names, details=True)
            except PoseRecoveryError as e:
                if on_corrupt == "raise":
                    raise
                reason = POSE_MISMATCH if isinstance(e, PoseMismatchError) else INCONSISTENT_SEQUENCE
                self.skips.append(Skip(str(self.paths[rows[0][1]]), reason, f"sequence {seq}", str(e), len(rows)))
                continue
            self.sequences.append(SequenceInfo(
                sequence_id=seq, shard=np.asarray([r[1] for r in rows]), record=np.asarray([r[3] for r in rows]),
                names=np.asarray(names, dtype=str), frame_index=np.asarray(idxs), time=times,
                pose=pose, residual=residual, pose_source=info["source"],
                runs=contiguous_runs(np.asarray(idxs), times), yaw_sigma=info["yaw_sigma"], carried=info["carried"],
                has_future=np.asarray([bool(tables[s].has_future[row]) for _, s, row, _, _ in rows]),
                rated=np.asarray([bool(tables[s].rated[row]) for _, s, row, _, _ in rows]),
                cameras=np.asarray([int(tables[s].cameras[row]) for _, s, row, _, _ in rows], np.int64)))
        self._tables = tables  # kept for frame_arrays (stats); dropped when pickled
        # A frame step in seconds (``frame_step_s`` > 0) overrides the one in frames: the model's memory is
        # trained and evaluated at one spacing in time, whatever the data's frame rate.
        self.frame_step = frame_steps(frame_step_s, self.frame_period()) if frame_step_s > 0 else frame_step
        frame_step = self.frame_step
        self.windows: list[tuple[int, np.ndarray]] = [
            (q, np.where(pos >= 0, pos + a, -1)) for q, info in enumerate(self.sequences) for a, b in info.runs
            for pos in window_starts(int(b - a), window, stride, frame_step, pad_short)]

    def _unique(self, seq: str, rows: list) -> list:
        """``rows`` without repeated frame indices: a repeat raises, or under "skip" is dropped as an invalid
        frame (the first occurrence, in shard order, is kept)."""
        out = []
        for r in rows:
            if out and out[-1][0] == r[0]:
                first = f"{self.paths[out[-1][1]]}:{self.readers[out[-1][1]].offset(out[-1][3])}"
                where = f"{self.paths[r[1]]}:{self.readers[r[1]].offset(r[3])}"
                err = FrameFormatError(first, "frame.context.name",
                                       f"frame {seq}-{r[0]} appears more than once (also at {[where]})")
                if self.on_corrupt == "raise":
                    raise err
                self.skips.append(Skip(str(self.paths[r[1]]), INVALID_FRAME, where, str(err)))
                continue
            out.append(r)
        return out

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_tables", None)
        state.pop("frame_position", None)   # derived: rebuilt on first use
        return state

    @functools.cached_property
    def frame_position(self) -> dict[str, tuple[int, int]]:
        """Frame name -> (sequence number, position in it): where a frame named by the user (a fan-out
        target, a picture's road) sits in the index."""
        return {name: (q, i) for q, info in enumerate(self.sequences) for i, name in enumerate(info.names)}

    @property
    def runs(self) -> list[tuple[int, int, int]]:
        """Every gap-free run of every sequence as ``(sequence number, start, stop)`` positions: the units a
        stream (training's :class:`StreamSchedule`, evaluation's streams) follows without a reset."""
        return [(q, int(a), int(b)) for q, info in enumerate(self.sequences) for a, b in info.runs]

    def __len__(self) -> int:
        return len(self.windows)

    def frame_bytes(self, seq: int, pos: int) -> tuple[bytes, str]:
        """Serialized frame at position ``pos`` of sequence ``seq`` and its ``"shard:offset"`` source."""
        info = self.sequences[seq]
        reader = self.readers[int(info.shard[pos])]
        rec = int(info.record[pos])
        return reader[rec], f"{reader.path}:{reader.offset(rec)}"

    def get_window(self, i: int) -> dict:
        """Raw window ``i``: serialized frames (``b""`` for padding), sources, pose [W, 3], time [W], valid [W].

        Times are seconds since the sequence's first frame, poses in its ego frame (see the module docstring).
        """
        seq, positions = self.windows[i]
        return self.window_at(seq, positions)

    def window_at(self, seq: int, positions: np.ndarray) -> dict:
        """The raw window of sequence number ``seq`` at ``positions`` [W] (-1 = padding), as :meth:`get_window`."""
        positions = np.asarray(positions)
        info = self.sequences[seq]
        valid = positions >= 0
        safe = np.where(valid, positions, 0)
        records, sources = [], []
        for pos, ok in zip(safe, valid):
            data, src = self.frame_bytes(seq, int(pos)) if ok else (b"", "")
            records.append(data)
            sources.append(src)
        names = [str(info.names[p]) if ok else "" for p, ok in zip(safe, valid)]
        return {"records": records, "sources": sources, "names": names, "sequence_id": info.sequence_id,
                "pose": np.where(valid[:, None], info.pose[safe], 0.0).astype(np.float32),
                "time": np.where(valid, info.time[safe], 0.0).astype(np.float32),
                "valid": valid}

    def frame_period(self) -> float:
        """The median time between consecutive frames over all sequences, in seconds (0.1 s for WOD-E2E and
        the synthetic world); what a frame step given in seconds is converted with."""
        gaps = np.concatenate([np.diff(s.time) for s in self.sequences if len(s.time) > 1] or [np.zeros(0)])
        return float(np.median(gaps)) if len(gaps) else 0.0

    def summary(self) -> dict:
        """Counts for logs: shards, sequences, frames, windows, gaps (run boundaries inside sequences), the
        largest join residual and yaw uncertainty, and the skips (:func:`~mindvla_jax.data.skips.count_skips`)."""
        res = [float(s.residual.max()) if len(s.residual) else 0.0 for s in self.sequences]
        sig = [float(s.yaw_sigma.max()) if len(s.yaw_sigma) else 0.0 for s in self.sequences]
        return {"shards": len(self.paths), "sequences": len(self.sequences),
                "frames": int(sum(len(s.names) for s in self.sequences)), "windows": len(self.windows),
                "gaps": int(sum(len(s.runs) - 1 for s in self.sequences)),
                "max_join_residual_m": max(res, default=0.0), "max_join_yaw_sigma_rad": max(sig, default=0.0),
                "skips": count_skips(self.skips)}

    def frame_arrays(self, seq: int) -> dict[str, np.ndarray]:
        """The state arrays of sequence ``seq``'s frames, in order, from the frame tables (no decoding):
        ``past_states`` [N, 16, 6], ``future_xy`` [N, 20, 2], ``has_future`` [N], ``future_vel`` [N, 20, 2],
        ``has_future_vel`` [N]. Available on the index that read the shards (not after pickling)."""
        info = self.sequences[seq]
        tables = self.__dict__.get("_tables")
        if tables is None:
            raise RuntimeError("frame_arrays: this WindowIndex was unpickled; its frame tables are not kept")
        rows = {}
        for s in np.unique(info.shard):
            t = tables[int(s)]
            rows[int(s)] = {int(r): k for k, r in enumerate(t.record)}
        pick = [(int(s), rows[int(s)][int(r)]) for s, r in zip(info.shard, info.record)]
        get = lambda f: np.stack([getattr(tables[s], f)[k] for s, k in pick])  # noqa: E731
        return {"past_states": get("past"), "future_xy": get("future"), "has_future": get("has_future"),
                "future_vel": get("future_vel"), "has_future_vel": get("has_future_vel")}


def frame_steps(seconds: float, period: float) -> int:
    """Frames per step of ``seconds`` at a frame ``period`` (s); at least 1."""
    if seconds <= 0:
        raise ValueError(f"frame step must be positive seconds, got {seconds}")
    return max(1, int(round(seconds / period))) if period > 0 else 1


def frames_dir(data: str | os.PathLike | Sequence[str | os.PathLike]) -> Path:
    """The directory holding the shards (where ``labels.jsonl`` is looked for)."""
    return shard_paths(data)[0].parent


# ------------------------------------------------------------------------------------------ stream schedule


class StreamSchedule:
    """Which window of which sequence every batch row reads at every training step (stateful streaming).

    Each row of the global batch follows one sequence through consecutive windows, so the memory channel the
    row ends window k with is the channel it starts window k + 1 with; when a sequence is used up the row
    moves on to its next sequence and its channel is reset. A row's stream of one sequence is the frames
    ``o, o + k, o + 2k, ...`` (``k`` = frame step in positions, ``o`` a per-visit offset in ``[0, k)`` so that
    every frame is used over the epochs), cut into windows of ``window`` frames; the last window of a visit is
    padded (-1) where the sequence ends.

    Visits are dealt deterministically: visit ``v`` is epoch ``v // S`` (a seeded permutation of the ``S``
    sequences) position ``v % S``, and row ``r`` takes visits ``r, r + B, r + 2B, ...``. So the plan of step
    ``i`` is a pure function of ``(seed, i)``: any process computes the rows it owns with no communication, a
    resumed run continues exactly, and the rows of different processes never read the same visit.
    """

    def __init__(self, lengths, batch_size: int, window: int, frame_step: int, seed: int = 0,
                 rows: range | None = None, shuffle: bool = True, random_offset: bool = True):
        self.lengths = np.asarray(lengths, np.int64)
        if len(self.lengths) == 0 or np.any(self.lengths < 1):
            raise ValueError(f"stream schedule: need at least one non-empty sequence, got lengths {list(lengths)}")
        if window < 1 or frame_step < 1 or batch_size < 1:
            raise ValueError(f"stream schedule: window={window}, frame_step={frame_step}, batch_size={batch_size} "
                             "must all be >= 1")
        self.batch_size, self.window, self.frame_step, self.seed = batch_size, window, frame_step, seed
        self.shuffle, self.random_offset = shuffle, random_offset
        self.rows = range(batch_size) if rows is None else rows
        self._epochs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._cum: dict[int, list[int]] = {r: [0] for r in self.rows}  # row -> cumulative windows per visit
        import threading
        self._lock = threading.Lock()

    # visits
    def _epoch(self, e: int):
        got = self._epochs.get(e)
        if got is None:
            s = len(self.lengths)
            rng = np.random.default_rng([self.seed, e])
            order = rng.permutation(s) if self.shuffle else np.arange(s)
            span = np.minimum(self.frame_step, self.lengths[order])
            offsets = rng.integers(0, span) if self.random_offset else np.zeros(s, np.int64)
            got = self._epochs[e] = (order, offsets)
        return got

    def visit(self, v: int) -> tuple[int, int]:
        """(sequence number, frame offset) of visit ``v``."""
        order, offsets = self._epoch(v // len(self.lengths))
        j = v % len(self.lengths)
        return int(order[j]), int(offsets[j])

    def windows_of_visit(self, v: int) -> int:
        seq, off = self.visit(v)
        frames = -(-(int(self.lengths[seq]) - off) // self.frame_step)
        return -(-frames // self.window)

    # rows
    def locate(self, row: int, step: int) -> tuple[int, int]:
        """(visit, window within the visit) that ``row`` reads at ``step``."""
        with self._lock:
            cum = self._cum[row]
            while cum[-1] <= step:
                cum.append(cum[-1] + self.windows_of_visit(row + (len(cum) - 1) * self.batch_size))
            j = int(np.searchsorted(cum, step, side="right")) - 1
        return row + j * self.batch_size, step - cum[j]

    def plan(self, step: int) -> list[dict]:
        """One entry per owned row: ``row``, ``sequence`` (number), ``visit``, ``window`` (index within the
        visit), ``positions`` [W] (-1 = padding) and ``start`` (the row begins a new sequence: reset its
        channel)."""
        out = []
        for r in self.rows:
            v, w = self.locate(r, step)
            seq, off = self.visit(v)
            pos = off + (w * self.window + np.arange(self.window)) * self.frame_step
            pos = np.where(pos < self.lengths[seq], pos, -1)
            out.append({"row": r, "sequence": seq, "visit": v, "window": w, "positions": pos, "start": w == 0})
        return out
