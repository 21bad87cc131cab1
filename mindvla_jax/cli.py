"""The ``mindvla`` command (also ``python -m mindvla_jax``): one entry point, one subcommand per job.

Subcommands are imported lazily so that ``mindvla --help`` is instant. Each subcommand module exposes
``cli(argv) -> int`` and writes its JSON results into its work directory.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("mindvla_jax.commands.train", "train a preset (synth-tiny trains on the embedded synthetic data)"),
    "rl": ("mindvla_jax.commands.rl", "RL post-training: GRPO on the Rater Feedback Score from an SFT work directory"),
    "eval": ("mindvla_jax.commands.eval", "evaluate a trained work directory: RFS, ADE, language, intent"),
    "compare": ("mindvla_jax.commands.compare",
                "paired differences of runs (work directories, baseline:NAME) on the same frames, with intervals"),
    "fanout": ("mindvla_jax.commands.fanout",
               "Intent-CFG fan-out: plan frames under every intent of both vocabularies, adherence and spread"),
    "drive": ("mindvla_jax.commands.drive",
              "closed-loop driving in the procedural world: the model drives, the world reacts; safety, progress"),
    "submit": ("mindvla_jax.commands.submit", "predict every frame of a split, write and verify a WOD-E2E submission"),
    "data": ("mindvla_jax.commands.data",
             "synthetic data (`data synth`), frame inspection (`data inspect`), statistics (`data stats`)"),
    "bench": ("mindvla_jax.bench", "benchmarks: `bench sample`, `bench stream`, `bench train`, `bench data`, `bench drive`, `bench gpu`"),
    "config": ("mindvla_jax.commands.config", "print a model or training preset"),
    "export": ("mindvla_jax.commands.export", "write a work directory's backbone as a Hugging Face Qwen3-VL directory"),
}


def _usage() -> str:
    lines = ["usage: mindvla <command> [options]", "", "commands:"]
    width = max(len(c) for c in COMMANDS)
    for name, (_, help_) in COMMANDS.items():
        lines.append(f"  {name:<{width}}  {help_}")
    lines += ["", "Run `mindvla <command> --help` for the options of one command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"mindvla: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    code = module.cli(rest)
    if __name__ != "__main__":
        sys.exit(code or 0)
    return code or 0


if __name__ == "__main__":
    main()
