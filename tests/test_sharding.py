"""Sharded training: the rules table on the train state, 8 simulated devices (data=2, fsdp=4) against one, the
ahead-of-time dry run, and two processes on localhost against one process.

Multi-device runs happen in subprocesses with ``XLA_FLAGS=--xla_force_host_platform_device_count=8`` so this
process keeps its single device; the one-device reference is :func:`_train_helpers.straight_run`.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import warnings

import jax
import pytest
from jax.sharding import PartitionSpec as P

from _train_helpers import ROOT, rel, straight_run, subprocess_env
from mindvla_jax.sharding import make_mesh
from mindvla_jax.train import checkpoint as CK
from mindvla_jax.train import config as TC
from mindvla_jax.train import state as S
from mindvla_jax.train.logging import read_jsonl


def test_optimizer_moments_follow_their_parameters():
    tcfg = TC.get_train_config("tiny")
    cfg = tcfg.model_config()
    mesh = make_mesh(devices=jax.devices()[:1])
    abstract = S.abstract_state(cfg, tcfg)
    sh = S.state_shardings(cfg, tcfg, mesh, abstract)
    emb = sh["params"]["text"]["embed"]["embedding"].spec
    assert "fsdp" in jax.tree.leaves(tuple(emb))
    adam = sh["opt_state"].inner_states["train"].inner_state[1][0]
    assert adam.mu["text"]["embed"]["embedding"].spec == emb
    q = sh["params"]["text"]["layers"]["group_0"]["q_proj"]["kernel"].spec
    assert adam.nu["text"]["layers"]["group_0"]["q_proj"]["kernel"].spec == q
    assert q[0] is None  # the stacked-layer axis is never sharded
    assert adam.count.spec == P() and sh["step"].spec == P() and sh["rng"].spec == P()


def _run(cmd, env, timeout=600):
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


@pytest.mark.slow
def test_eight_devices_match_one_and_dry_run(tmp_path):
    """data=2 x fsdp=4 on 8 simulated CPU devices, in both sharding modes: the first steps' losses and gradient
    norms equal one device's within 1e-5; fsdp shards the parameters (a device holds about a quarter), zero2
    replicates them while the Adam moments stay sharded; the dry run compiles both steps ahead of time and
    reports their memory side by side."""
    _, ref, _ = straight_run()
    # The dry run goes first, with no XLA_FLAGS: the CLI must ask for 8 host devices before importing jax. It
    # compiles the 8-device steps into the shared cache that the training runs then load.
    dry = _run([sys.executable, "-m", "mindvla_jax", "train", "--config", "tiny", "--mesh", "data=2,fsdp=4",
                "--dry-run", "--workdir", str(tmp_path / "dry")], subprocess_env())
    env = subprocess_env(devices=8)
    report = json.loads((tmp_path / "dry" / "dry_run.json").read_text())
    assert "per device" in dry.stdout and "zero2" in dry.stdout
    assert report["devices"] == 8 and report["mesh"]["fsdp"] == 4
    total = report["parameters"] * 4
    fsdp, zero2 = report["modes"]["fsdp"], report["modes"]["zero2"]
    assert fsdp["temp_size_in_bytes"] > 0 and fsdp["argument_size_in_bytes"] > 0
    assert 0.2 < fsdp["param_bytes_per_device"] / total < 0.35
    assert zero2["param_bytes_per_device"] > 0.9 * total  # replicated parameters ...
    assert zero2["opt_state_bytes_per_device"] == fsdp["opt_state_bytes_per_device"]  # ... sharded moments

    for mode, share in (("fsdp", (0.2, 0.35)), ("zero2", (0.9, 1.01))):
        out = _run([sys.executable, str(ROOT / "tests" / "_train_helpers.py"), str(tmp_path / mode), "--mesh",
                    "data=2,fsdp=4", "--stop-after", "3", "--sharding", mode], env)
        summary = json.loads(out.stdout.strip().splitlines()[-1])
        assert summary["mesh"] == {"data": 2, "fsdp": 4, "tensor": 1} and summary["sharding"] == mode
        assert share[0] < summary["param_bytes_device0"] / summary["param_bytes_total"] < share[1]
        assert summary["param_bytes_total"] == total
        recs = read_jsonl(tmp_path / mode / "metrics.jsonl")
        assert [r["step"] for r in recs] == [1, 2, 3]
        for a, b in zip(recs, ref[:3]):
            assert rel(a["loss"], b["loss"]) < 1e-5 and rel(a["grad_norm"], b["grad_norm"]) < 1e-5, mode
    # the checksums were taken per shard; evaluation restores on one device and checks every region there
    sums = CK.read_checksums(tmp_path / "fsdp" / "checkpoints" / "3")
    assert any(len(m["shards"]) >= 4 for p, m in sums.items() if p.startswith("params/"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert CK.load_for_eval(tmp_path / "fsdp").step == 3
    assert not [w for w in caught if "verif" in str(w.message)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def _two_processes(tmp_path, extra=()):
    port = _free_port()
    procs = []
    for i in range(2):
        env = subprocess_env()
        env.update(MINDVLA_COORDINATOR=f"localhost:{port}", MINDVLA_NUM_PROCESSES="2", MINDVLA_PROCESS_ID=str(i))
        procs.append(subprocess.Popen([sys.executable, str(ROOT / "tests" / "_train_helpers.py"), str(tmp_path),
                                       *extra], env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))
    outs = []
    for p in procs:
        try:
            outs.append(p.communicate(timeout=600)[0])
        finally:
            if p.poll() is None:
                p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(o[-3000:] for o in outs)
    return outs


def test_two_processes_match_one_process(tmp_path):
    """jax.distributed over two CPU processes (gloo collectives), each reading its half of every batch and
    saving its own data-iterator state: the losses are the single-process ones, and stopping and resuming
    the two processes (carried memory channels and stream positions in the checkpoint) continues them."""
    _, ref, _ = straight_run()
    outs = _two_processes(tmp_path, ("--stop-after", "3"))
    summary = json.loads(outs[0].strip().splitlines()[-1])
    assert summary["mesh"]["fsdp"] == 2 and summary["param_bytes_device0"] < summary["param_bytes_total"]
    recs = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in recs] == [1, 2, 3]
    for a, b in zip(recs, ref[:3]):
        assert rel(a["loss"], b["loss"]) < 1e-5 and rel(a["grad_norm"], b["grad_norm"]) < 1e-5
    for item in ("data", "checksums"):
        files = sorted(p.name for p in (tmp_path / "checkpoints" / "3" / item).glob("process_*.json"))
        assert files == ["process_0-of-2.json", "process_1-of-2.json"]
    outs = _two_processes(tmp_path)  # resume to the preset's 6 steps (each process verifies what it restored)
    assert not any("damaged" in o or "not verified" in o for o in outs)
    recs = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in recs] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(recs[3:], ref[3:]):
        assert rel(a["loss"], b["loss"]) < 1e-5 and rel(a["grad_norm"], b["grad_norm"]) < 1e-5
