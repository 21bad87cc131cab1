"""``mindvla bench train``: how fast the real train step runs, against this machine's matmul peak and against
Hugging Face transformers on the same backbone.

Two comparisons, one process:

* **MFU.** The real ``train_step`` (:func:`mindvla_jax.train.step.make_train_step`: carried memory channel,
  frame scan, value and gradient, AdamW) of a training preset, fed a synthetic window
  (:func:`mindvla_jax.bench.stream.synthetic_window`). Its matmul FLOPs per step (counted from the jaxpr with
  scan lengths, :func:`mindvla_jax.bench.flops.matmul_flops`; XLA's cost-analysis count is printed beside it and
  is low wherever the step scans) over its median step time is the achieved rate, divided by the peak of one
  large matmul timed in the same process, in fp32 and in bf16 with fp32 accumulation.
* **Backbone vs Hugging Face.** The same text-decoder config (made dense: one MoT group, which is what a
  Hugging Face Qwen3-VL decoder is), forward + backward of ``sum(h ** 2)`` over the final hidden states for a
  random [B, T, H] input: ``jax.value_and_grad`` over :func:`mindvla_jax.model.backbone.forward` against
  ``Qwen3VLTextModel`` (PyTorch, CPU, fp32) holding the same weights (written through
  :func:`mindvla_jax.hf.weights.write_weights`); their hidden states must agree (``--hf-tol``) before the
  ratio is printed.
  torch runs with as many intra-op threads as XLA's CPU client (one per schedulable core), and with
  ``OMP_WAIT_POLICY=PASSIVE`` unless set otherwise (spinning OpenMP workers are ~10x slower on shared cores).

Results are written to ``WORKDIR/bench_train.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import config as C
from mindvla_jax.bench import flops as F


def _median_s(fn, reps: int) -> float:
    return F.median_seconds(fn, reps)


def jax_threads() -> int:
    """Intra-op threads of XLA's CPU client: one per core this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def parse_overrides(items: list[str]) -> tuple:
    """``["text.num_layers=4", "dtype=bfloat16"]`` -> TrainConfig.model_overrides."""
    top, nested = {}, {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"--override {item!r}: expected FIELD=VALUE or SUB.FIELD=VALUE")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if "." in key:
            sub, name = key.split(".", 1)
            nested.setdefault(sub, {})[name] = tuple(value) if isinstance(value, list) else value
        else:
            top[key] = value
    return tuple(top.items()) + tuple((k, v) for k, v in nested.items())


def train_config(preset: str, batch: int | None, window: int | None, microbatches: int | None,
                 ordering: str | None, overrides: tuple = ()):
    from mindvla_jax.train.config import get_train_config

    tcfg = get_train_config(preset)
    kw = {k: v for k, v in dict(batch_size=batch, window=window, microbatches=microbatches).items() if v}
    if ordering:
        kw["orderings"] = (ordering,)
    if overrides:
        kw["model_overrides"] = tcfg.model_overrides + overrides
    return tcfg.replace(**kw) if kw else tcfg


# ---------------------------------------------------------------------------------------------- MFU
def train_step_row(tcfg, reps: int) -> dict:
    """The real train step (``jit_train_step`` on a one-device mesh: the shardings and donation of training,
    so its executable is the trainer's) timed over ``reps`` steps, with its FLOPs counted two ways."""
    from mindvla_jax.bench.stream import synthetic_window
    from mindvla_jax.sharding import make_mesh
    from mindvla_jax.train import state as S
    from mindvla_jax.train import step as ST

    cfg = tcfg.model_config()
    mesh = make_mesh(devices=jax.devices()[:1])
    abstract = S.abstract_state(cfg, tcfg)
    shardings = S.state_shardings(cfg, tcfg, mesh, abstract)
    box = {"state": S.create_state(cfg, tcfg, mesh, shardings)}
    batch = {k: jnp.asarray(v) for k, v in synthetic_window(cfg, tcfg.batch_size, tcfg.frames_per_step).items()}
    batch["reset"] = jnp.zeros((tcfg.batch_size,), bool)
    rng = np.asarray(jax.random.key_data(jax.random.key(2)), np.uint32)
    step_fn = ST.jit_train_step(cfg, tcfg, mesh, shardings, abstract["params"])
    t0 = time.perf_counter()
    compiled = step_fn.lower(box["state"], batch, rng).compile()
    compile_s = time.perf_counter() - t0

    def one():
        box["state"], metrics = compiled(box["state"], batch, rng)  # the state is donated: thread it
        return metrics

    counted = F.matmul_flops(ST.make_train_step(cfg, tcfg, abstract["params"]), abstract, batch, rng)
    step_s = _median_s(one, reps)
    return {"train_preset": tcfg.name, "model": tcfg.model, "dtype": cfg.dtype, "remat": cfg.remat,
            "batch": tcfg.batch_size, "frames": tcfg.frames_per_step, "microbatches": tcfg.microbatches,
            "orderings": list(tcfg.orderings), "tokens_per_step": ST.tokens_per_step(cfg, tcfg),
            "compile_s": compile_s, "step_s": step_s, "matmul_flops": counted["flops"],
            "unknown_loops": counted["unknown_loops"], "xla_flops": F.xla_flops(compiled),
            "achieved_flops_per_s": counted["flops"] / step_s}


