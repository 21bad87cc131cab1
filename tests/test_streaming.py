"""Stateful streaming training: the stream schedule, carried channels, chained windows, the detached ablation,
and the stream source on real shards."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from _wod_fixtures import make_sequence, tiny_tokenizer
from test_memory import make_model_window
from mindvla_jax import memory as mem
from mindvla_jax import streaming
from mindvla_jax.config import SYNTH_MINDLABEL_TOKEN_IDS, DataConfig, get_model_config
from mindvla_jax.data import wod
from mindvla_jax.data.prompt import PromptEncoder
from mindvla_jax.data.streams import StreamSchedule, WindowIndex
from mindvla_jax.train import config as TC
from mindvla_jax.model import model as M
from mindvla_jax.train import step as ST
from mindvla_jax.train.source import StreamSource

def _micro():
    """The tiny preset cut further (1 text layer, a 1-block ViT, one 16 x 16 view, dense backbone, one memory
    layer): these tests compile several gradients through scans of the whole model."""
    c = get_model_config("tiny")
    return c.replace(text=dataclasses.replace(c.text, num_layers=1),
                     vision=dataclasses.replace(c.vision, depth=1, num_position_embeddings=4),
                     tokens=dataclasses.replace(c.tokens, num_views=1, image_size=(16, 16)),
                     mot=dataclasses.replace(c.mot, groups=("VLMSA",), num_heads=(None,), intermediate_size=(None,)),
                     memory=dataclasses.replace(c.memory, num_layers=1))


CFG = _micro()
TCFG = TC.get_train_config("tiny", batch_size=2, microbatches=1, orderings=("vqa_first",))


def with_mode(mode):
    return CFG.replace(memory=dataclasses.replace(CFG.memory, mode=mode))


# ------------------------------------------------------------------------------------------------ schedule
@settings(max_examples=40, deadline=None)
@given(lengths=st.lists(st.integers(1, 30), min_size=1, max_size=6), batch=st.integers(1, 5),
       window=st.integers(1, 4), frame_step=st.integers(1, 4), seed=st.integers(0, 3))
def test_schedule_rows_walk_whole_sequences(lengths, batch, window, frame_step, seed):
    """Every row reads consecutive windows of one sequence, then starts the next with ``start`` set; the
    frames of a visit are every frame_step-th frame from its offset, each read once; the plan of a step is a
    pure function of the step (random access == sequential), and a process's rows equal the full plan's."""
    sched = StreamSchedule(lengths, batch, window, frame_step, seed=seed)
    steps = 25
    plans = [sched.plan(i) for i in range(steps)]
    fresh = StreamSchedule(lengths, batch, window, frame_step, seed=seed)
    for i in np.random.default_rng(seed).permutation(steps):
        assert _same(fresh.plan(int(i)), plans[i])
    lo = batch // 2
    part = StreamSchedule(lengths, batch, window, frame_step, seed=seed, rows=range(lo, batch))
    assert all(_same(part.plan(i), plans[i][lo:]) for i in range(steps))
    for r in range(batch):
        seen: dict[int, list] = {}
        for i in range(steps):
            e = plans[i][r]
            pos = e["positions"]
            assert e["start"] == (e["window"] == 0)
            if i and not e["start"]:
                prev = plans[i - 1][r]
                assert (prev["visit"], prev["window"] + 1) == (e["visit"], e["window"])
            n = lengths[e["sequence"]]
            real = pos[pos >= 0]
            assert np.all(real < n) and np.all(np.diff(real) == frame_step)
            assert np.all(pos[len(real):] == -1)  # padding only at the end
            seen.setdefault(e["visit"], []).extend(real.tolist())
        for v, frames in seen.items():
            seq, off = sched.visit(v)
            full = list(range(off, lengths[seq], frame_step))
            assert frames == full[:len(frames)]
            assert 0 <= off < max(1, min(frame_step, lengths[seq]))
    # one epoch of visits is a permutation of the sequences
    assert sorted(sched.visit(v)[0] for v in range(len(lengths))) == list(range(len(lengths)))


def _same(a, b):
    return all(x["sequence"] == y["sequence"] and x["window"] == y["window"] and x["start"] == y["start"]
               and np.array_equal(x["positions"], y["positions"]) for x, y in zip(a, b)) and len(a) == len(b)


# --------------------------------------------------------------------------------------------- the model
def model_window(cfg, b, w, seed=0):
    """A window in the SAMPLE_FIELDS layout (test_memory's, as jax arrays)."""
    return {k: jnp.asarray(v) for k, v in make_model_window(cfg, b, w, seed).items()}


@pytest.fixture(scope="module")
def params():
    p = jax.jit(lambda k: streaming.init_params(k, CFG)[0])(jax.random.key(0))
    return p


def chain(params, tcfg, frames, channel, rng, cfg=CFG):
    """The chain's loss (token-mean AR + sample-mean FM) and final channel, with per-row frame keys."""
    b, f = frames["valid"].shape
    sums, ch = ST.chain_loss(params, cfg, tcfg, {**frames, "rng": ST.frame_keys(rng, b, f)}, channel, "vqa_first")
    return (sums["ar_sum"] / jnp.maximum(sums["ar_count"], 1.0)
            + sums["fm_sum"] / jnp.maximum(sums["fm_count"], 1.0)), ch


def toy_frame_loss(params, cfg, batch, memory_tokens, ordering, rng, train=True):
    """A stand-in for the model's frame loss (cheap to compile): a token from the ego history mixed with
    the memory tokens, read out against the future. Same contract as ``model.frame_loss``."""
    b = batch["past_states"].shape[0]
    x = jnp.tanh(batch["past_states"].reshape(b, -1) @ params["toy"]["w_in"])
    x = x + 0.1 * jax.vmap(lambda r: jax.random.normal(r, x.shape[1:]))(M.row_keys(rng, b))
    hidden = jnp.tanh((memory_tokens + x[:, None]) @ params["toy"]["w_mix"])
    pred = jnp.mean(hidden, axis=1) @ params["toy"]["w_out"]
    err = jnp.sum(jnp.square(pred - batch["future_xy"][:, -1]), -1)
    v = batch["valid"].astype(jnp.float32)
    loss = jnp.sum(err * v) / jnp.maximum(jnp.sum(v), 1.0)
    zero = jnp.zeros((), jnp.float32)
    return loss, {"loss_ar": zero, "loss_fm": loss, "ar_sum": zero, "ar_count": zero, "fm_sum": jnp.sum(err * v),
                  "fm_count": jnp.sum(v), "hidden": hidden, "hidden_valid": jnp.ones(hidden.shape[:2], bool)}


@pytest.fixture()
def toy(monkeypatch, params):
    """Real memory parameters, the toy frame loss in place of the model's."""
    monkeypatch.setattr(streaming.M, "frame_loss", toy_frame_loss)
    k1, k2, k3 = jax.random.split(jax.random.key(9), 3)
    h = CFG.hidden
    return {"memory": params["memory"],
            "toy": {"w_in": jax.random.normal(k1, (16 * 6, h)) / 10.0, "w_mix": jax.random.normal(k2, (h, h)) / 8.0,
                    "w_out": jax.random.normal(k3, (h, 2)) / 8.0}}


def test_two_chained_windows_equal_one_window_of_twice_the_length(toy):
    """With truncation off, windows of W frames chained through the channel are one window of 2W: same
    loss, same gradients (1e-5). With truncation on the losses agree but the gradients do not (the test can
    fail)."""
    frames = model_window(CFG, 2, 4)
    ch0 = mem.empty_channel(CFG, 2)
    rng = jax.random.key(3)
    one = TCFG.replace(window=4, chain_windows=1)
    two = TCFG.replace(window=2, chain_windows=2, truncate_bptt=False)
    cut = TCFG.replace(window=2, chain_windows=2, truncate_bptt=True)

    def vg(tcfg):
        return jax.jit(jax.value_and_grad(lambda p: chain(p, tcfg, frames, ch0, rng)[0]))(toy)

    (l1, g1), (l2, g2), (l3, g3) = vg(one), vg(two), vg(cut)
    np.testing.assert_allclose(float(l1), float(l2), rtol=1e-5)
    np.testing.assert_allclose(float(l1), float(l3), rtol=1e-5)
    flat1, flat2, flat3 = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]) for g in (g1, g2, g3))
    np.testing.assert_allclose(flat2, flat1, rtol=1e-5, atol=1e-5 * np.abs(flat1).max())
    assert np.abs(flat3 - flat1).max() > 1e-3 * np.abs(flat1).max()


