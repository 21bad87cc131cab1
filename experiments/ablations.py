"""Reproduce the paper's ablation tables on the embedded synthetic driving data.

Each architecture variant trains ``synth-tiny`` for ``--steps`` steps in its own work directory (resumable: a
rerun continues), then is streamed over the validation sequences. The evaluation variants reuse the full
model's checkpoint:

* streaming (paper table "Streaming memory"): ``stream`` / ``no_memory`` / ``single_frame``, plus ``detached``
  (gradient stopped at every memory write), which the paper does not run; the paired comparison with
  intervals of the streaming rows is ``experiments/memory_ablation.py``;
* MoT grouping (paper table "MoT expert grouping"): (V,L)+(M,S,A) / (V,L,M,S)+(A) / dense;
* Intent-CFG conditioning source (paper table "language helps action"): none / trajectory / gt / predicted;
* fast/slow orderings from one checkpoint: ``vqa_first`` / ``action_only``.

    python experiments/ablations.py --steps 600 --workdir runs/ablations [--only stream,dense]

Prints one results table per study and writes ``WORKDIR/ablations.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mindvla_jax import evaluation
from mindvla_jax.metrics.report import format_table
from mindvla_jax.train import checkpoint, trainer
from mindvla_jax.train.config import get_train_config

ARCH_VARIANTS = {
    "stream": (),
    "detached": (("memory", {"mode": "detached"}),),
    "no_memory": (("memory", {"mode": "no_memory"}),),
    "single_frame": (("memory", {"mode": "single_frame"}),),
    "mot_vlms_a": (("mot", {"groups": ("VLMS", "A")}),),
    "dense": (("mot", {"groups": ("VLMSA",), "num_heads": (None,), "intermediate_size": (None,)}),),
}
STUDIES = {
    "streaming": ("stream", "detached", "no_memory", "single_frame"),
    "mot": ("stream", "mot_vlms_a", "dense"),
}
EVAL_VARIANTS = {
    "intent_source": [("vqa_first", s) for s in ("none", "trajectory", "gt", "predicted")],
    "orderings": [("vqa_first", "predicted"), ("action_only", "gt"), ("action_only", "none")],
}


def _eval(workdir: Path, ordering: str, intent_source: str, max_sequences: int | None):
    b = checkpoint.load_for_eval(workdir)
    rows, _ = evaluation.evaluate(b.params, b.model_cfg, b.data_dir, b.data_cfg, b.prompt_encoder,
                                  out_dir=workdir / "eval", ordering=ordering, intent_source=intent_source,
                                  max_sequences=max_sequences)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", default="runs/ablations")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--only", default="", help="comma list of architecture variants to train")
    ap.add_argument("--max-sequences", type=int, default=None)
    a = ap.parse_args(argv)
    root = Path(a.workdir)
    wanted = [v for v in (a.only.split(",") if a.only else ARCH_VARIANTS)]
    base = get_train_config("synth-tiny")
    results: dict[str, dict] = {}
    for name in wanted:
        tcfg = base.replace(name=f"synth-tiny-{name}", model_overrides=ARCH_VARIANTS[name], steps=a.steps,
                            eval_sequences=0)
        trainer.train(tcfg, root / name, progress=False)
        results[name] = _eval(root / name, "vqa_first", "predicted", a.max_sequences)
    for study, names in STUDIES.items():
        have = {n: results[n]["MindVLA-U1 (ours)"] for n in names if n in results}
        if have:
            base_rows = next(iter(results[n] for n in names if n in results))
            have["constant velocity"] = base_rows["constant velocity"]
            print(f"\n== {study}\n" + format_table(have, sub_rows=False))
    if "stream" in results:
        for study, variants in EVAL_VARIANTS.items():
            rows = {f"{o} / intent={s}": _eval(root / "stream", o, s, a.max_sequences)["MindVLA-U1 (ours)"]
                    for o, s in variants}
            results[f"eval:{study}"] = rows
            print(f"\n== {study} (one checkpoint)\n" + format_table(rows, sub_rows=False))
    (root / "ablations.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
