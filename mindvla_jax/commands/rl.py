"""``mindvla rl``: GRPO post-training of an SFT work directory on the RFS reward (composed from above the RL
loop and the evaluator, which do not import each other).

    mindvla rl --from runs/synth-tiny --workdir runs/synth-tiny-rl [--config synth-tiny-rl] [--steps N]
               [--mesh fsdp=8] [--data ROOT] [--rl.<field> VALUE ...]
    mindvla eval --workdir runs/synth-tiny-rl                 # the RL policy, like any work directory
    mindvla compare runs/synth-tiny runs/synth-tiny-rl --frames rated   # paired before/after

1. The SFT run's latest checkpoint (``--step`` for another) is loaded: parameters, configs, tokenizer.
2. Frames: every stream of the RL split (``rl.split``, default train) that holds a rated frame is streamed
   with the SFT model by the evaluator's deployed loop (:func:`mindvla_jax.evaluation.predict` with
   ``with_inputs``), keeping each frame's inputs and the memory channel it read; the rated frames form the
   RL set. It is written to ``<workdir>/rl_frames.npz`` and reused by a resumed run (same SFT step, split and
   sequences). RL then holds that memory content fixed (docs/rl.md "Memory").
3. :func:`mindvla_jax.rl.trainer.train_rl` runs the steps; running the same command again resumes exactly.

Every field of the RL preset can be set as ``--rl.<field> VALUE`` (e.g. ``--rl.lr 1e-5``,
``--rl.trainable action_head``). Exit codes: 0 done, 2 bad input, 3 a non-finite loss stopped the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np

from mindvla_jax.config import ConfigError
from mindvla_jax.train.config import RL_PRESETS, RLConfig, get_rl_config, to_dict

FRAMES_FILE = "rl_frames.npz"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mindvla rl", allow_abbrev=False,
                                description="GRPO post-training of an SFT work directory on the RFS reward "
                                            "(Flow-GRPO SDE rollouts; resumes from --workdir).",
                                epilog="Any RL config field: --rl.<field> VALUE (e.g. --rl.lr 1e-5).")
    p.add_argument("--from", dest="sft", required=True, metavar="SFT_WORKDIR", help="the SFT work directory")
    p.add_argument("--workdir", required=True, help="the RL work directory (checkpoints, metrics.jsonl, tb/)")
    p.add_argument("--config", default="synth-tiny-rl", help=f"RL preset: {', '.join(sorted(RL_PRESETS))}")
    p.add_argument("--steps", type=int, default=None, help="total RL steps (rollout rounds)")
    p.add_argument("--step", type=int, default=None, help="the SFT checkpoint step (default: its latest)")
    p.add_argument("--mesh", default=None, help="mesh shape, e.g. data=2,fsdp=4 (default: the preset's, else "
                                                "fsdp over all devices)")
    p.add_argument("--data", default=None, metavar="ROOT", help="data root (default: the SFT run's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _rl_overrides(rcfg: RLConfig, rest: list[str]) -> RLConfig:
    """``--rl.<field> VALUE`` pairs, parsed by the field's type; an unknown field or a bad value names it."""
    fields = {f.name: f for f in dataclasses.fields(RLConfig) if f.name != "name"}
    kw, i = {}, 0
    while i < len(rest):
        flag = rest[i]
        if not flag.startswith("--rl.") or i + 1 >= len(rest):
            raise ConfigError(f"unrecognised argument {flag!r} (RL fields are --rl.<field> VALUE)")
        name, raw = flag[len("--rl."):].replace("-", "_"), rest[i + 1]
        if name not in fields:
            raise ConfigError(f"RLConfig has no field {name!r}; fields: {', '.join(sorted(fields))}")
        default = getattr(RLConfig(), name)
        try:
            if isinstance(default, bool):
                if raw.lower() not in ("true", "false"):
                    raise ValueError("expected True or False")
                value = raw.lower() == "true"
            elif name == "cfg_scale":
                value = None if raw.lower() == "none" else float(raw)
            else:
                value = type(default)(raw)
        except ValueError as e:
            raise ConfigError(f"--rl.{name} {raw!r}: {e}") from None
        kw[name] = value
        i += 2
    return rcfg.replace(**kw) if kw else rcfg


def build_frames(loaded, rcfg: RLConfig, data_dir, max_sequences: int | None) -> dict:
    """The RL set: the rated frames of the split's rated streams, each with its inputs and the channel it read
    when the SFT model streamed its sequence (:func:`mindvla_jax.evaluation.predict` ``with_inputs``)."""
    from mindvla_jax import evaluation
    from mindvla_jax.rl.grpo import FRAME_KEYS

    tcfg = loaded.train_cfg
    frames = evaluation.predict(loaded.params, loaded.model_cfg, data_dir, tcfg.data_config(tcfg.eval_split),
                                loaded.prompt_encoder, ordering=rcfg.ordering, intent_source=rcfg.intent_source,
                                max_sequences=max_sequences, trained_orderings=tuple(tcfg.orderings),
                                frames="rated", with_inputs=True)
    rated = np.asarray(frames["rater_scores"])[:, 0] >= 0
    if not rated.any():
        raise ValueError(f"no rated frame in {data_dir}: RL needs rater trajectories (preference_trajectories)")
    keep = [k for k in FRAME_KEYS if k in frames] + ["frame_name", "pred_xy"]
    return {k: np.asarray(frames[k])[rated] for k in keep if k in frames}