@pytest.mark.slow
def test_carried_channel_links_windows_of_a_sequence_and_nothing_else(params):
    """Step 2's loss depends on step 1's frames of the same row through the carried channel, and on nothing
    of a row that started a new sequence (reset): perturbation and gradient across the boundary."""
    b1, b2 = model_window(CFG, 2, 2, seed=1), model_window(CFG, 2, 2, seed=2)
    b2 = {k: v for k, v in b2.items()}
    b2["time"] = b2["time"] + 5.0  # the second window comes after the first
    ch0 = mem.empty_channel(CFG, 2)
    reset = jnp.asarray([False, True])  # row 0 continues its sequence, row 1 starts a new one
    rng1, rng2 = jax.random.key(5), jax.random.key(6)

    @jax.jit
    def second_loss(images1, carried=None):
        if carried is None:
            _, carried = chain(params, TCFG, {**b1, "images": images1}, ch0, rng1)
        return chain(params, TCFG, b2, mem.reset(carried, reset), rng2)[0]

    base = float(second_loss(b1["images"]))
    noise = jnp.asarray(np.random.default_rng(0).integers(0, 255, b1["images"].shape[1:]), jnp.uint8)
    row0 = float(second_loss(b1["images"].at[0].set(noise)))
    row1 = float(second_loss(b1["images"].at[1].set(noise)))
    assert row1 == base   # nothing crosses a sequence boundary: bit-identical
    assert row0 != base   # memory carried across the window boundary (small at init, but not zero)
    _, carried = chain(params, TCFG, b1, ch0, rng1)
    g = jax.grad(lambda tok: second_loss(b1["images"], carried._replace(tokens=tok)))(carried.tokens)
    assert float(jnp.abs(g[0]).max()) > 0 and float(jnp.abs(g[1]).max()) == 0


