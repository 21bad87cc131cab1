"""``mindvla bench drive``: where a closed-loop step's time goes -- simulation, rendering, model, control.

Drives ``--scenarios`` held-out scenarios with a model policy (a trained ``--workdir``, or a preset's
randomly initialised model: the same arithmetic, so the same time) exactly as ``mindvla drive`` does, and
reports, from the loop's own timers (:attr:`mindvla_jax.closedloop.loop.Rollout.seconds`):

* simulation: ms per 20 Hz step (every road user's driver model, the log), warm-up steps included;
* rendering: ms per planning frame (all the model's cameras ray cast, JPEG encoded);
* model: ms per plan (the deployed stream step: decode + resize the JPEGs, read, sample, write), the median
  over plans after the first, whose compile is reported on its own;
* control: ms per 20 Hz step of the tracking controller; metrics: s per scenario;
* the real-time factor: simulated seconds per wall-clock second of the whole loop.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time

from mindvla_jax import config as C


class _Timed:
    """A policy wrapper that records the wall time of every plan."""

    def __init__(self, inner):
        self.inner, self.name, self.images, self.times = inner, inner.name, inner.images, []

    def start(self, spec):
        self.inner.start(spec)

    def plan(self, obs):
        t0 = time.perf_counter()
        out = self.inner.plan(obs)
        self.times.append(time.perf_counter() - t0)
        return out


def _preset_policy(preset: str, seed: int):
    import jax

    from mindvla_jax import evaluation, streaming
    from mindvla_jax.data.prompt import PromptEncoder
    from mindvla_jax.data.synthetic.tokenizer import save_tokenizer
    from mindvla_jax.drive import ModelPolicy

    cfg = C.get_model_config(preset)
    params, _ = streaming.init_params(jax.random.PRNGKey(seed), cfg)
    encoder = None
    if preset.startswith("synth"):
        from transformers import AutoTokenizer

        tok = tempfile.mkdtemp(prefix="mindvla-bench-drive-tok-")
        save_tokenizer(tok)
        encoder = PromptEncoder(AutoTokenizer.from_pretrained(tok), cfg.tokens)
    settings = evaluation.resolve_settings(cfg)
    return ModelPolicy(params, cfg, encoder, settings, seed=seed), {"preset": preset, **settings}


def run(workdir: str | None, preset: str, scenarios: int, frames: int, replan: int, seed: int) -> dict:
    from mindvla_jax.closedloop.loop import held_out_scenarios, run_scenario
    from mindvla_jax.closedloop.metrics import scenario_metrics
    from mindvla_jax.data.synthetic.render import CameraRig
    from mindvla_jax.data.synthetic.simulate import DT, WARMUP

    if workdir:
        from mindvla_jax.drive import load_model_policy

        model, render, info = load_model_policy(workdir, seed=seed)
    else:
        model, info = _preset_policy(preset, seed)
        render = {"cameras": list(model.cameras), "image_size": list(model.cfg.tokens.image_size), "supersample": 2}
    rig = CameraRig(render["cameras"], tuple(render["image_size"]), render["supersample"]) if model.images else None
    policy = _Timed(model)
    tot = {"simulation": 0.0, "rendering": 0.0, "policy": 0.0, "control": 0.0, "total": 0.0}
    steps = frames_rendered = 0
    metric_s = []
    for spec in held_out_scenarios(scenarios, seed=seed, frames=frames):
        r = run_scenario(spec, policy, replan=replan, rig=rig)
        t0 = time.perf_counter()
        scenario_metrics(r, None)
        metric_s.append(time.perf_counter() - t0)
        for k in tot:
            tot[k] += r.seconds[k]
        steps += r.k_end
        frames_rendered += len(r.plans) if model.images else 0
    compile_s = policy.times[0]
    rest = policy.times[1:] or policy.times
    driven_s = scenarios * (frames - 1) * 0.1
    loop_s = tot["total"] - compile_s + statistics.median(rest)
    return {
        "source": {"workdir": workdir} if workdir else {"preset": preset}, "model": info, "render": render,
        "scenarios": scenarios, "frames": frames, "replan_frames": replan, "sim_steps": steps,
        "warmup_steps_per_scenario": int(round(WARMUP / DT)), "plans": len(policy.times),
        "ms_per_sim_step": 1e3 * tot["simulation"] / steps,
        "ms_per_rendered_frame": 1e3 * tot["rendering"] / frames_rendered if frames_rendered else None,
        "ms_per_plan": 1e3 * statistics.median(rest), "first_plan_s": compile_s,
        "ms_per_control_step": 1e3 * tot["control"] / max(steps - scenarios * int(round(WARMUP / DT)), 1),
        "s_metrics_per_scenario": statistics.mean(metric_s),
        "s_per_scenario": loop_s / scenarios, "realtime_factor": driven_s / loop_s,
    }


def _print(res: dict) -> None:
    r = res["render"]
    print(f"closed-loop step costs ({res['source']}, ordering {res['model'].get('ordering')}, "
          f"{res['scenarios']} scenarios x {res['frames']} frames, replanning every {res['replan_frames']} frames)")
    print(f"  simulation  {res['ms_per_sim_step']:8.2f} ms / 20 Hz step (all road users, the log)")
    if res["ms_per_rendered_frame"] is not None:
        print(f"  rendering   {res['ms_per_rendered_frame']:8.2f} ms / planning frame ({len(r['cameras'])} cameras "
              f"{r['image_size'][0]}x{r['image_size'][1]}, supersample {r['supersample']}, JPEG)")
    print(f"  model       {res['ms_per_plan']:8.2f} ms / plan (median of {res['plans'] - 1}; the first, with its "
          f"compile: {res['first_plan_s']:.1f} s)")
    print(f"  control     {res['ms_per_control_step']:8.3f} ms / 20 Hz step")
    print(f"  metrics     {res['s_metrics_per_scenario']:8.2f} s / scenario")
    print(f"  loop        {res['s_per_scenario']:8.2f} s / scenario without the compile; "
          f"real-time factor {res['realtime_factor']:.2f}")


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla bench drive", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default=None, help="a trained work directory (default: --preset, random weights)")
    ap.add_argument("--preset", default="synth-tiny", choices=sorted(C.MODEL_PRESETS))
    ap.add_argument("--scenarios", type=int, default=2)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--replan", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the numbers to this file")
    a = ap.parse_args(argv)
    if a.scenarios < 1 or a.frames < 2 or a.replan < 1:
        print("mindvla bench drive: --scenarios >= 1, --frames >= 2, --replan >= 1", file=sys.stderr)
        return 2
    try:
        res = run(a.workdir, a.preset, a.scenarios, a.frames, a.replan, a.seed)
    except (ValueError, FileNotFoundError) as e:
        print(f"mindvla bench drive: {e}", file=sys.stderr)
        return 2
    _print(res)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)
        print(f"wrote {a.json}")
    return 0
