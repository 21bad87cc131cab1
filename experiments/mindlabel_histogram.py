"""The MindLabel class histogram of a synthetic split, from the simulation alone (no rendering, no rollouts).

Why a separate script: the generator prints the same histogram (``mindvla data synth --report``, ``stats.json``
``intent20``), but tuning the scenario draws for balance needs many sequences quickly; the labels depend only
on the world-state log, so simulating is enough (~0.7 s per 100-frame sequence on one core).

    PYTHONPATH=. python experiments/mindlabel_histogram.py --split val --sequences 36 --frames 100
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from mindvla_jax.intents import MINDLABEL_INTENTS
from mindvla_jax.data.synthetic import labels as L
from mindvla_jax.data.synthetic.frames import SPLITS, cluster_of
from mindvla_jax.data.synthetic.scenario import build_scenario
from mindvla_jax.data.synthetic.simulate import frame_step, sequence_duration, simulate


def histogram(split: str, sequences: int, frames: int, seed: int = 0) -> dict[str, collections.Counter]:
    """{cluster: Counter of class names} over the frames of the first ``sequences`` sequences of ``split``."""
    per: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for i in range(sequences):
        cluster = cluster_of(seed, split, i)
        sc = build_scenario(np.random.default_rng([seed, SPLITS[split], i, 0]), cluster, sequence_duration(frames))
        log = simulate(sc)
        per[cluster].update(MINDLABEL_INTENTS[L.interaction_intent(log, frame_step(f), sc.world)]
                            for f in range(frames))
    return per


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--split", default="val", choices=list(SPLITS))
    ap.add_argument("--sequences", type=int, default=36)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    per = histogram(args.split, args.sequences, args.frames, args.seed)
    total = collections.Counter()
    for c in per.values():
        total.update(c)
    n = sum(total.values())
    for name in MINDLABEL_INTENTS:
        by = " ".join(f"{c}:{per[c][name]}" for c in sorted(per) if per[c][name])
        print(f"{name:<18} {total[name]:>6} {100.0 * total[name] / n:5.1f} %  {by}")


if __name__ == "__main__":
    main()
