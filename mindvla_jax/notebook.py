"""What the notebooks share: finding the work directory from wherever Jupyter started.

Jupyter starts a kernel in the notebook's folder (``notebooks/``), not in the project root where the README's
main job wrote ``runs/synth-tiny``; a notebook that looked only at a relative path would not find it, and one
that fell back to an untrained model would draw meaningless plans without saying so. So a notebook asks
:func:`find_workdir`, which looks in the usual places and otherwise stops with a message that says how to
make one.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "MINDVLA_WORKDIR"


def _is_run(path: Path) -> bool:
    return (path / "checkpoints").is_dir()


def find_workdir(name: str = "synth-tiny") -> Path:
    """The trained work directory a notebook reads: ``$MINDVLA_WORKDIR`` when set (it must be a work
    directory), else ``runs/<name>`` in the working directory or one of its parents, else in the project
    checkout this package was imported from. Raises FileNotFoundError naming every place looked at."""
    env = os.environ.get(ENV)
    if env:
        path = Path(env).expanduser()
        if not _is_run(path):
            raise FileNotFoundError(f"${ENV} is {env!r}, which is not a trained work directory (it has no "
                                    f"checkpoints/); train one with `mindvla train --config {name} --workdir {env}`")
        return path
    cwd = Path.cwd().resolve()
    bases = [cwd, *cwd.parents, Path(__file__).resolve().parents[1]]
    tried = []
    for base in dict.fromkeys(bases):
        cand = base / "runs" / name
        tried.append(str(cand))
        if _is_run(cand):
            return cand
    raise FileNotFoundError(f"no trained work directory runs/{name}: looked at {', '.join(tried)}. Run the "
                            f"README's main job (`mindvla train --config {name}` in the project root), or set "
                            f"${ENV} to a work directory")
