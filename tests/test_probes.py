"""The synthetic world's probes cannot be cheated: classifiers that see only what a model could read without
the decisive cue -- the current lane, the 16 past ego states and the road geometry -- score at chance on the
intent and memory probes, while the very same classifiers clearly beat chance on ordinary approach frames
(so the test can fail). Also: the counterfactual past check behind those probes, the balance of the
choices, and the occlusion probe's meaning.

The sequences take ~180 s to generate on the shared 2-core machine (one module fixture), so the tests that
use them are marked slow. Statistics: frames of one sequence share a junction and its label, so they are not
independent; accuracy is estimated leave-one-sequence-out and its interval is the shared cluster bootstrap
over sequences (:mod:`mindvla_jax.metrics.bootstrap`), never a binomial over frames.
"""

from __future__ import annotations

import numpy as np
import pytest

from mindvla_jax.data.synthetic.frames import (MEMORY_GAP_S, PAST_TOL_M, READABLE_PX, _Branches, cluster_of,
                                               command, generate_sequence, undecided_until)
from mindvla_jax.data.synthetic.planner import EGO_FRONT
from mindvla_jax.data.synthetic.render import CameraRig
from mindvla_jax.data.synthetic.road import GO_LEFT, GO_RIGHT, GO_STRAIGHT
from mindvla_jax.metrics.bootstrap import Resampler, interval

FRAMES = 150
SEQUENCES = 24
CONTROL_INTO_BOX_M = 10.0  # control frames reach this far into the box: the turn has begun


@pytest.fixture(scope="module")
def world_runs():
    """Intersection-cluster sequences (2-3 signalised boxes, mostly crossings) with one small FRONT camera:
    the probes do not depend on the rig except through pixel counts, and the cue is drawn on FRONT. The test
    split skips the rated trajectories (not needed here); its probes are computed all the same."""
    rig = CameraRig(["FRONT"], (24, 32), supersample=1)
    idx = [i for i in range(6 * SEQUENCES) if cluster_of(0, "test", i) == "intersection"][:SEQUENCES]
    return [generate_sequence(0, "test", i, rig, FRAMES, keep_world=True) for i in idx]


def _features(res, f):
    """What a model sees without the cue, summarised so that a small classifier can use it: the lane (ego
    offset from lane 0, lanes), the ego's motion from its 16 past states (speed now and 1, 2, 3.75 s ago,
    longitudinal and lateral acceleration now and its mean over the last second, lateral drift over the
    window) and the road geometry (distance to the box, curvature here, the limit, signal ahead and colour)."""
    log, world = res.log, res.scenario.world
    k = res.steps[f]
    s_front = log.ego[k, 5] + EGO_FRONT
    _, it, _ = command(world, s_front)
    light = it.light.state(k * log.dt) if it is not None and it.light is not None else -1
    past = res.metrics["past"][f]
    speed = np.hypot(past[:, 2], past[:, 3])
    motion = [speed[-1], speed[-5], speed[-9], speed[0], past[-1, 4], past[-1, 5], past[-4:, 4].mean(),
              past[-4:, 5].mean(), past[0, 1]]
    geo = [it.s_entry - s_front if it is not None else 300.0, world.lanes, float(world.route.curvature_at(s_front)),
           world.limit_at(s_front), float(light >= 0), float(light)]
    return np.array([log.ego[k, 6], *motion, *geo])


def _knn_loso(x, y, seq, k=5):
    """Leave-one-sequence-out k-nearest-neighbour predictions on standardised features."""
    pred = np.zeros(len(y), y.dtype)
    for s in np.unique(seq):
        tr, te = seq != s, seq == s
        mu, sd = x[tr].mean(0), x[tr].std(0) + 1e-6
        a, b = (x[tr] - mu) / sd, (x[te] - mu) / sd
        d = ((b[:, None, :] - a[None, :, :]) ** 2).sum(-1)
        nn = np.argsort(d, axis=1)[:, :k]
        votes = y[tr][nn]
        pred[te] = [np.bincount(v, minlength=4).argmax() for v in votes]
    return pred


def _centroid_loso(x, y, seq):
    pred = np.zeros(len(y), y.dtype)
    for s in np.unique(seq):
        tr, te = seq != s, seq == s
        mu, sd = x[tr].mean(0), x[tr].std(0) + 1e-6
        a, b = (x[tr] - mu) / sd, (x[te] - mu) / sd
        classes = np.unique(y[tr])
        cent = np.stack([a[y[tr] == c].mean(0) for c in classes])
        pred[te] = classes[np.argmin(((b[:, None, :] - cent[None]) ** 2).sum(-1), axis=1)]
    return pred


