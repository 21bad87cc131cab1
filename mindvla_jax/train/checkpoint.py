"""Checkpoints: one orbax ``CheckpointManager`` step directory per saved step.

Layout of ``<workdir>/checkpoints/<step>/``::

    params/        model parameters (an inference artifact never needs more; includes action_stats)
    train_state/   optimizer state, step, rng
    data/          the data iterator state, one ``process_<i>-of-<n>.json`` per process (grain's handler)
    assets/        config.json (model + train config), action_stats.json, tokenizer/ (copy, if any)
    checksums/     one ``process_<i>-of-<n>.json`` per process: a crc32c per saved shard of every array

Saving is asynchronous (arrays are copied to host before ``save`` returns, then written in the
background) and atomic: orbax writes into ``<step>.orbax-checkpoint-tmp-*`` and renames it when every item
is complete, and directories still carrying the tmp suffix are never listed as steps, so a run killed in the
middle of a save resumes from the previous complete step. The last ``keep`` steps are kept.

:meth:`Checkpointer.restore` first compares the saved tree with the abstract target and raises ONE
:class:`CheckpointMismatchError` listing missing keys, unexpected keys and shape/dtype mismatches.

Integrity. The storage layer does not notice a flipped byte in an array's chunk (a zstd frame decodes to
other numbers without complaint), so every array of ``params`` and ``train_state`` gets a crc32c at save:

* What is hashed: the bytes (native order) of each shard this process owns (``replica_id == 0``, so every
  region of the global array is hashed exactly once over all processes), keyed by the tree path
  (``params/text/...``) and the shard's index region in the global array. Each process writes its records to
  ``checksums/process_<i>-of-<n>.json``; no process needs another's data and nothing is gathered.
* When: ``save`` takes the host copies of the owned shards before it returns (it waits for the same
  device-to-host copies that orbax waits for; orbax reads the shard objects whose host copy jax has then
  cached, so nothing is copied twice, except replicated arrays that orbax splits over replicas), and the
  crc32c (hardware, about 4 GB/s, off the main thread) runs in the item's background commit. The item is
  written inside orbax's ``<step>.orbax-checkpoint-tmp-*`` directory and renamed with the step, so a listed
  step always has its checksums.
* At restore every restored array is hashed again over each saved region (sliced out of whichever local
  shard contains it, or out of the whole array when it is fully addressable), so a restore on another mesh
  still verifies. With several processes the verdicts are combined (an allgather of one byte per region), so
  all processes agree; a region that no process holds whole is counted and reported as unverified.
* A mismatch raises :class:`CheckpointCorruptError` naming the array path, the region, the step directory
  and the OCDBT data files that hold the array's chunks. A failure of the storage layer itself (a zstd frame
  or a B+tree node that no longer decodes, a metadata file that is no longer JSON) raises the same error,
  naming the item, the array key and the file from tensorstore's message. A step written before checksums
  existed restores with a warning.
* :meth:`Checkpointer.restore_latest` (what resuming uses) restores the newest step that verifies: a damaged
  step is reported, the previous one is tried, and once one restores the damaged newer steps are renamed
  ``<step>.damaged`` (kept for inspection, and out of the way of the run that saves that step again). If no
  step verifies it raises and moves nothing.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import json
import re
import shutil
import warnings
from pathlib import Path
from typing import Any, Callable

import crc32c
import grain
import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

ITEMS = ("params", "train_state", "data", "assets", "checksums")
CHECKSUMMED = ("params", "train_state")
CHECKSUMS_FORMAT = "mindvla-checksums/1 crc32c"


class CheckpointMismatchError(ValueError):
    """The checkpoint's tree does not match the model/optimizer that is being restored."""


class CheckpointCorruptError(ValueError):
    """A saved step does not read back as it was written: an array's checksum differs, or the storage layer
    cannot decode what it reads. ``step_dir``, ``item``, ``array`` (tree path, ``params/...``) and ``file``
    say where, as far as known (None otherwise)."""

    def __init__(self, message: str, *, step_dir: Path | None = None, item: str | None = None,
                 array: str | None = None, file: str | None = None):
        super().__init__(message)
        self.step_dir, self.item, self.array, self.file = step_dir, item, array, file

    @property
    def where(self) -> str:
        """The damaged place in a few words: the array (or item) and the file, if known."""
        what = self.array or (f"item `{self.item}`" if self.item else "its metadata")
        return what + (f" (file {self.file})" if self.file else "")


