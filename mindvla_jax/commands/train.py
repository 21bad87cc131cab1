"""``mindvla train``: the command line of the trainer, composed from above the trainer and the evaluator.

    mindvla train --config synth-tiny --workdir runs/synth-tiny            # the CPU main job
    mindvla train --config wod-qwen3vl-2b --mesh fsdp=8 --dry-run          # compile the 2B step, print memory
    mindvla train --config wod-qwen3vl-2b --init-from /models/Qwen3-VL-2B-Instruct --data /data/wod_e2e
    mindvla train --config tiny --model.text.num_layers 4 --train.lr 3e-4  # any config field (tyro)

Config fields. Besides the options below, every field of the training preset (``--train.<field>``) and of its
model config (``--model.<section>.<field>``, e.g. ``--model.memory.mode no_memory``) can be set; they are
parsed by tyro from the dataclass types (:func:`mindvla_jax.train.config.cli_overrides`), applied to the
preset, and validated; ``--help-fields`` lists them with the preset's values.

``--init-from HF_DIR`` (:mod:`mindvla_jax.hf.init`): the backbone's dimensions and weights come from the
checkpoint, the rest of the model from the preset and the run's seed; the extended tokenizer is written to
``<workdir>/tokenizer`` and the resolution to ``<workdir>/init_from.json``. Step 0 is checkpointed at once, and
the same command (or the same command without ``--init-from``) resumes as any run does.

The trainer (:mod:`mindvla_jax.train.trainer`) and the evaluator (:mod:`mindvla_jax.evaluation`) do not import
each other; this module builds the evaluation hook from the evaluator and hands it to the trainer.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from mindvla_jax.config import ConfigError, get_model_config, model_overrides
from mindvla_jax.train.config import TRAIN_PRESETS, TrainConfig, cli_overrides, get_train_config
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
            intent_source=tcfg.eval_intent_source, max_sequences=tcfg.eval_sequences, frames=tcfg.eval_frames,
            trained_orderings=tcfg.orderings, meta={"split": tcfg.eval_split, "step": int(step)})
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
    p = argparse.ArgumentParser(
        prog="mindvla train", description="Train a preset (resumes from --workdir).", allow_abbrev=False,
        epilog="Any config field: --train.<field> VALUE, --model.<section>.<field> VALUE (e.g. "
               "--model.text.num_layers 4); --help-fields lists them all.")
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
    p.add_argument("--init-from", default=None, metavar="HF_DIR",
                   help="initialise from a local Hugging Face Qwen3-VL directory (config.json, safetensors, "
                        "tokenizer): backbone dims and weights from it, the rest from the preset and seed")
    p.add_argument("--data", default=None, metavar="ROOT",
                   help="data root: WOD-E2E shards (ROOT/<split>/ or the flat layout) or the synthetic cache")
    p.add_argument("--help-fields", action="store_true",
                   help="list every --train.* / --model.* config field with the preset's value and exit")
    return p


def _mesh_devices(spec: str | None) -> int:
    if not spec:
        return 1
    n = 1
    for part in spec.split(","):
        _, _, v = part.partition("=")
        n *= int(v) if v.strip().isdigit() else 1
    return n


# ------------------------------------------------------------------------------------------- init-from
def _backbone_fields(base, new) -> tuple[str, ...]:
    """``"text.num_layers"``-style names of the backbone fields that differ between two model configs."""
    return tuple(f"{sec}.{k}" for sec, v in model_overrides(base, new) if sec in ("text", "vision")
                 for k in dict(v))


def resolve_init_from(tcfg: TrainConfig, hf_dir: str | None, workdir: Path, user_set: tuple[str, ...] = (),
                      write: bool = True):
    """``(tcfg, init_params)`` of a run initialised from a Hugging Face directory.

    With ``hf_dir``: resolve the model config against the checkpoint (:func:`mindvla_jax.hf.init.resolve`),
    write the extended tokenizer to ``<workdir>/tokenizer`` and the resolution to ``<workdir>/init_from.json``,
    and return the training config that builds that model (preset + ``model_overrides``, ``init_from``,
    ``tokenizer_dir``) and the trainer's ``init_params`` hook (reads the weights only if nothing is restored).
    Without it, a work directory that was started with ``--init-from`` gets the same config back from its
    record (resume). Otherwise ``(tcfg, None)``. ``write=False`` (the dry run) resolves without writing;
    its tokenizer directory is then not created."""
    from mindvla_jax.hf import init as hfinit

    record = workdir / hfinit.RECORD
    if hf_dir is None:
        if not record.is_file():
            return tcfg, None
        saved = json.loads(record.read_text())
        hf_dir = saved["hf_dir"]
        if saved["config"] != tcfg.name:
            raise ConfigError(f"{record}: this work directory was started from preset {saved['config']!r}, "
                              f"not {tcfg.name!r}")
        base = tcfg.replace(model_overrides=tuple((k, v) for k, v in saved["model_overrides"]),
                            init_from=hf_dir, tokenizer_dir=saved["tokenizer_dir"])
        if not os.path.isdir(hf_dir):  # a resume needs the config only; the weights are in the checkpoint
            return base, None
    res = hfinit.resolve(tcfg.model_config(), hf_dir, user_set)
    tok_dir = workdir.resolve() / "tokenizer"  # absolute: the saved config is read from any directory
    out = tcfg.replace(model_overrides=model_overrides(get_model_config(tcfg.model), res.config),
                       init_from=os.path.abspath(hf_dir), tokenizer_dir=str(tok_dir))
    if out.model_config() != res.config:  # the overrides must rebuild the resolved model exactly
        raise ConfigError("internal: the resolved model config does not round-trip through model_overrides")
    import jax

    if write and jax.process_index() == 0:
        workdir.mkdir(parents=True, exist_ok=True)
        res.tokenizer.save_pretrained(str(tok_dir))
        from mindvla_jax.train.config import to_dict

        rec = {"config": tcfg.name, **res.report, "tokenizer_dir": str(tok_dir),
               "model_overrides": to_dict(out)["model_overrides"]}
        record.write_text(json.dumps(rec, indent=2))
    if write and jax.process_count() > 1:  # the others read the tokenizer process 0 wrote
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("mindvla init-from tokenizer")
    return out, lambda params: hfinit.load_params(res, params)


def _check_tokenizer(tcfg: TrainConfig) -> None:
    """Real or synthetic data need a tokenizer that knows the prompt's special tokens: say so at the start,
    not as a missing batch field mid-pipeline."""
    from mindvla_jax.train.data import tokenizer_dir

    if tcfg.data == "wod" and tokenizer_dir(tcfg) is None:
        raise ConfigError(f"preset {tcfg.name!r} reads WOD-E2E shards from {tcfg.data_dir} and needs a tokenizer: "
                          "pass --init-from HF_DIR (the checkpoint's tokenizer, extended with the intent tokens), "
                          "--train.tokenizer_dir DIR, or put one in <data root>/tokenizer")


def cli(argv: list[str]) -> int:
    parser = _parser()
    args, rest = parser.parse_known_args(argv)
    workdir = Path(args.workdir or f"runs/{args.config}")
    try:
        preset = get_train_config(args.config)
        if args.help_fields:
            cli_overrides(preset, ["--help"])
        tcfg = cli_overrides(preset, rest)
        over = {k: v for k, v in (("steps", args.steps), ("log_every", args.log_every),
                                   ("checkpoint_every", args.checkpoint_every), ("eval_every", args.eval_every),
                                   ("batch_size", args.batch_size)) if v is not None}
        if args.sharding and not args.dry_run:
            over["sharding"] = args.sharding
        if args.data:
            if tcfg.data == "random":
                raise ConfigError(f"preset {tcfg.name!r} reads random in-memory data; --data needs a preset with "
                                  "real or synthetic data (or --train.data wod)")
            over["cache_dir" if tcfg.data == "synthetic" else "data_dir"] = args.data
        tcfg = tcfg.replace(**over) if over else tcfg
    except SystemExit as e:  # tyro's usage errors and --help-fields
        return int(e.code or 0)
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
    else:
        maybe_initialize_distributed()  # before the init-from resolution writes into the work directory
    try:
        if args.init_from and tcfg.model_config().planner != "vla":
            raise ConfigError(f"--init-from loads a Qwen3-VL backbone; the {tcfg.model_config().planner!r} planner "
                              f"of preset {tcfg.name!r} has none")
        user_set = _backbone_fields(preset.model_config(), tcfg.model_config())
        tcfg, init_params = resolve_init_from(tcfg, args.init_from, workdir, user_set, write=not args.dry_run)
        if not args.dry_run:
            _check_tokenizer(tcfg)
    except (ConfigError, ValueError) as e:
        print(f"mindvla train: {e}", file=sys.stderr)
        return 2
    if args.dry_run:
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
    try:
        evaluate_fn = (make_evaluator(tcfg.model_config(), tcfg, workdir)
                       if tcfg.eval_sequences and tcfg.data != "random" else None)
        summary = train(tcfg, workdir, mesh_spec=args.mesh, progress=not args.no_progress,
                        compilation_cache=args.compilation_cache, evaluate_fn=evaluate_fn,
                        init_params=init_params)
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