def _frame_sets(runs):
    """(features, choice, sequence) of the intent/memory probe frames and of the control frames: non-probe
    frames from 40 m before a crossing's box to CONTROL_INTO_BOX_M into it, where the driver already acts on its choice -- moving,
    and past the last step at which every option's rollout still matches the log (``undecided_until``).

    Why "acts" is checked and not assumed: generator 3's controls were cheatable partly through the approach's
    drift (a route drifted left could not turn left, ``road.MAX_DRIFT``); generator 4 aligns every approach,
    and its controls that do not yet act (stuck behind cross traffic, standing at a red start) are at chance."""
    sets = {"probe": ([], [], []), "control": ([], [], [])}
    for r in runs:
        br, until = _Branches(r.scenario), {}
        for f, lab in enumerate(r.labels):
            k = r.steps[f]
            s_front = r.log.ego[k, 5] + EGO_FRONT
            _, it, _ = command(r.scenario.world, s_front)
            if it is None or it.kind != "cross" or s_front >= it.s_entry + CONTROL_INTO_BOX_M:
                continue
            p = lab["probes"]
            if p["intent"]:            # every memory probe of the cue is an intent probe too
                key = "probe"
            elif it.s_entry - s_front <= 40.0 and r.log.ego[k, 3] > 1.0:
                if it.index not in until:
                    until[it.index] = undecided_until(r.log, r.scenario, it, br.routes(it))
                if k <= until[it.index]:
                    continue
                key = "control"
            else:
                continue
            sets[key][0].append(_features(r, f))
            sets[key][1].append(it.choice)
            sets[key][2].append(lab["frame"].rsplit("-", 1)[0])
    return {k: (np.array(x), np.array(y), np.array(s)) for k, (x, y, s) in sets.items()}


def _balanced_accuracy(pred, y, seq):
    """Mean per-choice recall (chance is 1 / number of choices whatever their frequencies, which differ from
    fold to fold) with its 95 % cluster-bootstrap interval over sequences."""
    classes = np.unique(y)
    per_frame = np.concatenate([np.stack([(pred == y) & (y == c), y == c], -1) for c in classes], -1).astype(float)
    stat = lambda t: float(np.mean([t[2 * i] / t[2 * i + 1] if t[2 * i + 1] > 0 else np.nan
                                    for i in range(len(classes))]))
    point, reps = Resampler.make(seq, replicates=2000, seed=0).ratio(stat, per_frame)
    return interval(point, reps), 1.0 / len(classes)


@pytest.mark.slow
def test_cheat_classifiers_are_at_chance_on_probes_and_not_on_approaches(world_runs):
    sets = _frame_sets(world_runs)
    xp, yp, sp = sets["probe"]
    xc, yc, sc = sets["control"]
    print("probe frames", len(yp), "sequences", len(np.unique(sp)), "choices", np.bincount(yp, minlength=4)[1:],
          "control frames", len(yc), "sequences", len(np.unique(sc)), "choices", np.bincount(yc, minlength=4)[1:])
    assert len(yp) >= 30 and len(np.unique(sp)) >= 3, (len(yp), np.unique(sp))
    assert len(yc) >= 30
    for name, fit in (("knn", _knn_loso), ("centroid", _centroid_loso)):
        acc_p, chance = _balanced_accuracy(fit(xp, yp, sp), yp, sp)
        acc_c, chance_c = _balanced_accuracy(fit(xc, yc, sc), yc, sc)
        print(name, "probe", acc_p, chance, "control", acc_c, chance_c)
        # probes: no better than chance (the 95 % interval over sequences reaches down to it); controls:
        # clearly better (the whole interval above chance), so these features and classifiers can cheat
        assert acc_p["lo"] <= chance, (name, acc_p)
        assert acc_c["lo"] > chance_c and acc_c["value"] >= chance_c + 0.15, (name, acc_c)


@pytest.mark.slow
def test_probe_pasts_are_the_same_under_every_option(world_runs):
    """An intent/memory probe frame lies before the first step where any other option's rollout leaves the
    logged motion; and at some later step the options do part (the check is not vacuous)."""
    n = 0
    for r in world_runs:
        br = _Branches(r.scenario)
        front = r.log.ego[:, 5] + EGO_FRONT
        for it in r.scenario.world.intersections:
            frames = [f for f, lab in enumerate(r.labels) if lab["probes"]["intent"]
                      and command(r.scenario.world, front[r.steps[f]])[1] is it]
            if not frames:
                continue
            until = undecided_until(r.log, r.scenario, it, br.routes(it))
            assert all(r.steps[f] + 1 <= until for f in frames)
            n += len(frames)
    assert n > 0
    assert PAST_TOL_M < 0.5


