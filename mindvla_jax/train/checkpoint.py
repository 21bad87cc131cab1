"""Checkpoints: one orbax ``CheckpointManager`` step directory per saved step.

Layout of ``<workdir>/checkpoints/<step>/``::

    params/        model parameters (an inference artifact never needs more; includes action_stats)
    train_state/   optimizer state, step, rng
    data/          the data iterator state, one ``process_<i>-of-<n>.json`` per process (grain's handler)
    assets/        config.json (model + train config), action_stats.json, tokenizer/ (copy, if any)

Saving is asynchronous (arrays are copied to host before ``save`` returns, then written in the
background) and atomic: orbax writes into ``<step>.orbax-checkpoint-tmp-*`` and renames it when every item
is complete, and directories still carrying the tmp suffix are never listed as steps, so a run killed in the
middle of a save resumes from the previous complete step. The last ``keep`` steps are kept.

:meth:`Checkpointer.restore` first compares the saved tree with the abstract target and raises ONE
:class:`CheckpointMismatchError` listing missing keys, unexpected keys and shape/dtype mismatches.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import re
import shutil
from pathlib import Path
from typing import Any

import grain
import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

ITEMS = ("params", "train_state", "data", "assets")


class CheckpointMismatchError(ValueError):
    """The checkpoint's tree does not match the model/optimizer that is being restored."""


# ------------------------------------------------------------------------------------------------- assets
class AssetsHandler:
    """Writes the run's assets (JSON dicts and a tokenizer directory) from the primary process only."""

    def save(self, directory: epath.Path, args: "AssetsSave"):
        if jax.process_index() != 0:
            return
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        for name, obj in args.json_files.items():
            (directory / name).write_text(json.dumps(obj, indent=2, sort_keys=True))
        if args.tokenizer_dir:
            shutil.copytree(args.tokenizer_dir, directory / "tokenizer", dirs_exist_ok=True)

    def restore(self, directory: epath.Path, args: "AssetsRestore" = None) -> dict:
        directory = Path(directory)
        out = {p.name: json.loads(p.read_text()) for p in sorted(directory.glob("*.json"))}
        if (directory / "tokenizer").is_dir():
            out["tokenizer_dir"] = str(directory / "tokenizer")
        return out

    def structure(self, directory):
        return None

    def metadata(self, directory):
        return None

    def finalize(self, directory):
        pass

    def close(self):
        pass

    @classmethod
    def typestr(cls):
        return f"{cls.__module__}.{cls.__qualname__}"


@ocp.args.register_with_handler(AssetsHandler, for_save=True)
@dataclasses.dataclass
class AssetsSave(ocp.args.CheckpointArgs):
    json_files: dict
    tokenizer_dir: str | None = None


@ocp.args.register_with_handler(AssetsHandler, for_restore=True)
@dataclasses.dataclass
class AssetsRestore(ocp.args.CheckpointArgs):
    pass


# ---------------------------------------------------------------------------------------------- data state
class DataStateView:
    """Adapter between a source's ``get_state()/set_state()`` (dict, JSON-able or bytes) and grain's orbax
    handler (bytes). The state is snapshotted when the view is built, i.e. exactly at the saved step."""

    def __init__(self, source):
        self.source = source
        self._snapshot = encode_state(source.get_state())

    def get_state(self) -> bytes:
        return self._snapshot

    def set_state(self, raw: bytes) -> None:
        self.source.set_state(decode_state(raw))

    def start_prefetch(self) -> None:
        if hasattr(self.source, "start_prefetch"):
            self.source.start_prefetch()


def encode_state(state) -> bytes:
    if isinstance(state, (bytes, bytearray)):
        return json.dumps({"__bytes_b64__": base64.b64encode(bytes(state)).decode()}).encode()
    return json.dumps(state, sort_keys=True).encode()


def decode_state(raw):
    obj = json.loads(raw.decode() if isinstance(raw, (bytes, bytearray)) else raw)
    if isinstance(obj, dict) and set(obj) == {"__bytes_b64__"}:
        return base64.b64decode(obj["__bytes_b64__"])
    return obj