# ------------------------------------------------------------------------------------------------- assets
class _PlainHandler:
    """The parts of orbax's handler protocol that this project's own items (assets, checksums) do not use."""

    def metadata(self, directory):
        return None

    def finalize(self, directory):
        pass

    def close(self):
        pass

    @classmethod
    def typestr(cls):
        return f"{cls.__module__}.{cls.__qualname__}"


class AssetsHandler(_PlainHandler):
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


# --------------------------------------------------------------------------------------------- checksums
Region = tuple[tuple[int, int], ...]


def _region(index: tuple, shape: tuple) -> Region:
    return tuple((s.start or 0, n if s.stop is None else s.stop) for s, n in zip(index, shape))


def _physical(x):
    """What orbax stores for ``x``: the raw key data of a typed PRNG key, a host value as an ndarray."""
    if not isinstance(x, jax.Array):
        return np.asarray(x)
    return jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x


def _shards(x, owned: bool) -> list[tuple[Region, Any]]:
    """(region in the global array, data) of this process's shards of ``x``; ``owned``: only those it hashes
    at save (replica 0 of each region, so all processes together hash every region exactly once)."""
    if isinstance(x, jax.Array):
        return [(_region(s.index, x.shape), s.data) for s in x.addressable_shards if not owned or s.replica_id == 0]
    if owned and jax.process_index() != 0:
        return []  # a host value: the same on every process, hashed by the primary
    a = np.asarray(x)
    return [(tuple((0, n) for n in a.shape), a)]


def _crc(a: np.ndarray) -> int:
    return crc32c.crc32c(np.ascontiguousarray(a).reshape(-1).view(np.uint8))


def host_shards(items: dict[str, Any]) -> dict[str, dict]:
    """The host copies of this process's owned shards of every array in ``items`` (item name -> tree), by
    tree path (``params/text/...``): what :class:`ChecksumsHandler` hashes. Blocks until the copies are on
    the host (the state may be donated as soon as ``save`` returns); all transfers are started first."""
    out = {}
    for item, tree in items.items():
        for path, x in _flat(tree, "/").items():
            x = _physical(x)
            out[f"{item}/{path}"] = {"shape": list(np.shape(x)), "dtype": str(np.dtype(x.dtype)),
                                     "shards": _shards(x, owned=True)}
    for entry in out.values():
        for _, data in entry["shards"]:
            if isinstance(data, jax.Array):
                data.copy_to_host_async()
    for entry in out.values():
        entry["shards"] = [(region, np.asarray(data)) for region, data in entry["shards"]]
    return out


class ChecksumsHandler(_PlainHandler, ocp.AsyncCheckpointHandler):
    """Writes this process's ``process_<i>-of-<n>.json`` (crc32c per owned shard) in the background commit."""

    def _write(self, directory: Path, arrays: dict[str, dict]) -> None:
        records = {path: {"shape": e["shape"], "dtype": e["dtype"],
                          "shards": [{"index": [list(r) for r in region], "crc32c": _crc(a)}
                                     for region, a in e["shards"]]} for path, e in arrays.items()}
        i, n = jax.process_index(), jax.process_count()
        directory.mkdir(parents=True, exist_ok=True)
        (directory / f"process_{i}-of-{n}.json").write_text(json.dumps(
            {"format": CHECKSUMS_FORMAT, "arrays": records}, sort_keys=True))

    async def async_save(self, directory: epath.Path, args: "ChecksumsSave"):
        async def commit():
            self._write(Path(directory), args.arrays)

        return [ocp.future.CommitFutureAwaitingContractedSignals(commit(), name="mindvla_checksums")]

    def save(self, directory: epath.Path, args: "ChecksumsSave"):
        self._write(Path(directory), args.arrays)

    def restore(self, directory: epath.Path, args: "ChecksumsRestore" = None) -> dict | None:
        return read_checksums(Path(directory).parent)



@ocp.args.register_with_handler(ChecksumsHandler, for_save=True)
@dataclasses.dataclass
class ChecksumsSave(ocp.args.CheckpointArgs):
    arrays: dict  # host_shards(...)


@ocp.args.register_with_handler(ChecksumsHandler, for_restore=True)
@dataclasses.dataclass
class ChecksumsRestore(ocp.args.CheckpointArgs):
    pass


