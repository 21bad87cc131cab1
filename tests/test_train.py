"""Training: presets, optimizer recipe, ordering split, statistics, checkpoints (exact resume, signals,
unfinalized steps, mismatch errors), NaN handling.

The compiled tests share one compiled ``tiny`` train step: :func:`_train_helpers.straight_run` trains it once
in this process, later runs in this process reuse the executable, and subprocesses load it from a persistent
XLA cache (``_train_helpers.compile_cache``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _train_helpers import ROOT, Recorder, compile_cache, rel, straight_run, subprocess_env
from mindvla_jax.config import ORDERINGS, ConfigError
from mindvla_jax.memory import empty_channel
from mindvla_jax.train import checkpoint as CK
from mindvla_jax.train import config as TC
from mindvla_jax.train import state as S
from mindvla_jax.train import step as ST
from mindvla_jax.train import trainer
from mindvla_jax.train.logging import read_jsonl, truncate_jsonl
from mindvla_jax.train.source import RandomSource, check_windows, random_windows


# ----------------------------------------------------------------------------------------------- configs
@pytest.mark.parametrize("name", sorted(TC.TRAIN_PRESETS))
def test_presets_validate_and_round_trip(name):
    tcfg = TC.get_train_config(name)
    assert TC.from_dict(json.loads(json.dumps(TC.to_dict(tcfg)))) == tcfg
    hash(tcfg)
    tcfg.model_config()
    assert sum(tcfg.ordering_sizes()) == tcfg.micro_batch


def test_paper_optimisation_recipe():
    t = TC.get_train_config("wod-qwen3vl-2b")
    assert (t.lr, t.weight_decay, t.b1, t.b2, t.warmup_steps, t.min_lr_ratio, t.clip_norm) == \
        (1e-4, 0.1, 0.9, 0.999, 1000, 0.1, 1.0)
    assert t.orderings == ORDERINGS and t.model_config().vision.frozen


def test_nested_model_overrides_and_errors():
    t = TC.get_train_config("tiny", model_overrides={"memory": {"mode": "no_memory"}, "remat": "full"}.items())
    cfg = t.model_config()
    assert cfg.memory.mode == "no_memory" and cfg.remat == "full"
    assert TC.from_dict(json.loads(json.dumps(TC.to_dict(t)))).model_config() == cfg
    with pytest.raises(ConfigError, match="MemoryConfig has no field"):
        TC.get_train_config("tiny", model_overrides=(("memory", {"nope": 1}),)).model_config()
    with pytest.raises(ConfigError, match="`microbatches`"):
        TC.get_train_config("tiny", batch_size=15, microbatches=2)
    with pytest.raises(ConfigError, match="`orderings`"):
        TC.get_train_config("tiny", orderings=("vqa_first", "sideways"))
    with pytest.raises(ConfigError, match="`batch_size`"):
        TC.get_train_config("tiny", batch_size=12, microbatches=2, orderings=ORDERINGS)
    with pytest.raises(ConfigError, match="unknown training preset"):
        TC.get_train_config("nope")


def test_lr_schedule_warmup_then_cosine_to_floor():
    t = TC.get_train_config("tiny", lr=1.0, warmup_steps=10, steps=110, min_lr_ratio=0.1)
    f = S.lr_schedule(t)
    v = np.asarray([float(f(s)) for s in range(111)])
    np.testing.assert_allclose(v[:10], (np.arange(10) + 1) / 10, rtol=1e-6)
    assert v[10] == pytest.approx(1.0) and v[110] == pytest.approx(0.1) and v[60] == pytest.approx(0.55)
    assert np.all(np.diff(v[10:]) <= 1e-7)


# ------------------------------------------------------------------------------------------------- data
def test_random_source_is_deterministic_sharded_and_matches_the_spec():
    cfg = TC.get_train_config("tiny").model_config()
    full = RandomSource(cfg, 4, 2, seed=3)
    halves = [RandomSource(cfg, 4, 2, seed=3, process_index=i, process_count=2) for i in range(2)]
    a = next(full)
    b = [next(h) for h in halves]
    check_windows(cfg, a, 2)
    for k in a:
        np.testing.assert_array_equal(a[k], np.concatenate([b[0][k], b[1][k]]))
    full.set_state({"index": 0, "seed": 3})
    np.testing.assert_array_equal(next(full)["images"], a["images"])
    with pytest.raises(ValueError, match="seed"):
        full.set_state({"index": 0, "seed": 4})
    bad = dict(a, past_states=a["past_states"][:, :, :8])
    with pytest.raises(ValueError, match="past_states"):
        check_windows(cfg, bad, 2)


def test_action_statistics_moments_add_up():
    cfg = TC.get_train_config("tiny").model_config()
    wins = [random_windows(cfg, np.random.default_rng(i), 3, 2) for i in range(3)]
    wins[1]["valid"][0, 1] = False  # a padding frame is not counted
    whole = S.action_moments(wins)
    parts = S.action_moments(wins[:1]) + S.action_moments(wins[1:])
    np.testing.assert_allclose(whole, parts)
    assert whole[0] == (3 * 3 * 2 - 1) * 20
    stats = S.action_statistics(whole)
    from mindvla_jax.model.action import action_targets
    a = np.concatenate([np.asarray(action_targets(w["future_xy"][w["valid"]], w["past_states"][w["valid"]],
                                                  w["future_vel"][w["valid"]], w["has_future_vel"][w["valid"]]))
                        for w in wins]).reshape(-1, 6)
    np.testing.assert_allclose(stats["mean"], a.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(stats["std"], a.std(0), rtol=1e-3)


def test_cells_partition_every_batch_whatever_the_microbatches():
    """Each (microbatch, ordering) cell is a static slice; together they cover every row once; the rng
    decides which row of each group of 4 neighbours gets which ordering, and that assignment is the same for
    1, 2 or 4 microbatches (so microbatching cannot change a sample's loss). from_cells inverts to_cells."""
    k, b = len(ORDERINGS), 16
    ids = jnp.arange(b)

    def assignment(m, perm):
        cells = ST.to_cells(ids, k, m, perm)                       # [m, k, b / (k m)]
        assert cells.shape == (m, k, b // (k * m))
        np.testing.assert_array_equal(ST.from_cells(cells, perm), ids)
        return {int(i): j for j in range(k) for i in np.asarray(cells[:, j]).ravel()}

    seen = set()
    for seed in range(4):
        perm = jnp.argsort(jax.random.uniform(jax.random.PRNGKey(seed), (b // k, k)), axis=1)
        by_m = [assignment(m, perm) for m in (1, 2, 4)]
        assert by_m[0] == by_m[1] == by_m[2] and sorted(by_m[0]) == list(range(b))
        # each group of 4 neighbours (rows a device holds together) sends one row to every ordering
        assert all(sorted(by_m[0][4 * g + r] for r in range(4)) == [0, 1, 2, 3] for g in range(b // 4))
        seen.add(tuple(sorted(by_m[0].items())))
    assert len(seen) > 1
    assert assignment(2, None) == {i: i % 4 for i in range(b)}
    # microbatch g mod m of group g: with m = 2, microbatch 0 holds groups 0 and 2
    assert set(np.asarray(ST.to_cells(ids, k, 2)[0]).ravel()) == {0, 1, 2, 3, 8, 9, 10, 11}


@pytest.mark.slow
def test_microbatches_give_the_big_batch_gradient_with_padding():
    """1, 2 and 4 microbatches: the same gradients (1e-5) and loss, with padding frames (a short window at a
    sequence end) and frames without a future in the batch. The step's loss is one mean over every answer
    token and action sample, so how the batch is split cannot change it."""
    tcfg = TC.get_train_config("tiny", batch_size=8, microbatches=1, orderings=("vqa_first",),
                               model_overrides=(("text", {"num_layers": 1}), ("vision", {"depth": 1})))
    cfg = tcfg.model_config()
    params = jax.jit(lambda k: S.init_params(k, cfg)[0])(jax.random.PRNGKey(0))
    batch = random_windows(cfg, np.random.default_rng(3), 8, 2)
    batch["valid"][1, 1] = batch["valid"][6, 1] = False   # padding frames
    batch["has_future"][2, 0] = False                      # a frame without a logged future
    batch["answer_mask"][5, :, 3:] = False                 # a shorter answer
    batch = jax.tree.map(jnp.asarray, batch)
    channel = empty_channel(cfg, 8)
    out = {}
    for m in (1, 2, 4):
        fn = jax.jit(ST.make_grad_fn(cfg, tcfg.replace(microbatches=m)))
        grads, sums, ch = fn(params, batch, channel, jax.random.PRNGKey(7))
        out[m] = grads, ST.step_metrics(sums, tcfg)["loss"], ch
    flat = {m: np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]) for m, (g, _, _) in out.items()}
    scale = np.abs(flat[1]).max()
    assert scale > 0
    for m in (2, 4):
        np.testing.assert_allclose(flat[m], flat[1], rtol=1e-5, atol=1e-5 * scale)
        np.testing.assert_allclose(float(out[m][1]), float(out[1][1]), rtol=1e-6)
        for a, b in zip(jax.tree.leaves(out[m][2]), jax.tree.leaves(out[1][2])):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


# -------------------------------------------------------------------------------------------- optimizer
def test_frozen_vit_is_outside_the_optimizer():
    """vision.frozen: the ViT (and the dataset statistics) have no optimizer state and get no update; the
    vision mergers train, as in the paper."""
    tcfg = TC.get_train_config("tiny", model_overrides=(("vision", {"frozen": True}),))
    cfg = tcfg.model_config()
    abstract = S.abstract_state(cfg, tcfg)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(abstract["opt_state"])]
    vit = ("'patch_embed'", "'pos_embed'", "'blocks'")
    assert paths and not any("'action_stats'" in p or ("'vision'" in p and any(v in p for v in vit))
                             for p in paths)
    assert any("'text'" in p for p in paths) and any("'vision']['merger'" in p for p in paths)
    assert any("'vision']['deepstack'" in p for p in paths)
    params = jax.tree.map(lambda a: jnp.ones(a.shape, a.dtype), abstract["params"])
    opt = S.make_optimizer(cfg, tcfg, params)
    updates, _ = jax.jit(opt.update)(params, opt.init(params), params)
    for name in ("patch_embed", "pos_embed", "blocks"):
        assert all(float(jnp.abs(u).max()) == 0 for u in jax.tree.leaves(updates["vision"][name]))
    assert all(float(jnp.abs(u).max()) > 0 for u in jax.tree.leaves(updates["vision"]["merger"]))
    assert all(float(jnp.abs(u).max()) == 0 for u in jax.tree.leaves(updates["action_stats"]))
    assert float(jnp.abs(updates["text"]["embed"]["embedding"]).max()) > 0


# ------------------------------------------------------------------------------------------ checkpoints
def test_data_state_encoding_round_trips():
    for state in ({"index": 3, "seed": 1}, b"\x00grain-bytes\xff"):
        assert CK.decode_state(CK.encode_state(state)) == state


def test_truncate_jsonl_drops_steps_after_the_checkpoint(tmp_path):
    p = tmp_path / "metrics.jsonl"
    p.write_text("".join(json.dumps({"step": s, "loss": 1.0}) + "\n" for s in range(1, 6)) + '{"step": 6, "lo')
    truncate_jsonl(p, 3)
    assert [r["step"] for r in read_jsonl(p)] == [1, 2, 3]


def _toy_state(x: float):
    return {"step": jnp.asarray(1, jnp.int32), "params": {"w": jnp.full((4, 2), x), "b": jnp.zeros(2)},
            "opt_state": {"mu": jnp.zeros((4, 2))}, "rng": jnp.zeros(2, jnp.uint32)}


def test_unfinalized_step_is_never_loaded(tmp_path):
    src = RandomSource(TC.get_train_config("tiny").model_config(), 2, 1)
    ck = CK.Checkpointer(tmp_path, keep=2)
    ck.save(1, _toy_state(1.0), src, {"config.json": {"x": 1}})
    ck.close()
    tmp = tmp_path / "2.orbax-checkpoint-tmp-1234567"  # what a save killed half-way leaves behind
    (tmp / "params").mkdir(parents=True)
    (tmp / "params" / "junk").write_text("half-written")
    ck = CK.Checkpointer(tmp_path)
    assert ck.latest_step() == 1 and ck.all_steps() == [1]
    target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), _toy_state(0.0))
    state, assets = ck.restore(1, target, src)
    assert float(state["params"]["w"][0, 0]) == 1.0 and assets["config.json"] == {"x": 1}
    ck.close()


def test_restore_mismatch_is_one_clear_error(tmp_path):
    src = RandomSource(TC.get_train_config("tiny").model_config(), 2, 1)
    ck = CK.Checkpointer(tmp_path)
    ck.save(1, _toy_state(1.0), src, {})
    ck.wait()
    target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), _toy_state(0.0))
    target["params"] = {"w": jax.ShapeDtypeStruct((4, 3), jnp.float32), "extra": jax.ShapeDtypeStruct((5,), jnp.float32)}
    with pytest.raises(CK.CheckpointMismatchError) as e:
        ck.restore(1, target, src)
    msg = str(e.value)
    assert "3 problems" in msg
    assert "missing in checkpoint: extra (5,)" in msg
    assert "unexpected in checkpoint: b (2,)" in msg
    assert "shape mismatch at w: checkpoint (4, 2), model (4, 3)" in msg
    ck.close()


