"""Subprocess entry points for the training tests (multi-device, multi-process, signals).

    python tests/_train_helpers.py WORKDIR [--mesh SPEC] [--stop-after N] [--delay-after K --delay S]

trains the ``tiny`` preset in WORKDIR (resuming if it holds checkpoints) and prints the summary as JSON on
the last line. ``--delay-after K`` makes every batch after the K-th take S extra seconds, so a test can signal
the process while it is between checkpoints. Multi-process runs are configured by the MINDVLA_* variables.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


class SlowSource:
    def __init__(self, inner, after: int, delay: float):
        self.inner, self.after, self.delay = inner, after, delay

    def __next__(self):
        if self.inner.index >= self.after:
            time.sleep(self.delay)
        return next(self.inner)

    def get_state(self):
        return self.inner.get_state()

    def set_state(self, state):
        self.inner.set_state(state)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("workdir")
    ap.add_argument("--mesh", default=None)
    ap.add_argument("--stop-after", type=int, default=None)
    ap.add_argument("--delay-after", type=int, default=None)
    ap.add_argument("--delay", type=float, default=1.0)
    a = ap.parse_args(argv)
    from mindvla_jax.train import trainer
    from mindvla_jax.train.config import get_train_config

    trainer.maybe_initialize_distributed()
    tcfg = get_train_config("tiny")
    source = None
    if a.delay_after is not None:
        source = SlowSource(trainer.make_source(tcfg, tcfg.model_config()), a.delay_after, a.delay)
    summary = trainer.train(tcfg, a.workdir, mesh_spec=a.mesh, source=source, stop_after=a.stop_after,
                            progress=False)
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
