"""The generator's fast paths give the values of the plain formulas they replace, exactly.

Why exact: a speed-up of the synthetic world must not change a single byte of what a seed generates (the
shards, the labels), or the study's results and every cached split would silently describe another world
(``generate.GENERATOR_VERSION`` is bumped only when the world is meant to change). Each fast path is checked
against the straightforward formula on random inputs, including the edge cases it handles differently
(points off the texture, the ends of a path window, non-default supersampling)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings, strategies as st

from mindvla_jax.data.synthetic.planner import LaneShift
from mindvla_jax.data.synthetic.render import CameraRig
from mindvla_jax.data.synthetic.road import STEP, right_normal
from mindvla_jax.data.synthetic.scenario import build_scenario
from mindvla_jax.data.synthetic.texture import GRASS, RES, GroundTexture

_SC = build_scenario(np.random.default_rng([0, 1, 3, 0]), "intersection", 10.0)   # a route with turns


def _project_reference(path, points, s_lo, s_hi):
    """Path.project as first written: broadcast differences and dot products over the last axis."""
    i0 = int(max(0, math.floor(s_lo / STEP)))
    i1 = int(min(path.n, math.ceil(s_hi / STEP) + 1))
    if i1 - i0 < 2:
        i0, i1 = max(0, min(i0, path.n - 2)), max(2, min(i1, path.n))
    seg = path.xy[i0:i1:4]
    diff = points[:, None, :] - seg[None, :, :]
    jc = np.argmin(np.einsum("nkc,nkc->nk", diff, diff), axis=1) * 4 + i0
    cand = np.clip(jc[:, None] + np.arange(-4, 5)[None, :], i0, i1 - 1)
    diff = points[:, None, :] - path.xy[cand]
    j = cand[np.arange(len(points)), np.argmin(np.einsum("nkc,nkc->nk", diff, diff), axis=1)] - i0
    base = path.xy[i0:i1][j]
    h = path.heading[i0 + j]
    rel = points - base
    s = np.clip((i0 + j) * STEP + np.einsum("nc,nc->n", rel, np.stack([np.cos(h), np.sin(h)], -1)), 0.0,
                path.length)
    return s, np.einsum("nc,nc->n", rel, right_normal(h))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 300), st.floats(-20.0, 400.0), st.floats(1.0, 300.0))
def test_path_projection_equals_the_reference_formula(seed, n, s_lo, span):
    path = _SC.world.route
    rng = np.random.default_rng(seed)
    s = rng.uniform(-10.0, path.length + 10.0, n)
    pts = path.point(np.clip(s, 0.0, path.length), rng.uniform(-8.0, 8.0, n)) + rng.normal(0.0, 0.3, (n, 2))
    got, want = path.project(pts, s_lo, s_lo + span), _project_reference(path, pts, s_lo, s_lo + span)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_texture_lookup_equals_the_masked_gather():
    tex = GroundTexture(_SC.world, np.random.default_rng(5))
    rng = np.random.default_rng(0)
    lo, hi = np.array([tex.x0, tex.y0]) - 30.0, np.array([tex.x0 + tex.w * RES, tex.y0 + tex.h * RES]) + 30.0
    xy = rng.uniform(lo, hi, (4, 500, 2))                       # a batch shape, points on and off the texture
    c = np.floor((xy[..., 0] - tex.x0) / RES).astype(np.int64)
    r = np.floor((xy[..., 1] - tex.y0) / RES).astype(np.int64)
    inside = (c >= 0) & (c < tex.w) & (r >= 0) & (r < tex.h)
    want = np.empty(xy.shape[:-1] + (3,), np.uint8)
    want[...] = GRASS
    want[inside] = tex.texels[r[inside], c[inside]]
    assert 0 < inside.mean() < 1
    got = tex.lookup(xy)
    assert got.dtype == np.uint8 and np.array_equal(got, want)


def test_supersampled_images_are_the_block_means():
    rng = np.random.default_rng(1)
    for ss in (1, 2, 3):
        rig = CameraRig(["FRONT"], (16, 24), supersample=ss)
        for _ in range(20):
            colour = (rng.random((16 * ss, 24 * ss, 3)) * 255).astype(np.float32)
            want = colour.reshape(16, ss, 24, ss, 3).mean((1, 3))
            assert np.array_equal(rig._downsample(colour), want)


@given(st.floats(-50.0, 50.0), st.floats(-7.0, 7.0), st.floats(-7.0, 7.0), st.floats(1.0, 60.0))
def test_lane_offset_array_equals_the_clipped_blend(s_start, d_from, d_to, length):
    sh = LaneShift(s_start, d_from, d_to, length)
    s = np.linspace(s_start - 2 * length, s_start + 2 * length, 41)
    u = np.clip((s - s_start) / length, 0.0, 1.0)
    assert np.array_equal(sh.d_array(s), d_from + (d_to - d_from) * 0.5 * (1.0 - np.cos(np.pi * u)))


def test_box_occupancy_memo_answers_as_the_direct_test_and_a_reduced_snapshot_asks_afresh():
    from mindvla_jax.data.synthetic.planner import Snapshot, _box_occupied, _box_occupied_now

    it = _SC.world.intersections[0]
    rng = np.random.default_rng(3)
    for trial in range(40):
        n = int(rng.integers(0, 7))
        xy = it.centre + rng.uniform(-2.5, 2.5, (n, 2)) * it.half_size
        snap = Snapshot(0.0, np.arange(n), xy, rng.uniform(-3.2, 3.2, n), rng.uniform(0, 12, n), np.full(n, 4.5),
                        np.full(n, 1.9), rng.random(n) < 0.5, np.zeros((0, 2)), np.zeros((0, 2)))
        for by_cross in (True, False, True):          # the repeat is answered from the memo
            assert _box_occupied(it, snap, by_cross) == _box_occupied_now(it, snap, by_cross)
        for vid in range(n):                          # without a vehicle, the memo must not answer for it
            less = snap.without(vid)
            assert less.occupied == {} and snap.occupied
            for by_cross in (True, False):
                assert _box_occupied(it, less, by_cross) == _box_occupied_now(it, less, by_cross)