def read_checksums(step_dir: Path) -> dict[str, dict] | None:
    """The merged manifest of a step (tree path -> shape, dtype, shards), or None if it has none (a step
    saved before checksums were written). A missing process file, a file that is not JSON or a manifest
    that does not cover an array exactly once raises :class:`CheckpointCorruptError`."""
    directory = step_dir / "checksums"
    if not directory.is_dir():
        return None
    files = sorted(directory.glob("process_*-of-*.json"))
    counts = {int(m.group(1)) for f in files if (m := re.fullmatch(r"process_\d+-of-(\d+)\.json", f.name))}

    def corrupt(msg, file=None):
        return CheckpointCorruptError(f"checkpoint {step_dir} is damaged: {msg}", step_dir=step_dir,
                                      item="checksums", file=file)

    if len(counts) != 1:
        raise corrupt(f"its checksums directory {directory} holds no consistent set of process files "
                      f"({[f.name for f in files]})")
    n = counts.pop()
    merged: dict[str, dict] = {}
    for i in range(n):
        f = directory / f"process_{i}-of-{n}.json"
        if not f.is_file():
            raise corrupt(f"checksums file {f} is missing", str(f))
        try:
            doc = json.loads(f.read_text())
            if doc.get("format") != CHECKSUMS_FORMAT:
                raise ValueError(f"format {doc.get('format')!r}, expected {CHECKSUMS_FORMAT!r}")
            for path, e in doc["arrays"].items():
                m = merged.setdefault(path, {"shape": e["shape"], "dtype": e["dtype"], "shards": []})
                if (m["shape"], m["dtype"]) != (e["shape"], e["dtype"]):
                    raise ValueError(f"{path}: {e['shape']} {e['dtype']}, another process wrote "
                                     f"{m['shape']} {m['dtype']}")
                m["shards"] += [(tuple(tuple(r) for r in s["index"]), int(s["crc32c"])) for s in e["shards"]]
        except (ValueError, KeyError, TypeError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            raise corrupt(f"checksums file {f} does not parse ({type(e).__name__}: {e})", str(f)) from None
    for path, m in merged.items():
        covered = sum(int(np.prod([b - a for a, b in r])) for r, _ in m["shards"])
        if covered != int(np.prod(m["shape"])):
            raise corrupt(f"its checksums cover {covered} of the {int(np.prod(m['shape']))} elements of {path}",
                          str(directory))
    return merged


def _local_view(x, shards: list[tuple[Region, Any]], region: Region) -> np.ndarray | None:
    """``x[region]`` on the host, from a local shard that contains the region whole, or from the whole array
    when this process holds all of it; None when neither (the region spans shards of other processes)."""
    for have, data in shards:
        if all(a <= c and d <= b for (a, b), (c, d) in zip(have, region)):
            return np.asarray(data)[tuple(slice(c - a, d - a) for (a, _), (c, d) in zip(have, region))]
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)[tuple(slice(c, d) for c, d in region)]
    return None


def _fmt_region(region: Region) -> str:
    return "[" + ", ".join(f"{a}:{b}" for a, b in region) + "]"


def ocdbt_data_files(item_dir: Path, key: str) -> list[str]:
    """The OCDBT data files that hold the chunks of orbax key ``key`` (dotted tree path) in ``item_dir``,
    relative to the step directory. Best effort, for error messages only: [] if the layout is not OCDBT."""
    try:
        import tensorstore as ts

        base = ts.KvStore.open({"driver": "file", "path": str(item_dir) + "/"}).result()
        pending = [ts.ocdbt.dump(base).result()["versions"][-1]["root"]["location"]]
        files = set()
        while pending:
            node = ts.ocdbt.dump(base, pending.pop()).result()
            prefix = node.get("key_prefix", b"")
            for e in node.get("entries", []):
                if "location" in e:  # an interior node's child
                    pending.append(e["location"])
                elif (prefix + e.get("key", b"")).startswith(key.encode() + b"/") and "indirect_value" in e:
                    _, sub, name, *_ = e["indirect_value"].split(":")
                    files.add(str((item_dir / sub / name).relative_to(item_dir.parent)))
        return sorted(files)
    except Exception:  # noqa: BLE001 -- naming the file is a courtesy; the error itself is raised anyway
        return []


_STORAGE_CODES = re.compile(r"^(DATA_LOSS|FAILED_PRECONDITION|OUT_OF_RANGE|NOT_FOUND): ")