# --------------------------------------------------------------------------------- backbone vs HF
def _dense(cfg: C.ModelConfig) -> C.ModelConfig:
    return cfg.replace(mot=C.MoTConfig(), remat="none", dtype="float32", param_dtype="float32")


def _hf_text_model(cfg: C.ModelConfig, params):
    """transformers ``Qwen3VLTextModel`` of ``cfg`` holding ``params``' text weights (via the project's table)."""
    import torch
    from safetensors.torch import load_file
    from transformers import Qwen3VLTextConfig
    from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLTextModel

    from mindvla_jax.hf.config import config_to_hf
    from mindvla_jax.hf.weights import write_weights

    tc = dict(config_to_hf(cfg)["text_config"])
    tc.pop("model_type")
    hf_cfg = Qwen3VLTextConfig(**tc)
    hf_cfg._attn_implementation = "sdpa"
    model = Qwen3VLTextModel(hf_cfg)
    with tempfile.TemporaryDirectory() as d:
        write_weights(d, cfg, params)
        sd = load_file(os.path.join(d, "model.safetensors"))
    prefix = "model.language_model."
    text = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
    missing, unexpected = model.load_state_dict(text, strict=False)
    if missing or unexpected:
        raise RuntimeError(f"weights do not fit Qwen3VLTextModel: missing {missing}, unexpected {unexpected}")
    return model.to(torch.float32).train()


def backbone_row(cfg: C.ModelConfig, batch: int, seq: int, reps: int, threads: int, peak_n: int = 2048) -> dict:
    # Spinning OpenMP workers make torch ~10x slower on a machine whose cores other work shares (measured on
    # 2 shared cores: 35 ms passive vs 400 ms spinning, 2 threads); XLA's pool does not spin that way. Takes
    # effect only if torch is not imported yet; the policy in force is recorded.
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    from mindvla_jax.model import backbone
    from mindvla_jax.model import model as M

    cfg = _dense(cfg)
    params, _ = M.init_params(jax.random.PRNGKey(0), cfg)
    # Norm scales re-drawn around 1: with unit scales sum(h ** 2) after the final RMSNorm would be B * T * H
    # whatever the weights, and the two losses would agree by construction.
    rs = np.random.default_rng(1)
    params = jax.tree_util.tree_map_with_path(
        lambda path, v: v * (1 + 0.2 * rs.normal(size=v.shape)).astype(v.dtype)
        if getattr(path[-1], "key", None) == "scale" else v, params)
    text = params["text"]
    x = np.random.default_rng(0).normal(size=(batch, seq, cfg.hidden)).astype(np.float32)
    pos = jnp.broadcast_to(jnp.arange(seq)[None, None], (3, batch, seq))
    mask = jnp.broadcast_to(jnp.tril(jnp.ones((seq, seq), bool))[None], (batch, seq, seq))
    trained = {k: v for k, v in text.items() if k != "embed"}  # the input is embedded already

    def hidden(p, x):
        return backbone.forward(dict(p, embed=text["embed"]), cfg, x, pos, mask)[0].astype(jnp.float32)

    vg = jax.jit(jax.value_and_grad(lambda p, x: jnp.sum(jnp.square(hidden(p, x)))))
    xj = jnp.asarray(x)
    ours_loss = float(vg(trained, xj)[0])
    ours_h = np.asarray(jax.jit(hidden)(trained, xj))
    ours_s = _median_s(lambda: vg(trained, xj), reps)

    torch.set_num_threads(threads)
    model = _hf_text_model(cfg, params)
    xt = torch.from_numpy(x)

    def hf_step():
        model.zero_grad(set_to_none=True)
        out = model(inputs_embeds=xt, use_cache=False).last_hidden_state
        loss_t = out.pow(2).sum()
        loss_t.backward()
        return loss_t.detach()

    hf_loss = float(hf_step())
    with torch.no_grad():
        hf_h = model(inputs_embeds=xt, use_cache=False).last_hidden_state.numpy()
    hf_step()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        hf_step()
        times.append(time.perf_counter() - t0)
    hf_s = statistics.median(times)
    a = torch.randn(peak_n, peak_n)
    torch.matmul(a, a)
    best = min(_median_s(lambda: torch.matmul(a, a), 1) for _ in range(5))
    n_ours = sum(int(np.prod(v.shape)) for v in jax.tree.leaves(trained))
    n_hf = sum(p.numel() for n, p in model.named_parameters() if not n.startswith("embed_tokens"))
    return {"batch": batch, "seq": seq, "hidden": cfg.hidden, "layers": cfg.text.num_layers, "dtype": "float32",
            "params_ours": n_ours, "params_hf": n_hf, "loss_ours": ours_loss, "loss_hf": hf_loss,
            "loss_rel_diff": abs(ours_loss - hf_loss) / max(abs(hf_loss), 1e-30),
            "hidden_rel_diff": float(np.abs(ours_h - hf_h).max() / np.abs(hf_h).max()),
            "ours_s": ours_s, "hf_s": hf_s, "hf_over_ours": hf_s / ours_s, "torch_threads": threads,
            "hf_attention": model.config._attn_implementation, "torch_version": torch.__version__,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
            "torch_matmul_peak_flops_per_s": 2.0 * peak_n ** 3 / best, "peak_n": peak_n,
            "jax_matmul_peak_flops_per_s": F.matmul_peak(peak_n, jnp.float32)}