def test_detached_mode_stops_the_gradient_at_every_write(toy):
    """``detached``: the same forward values as ``stream`` but no loss reaches the WRITE, so the write
    queries get no gradient; in ``stream`` they do."""
    frames = model_window(CFG, 2, 3)
    ch0 = mem.empty_channel(CFG, 2)
    rng = jax.random.key(2)

    def run(cfg):
        def f(p):
            return chain(p, TCFG.replace(window=3), frames, ch0, rng, cfg)[0]
        return jax.jit(jax.value_and_grad(f))(toy)

    (ls, gs), (ld, gd) = run(CFG), run(with_mode("detached"))
    np.testing.assert_allclose(float(ls), float(ld), rtol=1e-6)
    write = lambda g: float(jnp.abs(g["memory"]["propagation"]["write"]["queries"]).max())  # noqa: E731
    read = lambda g: float(jnp.abs(g["memory"]["propagation"]["read"]["queries"]).max())  # noqa: E731
    assert write(gs) > 0 and write(gd) == 0 and read(gd) > 0


def test_failing_memory_import_is_an_error():
    """A broken memory package must stop training, never run with zero memory tokens (the import is not
    guarded anywhere: the train step, evaluation and the model composition all fail loudly)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'mindvla_jax.memory':\n"
        "            raise ImportError('simulated broken memory package')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import importlib\n"
        "for m in ('mindvla_jax.train.step', 'mindvla_jax.evaluation', 'mindvla_jax.streaming'):\n"
        "    try:\n"
        "        importlib.import_module(m)\n"
        "    except ImportError as e:\n"
        "        print(m, 'FAILED', e)\n"
        "    else:\n"
        "        print(m, 'IMPORTED')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 3 and all("FAILED simulated broken memory package" in ln for ln in lines), out


# ------------------------------------------------------------------------------------------ stream source
@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """Three sequences at 10 Hz (3, 2 and 1.4 s long) in one shard."""
    d = tmp_path_factory.mktemp("stream_shards")
    frames = (make_sequence("seqA", 30, 0.1, start=1.0) + make_sequence("seqB", 20, 0.1, start=10.0)
              + make_sequence("seqC", 14, 0.1, start=30.0))
    wod.write_shard(d / "train.tfrecord-00000-of-00001", frames)
    return d


def test_stream_source_follows_sequences_and_resumes(shards, tmp_path):
    """Rows read consecutive frames ``frame_step_s`` apart of one sequence (times increase by the step
    across windows), ``reset`` marks a new sequence, and a restored state yields the same batches."""
    cfg = CFG.replace(tokens=dataclasses.replace(CFG.tokens, vision_start_id=1, vision_end_id=2, image_pad_id=3,
                                                 answer_start_id=4, eos_id=5, pad_id=0, intent_token_ids=(6, 7, 8),
                                                 mindlabel_token_ids=SYNTH_MINDLABEL_TOKEN_IDS))
    enc = PromptEncoder(tiny_tokenizer(tmp_path), cfg.tokens)
    data_cfg = DataConfig(window=2, stride=2, frame_step_s=0.5, batch_size=2, seed=1, cameras=("FRONT",))
    assert WindowIndex(shards, frame_step_s=0.5).frame_step == 5
    src = StreamSource(shards, cfg, data_cfg, enc, global_batch=2, threads=1)
    batches = [next(src) for _ in range(6)]
    assert batches[0]["reset"].all()
    for r in range(2):
        for prev, cur in zip(batches, batches[1:]):
            if not cur["reset"][r]:
                assert cur["time"][r, 0] == pytest.approx(prev["time"][r, -1] + 0.5, abs=1e-5)
        for bt in batches:
            t = bt["time"][r][bt["valid"][r]]
            np.testing.assert_allclose(np.diff(t), 0.5, atol=1e-5)
    state = None
    src2 = StreamSource(shards, cfg, data_cfg, enc, global_batch=2, threads=1)
    for _ in range(3):
        next(src2)
    state = src2.get_state()
    assert state["next_step"] == 3 and len(state["rows"]) == 2
    src3 = StreamSource(shards, cfg, data_cfg, enc, global_batch=2, threads=1)
    src3.set_state(state)
    for want in batches[3:]:
        got = next(src3)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k])
    bad = dict(state, rows=[dict(state["rows"][0], window=99)] + state["rows"][1:])
    with pytest.raises(ValueError, match="do not match"):
        src3.set_state(bad)
    # two processes own disjoint rows of the same global batch
    p0 = StreamSource(shards, cfg, dataclasses.replace(data_cfg, batch_size=1), enc, global_batch=2,
                      process_index=0, process_count=2, threads=1)
    p1 = StreamSource(shards, cfg, dataclasses.replace(data_cfg, batch_size=1), enc, global_batch=2,
                      process_index=1, process_count=2, threads=1)
    a, b = next(p0), next(p1)
    for k in a:
        np.testing.assert_array_equal(np.concatenate([a[k], b[k]]), batches[0][k])