def _storage_failure(e: BaseException) -> str | None:
    """The storage layer's own complaint in ``e``'s chain (a tensorstore status, or bytes that are no longer
    text/JSON), or None when ``e`` is about something else."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, (UnicodeDecodeError, json.JSONDecodeError)):
            return f"{type(e).__name__}: {e}"
        if isinstance(e, ValueError) and _STORAGE_CODES.match(str(e)):
            return str(e)
        e = e.__cause__ or e.__context__
    return None


@contextlib.contextmanager
def _reading(step_dir: Path, item: str | None):
    """Turns the storage layer's failures while reading ``item`` of a step into CheckpointCorruptError."""
    try:
        yield
    except CheckpointCorruptError:
        raise
    except Exception as e:
        detail = _storage_failure(e)
        if detail is None:
            raise
        key = re.search(r'Error reading "([^"/]+)/[^"]*" in OCDBT', detail)
        array = f"{item}/{key.group(1).replace('.', '/')}" if key and item else None
        files = [_relative(f, step_dir) for f in re.findall(r'local file "([^"]+)"', detail) if not f.endswith("/")]
        if not files and key and item:
            files = ocdbt_data_files(step_dir / item, key.group(1))
        file = files[-1] if len(files) == 1 or not key else None
        what = f"array {array}" if array else (f"item `{item}`" if item else "its metadata")
        raise CheckpointCorruptError(
            f"checkpoint {step_dir} is damaged: the storage layer cannot read {what}"
            + (f" from {step_dir / item}" if item else "") + (f" ({', '.join(files)})" if files else "")
            + f": {detail}", step_dir=step_dir, item=item, array=array, file=file) from e


def _relative(path: str, step_dir: Path) -> str:
    p = Path(path)
    return str(p.relative_to(step_dir)) if p.is_relative_to(step_dir) else path


def verify(step_dir: Path, restored: dict[str, Any]) -> CheckpointCorruptError | None:
    """Check every array of ``restored`` (item name -> tree) against the step's checksums; returns the error
    for the first damaged region (the same on every process), or None. Warns when the step has no checksums
    or when some regions could not be checked here."""
    try:
        manifest = read_checksums(step_dir)
    except CheckpointCorruptError as e:
        return e
    if manifest is None:
        warnings.warn(f"checkpoint {step_dir} has no checksums (saved before they were written); its arrays "
                      "are restored without verification", stacklevel=3)
        return None
    arrays = {f"{item}/{p}": _physical(x) for item, tree in restored.items() for p, x in _flat(tree, "/").items()}
    records: list[tuple[str, Region, int]] = []
    for path, x in arrays.items():
        m = manifest.get(path)
        if m is None or (m["shape"], m["dtype"]) != (list(np.shape(x)), str(np.dtype(x.dtype))):
            saved = "no entry" if m is None else f"{tuple(m['shape'])} {m['dtype']}"
            return CheckpointCorruptError(
                f"checkpoint {step_dir} is damaged: its checksums have {saved} for array {path} "
                f"({tuple(np.shape(x))} {np.dtype(x.dtype)})", step_dir=step_dir, item="checksums", array=path)
        records += [(path, region, crc) for region, crc in m["shards"]]
    local = {path: _shards(x, owned=False) for path, x in arrays.items()}
    status = np.zeros(len(records), np.int8)  # 0 not checked here, 1 good, 2 damaged
    for k, (path, region, crc) in enumerate(records):
        view = _local_view(arrays[path], local[path], region)
        if view is not None:
            status[k] = 1 if _crc(view) == crc else 2
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        status = np.asarray(multihost_utils.process_allgather(status)).max(0)
    if (status == 2).any():
        path, region, crc = records[int(np.argmax(status == 2))]
        item = path.split("/", 1)[0]
        files = ocdbt_data_files(step_dir / item, path.split("/", 1)[1].replace("/", "."))
        view = _local_view(arrays[path], local[path], region)
        got = f"{_crc(view):08x}" if view is not None else "(computed on another process)"
        return CheckpointCorruptError(
            f"checkpoint {step_dir} is damaged: array {path} {_fmt_region(region)} does not match its checksum "
            f"(crc32c {got}, saved {crc:08x}); it is stored in {step_dir / item}"
            + (f" ({', '.join(files)})" if files else ""), step_dir=step_dir, item=item, array=path,
            file=files[0] if len(files) == 1 else None)
    if (status == 0).any():
        warnings.warn(f"checkpoint {step_dir}: {int((status == 0).sum())} of {len(records)} saved regions are "
                      "not held whole by any process on this mesh and were not verified", stacklevel=3)
    return None