def _chunky_state(x: float):
    """A toy state whose ``params/w`` is big and varied enough to be stored as a compressed chunk of its own
    (OCDBT inlines values under 1 KiB in its B+tree nodes)."""
    return dict(_toy_state(x), params={"w": jnp.arange(64 * 64, dtype=jnp.float32).reshape(64, 64) / 7 + x,
                                       "b": jnp.zeros(2)})


def _abstract(state):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), state)


def _flip_byte(item_dir: Path, where: str = "middle") -> Path:
    """Flip one byte of the largest file under ``item_dir`` (the chunk file of its biggest array)."""
    f = max((p for p in item_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(f.read_bytes())
    data[len(data) // 2 if where == "middle" else 0] ^= 0xFF
    f.write_bytes(bytes(data))
    return f


@pytest.mark.parametrize("where", ["middle", "start"])
def test_a_flipped_byte_in_a_param_chunk_is_one_clear_error(tmp_path, where):
    """In the middle of the zstd frame the bytes decode to other numbers (only the checksum notices); at its
    start the frame no longer decodes (the storage layer notices). Either way: CheckpointCorruptError naming
    the array, the step directory and the chunk file, and the data source is left where it was."""
    src = RandomSource(TC.get_train_config("tiny").model_config(), 2, 1)
    ck = CK.Checkpointer(tmp_path)
    ck.save(1, _chunky_state(1.0), src, {})
    ck.wait()
    next(src)
    position = src.get_state()
    flipped = _flip_byte(tmp_path / "1" / "params", where)
    target = _abstract(_chunky_state(0.0))
    for restore in (lambda: ck.restore(1, target, src), lambda: ck.restore_params(1, target["params"])):
        with pytest.raises(CK.CheckpointCorruptError) as e:
            restore()
        assert (e.value.step_dir, e.value.item, e.value.array) == (tmp_path / "1", "params", "params/w")
        assert tmp_path / "1" / e.value.file == flipped
        assert f"checkpoint {tmp_path / '1'} is damaged" in str(e.value) and "params/w" in str(e.value)
    assert src.get_state() == position
    ck.close()


def _rewrite_checksums(step_dir: Path, edit) -> None:
    f = step_dir / "checksums" / "process_0-of-1.json"
    doc = json.loads(f.read_text())
    edit(doc["arrays"])
    f.write_text(json.dumps(doc))


def test_checksums_verify_on_another_layout_and_name_the_region(tmp_path):
    """A manifest written by four shards (rows of ``w``) verifies against the one-device restore, each region
    sliced out of the restored array; a region whose checksum differs is named with its index range."""
    src = RandomSource(TC.get_train_config("tiny").model_config(), 2, 1)
    ck = CK.Checkpointer(tmp_path)
    state = _chunky_state(1.0)
    ck.save(1, state, src, {})
    ck.wait()
    w = np.asarray(state["params"]["w"])

    def four_shards(arrays, bad=None):
        arrays["params/w"]["shards"] = [{"index": [[r, r + 16], [0, 64]],
                                         "crc32c": CK._crc(w[r:r + 16]) ^ (r == bad)} for r in (0, 16, 32, 48)]

    _rewrite_checksums(tmp_path / "1", four_shards)
    restored = ck.restore_params(1, _abstract(state)["params"])
    np.testing.assert_array_equal(np.asarray(restored["w"]), w)
    _rewrite_checksums(tmp_path / "1", lambda a: four_shards(a, bad=32))
    with pytest.raises(CK.CheckpointCorruptError, match=r"array params/w \[32:48, 0:64\] does not match its checksum"):
        ck.restore_params(1, _abstract(state)["params"])
    _rewrite_checksums(tmp_path / "1", lambda a: a["params/w"]["shards"].pop())
    with pytest.raises(CK.CheckpointCorruptError, match=r"cover 3072 of the 4096 elements of params/w"):
        ck.restore_params(1, _abstract(state)["params"])
    ck.close()


def test_a_step_without_checksums_restores_with_a_warning(tmp_path):
    src = RandomSource(TC.get_train_config("tiny").model_config(), 2, 1)
    ck = CK.Checkpointer(tmp_path)
    ck.save(1, _toy_state(1.0), src, {})
    ck.wait()
    shutil.rmtree(tmp_path / "1" / "checksums")  # as written before checksums existed
    with pytest.warns(UserWarning, match=r"checkpoint .*1 has no checksums"):
        state, _ = ck.restore(1, _abstract(_toy_state(0.0)), src)
    assert float(state["params"]["w"][0, 0]) == 1.0
    ck.close()


def test_restore_latest_falls_back_past_a_damaged_step(tmp_path):
    src = RandomSource(TC.get_train_config("tiny").model_config(), 2, 1)
    ck = CK.Checkpointer(tmp_path)
    for step in (1, 2):
        ck.save(step, _chunky_state(float(step)), src, {})
    ck.wait()
    _flip_byte(tmp_path / "2" / "params")
    notes = []
    step, state, _ = ck.restore_latest(_abstract(_chunky_state(0.0)), src, report=notes.append)
    assert step == 1 and float(state["params"]["w"][0, 0]) == 1.0
    assert notes[0].startswith(f"checkpoint step 2 in {tmp_path} is damaged: params/w (file params/")
    assert notes[0].endswith("; falling back to step 1")
    assert notes[1] == f"moved the damaged step to {tmp_path / '2.damaged'}"
    assert ck.all_steps() == [1] and (tmp_path / "2.damaged" / "params").is_dir()
    ck.save(2, _chunky_state(2.0), src, {})  # the resumed run reaches step 2 again
    ck.wait()
    for step in (1, 2):
        _flip_byte(tmp_path / str(step) / "params")
    notes.clear()
    with pytest.raises(CK.CheckpointCorruptError, match=r"(?s)no checkpoint in .* verifies:.*/2 is damaged.*/1 is "
                                                        r"damaged"):
        ck.restore_latest(_abstract(_chunky_state(0.0)), src, report=notes.append)
    assert notes[-1].endswith("no earlier step is left") and ck.all_steps() == [1, 2]  # nothing moved
    ck.close()


# ----------------------------------------------------------------------------------- compiled training
@pytest.mark.slow
def test_stop_and_resume_is_exact(tmp_path):
    """Six steps straight == three steps, a stop, three more (losses, gradient norms and data order)."""
    _, ref, ref_seen = straight_run()
    tcfg = TC.get_train_config("tiny")
    dev = jax.devices()[:1]
    s1 = trainer.train(tcfg, tmp_path, mesh_spec="fsdp=1", devices=dev, stop_after=3, progress=False,
                       compilation_cache=compile_cache())
    assert s1["step"] == 3 and s1["stopped"] == "stop_after"
    src = Recorder(trainer.make_source(tcfg, tcfg.model_config()))
    s2 = trainer.train(tcfg, tmp_path, mesh_spec="fsdp=1", devices=dev, source=src, progress=False)
    assert s2["step"] == 6 and s2["stopped"] == "done"
    recs = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in recs] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(recs[3:], ref[3:]):
        assert rel(a["loss"], b["loss"]) < 1e-6 and rel(a["grad_norm"], b["grad_norm"]) < 1e-6
    assert tuple(src.seen) == ref_seen[3:]
    assert all(k in recs[0] for k in ("loss", "loss_ar", "loss_fm", "lr", "grad_norm", "tokens_per_s"))
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assets = CK.Checkpointer(tmp_path / "checkpoints").mngr.restore(
        6, args=CK.ocp.args.Composite(assets=CK.AssetsRestore()))["assets"]
    assert assets["config.json"]["train"]["name"] == "tiny"
    # the checkpoint carries the rows' memory channels (valid entries written in earlier windows) and the
    # rows' stream positions: the exact resume above depends on both
    ts = CK.Checkpointer(tmp_path / "checkpoints").mngr.restore(
        3, args=CK.ocp.args.Composite(train_state=CK.ocp.args.StandardRestore()))["train_state"]
    assert np.asarray(ts["stream"]["valid"]).any() and np.abs(np.asarray(ts["stream"]["tokens"])).max() > 0
    assert len(assets["action_stats.json"]["std"]) == 6 and min(assets["action_stats.json"]["std"]) > 0


@jax.custom_vjp
def _nan_gradient_if(x, poison):
    """Identity whose gradient is NaN when ``poison``: a finite loss with a NaN gradient."""
    return x


_nan_gradient_if.defvjp(lambda x, poison: (x, poison),
                        lambda poison, g: (jnp.where(poison, jnp.nan, g), None))
POISON_ID = 77  # a question token that marks a poisoned batch


@pytest.fixture
def nan_gradient_loss(monkeypatch):
    """The real batch loss, with a NaN gradient (and an unchanged, finite loss) on batches whose first
    question token is POISON_ID in every row."""
    real = ST.cell_loss

    def poisoned(params, cfg, tcfg, cell, scale):
        total, aux = real(params, cfg, tcfg, cell, scale)
        return _nan_gradient_if(total, jnp.all(cell["frames"]["question_ids"][..., 0, 0] == POISON_ID)), aux

    monkeypatch.setattr(ST, "cell_loss", poisoned)


class PoisonAt5(Recorder):
    def __next__(self):
        b = next(self.inner)
        if self.inner.index == 5:
            q = np.array(b["question_ids"])
            q[:, 0, 0] = POISON_ID
            b = dict(b, question_ids=q)
        return b


@pytest.mark.slow
def test_nan_gradient_stops_and_names_the_last_good_checkpoint(tmp_path, nan_gradient_loss):
    """on_nonfinite="stop": a finite loss with a NaN gradient at step 5 is never applied nor saved; the run
    stops naming step 5 and the checkpoint of step 3, which holds finite parameters."""
    tcfg = TC.get_train_config("tiny", seed=11)  # its own compile: the poisoned loss must not be cached
    src = PoisonAt5(trainer.make_source(tcfg, tcfg.model_config()))
    with pytest.raises(trainer.NonFiniteLossError, match=r"step 5: the loss, gradient norm or update is not "
                                                         r"finite") as e:
        trainer.train(tcfg, tmp_path, mesh_spec="fsdp=1", devices=jax.devices()[:1], source=src, progress=False)
    msg = str(e.value)
    assert "last good checkpoint is step 3" in msg and "loss=nan" not in msg and "grad_norm=nan" in msg
    recs = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in recs] == [1, 2, 3, 4, 5]
    assert np.isfinite(recs[-1]["loss"]) and recs[-1]["update_applied"] == 0 and recs[-1]["nonfinite_steps"] == 1
    ck = CK.Checkpointer(tmp_path / "checkpoints")
    assert ck.all_steps() == [3]
    _, abstract, shardings, _, _ = trainer._setup(tcfg, trainer.resolve_mesh("fsdp=1", jax.devices()[:1]))
    state, _ = ck.restore(3, S.with_shardings(abstract, shardings))
    assert int(state["step"]) == 3
    assert all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(state["params"]))
    ck.close()