# ------------------------------------------------------------------------------------------------ run
def run(tcfg, reps: int = 3, peak_n: int = 2048, mfu: bool = True, hf: bool = True, hf_batch: int | None = None,
        hf_seq: int | None = None) -> dict:
    from mindvla_jax.model import tokens

    threads = jax_threads()
    out = {"device": str(jax.devices()[0].device_kind), "platform": jax.devices()[0].platform,
           "jax_threads": threads}
    if mfu:
        peaks = {"float32": F.matmul_peak(peak_n, jnp.float32), "bfloat16": F.matmul_peak(peak_n, jnp.bfloat16)}
        step = train_step_row(tcfg, reps)
        step.update({f"mfu_vs_{k}_peak": step["achieved_flops_per_s"] / v for k, v in peaks.items()})
        out.update(peak_n=peak_n, peak_flops_per_s=peaks, train_step=step)
    if hf:
        cfg = tcfg.model_config()
        seq = hf_seq or tokens.build_layout(cfg, tcfg.orderings[0]).length
        out["backbone_vs_hf"] = backbone_row(cfg, hf_batch or tcfg.micro_batch, seq, reps, threads, peak_n)
    return out


def print_result(r: dict, hf_tol: float = 1e-4) -> None:
    threads = f", {r['jax_threads']} XLA CPU threads" if r["platform"] == "cpu" else ""
    print(f"bench train: device={r['device']} ({r['platform']}){threads}")
    if "train_step" in r:
        _print_mfu(r)
    if "backbone_vs_hf" in r:
        _print_hf(r["backbone_vs_hf"], hf_tol)


def _print_mfu(r: dict) -> None:
    s, pk = r["train_step"], r["peak_flops_per_s"]
    print(f"matmul peak ({r['peak_n']}^3, fp32 accumulation, best of 5): fp32 {pk['float32'] / 1e9:.1f} GFLOP/s, "
          f"bf16 {pk['bfloat16'] / 1e9:.1f} GFLOP/s")
    print(f"train step [{s['train_preset']}: model {s['model']} {s['dtype']} remat={s['remat']}, batch {s['batch']} x "
          f"{s['frames']} frames, {s['microbatches']} microbatch(es), {'/'.join(s['orderings'])}, "
          f"{s['tokens_per_step']} tokens]: {1e3 * s['step_s']:.1f} ms/step (median), compile {s['compile_s']:.1f} s")
    print(f"  matmul FLOPs/step {s['matmul_flops'] / 1e9:.3f} G (jaxpr, scans x length"
          f"{'; %d while loop(s) counted once' % s['unknown_loops'] if s['unknown_loops'] else ''}); "
          f"XLA cost analysis {s['xla_flops'] / 1e9:.3f} G (counts each loop body once)")
    print(f"  achieved {s['achieved_flops_per_s'] / 1e9:.2f} GFLOP/s = MFU {100 * s['mfu_vs_float32_peak']:.1f}% "
          f"of the fp32 peak, {100 * s['mfu_vs_bfloat16_peak']:.1f}% of the bf16 peak")


