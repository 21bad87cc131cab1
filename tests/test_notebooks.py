"""The notebooks run as notebooks, on a real Jupyter kernel (nbclient + ipykernel), against a small synthetic
checkpoint that one fixture trains once per test run; each ends in checks that a broken model or sampler
fails, and the fan-out notebook is shown to fail them on an untrained checkpoint.

The fixture is trained in the run's shared scratch space under a file lock, so whichever pytest-xdist worker
asks first trains it and every other one reuses it."""

from __future__ import annotations

import fcntl
import os
import shutil
from pathlib import Path

import jax
import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

from _train_helpers import ROOT, compile_cache, session_dir

NOTEBOOKS = ("intent_cfg_fanout", "denoising_steps", "streaming_demo")
STEPS = 400


def _config(root: Path, steps: int):
    from mindvla_jax.train.config import get_train_config

    # synth-tiny (its tokens match the synthetic tokenizer) on 2 cameras with a 2-layer backbone and the
    # deployed ordering only: 8 training sequences of the synthetic world, 3 val sequences
    return get_train_config("synth-tiny", cache_dir=str(root / "data"), synth_sequences=8, synth_eval_sequences=3,
                            steps=steps, warmup_steps=20, eval_sequences=0, checkpoint_every=steps,
                            stats_windows=32, log_every=50, orderings=("vqa_first",),
                            model_overrides=(("tokens", {"num_views": 2}), ("text", {"num_layers": 2})))


def _train(root: Path, steps: int) -> Path:
    from mindvla_jax.data.pipeline import default_cameras
    from mindvla_jax.data.synthetic.generate import generate
    from mindvla_jax.train import trainer

    tcfg = _config(root, steps)
    tk = tcfg.model_config().tokens
    if not (root / "data" / "val" / "stats.json").exists():     # one process: no spawn pool under pytest
        for split, n in (("train", tcfg.synth_sequences), ("val", tcfg.synth_eval_sequences)):
            generate(root / "data", sequences=n, seed=tcfg.seed, split=split, workers=1, report=False,
                     cameras=default_cameras(tk.num_views), image_size=tuple(tk.image_size))
    work = root / f"run-{steps}"
    # init_params (the identity) makes the trainer save step 0 too: the untrained checkpoint, with the data's
    # action statistics, that the failing-notebook test reads
    trainer.train(tcfg, work, mesh_spec="fsdp=1", devices=jax.devices()[:1], progress=False,
                  compilation_cache=compile_cache(), init_params=lambda p: p)
    return work


@pytest.fixture(scope="session")
def notebook_run() -> Path:
    """The synthetic tiny model trained for ``STEPS`` steps, once per test run (shared by the xdist workers)."""
    root = session_dir() / "notebook-run"
    root.mkdir(exist_ok=True)
    with open(root / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = root / "done"
        if not done.exists():
            work = _train(root, STEPS)
            done.write_text(str(work))
    return Path(done.read_text())


def _execute(name: str, workdir: Path, cwd: Path):
    nb = nbformat.read(ROOT / "notebooks" / f"{name}.ipynb", as_version=4)
    env = {"MINDVLA_WORKDIR": str(workdir), "MINDVLA_NOTEBOOK_SEQUENCES": "3", "PYTHONPATH": str(ROOT),
           "MINDVLA_COMPILATION_CACHE": compile_cache()}
    old = {k: os.environ.get(k) for k in [*env, "MPLBACKEND"]}
    os.environ.update(env)                  # the kernel inherits this process's environment
    os.environ.pop("MPLBACKEND", None)      # the kernel's own inline backend, so figures reach the outputs
    try:
        NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}).execute()
    finally:
        for k, v in old.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    return nb


def _stream(nb) -> str:
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                   if o.get("output_type") == "stream")


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
               for o in c.get("outputs", []))


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_on_a_kernel_and_its_checks_pass(notebook_run, name, tmp_path):
    """Run from an unrelated working directory (Jupyter's is the notebook's folder): the work directory and
    its relative data path are found anyway; every figure is drawn and the closing checks pass."""
    nb = _execute(name, notebook_run, tmp_path)
    out = _stream(nb)
    check = {"intent_cfg_fanout": "fan-out checks passed", "denoising_steps": "denoising checks passed",
             "streaming_demo": "streaming checks passed"}[name]
    assert check in out, out[-2000:]
    assert _images(nb) >= {"intent_cfg_fanout": 2, "denoising_steps": 2, "streaming_demo": 2}[name]


@pytest.mark.slow
def test_the_fanout_notebook_fails_on_an_untrained_checkpoint(notebook_run, tmp_path):
    """The same run at step 0 (initial weights, the data's action statistics): the notebook's check that the
    plans follow the road stops it."""
    broken = tmp_path / "untrained"
    shutil.copytree(notebook_run, broken)
    shutil.rmtree(broken / "checkpoints" / str(STEPS))
    assert sorted(p.name for p in (broken / "checkpoints").iterdir() if p.name.isdigit()) == ["0"]
    with pytest.raises(CellExecutionError, match="is this a trained checkpoint"):
        _execute("intent_cfg_fanout", broken, tmp_path)


def test_find_workdir_looks_upwards_and_says_how_to_make_one(tmp_path, monkeypatch):
    from mindvla_jax.notebook import find_workdir

    run = tmp_path / "runs" / "synth-tiny"
    (run / "checkpoints").mkdir(parents=True)
    (tmp_path / "notebooks").mkdir()
    monkeypatch.delenv("MINDVLA_WORKDIR", raising=False)
    monkeypatch.chdir(tmp_path / "notebooks")
    assert find_workdir() == run
    monkeypatch.setenv("MINDVLA_WORKDIR", str(tmp_path / "nothing"))
    with pytest.raises(FileNotFoundError, match="not a trained work directory"):
        find_workdir()
    monkeypatch.delenv("MINDVLA_WORKDIR")
    with pytest.raises(FileNotFoundError, match="mindvla train --config other"):
        find_workdir("other")


def test_a_relative_data_root_is_found_from_another_working_directory(tmp_path, monkeypatch):
    from mindvla_jax.train.checkpoint import resolve_data_root

    (tmp_path / "data_cache" / "synth-tiny").mkdir(parents=True)
    work = tmp_path / "runs" / "synth-tiny"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    assert resolve_data_root("data_cache/synth-tiny", work) == tmp_path / "data_cache" / "synth-tiny"
    assert resolve_data_root("elsewhere", work) == Path("elsewhere")   # not found: as named