@pytest.mark.slow
def test_nan_gradient_skip_drops_the_step_and_counts_it(nan_gradient_loss):
    """on_nonfinite="skip": the poisoned step leaves parameters and optimizer state bit-identical and is
    counted; the next clean step updates again."""
    tcfg = TC.get_train_config("tiny", on_nonfinite="skip", seed=12)
    cfg = tcfg.model_config()
    mesh = trainer.resolve_mesh("fsdp=1", jax.devices()[:1])
    _, abstract, shardings, step_fn, init_fn = trainer._setup(tcfg, mesh)
    state = init_fn(jax.random.PRNGKey(0))
    src = PoisonAt5(trainer.make_source(tcfg, cfg))
    batches = [next(src) for _ in range(5)]
    copy = lambda t: jax.tree.map(jnp.copy, t)
    before = copy(state)
    state, m = step_fn(state, batches[4], ST.step_rng(state["rng"], 0))  # the poisoned batch
    assert np.isfinite(float(m["loss"])) and not np.isfinite(float(m["grad_norm"]))
    assert float(m["update_applied"]) == 0 and int(state["nonfinite"]["count"]) == 1
    assert int(state["nonfinite"]["first"]) == 1 and int(state["step"]) == 1
    for a, b in zip(jax.tree.leaves((state["params"], state["opt_state"])),
                    jax.tree.leaves((before["params"], before["opt_state"]))):
        np.testing.assert_array_equal(a, b)
    kept = copy(state["params"])
    state, m = step_fn(state, batches[0], ST.step_rng(state["rng"], 1))
    assert float(m["update_applied"]) == 1 and int(state["nonfinite"]["count"]) == 1
    assert any(bool((a != b).any()) for a, b in zip(jax.tree.leaves(state["params"]), jax.tree.leaves(kept)))


