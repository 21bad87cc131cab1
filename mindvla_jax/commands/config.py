"""``mindvla config NAME``: print a model or training preset as JSON (the form saved with checkpoints).

A model preset prints its ModelConfig; a training preset prints ``{"train": ..., "model": ...}``: the
TrainConfig and the model config it builds (its model preset with its overrides applied). A name that is
both (``tiny``, ``synth-tiny``) prints the training preset, whose ``model`` part is that model preset.
"""

from __future__ import annotations

import json
import sys

from mindvla_jax import config as C
from mindvla_jax.train import config as TC


def cli(argv: list[str]) -> int:
    names = f"model presets: {', '.join(sorted(C.MODEL_PRESETS))}\ntraining presets: " \
            f"{', '.join(sorted(TC.TRAIN_PRESETS))}\nRL presets (mindvla rl): {', '.join(sorted(TC.RL_PRESETS))}"
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: mindvla config NAME\n\n{names}")
        return 0
    name = argv[0]
    try:
        if name in TC.RL_PRESETS and name not in TC.TRAIN_PRESETS:
            import dataclasses

            out = {"rl": dataclasses.asdict(TC.get_rl_config(name))}
        elif name in TC.TRAIN_PRESETS:
            tcfg = TC.get_train_config(name)
            out = {"train": TC.to_dict(tcfg), "model": C.to_dict(tcfg.model_config())}
        else:
            out = C.to_dict(C.get_model_config(name))
    except C.ConfigError as e:
        print(f"mindvla config: {e}\n{names}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2))
    return 0