def _print_hf(h: dict, tol: float) -> None:
    print(f"backbone forward+backward, dense, fp32, batch {h['batch']} x {h['seq']} tokens, {h['layers']} layers "
          f"of {h['hidden']} ({h['params_ours']} params here, {h['params_hf']} in HF):")
    print(f"  {'this project (jax.value_and_grad)':<40} {1e3 * h['ours_s']:>9.2f} ms   loss {h['loss_ours']:.6g}")
    print(f"  {'HF transformers (torch ' + h['torch_version'] + ', ' + h['hf_attention'] + ')':<40} "
          f"{1e3 * h['hf_s']:>9.2f} ms   loss {h['loss_hf']:.6g}")
    print(f"  same function: hidden states differ by {h['hidden_rel_diff']:.1e} (max |diff| / max |h|), "
          f"losses by {h['loss_rel_diff']:.1e} (relative)")
    print(f"  fp32 matmul peak ({h['peak_n']}^3) in the same process: torch {h['torch_matmul_peak_flops_per_s'] / 1e9:.1f}"
          f" GFLOP/s, XLA {h['jax_matmul_peak_flops_per_s'] / 1e9:.1f} GFLOP/s (the libraries' GEMMs, apart from "
          "the models)")
    if not h["hidden_rel_diff"] <= tol:
        print(f"  no ratio: the hidden states differ by more than --hf-tol {tol:g}, so the two sides are not the same "
              "model")
        return
    print(f"  HF / ours = {h['hf_over_ours']:.2f}x  (torch.set_num_threads({h['torch_threads']}) = XLA's "
          f"CPU threads, so both use the same cores; OMP_WAIT_POLICY={h['omp_wait_policy'] or 'unset'})")


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla bench train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny", help="training preset (mindvla_jax.train.config)")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--window", type=int, default=None)
    ap.add_argument("--microbatches", type=int, default=None)
    ap.add_argument("--ordering", default=None, choices=C.ORDERINGS, help="train on this one ordering")
    ap.add_argument("--override", action="append", default=[], metavar="FIELD=VALUE",
                    help="model override, e.g. text.num_layers=4 or dtype=bfloat16 (repeatable)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--peak-n", type=int, default=2048)
    ap.add_argument("--only", default="all", choices=["all", "mfu", "hf"],
                    help="mfu: the train step only (no torch needed); hf: the backbone comparison only")
    ap.add_argument("--hf-batch", type=int, default=None, help="default: the preset's microbatch")
    ap.add_argument("--hf-seq", type=int, default=None, help="default: the training ordering's frame length")
    ap.add_argument("--hf-tol", type=float, default=1e-4, help="largest max|h - h_HF| / max|h_HF|")
    ap.add_argument("--workdir", default="runs/bench")
    a = ap.parse_args(argv)
    try:
        tcfg = train_config(a.preset, a.batch, a.window, a.microbatches, a.ordering, parse_overrides(a.override))
    except (ValueError, C.ConfigError) as e:
        print(f"mindvla bench train: {e}", file=sys.stderr)
        return 2
    r = run(tcfg, a.reps, a.peak_n, mfu=a.only != "hf", hf=a.only != "mfu", hf_batch=a.hf_batch, hf_seq=a.hf_seq)
    print_result(r, a.hf_tol)
    os.makedirs(a.workdir, exist_ok=True)
    path = os.path.join(a.workdir, "bench_train.json")
    with open(path, "w") as f:
        json.dump(r, f, indent=2)
    print(f"wrote {path}")
    if "backbone_vs_hf" in r and not r["backbone_vs_hf"]["hidden_rel_diff"] <= a.hf_tol:
        print(f"mindvla bench train: HF and this backbone compute different hidden states (relative difference "
              f"{r['backbone_vs_hf']['hidden_rel_diff']:.3g} > --hf-tol {a.hf_tol:g}); the timing ratio compares "
              "different models", file=sys.stderr)
        return 1
    return 0