def _wait_for(pred, proc, timeout=300.0):
    t0 = time.time()
    while not pred():
        if proc.poll() is not None:
            raise AssertionError(f"training exited early ({proc.returncode}):\n{proc.stdout.read()}")
        if time.time() - t0 > timeout:
            proc.kill()
            raise AssertionError("timed out waiting for the training subprocess")
        time.sleep(0.2)


@pytest.mark.slow
def test_sigterm_saves_a_checkpoint_and_resumes_exactly(tmp_path):
    _, ref, _ = straight_run()
    tcfg = TC.get_train_config("tiny")
    dev = jax.devices()[:1]

    class TermBefore5(Recorder):
        def __next__(self):
            if self.inner.index == 4:
                os.kill(os.getpid(), signal.SIGTERM)  # arrives while step 5 fetches its batch
            return next(self.inner)

    before = signal.getsignal(signal.SIGTERM)
    s1 = trainer.train(tcfg, tmp_path, mesh_spec="fsdp=1", devices=dev, source=TermBefore5(
        trainer.make_source(tcfg, tcfg.model_config())), progress=False)
    assert s1["stopped"] == "sigterm" and s1["step"] == 5
    assert CK.Checkpointer(tmp_path / "checkpoints").all_steps() == [3, 5]
    assert signal.getsignal(signal.SIGTERM) == before  # the previous handler is back
    s2 = trainer.train(tcfg, tmp_path, mesh_spec="fsdp=1", devices=dev, progress=False)
    assert s2["step"] == 6
    recs = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in recs] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(recs, ref):
        assert rel(a["loss"], b["loss"]) < 1e-6 and rel(a["grad_norm"], b["grad_norm"]) < 1e-6


