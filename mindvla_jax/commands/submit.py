"""``mindvla submit``: predict every frame of a split and write the WOD-E2E challenge submission.

    mindvla submit --workdir W --data ROOT --split test --out F.tar.gz \
        --account-name me@example.com --method-name mindvla-jax \
        --uses-public-model-pretraining --public-model-names Qwen3-VL-2B-Instruct \
        [--authors "A. Author,B. Author"] [--affiliation ...] [--description ...] [--method-link URL] \
        [--num-model-parameters 2B] [--step N] [--ordering vqa_first] [--intent-source ...] \
        [--cfg-scale S] [--euler-steps N] [--num-shards K]

The order of work is chosen so that a broken submission is never written and a written one is known good:

1. the metadata is checked (required fields, ``num_model_parameters`` format) before the model loads;
2. the model streams over every sequence of ``ROOT/<split>/`` (:func:`mindvla_jax.evaluation.predict`, the
   evaluator's own loop, every offset of the frame step, so every frame once);
3. the predicted frame names are checked against the split's frame names *before writing*: a frame missing,
   predicted twice or not in the split is an error naming it (:func:`~mindvla_jax.data.submission.check_coverage`);
4. the shards are written (:func:`~mindvla_jax.data.submission.write_submission`), then the archive is read back
   with the project's protos and compared with the predictions (frame set, [20, 2], finite, equal values:
   :func:`~mindvla_jax.data.submission.verify_submission`).

``--num-model-parameters`` defaults to the checkpoint's own count (all parameters, frozen vision tower
included, in the form "2.13B"); accepted forms are in :mod:`mindvla_jax.data.submission`. The summary is
printed and written to ``W/submission_<split>.json``. Corrupt records are never skipped here (a skipped
frame would be a frame the leaderboard expects and never gets).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from mindvla_jax import evaluation
from mindvla_jax.config import INTENT_SOURCES, ORDERINGS
from mindvla_jax.data import pipeline
from mindvla_jax.data.wod import describe_data, split_shards
from mindvla_jax.data import submission as S
from mindvla_jax.train import checkpoint as ckpt


def _csv(value: str | None) -> tuple[str, ...]:
    return tuple(v.strip() for v in (value or "").split(",") if v.strip())


def parameter_count(params) -> int:
    """Parameters of the model (every array of the tree except the saved action normalisation statistics)."""
    import jax

    return int(sum(np.size(x) for x in jax.tree.leaves({k: v for k, v in params.items() if k != "action_stats"})))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mindvla submit", description="Predict every frame of a split and write a "
                                 "WOD-E2E challenge submission (tar.gz of E2EDChallengeSubmission shards), checked "
                                 "for coverage before writing and read back after.")
    ap.add_argument("--workdir", required=True, help="trained work directory")
    ap.add_argument("--data", required=True, help="data root holding ROOT/<split>/ shards")
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", required=True, help="output archive, e.g. submission.tar.gz")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    g = ap.add_argument_group("submission metadata (E2EDChallengeSubmission)")
    g.add_argument("--account-name", required=True, help="the e-mail address registered with the challenge")
    g.add_argument("--method-name", required=True, help="unique_method_name")
    g.add_argument("--uses-public-model-pretraining", action=argparse.BooleanOptionalAction, required=True,
                   help="whether public LLM/VLM weights were used for pre-training (required, say it either way)")
    g.add_argument("--num-model-parameters", default="auto",
                   help="e.g. 2B, 1.5M, 300K or a plain integer; 'auto' (default) counts the checkpoint's")
    g.add_argument("--authors", default="", help="comma-separated")
    g.add_argument("--affiliation", default="")
    g.add_argument("--description", default="")
    g.add_argument("--method-link", default="")
    g.add_argument("--public-model-names", default="", help="comma-separated, e.g. Qwen3-VL-2B-Instruct")
    s = ap.add_argument_group("sampling (defaults: the checkpoint's action config)")
    s.add_argument("--ordering", default=None, choices=[o for o in ORDERINGS if o != "vqa_only"],
                   help="default: vqa_first where the model can run it (action_only for a VA model or the "
                        "ego-only planner)")
    s.add_argument("--intent-source", default=None, choices=[i for i in INTENT_SOURCES if i != "trajectory"],
                   help="default: predicted for vqa_first, none otherwise (test frames have no future to derive "
                        "an intent from)")
    s.add_argument("--cfg-scale", type=float, default=None)
    s.add_argument("--euler-steps", type=int, default=None)
    s.add_argument("--seed", type=int, default=0)
    ap.add_argument("--num-shards", type=int, default=None, help="default: one per 10000 frames")
    return ap


def cli(argv: list[str]) -> int:
    a = build_parser().parse_args(argv)
    fail = lambda e: (print(f"mindvla submit: {e}", file=sys.stderr), 2)[1]
    info = S.SubmissionInfo(account_name=a.account_name, unique_method_name=a.method_name,
                            uses_public_model_pretraining=a.uses_public_model_pretraining,
                            num_model_parameters="0", authors=_csv(a.authors), affiliation=a.affiliation,
                            description=a.description, method_link=a.method_link,
                            public_model_names=_csv(a.public_model_names))
    try:
        if a.num_model_parameters != "auto":
            info = dataclasses.replace(info, num_model_parameters=S.parse_num_model_parameters(a.num_model_parameters))
        info.validate()
        data_dir = split_shards(a.data, a.split)
    except (S.SubmissionError, FileNotFoundError) as e:
        return fail(e)
    try:
        loaded = ckpt.load_for_eval(a.workdir, split=a.split, step=a.step)
    except (FileNotFoundError, ckpt.CheckpointCorruptError, ckpt.CheckpointMismatchError) as e:
        return fail(e)
    if a.num_model_parameters == "auto":
        info = dataclasses.replace(info, num_model_parameters=S.format_num_parameters(parameter_count(loaded.params)))
    try:
        settings = evaluation.resolve_settings(loaded.model_cfg, a.ordering, a.intent_source, a.cfg_scale,
                                               a.euler_steps, loaded.train_cfg.orderings)
        if not settings["predicts_action"]:
            raise ValueError(f"{a.workdir} was trained without an action ordering: it has no trajectory to submit")
    except ValueError as e:
        return fail(e)
    data_cfg = dataclasses.replace(loaded.data_cfg, window=1, stride=1, on_corrupt="raise")
    source = pipeline.make_source(data_dir, data_cfg)
    expected = [n for seq in source.index.sequences for n in seq.names]
    frames = evaluation.predict(loaded.params, loaded.model_cfg, data_dir, data_cfg, loaded.prompt_encoder,
                                ordering=settings["ordering"], intent_source=a.intent_source, cfg_scale=a.cfg_scale,
                                steps=a.euler_steps, seed=a.seed, source=source,
                                trained_orderings=loaded.train_cfg.orderings)
    names = [str(n) for n in frames["frame_name"]]
    try:
        S.check_coverage(expected, names)            # before anything is written
        preds = dict(zip(names, np.asarray(frames["pred_xy"], np.float64)))
        out = Path(a.out).absolute()
        out.parent.mkdir(parents=True, exist_ok=True)
        # Written and verified beside the target, moved into place only once it reads back right.
        with tempfile.TemporaryDirectory(prefix=".submit-", dir=out.parent) as tmp:
            members = S.write_submission(Path(tmp) / out.name, preds, info, num_shards=a.num_shards)
            checked = S.verify_submission(Path(tmp) / out.name, preds, info)
            os.replace(Path(tmp) / out.name, out)
        checked["bytes"] = os.path.getsize(out)
    except S.SubmissionError as e:
        return fail(e)
    summary = {"out": str(out), **checked, "members": members, "split": a.split,
               "data": describe_data(data_dir), "step": int(loaded.step), "workdir": os.path.abspath(a.workdir),
               **settings, "metadata": dataclasses.asdict(info)}
    Path(a.workdir, f"submission_{a.split}.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: summary[k] for k in ("out", "frames", "shards", "step", "split")}))
    print(f"submission verified: {checked['frames']} frames of {a.split} in {checked['shards']} shard(s), "
          f"num_model_parameters={info.num_model_parameters}")
    return 0
