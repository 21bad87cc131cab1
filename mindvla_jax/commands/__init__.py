"""The command-line subcommands that compose packages which do not import each other (training with its
evaluation hook, evaluation of a work directory). The top layer: nothing below imports it."""