@pytest.mark.slow
def test_sigkill_resumes_from_the_last_complete_checkpoint(tmp_path):
    """A process killed between checkpoints (with a half-written later step on disk) resumes, by running the
    same command again, from its last complete checkpoint and ends where the uninterrupted run ends."""
    _, ref, _ = straight_run()
    env = subprocess_env()
    ckdir, metrics = tmp_path / "checkpoints", tmp_path / "metrics.jsonl"
    logged = lambda: [r["step"] for r in read_jsonl(metrics)] if metrics.exists() else []
    p = subprocess.Popen([sys.executable, str(ROOT / "tests" / "_train_helpers.py"), str(tmp_path),
                          "--delay-after", "4", "--delay", "5.0"], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    _wait_for(lambda: (ckdir / "3").is_dir() and 4 in logged(), p)
    p.kill()
    p.wait(timeout=60)
    assert CK.Checkpointer(ckdir).all_steps() == [3] and 4 in logged()
    (ckdir / "5.orbax-checkpoint-tmp-99" / "params").mkdir(parents=True)  # a save cut off half-way
    done = subprocess.run([sys.executable, "-m", "mindvla_jax", "train", "--config", "tiny", "--workdir",
                           str(tmp_path), "--no-progress"], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert f"resumed from {ckdir / '3'} (step 3)" in done.stdout
    recs = read_jsonl(metrics)
    assert [r["step"] for r in recs] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(recs, ref):
        assert rel(a["loss"], b["loss"]) < 1e-6 and rel(a["grad_norm"], b["grad_norm"]) < 1e-6
    assert json.loads((tmp_path / "train_summary.json").read_text())["stopped"] == "done"


@pytest.mark.slow
def test_damaged_checkpoint_eval_names_it_and_resume_falls_back(tmp_path, capsys):
    """One flipped byte in a parameter chunk of the newest step: ``mindvla eval`` stops with the error naming
    the array and the step, and the resumed run says so, falls back to the previous step and ends where the
    uninterrupted run ends (saving the damaged step's number again)."""
    from mindvla_jax.commands import eval as eval_cmd

    ref_dir, ref, _ = straight_run()
    shutil.copytree(ref_dir, tmp_path, dirs_exist_ok=True)
    ckdir = tmp_path / "checkpoints"
    assert CK.Checkpointer(ckdir).all_steps() == [3, 6]
    _flip_byte(ckdir / "6" / "params")
    tcfg = TC.get_train_config("tiny")
    names = {"params/" + p for p in CK._flat(S.abstract_state(tcfg.model_config(), tcfg)["params"], "/")}
    with pytest.raises(CK.CheckpointCorruptError) as e:
        CK.load_for_eval(tmp_path)
    assert e.value.step_dir == ckdir / "6" and e.value.array in names and e.value.array in str(e.value)
    assert eval_cmd.cli(["--workdir", str(tmp_path)]) == 2
    assert f"mindvla eval: checkpoint {ckdir / '6'} is damaged" in capsys.readouterr().err

    summary = trainer.train(tcfg, tmp_path, mesh_spec="fsdp=1", devices=jax.devices()[:1], progress=False)
    out = capsys.readouterr().out
    assert f"checkpoint step 6 in {ckdir} is damaged: {e.value.array}" in out
    assert "; falling back to step 3" in out and f"resumed from {ckdir / '3'} (step 3)" in out
    assert summary["step"] == 6 and CK.Checkpointer(ckdir).all_steps() == [3, 6] and (ckdir / "6.damaged").is_dir()
    recs = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in recs] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(recs, ref):
        assert rel(a["loss"], b["loss"]) < 1e-6 and rel(a["grad_norm"], b["grad_norm"]) < 1e-6


def test_a_synthetic_cache_from_another_generator_or_rig_is_regenerated(tmp_path):
    import json

    from mindvla_jax.data.pipeline import default_cameras
    from mindvla_jax.data.synthetic.generate import GENERATOR_VERSION
    from mindvla_jax.train.config import get_train_config
    from mindvla_jax.train.data import _stale

    tcfg = get_train_config("synth-tiny").replace(cache_dir=str(tmp_path))
    tk = tcfg.model_config().tokens
    path = tmp_path / "val" / "stats.json"
    assert _stale(tcfg, path, "val") == "once"
    path.parent.mkdir()
    good = {"generator_version": GENERATOR_VERSION, "seed": tcfg.synth_seed, "cameras": list(default_cameras(tk.num_views)),
            "image_size": list(tk.image_size), "sequences": tcfg.synth_eval_sequences, "frames_per_sequence": 100,
            "rated_every": 10}
    path.write_text(json.dumps(good))
    assert _stale(tcfg, path, "val") is None
    for key, old in (("generator_version", GENERATOR_VERSION - 1), ("cameras", ["FRONT"]), ("image_size", [48, 64]),
                     ("sequences", 6), ("seed", 3), ("frames_per_sequence", 50), ("rated_every", 5)):
        path.write_text(json.dumps({**good, key: old}))
        assert key in _stale(tcfg, path, "val")
    # a config that leaves the count to the generator wants the split's default count: a val cache written
    # when the default was 288 sequences is regenerated at 480
    from mindvla_jax.data.synthetic.generate import DEFAULT_SEQUENCES
    path.write_text(json.dumps({**good, "sequences": 288}))
    assert "sequences" in _stale(tcfg.replace(synth_eval_sequences=0), path, "val")
    path.write_text(json.dumps({**good, "sequences": DEFAULT_SEQUENCES["val"]}))
    assert _stale(tcfg.replace(synth_eval_sequences=0), path, "val") is None
    # another training seed trains on the same world; only synth_seed asks for another one
    path.write_text(json.dumps(good))
    assert _stale(tcfg.replace(seed=2), path, "val") is None
    assert "seed" in _stale(tcfg.replace(synth_seed=2), path, "val")