def _frames(loaded, rcfg: RLConfig, data_dir, workdir: Path, sft: str) -> dict:
    """The RL set of this work directory: the saved one when it was built from the same SFT step, split and
    sequences, else built now (and saved)."""
    want = {"sft_workdir": os.path.abspath(sft), "sft_step": int(loaded.step), "split": rcfg.split,
            "max_sequences": rcfg.max_sequences, "ordering": rcfg.ordering, "intent_source": rcfg.intent_source}
    path = workdir / FRAMES_FILE
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta_json"]))
            if meta == want:
                print(f"mindvla rl: reusing the RL frames in {path}", flush=True)
                return {k: z[k] for k in z.files if k != "meta_json"}
        print(f"mindvla rl: {path} was built for {meta}, not {want}: rebuilding", flush=True)
    print(f"mindvla rl: streaming the {rcfg.split} split with the SFT model for the rated frames' memory ...",
          flush=True)
    frames = build_frames(loaded, rcfg, data_dir, rcfg.max_sequences or None)
    workdir.mkdir(parents=True, exist_ok=True)
    out = {k: (v.astype(str) if v.dtype == object else v) for k, v in frames.items()}
    np.savez(path, meta_json=np.asarray(json.dumps(want)), **out)
    return frames


def _absolute_data(tcfg, root: Path | None):
    """The SFT train config with its data root absolute (and ``--data`` applied), so that ``mindvla eval`` of
    the RL work directory finds the same data from any directory."""
    if tcfg.data == "random":
        return tcfg
    if root is None:
        root = Path(tcfg.cache_dir or tcfg.data_dir) if tcfg.data == "synthetic" else Path(tcfg.data_dir)
    field = "cache_dir" if tcfg.data == "synthetic" else "data_dir"
    return tcfg.replace(**{field: str(root.resolve())})


def cli(argv: list[str]) -> int:
    args, rest = _parser().parse_known_args(argv)
    try:
        rcfg = _rl_overrides(get_rl_config(args.config), rest)
        if args.steps is not None:
            rcfg = rcfg.replace(steps=args.steps)
    except ConfigError as e:
        print(f"mindvla rl: {e}", file=sys.stderr)
        return 2
    from mindvla_jax.config import to_dict as model_to_dict
    from mindvla_jax.data.wod import split_shards
    from mindvla_jax.rl.trainer import FramePool, train_rl
    from mindvla_jax.train import checkpoint as ckpt
    from mindvla_jax.train.trainer import NonFiniteLossError

    workdir = Path(args.workdir)
    if workdir.resolve() == Path(args.sft).resolve():
        print("mindvla rl: --workdir must differ from --from (the SFT run is read, never written)", file=sys.stderr)
        return 2
    try:
        loaded = ckpt.load_for_eval(args.sft, split=rcfg.split, step=args.step)
        if loaded.model_cfg.planner != "vla":
            raise ValueError(f"{args.sft}: the {loaded.model_cfg.planner!r} planner has no flow-matching policy")
        data_dir = split_shards(args.data, rcfg.split) if args.data else loaded.data_dir
        if data_dir is None:
            raise ValueError(f"{args.sft} was trained on random in-memory data; pass --data ROOT")
        frames = _frames(loaded, rcfg, data_dir, workdir, args.sft)
        pool = FramePool(frames, rcfg.frames_per_step, rcfg.seed)
        tcfg = _absolute_data(loaded.train_cfg, Path(args.data) if args.data else None)
        stats = {k: [float(x) for x in np.asarray(v)] for k, v in loaded.params["action_stats"].items()}
        assets = {"config.json": {"model": model_to_dict(loaded.model_cfg), "train": to_dict(tcfg),
                                  "rl": dataclasses.asdict(rcfg),
                                  "rl_from": {"workdir": os.path.abspath(args.sft), "step": int(loaded.step)}},
                  "action_stats.json": stats}
        print(f"mindvla rl: {pool.size} rated frames from {args.sft} step {loaded.step}; {rcfg.steps} steps of "
              f"{rcfg.frames_per_step} frames x {rcfg.group_size} rollouts", flush=True)
        summary = train_rl(rcfg, loaded.model_cfg, loaded.params, pool, workdir, assets=assets,
                           tokenizer_dir=loaded.assets.get("tokenizer_dir"), mesh_spec=args.mesh,
                           progress=not args.no_progress)
    except NonFiniteLossError as e:
        print(f"mindvla rl: {e}", file=sys.stderr)
        return 3
    except (ValueError, FileNotFoundError, ConfigError, ckpt.CheckpointCorruptError) as e:
        print(f"mindvla rl: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    print(f"evaluate: mindvla eval --workdir {workdir}; before/after: mindvla compare {args.sft} {workdir}")
    return 0
