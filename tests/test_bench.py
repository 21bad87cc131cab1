"""The streaming benchmark runs the deployed step and the real train step and reports what it claims."""

import pytest

from mindvla_jax import config as C
from mindvla_jax.bench import stream
from mindvla_jax.memory import channel_bytes


@pytest.mark.slow
def test_bench_stream_times_the_deployed_and_training_steps(capsys):
    # one stream length: every further length compiles another train step (the suite's budget)
    res = stream.run("tiny", [2], batch=1, repeats=1, remat="", ordering="action_only")
    rows = res["rows"]
    assert [r["frames"] for r in rows] == [2]
    for r in rows:
        assert r["infer_s_per_frame"] > 0 and r["train_s_per_frame"] > 0
        assert r["state_bytes"] == channel_bytes(C.get_model_config("tiny"), 1)
        assert r["train_total_bytes"] > 0 and r["infer_step_bytes"] > 0
    stream._print(res)
    assert "deployed ms/frame" in capsys.readouterr().out


def test_bench_sample_refuses_disagreeing_samplers():
    from mindvla_jax.bench import sample

    row = dict(config="tiny", ordering="action_only", action_scale=1.0, diff_cached=1e-7, diff_batched=1e-7)
    assert sample.disagreements([row], 1e-3) == []
    bad = sample.disagreements([dict(row, diff_batched=0.5), dict(row, diff_cached=float("nan"))], 1e-3)
    assert len(bad) == 2 and "batched vs naive" in bad[0] and "cached vs naive" in bad[1]


def test_matmul_flops_counts_scan_bodies_by_their_length():
    """XLA's cost analysis counts a loop body once; the jaxpr count multiplies it by the trip count."""
    import jax
    import jax.numpy as jnp

    from mindvla_jax.bench import flops

    x = jnp.ones((32, 32))
    one = 2 * 32 ** 3
    loop = lambda x: jax.lax.fori_loop(0, 10, lambda i, y: y @ x, x)
    nested = lambda x: jax.lax.scan(lambda c, _: (loop(c), None), x, None, length=3)[0]
    assert flops.matmul_flops(lambda x: x @ x, x)["flops"] == one
    assert flops.matmul_flops(loop, x)["flops"] == 10 * one
    assert flops.matmul_flops(nested, x)["flops"] == 30 * one
    assert flops.xla_flops(jax.jit(loop).lower(x).compile()) < 2 * one  # why the jaxpr count exists
    grad = flops.matmul_flops(jax.grad(lambda x: jnp.sum(x @ x)), x)["flops"]
    assert grad == 3 * one  # forward, and one matmul per operand backward
    while_ = lambda x: jax.lax.while_loop(lambda c: c[0] < 5, lambda c: (c[0] + 1, c[1] @ x), (0, x))[1]
    assert flops.matmul_flops(while_, x) == {"flops": one, "unknown_loops": 1}


def test_parse_overrides():
    from mindvla_jax.bench import train

    assert train.parse_overrides(["dtype=bfloat16", "text.num_layers=4", "text.mrope_section=[8,4,4]"]) == (
        ("dtype", "bfloat16"), ("text", {"num_layers": 4, "mrope_section": (8, 4, 4)}))
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        train.parse_overrides(["text.num_layers"])


@pytest.mark.slow
def test_bench_train_rows_are_finite_and_positive(tmp_path, capsys):
    import math

    from mindvla_jax.bench import train

    # The tiny preset as trained: its step executable is the one the training tests compile (shared cache).
    tcfg = train.train_config("tiny", batch=None, window=None, microbatches=None, ordering=None)
    res = train.run(tcfg, reps=1, peak_n=128, hf_batch=2, hf_seq=16)
    step, hf = res["train_step"], res["backbone_vs_hf"]
    for v in (*res["peak_flops_per_s"].values(), step["step_s"], step["matmul_flops"], step["xla_flops"],
              step["mfu_vs_float32_peak"], step["mfu_vs_bfloat16_peak"], hf["ours_s"], hf["hf_s"],
              hf["hf_over_ours"]):
        assert math.isfinite(v) and v > 0
    assert hf["params_ours"] == hf["params_hf"] and hf["hidden_rel_diff"] < 1e-4
    assert hf["torch_threads"] == res["jax_threads"]
    train.print_result(res)
    out = capsys.readouterr().out
    assert "MFU" in out and "HF / ours" in out


def test_bench_gpu_refuses_without_a_gpu_and_unknown_phases(tmp_path, capsys):
    import jax

    from mindvla_jax.bench import gpu

    if jax.devices()[0].platform == "gpu":
        pytest.skip("a GPU is present")
    assert gpu.cli(["--require-gpu", "--workdir", str(tmp_path)]) == 2
    assert "not a GPU" in capsys.readouterr().err
    assert gpu.cli(["--quick", "--phases", "latency,bogus", "--workdir", str(tmp_path)]) == 2
    assert "bogus" in capsys.readouterr().err


def test_bench_data_prints_decode_rate_next_to_the_step_consumption(tmp_path, capsys):
    """--quick on synthesised JPEGs, in-process decoding only (the worker column is tested by
    test_pipeline.py's one multiprocessing test): the table, the consumption and a verdict, also as JSON."""
    import json

    from mindvla_jax.bench import data

    assert data.cli(["--config", "tiny", "--quick", "--workers", "0", "--step-time", "0.5",
                     "--json", str(tmp_path / "d.json")]) == 0
    out = capsys.readouterr().out
    res = json.loads((tmp_path / "d.json").read_text())
    [row] = res["rows"]
    assert row["workers"] == 0 and row["images_per_s"] > 0 and not row["decoded_in_workers"]
    c = res["consumption"]
    assert c["images_per_step"] == 8 * 2 * 2 and c["images_per_s"] == 32 / 0.5  # tiny: 8 rows x 2 frames x 2 views
    assert "images/s" in out and "VERDICT" in out and "consumes 64.0 images/s" in out
    assert res["bottleneck"] == (row["images_per_s"] < 64.0)
