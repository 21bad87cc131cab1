"""``mindvla train``: the command line of the trainer, composed from above the trainer and the evaluator.

    mindvla train --config synth-tiny --workdir runs/synth-tiny            # the CPU main job
    mindvla train --config wod-qwen3vl-2b --mesh fsdp=8 --dry-run          # compile the 2B step, print memory

The trainer (:mod:`mindvla_jax.train.trainer`) and the evaluator (:mod:`mindvla_jax.evaluation`) do not import
each other; this module builds the evaluation hook from the evaluator and hands it to the trainer.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from mindvla_jax.config import ConfigError
from mindvla_jax.train.config import TRAIN_PRESETS, TrainConfig, get_train_config
from mindvla_jax.train.trainer import NonFiniteLossError, dry_run, maybe_initialize_distributed, train


# -------------------------------------------------------------------------------------------- evaluation
def make_evaluator(cfg, tcfg: TrainConfig, workdir: Path):
    """The evaluation hook ``evaluate(state, step) -> rows``: streams the model over the eval split's
    sequences (:func:`mindvla_jax.evaluation.evaluate`) and returns the metrics rows of the model and the
    reference planners (constant velocity, logged future). Single-process only (the streaming evaluator
    is not sharded); other process counts skip it."""
    import jax

    def evaluate(state, step):
        if jax.process_count() > 1:
            return {}
        from mindvla_jax import evaluation
        from mindvla_jax.train.data import data_root, prompt_encoder, split_data, tokenizer_dir

        rows, _ = evaluation.evaluate(
            state["params"], cfg, split_data(data_root(tcfg), tcfg.eval_split),
            tcfg.data_config(tcfg.eval_split), prompt_encoder(tokenizer_dir(tcfg), cfg),
            out_dir=workdir / "eval" / f"step_{step}", ordering=tcfg.eval_ordering,
            intent_source=tcfg.eval_intent_source, max_sequences=tcfg.eval_sequences)
        return rows

    return evaluate


def print_results(rows: dict) -> None:
    from mindvla_jax.metrics.report import format_table

    print(format_table(rows, sub_rows=False))


def _human(b: int) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if b >= scale:
            return f"{b / scale:.2f} {unit}"
    return f"{b} B"


def _print_dry_run(r: dict) -> None:
    modes = list(r["modes"])
    print(f"dry run: {r['config']} ({r['model']}, {r['parameters'] / 1e6:.1f} M parameters) on "
          f"{r['devices']} x {r['platform']} devices, mesh {r['mesh']}")
    print(f"  {'per device':<30}" + "".join(f"{m:>14}" for m in modes))
    rows = [("lower (s, this machine)", "lower_s"), ("compile (s, this machine)", "compile_s"),
            ("parameters", "param_bytes_per_device"), ("optimizer state", "opt_state_bytes_per_device"),
            ("arguments", "argument_size_in_bytes"), ("outputs", "output_size_in_bytes"),
            ("aliased (donated)", "alias_size_in_bytes"), ("temporaries", "temp_size_in_bytes"),
            ("generated code", "generated_code_size_in_bytes"), ("peak estimate", "peak_estimate_bytes")]
    for label, key in rows:
        if key not in r["modes"][modes[0]]:
            continue
        vals = [r["modes"][m][key] for m in modes]
        cells = [f"{v:>14.1f}" if key.endswith("_s") else f"{_human(v):>14}" for v in vals]
        print(f"  {label:<30}" + "".join(cells))


# ---------------------------------------------------------------------------------------------------- cli
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mindvla train", description="Train a preset (resumes from --workdir).")
    p.add_argument("--config", default="synth-tiny", help=f"training preset: {', '.join(sorted(TRAIN_PRESETS))}")
    p.add_argument("--workdir", default=None, help="work directory (checkpoints, metrics.jsonl, tb/); "
                                                   "default runs/<config>")
    p.add_argument("--steps", type=int, default=None, help="total optimizer steps (sets the lr schedule)")
    p.add_argument("--mesh", default=None, help="mesh shape, e.g. data=2,fsdp=4,tensor=1 (default: the preset's, "
                                                "else fsdp over all devices)")
    p.add_argument("--log-every", type=int, default=None)
    p.add_argument("--checkpoint-every", type=int, default=None)
    p.add_argument("--eval-every", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--dry-run", action="store_true",
                   help="compile the step ahead of time for the mesh (simulated CPU devices if needed) and print "
                        "per-device memory; nothing is allocated or trained")
    p.add_argument("--sharding", default=None,
                   help="sharding mode: fsdp (ZeRO-3 style) or zero2; with --dry-run a comma list, default both")
    p.add_argument("--compilation-cache", default=None, help="persistent XLA compilation cache directory "
                                                             "(also $MINDVLA_COMPILATION_CACHE)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _mesh_devices(spec: str | None) -> int:
    if not spec:
        return 1
    n = 1
    for part in spec.split(","):
        _, _, v = part.partition("=")
        n *= int(v) if v.strip().isdigit() else 1
    return n


def cli(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    try:
        tcfg = get_train_config(args.config)
        over = {k: v for k, v in (("steps", args.steps), ("log_every", args.log_every),
                                   ("checkpoint_every", args.checkpoint_every), ("eval_every", args.eval_every),
                                   ("batch_size", args.batch_size)) if v is not None}
        if args.sharding and not args.dry_run:
            over["sharding"] = args.sharding
        tcfg = tcfg.replace(**over) if over else tcfg
    except ConfigError as e:
        print(f"mindvla train: {e}", file=sys.stderr)
        return 2
    spec = tcfg.mesh if args.mesh is None else args.mesh
    if args.dry_run:
        n = _mesh_devices(spec)
        if n > 1 and "jax" not in sys.modules and "xla_force_host_platform_device_count" not in os.environ.get(
                "XLA_FLAGS", ""):
            # Must happen before jax is imported; only affects the host (CPU) platform.
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                       f" --xla_force_host_platform_device_count={n}").strip()
        try:
            modes = tuple(args.sharding.split(",")) if args.sharding else None
            for m in modes or ():
                tcfg.replace(sharding=m)  # validates the name
            report = dry_run(tcfg, spec, args.workdir, args.compilation_cache, modes)
        except (ValueError, ConfigError) as e:
            print(f"mindvla train --dry-run: {e}", file=sys.stderr)
            return 2
        _print_dry_run(report)
        return 0
    maybe_initialize_distributed()
    workdir = args.workdir or f"runs/{tcfg.name}"
    try:
        evaluate_fn = (make_evaluator(tcfg.model_config(), tcfg, Path(workdir))
                       if tcfg.eval_sequences and tcfg.data != "random" else None)
        summary = train(tcfg, workdir, mesh_spec=args.mesh, progress=not args.no_progress,
                        compilation_cache=args.compilation_cache, evaluate_fn=evaluate_fn)
    except NonFiniteLossError as e:
        print(f"mindvla train: {e}", file=sys.stderr)
        return 3
    except (ValueError, ConfigError) as e:
        print(f"mindvla train: {e}", file=sys.stderr)
        return 2
    if summary.get("eval"):
        print_results(summary["eval"])
    print(json.dumps({k: v for k, v in summary.items() if k != "eval"}))
    return 0
