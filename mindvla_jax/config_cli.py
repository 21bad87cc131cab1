"""``mindvla config NAME``: print a model preset as JSON (the same form saved with checkpoints)."""

from __future__ import annotations

import json
import sys

from mindvla_jax import config as C


def cli(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: mindvla config NAME\n\nmodel presets: {', '.join(sorted(C.MODEL_PRESETS))}")
        return 0
    try:
        cfg = C.get_model_config(argv[0])
    except C.ConfigError as e:
        print(f"mindvla config: {e}", file=sys.stderr)
        return 2
    print(json.dumps(C.to_dict(cfg), indent=2))
    return 0
