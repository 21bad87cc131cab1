"""``mindvla drive``: closed-loop driving in the procedural world, the model next to the expert and baselines.

    mindvla drive --workdir runs/synth-tiny [--workdir runs/synth-tiny-ego] --scenarios 24 --out runs/drive
                  [--ordering action_only] [--intent-source none] [--replan 10] [--frames 100] [--seed S]
                  [--step N]
                  [--policies model,expert,constant_velocity] [--replicates 2000] [--bootstrap-seed 0]
    mindvla drive --scenarios 24 --out runs/drive-baselines          # expert and constant velocity only

The scenarios are held-out sequences of the val split (indices from ``closedloop.loop.FIRST_HELD_OUT`` on,
dealt over val's clusters) of world seed ``--seed`` (default: the seed the work directory's data was
generated with), each started from its own start state and driven for ``--frames`` 10 Hz frames. The
policy replans every ``--replan`` frames (default: the model's trained frame spacing, 10 frames = 1 s for
synth-tiny; baselines use the same), the tracking controller follows the plan on the world's vehicle
model, the other road users react. An ego-only work directory (synth-tiny-ego) is driven the same way.

Writes ``DIR/drive.json`` (settings, per-scenario metrics and events, rows with 95 % bootstrap intervals over
scenarios, paired differences to the expert and constant velocity, seconds per scenario), ``DIR/table.txt``,
a BEV strip + GIF of the first scenario per policy, and a failure snapshot of the first scenario where each
policy collided or broke a rule. docs/closed_loop.md describes every metric and the score.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from mindvla_jax.commands.eval import add_bootstrap_args
from mindvla_jax.config import INTENT_SOURCES, ORDERINGS
from mindvla_jax.drive import load_model_policy

POLICIES = ("model", "expert", "constant_velocity")


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla drive", description="Closed-loop driving in the procedural world: "
                                 "the model (or a baseline) drives held-out scenarios, the world reacts; safety, "
                                 "progress and comfort per scenario with 95 %% bootstrap intervals.")
    ap.add_argument("--workdir", action="append", default=None,
                    help="trained work directory (a model policy; repeat it to drive several, e.g. the model and "
                         "the ego-only planner, in one paired table); without it only the baselines drive")
    ap.add_argument("--scenarios", type=int, default=24,
                    help="held-out scenarios to drive (default 24: 4 per cluster, so the bootstrap is stratified)")
    ap.add_argument("--out", required=True, help="results folder")
    ap.add_argument("--frames", type=int, default=100, help="10 Hz frames per scenario (default 100 = 10 s)")
    ap.add_argument("--replan", type=int, default=None,
                    help="replan every K frames (default: the model's trained frame spacing, else 10)")
    ap.add_argument("--seed", type=int, default=None,
                    help="world seed of the scenarios and seed of the model's sampling (default: the work "
                         "directory's data seed, else 0)")
    ap.add_argument("--policies", default=None,
                    help=f"comma-separated subset of {','.join(POLICIES)} (default: all that apply; the expert "
                         "always drives, it is the progress reference)")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    ap.add_argument("--ordering", default=None, choices=ORDERINGS, help="default: the model's (see mindvla eval)")
    ap.add_argument("--intent-source", default=None, choices=INTENT_SOURCES)
    ap.add_argument("--cfg-scale", type=float, default=None)
    ap.add_argument("--euler-steps", type=int, default=None)
    ap.add_argument("--no-figures", action="store_true", help="skip the strips and failure snapshots")
    add_bootstrap_args(ap)
    a = ap.parse_args(argv)
    try:
        return run(a)
    except (ValueError, FileNotFoundError) as e:
        print(f"mindvla drive: {e}", file=sys.stderr)
        return 2


def run(a) -> int:
    from mindvla_jax.closedloop import figures, suite
    from mindvla_jax.closedloop.loop import ConstantVelocityPolicy, ExpertPolicy, held_out_scenarios
    from mindvla_jax.data.synthetic.render import CameraRig

    wanted = POLICIES if a.policies is None else tuple(p.strip() for p in a.policies.split(",") if p.strip())
    unknown = [p for p in wanted if p not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policies {unknown}; choose from {list(POLICIES)}")
    if a.replicates < 0:
        raise ValueError("--replicates must be >= 0")
    if a.replan is not None and a.replan < 1:
        raise ValueError(f"--replan must be >= 1 frame, got {a.replan}")
    held_out_scenarios(a.scenarios, frames=a.frames)        # --scenarios / --frames checked before any loading
    if "model" in wanted and a.workdir is None:
        if a.policies is not None:
            raise ValueError("the model policy needs --workdir")
        wanted = tuple(p for p in wanted if p != "model")
    policies, rig, infos, models = [ExpertPolicy()], None, [], []
    for workdir in (a.workdir or []) if "model" in wanted else []:
        model, render, info = load_model_policy(workdir, step=a.step, ordering=a.ordering,
                                                intent_source=a.intent_source, cfg_scale=a.cfg_scale,
                                                euler_steps=a.euler_steps, seed=0 if a.seed is None else a.seed)
        if a.seed is None:
            model.seed = int(infos[0]["data_seed"] if infos else info["data_seed"] or 0)
        if model.images:
            if rig is not None and (rig.cameras, [rig.h, rig.w]) != (render["cameras"], render["image_size"]):
                raise ValueError(f"{workdir} reads cameras {render['cameras']} at {render['image_size']}, another "
                                 f"work directory {rig.cameras} at {[rig.h, rig.w]}: drive them separately")
            rig = rig or CameraRig(render["cameras"], tuple(render["image_size"]), render["supersample"])
        if model.name in [p.name for p in policies]:
            model.name = f"{model.name} [{os.path.basename(os.path.normpath(workdir))}]"
        info["render"] = render
        infos.append(info)
        models.append(model.name)
        policies.append(model)
    info = infos[0] if infos else {}
    if "constant_velocity" in wanted:
        policies.append(ConstantVelocityPolicy())
    seed = a.seed if a.seed is not None else int(info.get("data_seed") or 0)
    trained_step = int(round(info["frame_step_s"] * 10)) if info.get("frame_step_s") else 10
    replan = a.replan if a.replan is not None else max(1, trained_step)
    specs = held_out_scenarios(a.scenarios, seed=seed, frames=a.frames)
    t0 = time.perf_counter()
    rollouts, metrics = suite.run_suite(specs, policies, replan=replan, rig=rig, progress=print)
    seconds = time.perf_counter() - t0
    doc = suite.aggregate(metrics, replicates=a.replicates, seed=a.bootstrap_seed, models=models)
    table = suite.format_table(doc)
    settings = {"scenarios": [s.name for s in specs], "clusters": [s.cluster for s in specs], "seed": seed,
                "frames": a.frames, "replan_frames": replan, "replan_s": replan * 0.1,
                "policies": [p.name for p in policies], "models": infos, "seconds": round(seconds, 2),
                "command": "mindvla drive " + " ".join(sys.argv[2:] if sys.argv[1:2] == ["drive"] else sys.argv[1:])}
    figs = {}
    if not a.no_figures:
        expert = rollouts[suite.EXPERT]
        for name, rs in rollouts.items():
            figs.setdefault(name, {}).update(figures.save_strip(rs[0], a.out, expert=None if name == suite.EXPERT
                                                                  else expert[0]))
            for i, (r, m) in enumerate(zip(rs, metrics[name])):
                if any(e["kind"] != "speeding" for e in m["events"]):
                    figs[name]["failure"] = figures.save_failure(r, m, a.out, expert=expert[i])
                    break
    settings["figures"] = figs
    path = suite.write_results(a.out, settings, metrics, doc, table)
    print(f"{len(specs)} scenarios x {len(policies)} policies in {seconds:.1f} s; results in {path}")
    print(table)
    return 0
