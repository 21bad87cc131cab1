"""Where a training run's data lives: the synthetic cache (generated on first use), the split folders, the
tokenizer, and the window source of this process. Below both the trainer and the checkpoint reader (which
finds an evaluation's data from a work directory's saved config)."""

from __future__ import annotations

import contextlib
from pathlib import Path

from mindvla_jax.train.config import TrainConfig


def synthetic_dir(tcfg: TrainConfig) -> Path:
    return Path(tcfg.cache_dir or tcfg.data_dir)


def ensure_synthetic_data(tcfg: TrainConfig, splits: tuple[str, ...] | None = None) -> Path:
    """Generate the synthetic driving data (``splits``: default the train split and the eval split) into the
    cache directory on first use, with the model's cameras and image size (process 0 writes, the others wait).
    A split is complete when the generator has written its ``stats.json`` (last), so an interrupted generation
    is redone."""
    import jax

    root = synthetic_dir(tcfg)
    splits = ("train", tcfg.eval_split) if splits is None else tuple(splits)
    stale = {sp: _stale(tcfg, root / sp / "stats.json", sp) for sp in splits}
    if any(stale.values()):
        if jax.process_index() == 0:
            with _generation_lock(root):
                _generate_stale(tcfg, root, splits)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("synthetic data")
    return root


@contextlib.contextmanager
def _generation_lock(root: Path):
    """One writer per cache: two runs started together (a study's parallel jobs) would otherwise both
    regenerate the same split into the same folder. The second waits, then finds the split current."""
    import fcntl

    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".generate.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _generate_stale(tcfg: TrainConfig, root: Path, splits) -> None:
    """Generate each split of ``splits`` that is stale now (re-checked under the lock)."""
    from mindvla_jax.data.pipeline import default_cameras
    from mindvla_jax.data.synthetic.generate import generate

    tk = tcfg.model_config().tokens
    for sp in splits:
        why = _stale(tcfg, root / sp / "stats.json", sp)
        if why is None:
            continue
        print(f"generating synthetic {sp} data into {root / sp} ({why}) ...", flush=True)
        n = tcfg.synth_sequences if sp == "train" else tcfg.synth_eval_sequences
        generate(root, sequences=n or None, seed=tcfg.synth_seed, split=sp,
                 cameras=default_cameras(tk.num_views), image_size=tuple(tk.image_size))


def _stale(tcfg: TrainConfig, stats_path: Path, split: str) -> str | None:
    """Why the cached split must be (re)generated, or None when it matches what this run asks for: the
    generator version, the seed, the model's cameras and image size, the sequence count (the config's, or the
    generator's default for the split when it is 0), and the split's sequence length and rating stride.

    Why the last three: they are generator defaults that can change without the world changing (the val
    default grew from 288 to 480 sequences), and a cache written under the old default must not pass for
    the new one."""
    import json

    from mindvla_jax.data.pipeline import default_cameras
    from mindvla_jax.data.synthetic.generate import (DEFAULT_FRAMES, DEFAULT_RATED_EVERY, DEFAULT_SEQUENCES,
                                                      GENERATOR_VERSION)

    if not stats_path.is_file():
        return "once"
    try:
        st = json.loads(stats_path.read_text())
    except (OSError, ValueError) as e:
        return f"unreadable {stats_path.name}: {e}"
    tk = tcfg.model_config().tokens
    want = {"generator_version": GENERATOR_VERSION, "seed": tcfg.synth_seed,
            "cameras": list(default_cameras(tk.num_views)), "image_size": list(tk.image_size)}
    n = tcfg.synth_sequences if split == "train" else tcfg.synth_eval_sequences
    want["sequences"] = n or DEFAULT_SEQUENCES[split]
    want["frames_per_sequence"] = DEFAULT_FRAMES[split]
    want["rated_every"] = DEFAULT_RATED_EVERY[split]
    for k, v in want.items():
        if st.get(k) != v:
            return f"the cache has {k} {st.get(k)!r}, this run needs {v!r}: regenerating"
    return None


def data_root(tcfg: TrainConfig) -> Path | None:
    if tcfg.data == "random":
        return None
    return ensure_synthetic_data(tcfg) if tcfg.data == "synthetic" else Path(tcfg.data_dir)


def split_data(root: Path, split: str) -> list[Path]:
    """The shards of ``split`` under the data root, in either layout (``ROOT/<split>/`` or the official flat
    one, :func:`mindvla_jax.data.wod.split_shards`). Never the root itself: in the flat layout that would
    train on the validation frames."""
    from mindvla_jax.data.wod import split_shards

    return split_shards(root, split)


def tokenizer_dir(tcfg: TrainConfig) -> str | None:
    """``tcfg.tokenizer_dir`` when set (``--init-from``: the extended Hugging Face tokenizer in the work
    directory), else the data root's ``tokenizer/`` (the synthetic world writes one), else None."""
    if tcfg.tokenizer_dir:
        return tcfg.tokenizer_dir
    root = data_root(tcfg)
    if root is not None and (root / "tokenizer").is_dir():
        return str(root / "tokenizer")
    return None


def prompt_encoder(tok_dir: str | None, cfg):
    if tok_dir is None:
        return None
    from transformers import AutoTokenizer

    from mindvla_jax.data.prompt import PromptEncoder

    return PromptEncoder(AutoTokenizer.from_pretrained(tok_dir), cfg.tokens)


def make_source(tcfg: TrainConfig, cfg, split: str = "train", seed_offset: int = 0):
    """The stream source of this process: rows ``[p * B / P, (p + 1) * B / P)`` of every global batch, each
    row continuing its own sequence from step to step (:class:`~mindvla_jax.train.source.StreamSource`)."""
    import dataclasses

    import jax

    from mindvla_jax.train.source import RandomSource, StreamSource

    pi, pc = jax.process_index(), jax.process_count()
    if tcfg.data == "random":
        return RandomSource(cfg, tcfg.batch_size, tcfg.frames_per_step,
                            seed=tcfg.seed + seed_offset + (7919 if split != "train" else 0),
                            process_index=pi, process_count=pc)
    if tcfg.batch_size % pc:
        raise ValueError(f"batch_size={tcfg.batch_size} is not divisible by {pc} processes")
    data_cfg = tcfg.data_config(split, tcfg.batch_size // pc)
    data_cfg = dataclasses.replace(data_cfg, seed=data_cfg.seed + seed_offset)
    return StreamSource(split_data(data_root(tcfg), split), cfg, data_cfg, prompt_encoder(tokenizer_dir(tcfg), cfg),
                        global_batch=tcfg.batch_size, process_index=pi, process_count=pc)