# ------------------------------------------------------------------------------------------- validation
def _key_name(k) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def _flat(tree) -> dict[str, Any]:
    """Leaves by dotted path (dict keys, named-tuple fields and list indices alike), as orbax names them, so
    a live tree and a checkpoint's metadata tree (where named tuples became dicts) compare directly."""
    leaves = jax.tree_util.tree_leaves_with_path(tree, is_leaf=lambda x: x is None)
    return {".".join(_key_name(k) for k in p): v for p, v in leaves if v is not None}


_UNSCANNED = re.compile(r"(^|\.)(layers\.layer_\d+|blocks\.block_\d+)\.")


def tree_diff(saved, target) -> list[str]:
    """Human-readable differences between two trees of arrays/metadata: missing, unexpected, shape/dtype.
    A checkpoint from before the layers were stacked (``layers.layer_<i>`` / ``blocks.block_<i>`` keys) gets
    one explanatory line first."""
    s, t = _flat(saved), _flat(target)
    problems = []
    old = sorted({m.group(2).split(".")[0] for k in s for m in [_UNSCANNED.search(k)] if m})
    if old and not any(_UNSCANNED.search(k) for k in t):
        problems.append(
            "the checkpoint has UNSCANNED layers (one subtree per layer: "
            + ", ".join(f"{o}.{'layer_<i>' if o == 'layers' else 'block_<i>'}" for o in old)
            + "); this version stacks decoder layers and ViT blocks along a leading `layers` axis and scans them. "
            "Retrain, or export the old run's weights to Hugging Face with the version that wrote it and load "
            "them with mindvla_jax.hf.load")
    problems += [f"missing in checkpoint: {k} {tuple(t[k].shape)}" for k in sorted(set(t) - set(s))]
    problems += [f"unexpected in checkpoint: {k} {tuple(getattr(s[k], 'shape', ()))}"
                 for k in sorted(set(s) - set(t))]
    for k in sorted(set(s) & set(t)):
        ss, ts = tuple(getattr(s[k], "shape", ())), tuple(t[k].shape)
        if ss != ts:
            problems.append(f"shape mismatch at {k}: checkpoint {ss}, model {ts}")
        else:
            sd = getattr(s[k], "dtype", None)
            if sd is not None and np.dtype(sd) != np.dtype(t[k].dtype):
                problems.append(f"dtype mismatch at {k}: checkpoint {np.dtype(sd)}, model {np.dtype(t[k].dtype)}")
    return problems


# ------------------------------------------------------------------------------------------- the manager
class Checkpointer:
    def __init__(self, directory: str | Path, keep: int = 3, async_save: bool = True):
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                               enable_async_checkpointing=async_save)
        self.mngr = ocp.CheckpointManager(
            self.directory, options=options,
            item_handlers={"params": ocp.StandardCheckpointHandler(),
                           "train_state": ocp.StandardCheckpointHandler(),
                           "data": grain.checkpoint.CheckpointHandler(),
                           "assets": AssetsHandler()})

    def latest_step(self) -> int | None:
        return self.mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.mngr.all_steps())

    def save(self, step: int, state, source, assets: dict, tokenizer_dir: str | None = None) -> None:
        train_state = {k: v for k, v in state.items() if k != "params"}
        self.mngr.save(step, args=ocp.args.Composite(
            params=ocp.args.StandardSave(state["params"]),
            train_state=ocp.args.StandardSave(train_state),
            data=grain.checkpoint.CheckpointSave(DataStateView(source)),
            assets=AssetsSave(json_files=assets, tokenizer_dir=tokenizer_dir)), force=True)

    def validate(self, step: int, target) -> None:
        """Raise CheckpointMismatchError if the saved tree differs from ``target`` (abstract state)."""
        meta = self.mngr.item_metadata(step)
        problems = []
        for item, sub in (("params", target["params"]),
                          ("train_state", {k: v for k, v in target.items() if k != "params"})):
            m = meta[item] if item in meta else None
            if m is None:
                problems.append(f"item `{item}` is missing from the checkpoint")
                continue
            tree = getattr(m, "tree", m)
            problems += [f"{item}: {p}" for p in tree_diff(tree, sub)]
        if problems:
            shown = "\n  ".join(problems[:40])
            more = f"\n  ... and {len(problems) - 40} more" if len(problems) > 40 else ""
            raise CheckpointMismatchError(
                f"checkpoint {self.directory / str(step)} does not match the model being restored "
                f"({len(problems)} problems):\n  {shown}{more}")

    def restore(self, step: int, target, source=None):
        """Restore ``step`` into the abstract ``target`` (ShapeDtypeStructs with shardings). The data source,
        if given, is set to the saved position. Returns (state, assets)."""
        self.validate(step, target)
        train_target = {k: v for k, v in target.items() if k != "params"}
        items = dict(params=ocp.args.StandardRestore(target["params"]),
                     train_state=ocp.args.StandardRestore(train_target),
                     assets=AssetsRestore())
        if source is not None:
            items["data"] = grain.checkpoint.CheckpointRestore(DataStateView(source))
        out = self.mngr.restore(step, args=ocp.args.Composite(**items))
        state = {"params": out["params"], **out["train_state"]}
        return state, out["assets"]

    def restore_params(self, step: int, target_params):
        """Only the parameters (what evaluation and inference need)."""
        out = self.mngr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(target_params)))
        return out["params"]

    def wait(self) -> None:
        self.mngr.wait_until_finished()

    def close(self) -> None:
        self.mngr.wait_until_finished()
        self.mngr.close()


