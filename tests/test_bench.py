"""The streaming benchmark runs the deployed step and the real train step and reports what it claims."""

import pytest

from mindvla_jax import config as C
from mindvla_jax.bench import stream
from mindvla_jax.memory import channel_bytes


@pytest.mark.slow
def test_bench_stream_times_the_deployed_and_training_steps(capsys):
    res = stream.run("tiny", [2, 3], batch=1, repeats=1, remat="", ordering="action_only")
    rows = res["rows"]
    assert [r["frames"] for r in rows] == [2, 3]
    for r in rows:
        assert r["infer_s_per_frame"] > 0 and r["train_s_per_frame"] > 0
        assert r["state_bytes"] == channel_bytes(C.get_model_config("tiny"), 1)
        assert r["train_total_bytes"] > 0 and r["infer_step_bytes"] > 0
    # the deployed step is one executable whatever the stream length
    assert rows[0]["infer_step_bytes"] == rows[1]["infer_step_bytes"]
    stream._print(res)
    assert "deployed ms/frame" in capsys.readouterr().out


def test_bench_sample_refuses_disagreeing_samplers():
    from mindvla_jax.bench import sample

    row = dict(config="tiny", ordering="action_only", action_scale=1.0, diff_cached=1e-7, diff_batched=1e-7)
    assert sample.disagreements([row], 1e-3) == []
    bad = sample.disagreements([dict(row, diff_batched=0.5), dict(row, diff_cached=float("nan"))], 1e-3)
    assert len(bad) == 2 and "batched vs naive" in bad[0] and "cached vs naive" in bad[1]