# ------------------------------------------------------------------------------------------- validation
def _key_name(k) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def _flat(tree, sep: str = ".") -> dict[str, Any]:
    """Leaves by dotted path (dict keys, named-tuple fields and list indices alike), as orbax names them, so
    a live tree and a checkpoint's metadata tree (where named tuples became dicts) compare directly."""
    leaves = jax.tree_util.tree_leaves_with_path(tree, is_leaf=lambda x: x is None)
    return {sep.join(_key_name(k) for k in p): v for p, v in leaves if v is not None}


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
                           "assets": AssetsHandler(),
                           "checksums": ChecksumsHandler()})

    def latest_step(self) -> int | None:
        return self.mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.mngr.all_steps())

    def step_dir(self, step: int) -> Path:
        return self.directory / str(step)

    def save(self, step: int, state, source, assets: dict, tokenizer_dir: str | None = None) -> None:
        train_state = {k: v for k, v in state.items() if k != "params"}
        self.mngr.save(step, args=ocp.args.Composite(
            params=ocp.args.StandardSave(state["params"]),
            train_state=ocp.args.StandardSave(train_state),
            data=grain.checkpoint.CheckpointSave(DataStateView(source)),
            assets=AssetsSave(json_files=assets, tokenizer_dir=tokenizer_dir),
            checksums=ChecksumsSave(host_shards({"params": state["params"], "train_state": train_state}))),
            force=True)

    def validate(self, step: int, target) -> None:
        """Raise CheckpointMismatchError if the saved tree differs from ``target`` (abstract state)."""
        with _reading(self.step_dir(step), None):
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
                f"checkpoint {self.step_dir(step)} does not match the model being restored "
                f"({len(problems)} problems):\n  {shown}{more}")

    def _restore_item(self, step: int, item: str, args):
        with _reading(self.step_dir(step), item):
            return self.mngr.restore(step, args=ocp.args.Composite(**{item: args}))[item]

    def _restore_arrays(self, step: int, targets: dict) -> dict:
        """Restore and verify the array items ``targets`` (item name -> abstract tree)."""
        out = {item: self._restore_item(step, item, ocp.args.StandardRestore(t)) for item, t in targets.items()}
        problem = verify(self.step_dir(step), out)
        if problem is not None:
            out = None  # free the damaged arrays before a caller tries another step
            raise problem
        return out

    def restore(self, step: int, target, source=None):
        """Restore ``step`` into the abstract ``target`` (ShapeDtypeStructs with shardings), verified against its
        checksums. The data source, if given, is set to the saved position (only once the arrays verified).
        Returns (state, assets)."""
        self.validate(step, target)
        train_target = {k: v for k, v in target.items() if k != "params"}
        out = self._restore_arrays(step, {"params": target["params"], "train_state": train_target})
        if source is not None:
            self._restore_item(step, "data", grain.checkpoint.CheckpointRestore(DataStateView(source)))
        state = {"params": out["params"], **out["train_state"]}
        return state, self.restore_assets(step)

    def restore_latest(self, target, source=None, report: Callable[[str], None] = print):
        """Restore the newest step that verifies (see :meth:`restore`). A damaged step is reported
        (``checkpoint step N in DIR is damaged: <array>; falling back to step M``) and the previous one is
        tried; once one restores, the damaged newer steps are renamed ``<step>.damaged``. Returns
        (step, state, assets), or None if there is no step; raises CheckpointCorruptError if none verifies."""
        steps = sorted(self.all_steps(), reverse=True)
        damaged: list[tuple[int, str]] = []
        for i, step in enumerate(steps):
            try:
                state, assets = self.restore(step, target, source)
            except CheckpointCorruptError as e:
                damaged.append((step, str(e)))
                then = f"falling back to step {steps[i + 1]}" if i + 1 < len(steps) else "no earlier step is left"
                report(f"checkpoint step {step} in {self.directory} is damaged: {e.where}; {then}")
                continue
            for bad, _ in damaged:
                report(f"moved the damaged step to {self._set_aside(bad)}")
            return step, state, assets
        if damaged:
            raise CheckpointCorruptError(f"no checkpoint in {self.directory} verifies:\n  " +
                                         "\n  ".join(msg for _, msg in damaged), step_dir=None)
        return None

    def _set_aside(self, step: int) -> Path:
        """Rename a damaged step to ``<step>.damaged`` (orbax no longer lists it, so it can be saved again)."""
        src, dst = self.step_dir(step), self.directory / f"{step}.damaged"
        k = 1
        while dst.exists():
            dst, k = self.directory / f"{step}.damaged.{k}", k + 1
        if jax.process_index() == 0:
            src.rename(dst)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(f"mindvla checkpoint set aside {step}")
        self.mngr.reload()
        return dst

    def restore_params(self, step: int, target_params):
        """Only the parameters (what evaluation and inference need), verified against the checksums."""
        return self._restore_arrays(step, {"params": target_params})["params"]

    def restore_assets(self, step: int) -> dict:
        return self._restore_item(step, "assets", AssetsRestore())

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
    data_dir: list[Path] | None  # the split's shards
    data_cfg: Any
    prompt_encoder: Any
    assets: dict