@pytest.mark.slow
def test_memory_probes_of_the_cue_have_it_only_long_before(world_runs):
    gap = int(round(MEMORY_GAP_S * 10))
    n = 0
    for r in world_runs:
        for f, lab in enumerate(r.labels):
            if not (lab["probes"]["memory"] and lab["probes"]["intent"]):
                continue
            n += 1
            assert not r.visibility[f]["nav"]
            assert any(v["nav"] for v in r.visibility[:f - gap + 1])
            assert not any(v["nav"] for v in r.visibility[f - gap + 1:f + 1])
    assert n > 0


def test_choices_are_balanced():
    """At the crossings of many drawn worlds straight, left and right are equally likely (within 4 standard
    errors of 1/3 each)."""
    from mindvla_jax.data.synthetic.scenario import build_scenario

    choices = []
    for i in range(60):
        sc = build_scenario(np.random.default_rng([5, 0, i, 0]), "intersection", 20.0)
        choices += [it.choice for it in sc.world.intersections if it.kind == "cross"]
    c = np.array(choices)
    frac = np.array([np.mean(c == o) for o in (GO_STRAIGHT, GO_LEFT, GO_RIGHT)])
    se = np.sqrt(frac * (1 - frac) / len(c))
    assert np.all(np.abs(frac - 1 / 3) < 4 * se + 1e-9), (frac, len(c))


@pytest.mark.slow
def test_occlusion_probes_hide_a_road_user_seen_just_before(world_runs):
    from mindvla_jax.data.synthetic.objects import Furniture, frame_boxes

    rig = CameraRig(["FRONT"], (24, 32), supersample=1)
    n = 0
    for r in world_runs:
        for f, ids in r.occluded.items():
            assert r.labels[f]["probes"]["occlusion"]
            vis = r.visibility[f]
            boxes = frame_boxes(Furniture(r.scenario.world), r.log, r.steps[f], tuple(r.log.ego[r.steps[f], :2]))
            for o in ids:
                assert all(o not in v for c, v in vis.items() if isinstance(v, dict) and c != "faces")
                i = int(np.nonzero(boxes.oid == o)[0][0])
                assert rig.solo_pixels(boxes, i, tuple(r.log.ego[r.steps[f], :3])) >= READABLE_PX
                earlier = [sum(v.get(o, 0.0) for c, v in r.visibility[g].items() if isinstance(v, dict) and
                               c != "faces") for g in range(max(0, f - 30), f)]
                assert max(earlier) >= READABLE_PX
                n += 1
    # every frame's label agrees with the rule's record, the frames without an occluded road user included
    # (this small rig rarely has one: a car 50 m ahead is under a pixel at 24x32; the hand-built scene below
    # checks the renderer facts the rule rests on, and the default rig counts them per split)
    for r in world_runs:
        for f, lab in enumerate(r.labels):
            assert lab["probes"]["occlusion"] == bool(r.occluded.get(f)), (r.labels[f]["frame"], n)


def test_a_car_behind_a_truck_is_occluded_not_out_of_view():
    """The occlusion rule's two renderer facts on a hand-built scene: the hidden car has no pixel in the
    visibility record, yet ray-cast alone with the same rays it covers enough pixels to be read; moved out
    from behind the truck it is seen."""
    import types

    from mindvla_jax.data.synthetic.render import VEHICLE, Boxes

    rig = CameraRig(["FRONT"], (24, 32), supersample=1)
    grey = types.SimpleNamespace(lookup=lambda xy: np.full(xy.shape[:-1] + (3,), 90.0, np.float32))

    def scene(car_y):
        return Boxes(centre=np.array([[12.0, 0.0, 1.6], [18.0, car_y, 0.75]]), yaw=np.zeros(2),
                     half=np.array([[3.5, 1.3, 1.6], [2.2, 0.9, 0.75]]),
                     colour=np.array([[200, 200, 200], [200, 30, 30]], np.float32),
                     kind=np.array([VEHICLE, VEHICLE]), extra=np.zeros(2), oid=np.array([101, 102]))

    _, vis = rig.render(grey, scene(0.0), (0.0, 0.0, 0.0))
    assert 101 in vis["FRONT"] and 102 not in vis["FRONT"]
    assert rig.solo_pixels(scene(0.0), 1, (0.0, 0.0, 0.0)) >= READABLE_PX
    _, vis = rig.render(grey, scene(3.5), (0.0, 0.0, 0.0))
    assert vis["FRONT"].get(102, 0.0) >= READABLE_PX