# ---------------------------------------------------------------------------------------- for evaluation
@dataclasses.dataclass
class EvalBundle:
    """What evaluation needs from a trained work directory."""

    params: Any
    model_cfg: Any
    train_cfg: Any
    step: int
    data_dir: Path | None
    data_cfg: Any
    prompt_encoder: Any
    assets: dict


def load_for_eval(workdir: str | Path, split: str = "val", step: int | None = None) -> EvalBundle:
    """Parameters (only), configs, data location and tokenizer of the latest (or ``step``) checkpoint of
    ``workdir``, on the local devices (replicated)."""
    from jax.sharding import NamedSharding, PartitionSpec as P

    from mindvla_jax import config as C
    from mindvla_jax.sharding import make_mesh
    from mindvla_jax.train import config as TC
    from mindvla_jax.train import data as D
    from mindvla_jax.train import state as S

    directory = Path(workdir) / "checkpoints"
    if not directory.is_dir():
        raise FileNotFoundError(f"no checkpoints in {directory} (train first: mindvla train --workdir {workdir})")
    ckpt = Checkpointer(directory, async_save=False)
    try:
        step = ckpt.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {directory}")
        assets = ckpt.mngr.restore(step, args=ocp.args.Composite(assets=AssetsRestore()))["assets"]
        conf = assets["config.json"]
        model_cfg = C.from_dict(C.ModelConfig, conf["model"])
        train_cfg = TC.from_dict(conf["train"])
        rep = NamedSharding(make_mesh(devices=jax.local_devices()[:1]), P())
        abstract = jax.eval_shape(lambda k: S.init_params(k, model_cfg)[0], jax.random.PRNGKey(0))
        target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=rep), abstract)
        problems = tree_diff(getattr(ckpt.mngr.item_metadata(step)["params"], "tree", {}), target)
        if problems:
            raise CheckpointMismatchError(f"checkpoint {directory / str(step)} params do not match the saved "
                                          "config:\n  " + "\n  ".join(problems[:40]))
        params = ckpt.restore_params(step, target)
    finally:
        ckpt.close()
    root = None if train_cfg.data == "random" else D.split_dir(D.synthetic_dir(train_cfg) if train_cfg.data ==
                                                                 "synthetic" else Path(train_cfg.data_dir), split)
    tok = assets.get("tokenizer_dir")
    return EvalBundle(params=params, model_cfg=model_cfg, train_cfg=train_cfg, step=step, data_dir=root,
                      data_cfg=train_cfg.data_config(split), prompt_encoder=D.prompt_encoder(tok, model_cfg),
                      assets=assets)