def load_run_configs(workdir: str | Path, step: int | None = None):
    """(model config, train config, step) saved with the latest (or ``step``) checkpoint of ``workdir``,
    without reading any parameter (what a command needs to resolve a run's defaults, e.g. its ordering)."""
    from mindvla_jax import config as C
    from mindvla_jax.train import config as TC

    directory = Path(workdir) / "checkpoints"
    if not directory.is_dir():
        raise FileNotFoundError(f"no checkpoints in {directory} (train first: mindvla train --workdir {workdir})")
    ckpt = Checkpointer(directory, async_save=False)
    try:
        step = ckpt.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {directory}")
        conf = ckpt.restore_assets(step)["config.json"]
    finally:
        ckpt.close()
    return C.from_dict(C.ModelConfig, conf["model"]), TC.from_dict(conf["train"]), int(step)


def resolve_data_root(path: str | Path, workdir: str | Path) -> Path:
    """A run's data root as its config names it, found from wherever the caller stands. A relative root (the
    main job's ``data_cache/synth-tiny``) is relative to the directory training ran in, which need not be
    today's working directory (a notebook starts in ``notebooks/``): it is tried against the working
    directory, then against the work directory's ancestors (``runs/synth-tiny`` -> the project root)."""
    path = Path(path)
    if path.is_absolute() or path.exists():     # absolute, or relative to the working directory
        return path
    for base in Path(workdir).resolve().parents[:4]:
        if (base / path).exists():
            return base / path
    return path   # nowhere: as named (the caller's own data flag, or its clear "no shards" error)


def run_data(train_cfg, workdir: str | Path, split: str) -> list[Path] | None:
    """The shards of ``split`` of the data a run trained on (None for random data): what its evaluation reads
    unless a command names other data, and what a saved evaluation without a data flag must have read."""
    from mindvla_jax.train import data as D

    if train_cfg.data == "random":
        return None
    where = D.synthetic_dir(train_cfg) if train_cfg.data == "synthetic" else Path(train_cfg.data_dir)
    return D.split_data(resolve_data_root(where, workdir), split)


def load_for_eval(workdir: str | Path, split: str = "val", step: int | None = None) -> EvalBundle:
    """Parameters (only), configs, data location and tokenizer of the latest (or ``step``) checkpoint of
    ``workdir``, on the local devices (replicated). A damaged step raises CheckpointCorruptError (no fallback:
    evaluating another step than the one asked for would mislead)."""
    from jax.sharding import NamedSharding, PartitionSpec as P

    from mindvla_jax.sharding import make_mesh
    from mindvla_jax.train import data as D
    from mindvla_jax.train import state as S

    directory = Path(workdir) / "checkpoints"
    model_cfg, train_cfg, step = load_run_configs(workdir, step)
    ckpt = Checkpointer(directory, async_save=False)
    try:
        assets = ckpt.restore_assets(step)
        rep = NamedSharding(make_mesh(devices=jax.local_devices()[:1]), P())
        abstract = jax.eval_shape(lambda k: S.init_params(k, model_cfg)[0], jax.random.PRNGKey(0))
        target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=rep), abstract)
        with _reading(ckpt.step_dir(step), None):
            meta = ckpt.mngr.item_metadata(step)["params"]
        problems = tree_diff(getattr(meta, "tree", {}), target)
        if problems:
            raise CheckpointMismatchError(f"checkpoint {ckpt.step_dir(step)} params do not match the saved "
                                          "config:\n  " + "\n  ".join(problems[:40]))
        params = ckpt.restore_params(step, target)
    finally:
        ckpt.close()
    root = run_data(train_cfg, workdir, split)
    tok = assets.get("tokenizer_dir")
    return EvalBundle(params=params, model_cfg=model_cfg, train_cfg=train_cfg, step=step, data_dir=root,
                      data_cfg=train_cfg.data_config(split), prompt_encoder=D.prompt_encoder(tok, model_cfg),
                      assets=assets)
