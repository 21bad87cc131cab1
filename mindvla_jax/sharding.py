"""Logical axis names and the one rules table that maps them to mesh axes.

Parameters carry logical names from their ``init_*`` function (see :mod:`mindvla_jax.nn`); activations are
tagged with :func:`constrain`. Changing the parallelism is a change of mesh shape or of ``RULES``, never of
model code. The mesh has three axes:

* ``data``   -- pure data parallelism (parameters replicated),
* ``fsdp``   -- data parallelism with optimizer state and gradients sharded, and the parameters too in the
  default ``fsdp`` mode (ZeRO-3 style) or replicated in ``zero2`` mode (``TrainConfig.sharding``),
* ``tensor`` -- tensor parallelism over heads and FFN width.

Logical names used in this code base:

=================  ============================================================
``batch``          leading batch axis of activations
``seq``            token axis of activations (never sharded here)
``embed``          model width of parameters (sharded over ``fsdp``)
``act_embed``      model width of activations (replicated)
``mlp``            FFN inner width
``heads``          query heads;  ``kv_heads`` key/value heads
``head_dim``       per-head width
``vocab``          vocabulary
``vision_embed``   vision tower width; ``vision_mlp`` its FFN width
``norm``           scale vectors of norms (replicated)
``memory_tokens``  learnable memory queries; ``frames`` the scanned frame axis
``layers``         the stacked-layer axis of scanned decoder / ViT parameters (never sharded)
=================  ============================================================
"""

from __future__ import annotations

import contextlib
import threading
from typing import Iterator

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

MESH_AXES = ("data", "fsdp", "tensor")

RULES: tuple[tuple[str, str | tuple[str, ...] | None], ...] = (
    ("batch", ("data", "fsdp")),
    ("layers", None),
    ("seq", None),
    ("frames", None),
    ("embed", "fsdp"),
    ("act_embed", None),
    ("mlp", "tensor"),
    ("heads", "tensor"),
    ("kv_heads", "tensor"),
    ("head_dim", None),
    ("vocab", "tensor"),
    ("vision_embed", "fsdp"),
    ("vision_mlp", "tensor"),
    ("vision_patch", None),
    ("norm", None),
    ("memory_tokens", None),
    ("action", None),
    ("state", None),
    ("intent", None),
    ("pos", None),
)

_RULE_MAP = dict(RULES)
_local = threading.local()


def make_mesh(data: int = 1, fsdp: int = 1, tensor: int = 1, devices=None) -> Mesh:
    devices = list(jax.devices() if devices is None else devices)
    n = data * fsdp * tensor
    if n != len(devices):
        raise ValueError(f"mesh data={data} x fsdp={fsdp} x tensor={tensor} = {n} devices, "
                         f"but {len(devices)} are available")
    return Mesh(np.asarray(devices).reshape(data, fsdp, tensor), MESH_AXES)


def parse_mesh(spec: str) -> dict[str, int]:
    """Parse ``"data=2,fsdp=4"`` into ``{"data": 2, "fsdp": 4, "tensor": 1}``."""
    out = {"data": 1, "fsdp": 1, "tensor": 1}
    if not spec:
        return out
    for part in spec.split(","):
        name, _, value = part.partition("=")
        name = name.strip()
        if name not in out or not value.strip().isdigit():
            raise ValueError(f"--mesh: cannot parse {part!r}; expected e.g. data=2,fsdp=4,tensor=1")
        out[name] = int(value)
    return out


def logical_to_spec(axes: tuple[str | None, ...], shape: tuple[int, ...] | None = None,
                    mesh: Mesh | None = None, replicate: tuple[str, ...] = ()) -> P:
    """Map logical names to a PartitionSpec. A mesh axis is used at most once per array, and an axis whose
    size does not divide the dimension is dropped (replicated) rather than failing, so tiny configs run on
    any mesh. Mesh axes in ``replicate`` are never used (ZeRO-2 parameters: replicated over ``fsdp``)."""
    used: set[str] = set(replicate)
    out = []
    for i, name in enumerate(axes):
        target = _RULE_MAP.get(name) if name is not None else None
        if isinstance(target, str):
            target = (target,)
        picked = []
        for ax in target or ():
            if ax in used:
                continue
            if mesh is not None and shape is not None:
                size = int(np.prod([mesh.shape[a] for a in picked + [ax]]))
                if shape[i] % size:
                    continue
            picked.append(ax)
        used.update(picked)
        out.append(None if not picked else (picked[0] if len(picked) == 1 else tuple(picked)))
    return P(*out)


def tree_shardings(mesh: Mesh, axes_tree, shapes_tree, replicate: tuple[str, ...] = ()):
    """NamedShardings for a parameter tree from its logical axes and shapes (``jax.ShapeDtypeStruct``s);
    ``replicate``: mesh axes to leave out (see :func:`logical_to_spec`)."""
    return jax.tree.map(
        lambda ax, s: NamedSharding(mesh, logical_to_spec(ax, tuple(s.shape), mesh, replicate)),
        axes_tree, shapes_tree, is_leaf=lambda x: isinstance(x, tuple))


@contextlib.contextmanager
def use_mesh(mesh: Mesh | None) -> Iterator[None]:
    """Activate a mesh for :func:`constrain` (a no-op outside)."""
    prev = getattr(_local, "mesh", None)
    _local.mesh = mesh
    try:
        yield
    finally:
        _local.mesh = prev


def constrain(x, axes: tuple[str | None, ...]):
    """Tag an activation with logical axis names (``with_sharding_constraint`` under an active mesh)."""
    mesh = getattr(_local, "mesh", None)
    if mesh is None or mesh.size == 1:
        return x
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, logical_to_spec(axes, x.shape, mesh)))
