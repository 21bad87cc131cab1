"""The paper's study on the embedded benchmark: every ablation with seeds, paired intervals and a results page.

    python experiments/study.py [--seeds 4] [--steps 1000] [--jobs 2] [--budget-hours 4] [--commit]
    python experiments/study.py --plan              # the tasks, what is done, the estimated time left
    python experiments/study.py --report            # docs/results.md, the figures and the JSON from the results

What runs. Each variant of :data:`VARIANTS` trains the README main job's recipe (``synth-tiny``: the same data,
schedule and step count; only the named part changes) once per training seed, in ``runs/study/<variant>-s<k>``.
Every run is streamed over the main job's 48 validation sequences where a frame is rated (480 RFS frames;
``--eval-sequences 480``: the benchmark's 480-sequence split, 4800 RFS frames, generated once)
exactly as ``mindvla compare`` evaluates it, under the settings each table needs (:data:`EVALS`: the four
orderings and the four intent sources on the full model's checkpoint). The full model of every seed is then
post-trained with RL (``mindvla rl``), every planner drives the closed-loop scenarios (``mindvla drive``), and
the full and the prototype model fan out 3 and 20 intents over the guidance scales (``mindvla fanout``).

Resumable. Every task writes one JSON into ``experiments/results/study/`` when it finishes (per-frame metric
values, not only means, so the report needs no run directory); a rerun skips what is there, and a training
interrupted half way continues from its last checkpoint. ``--commit`` commits each finished JSON at once.
``--budget-hours`` is the machine time of the whole study, every sitting together (``ledger.json``): no task is
started that its kind's measured duration says would end past it. ``--jobs 2`` runs two tasks at a time, each
in its own process pinned to its own core: on this 2-core machine two 150-step trainings side by side took
159 s against 173 s for one alone (each step 0.44 s on one core against 0.26 s on two, and the compiles, which
use one core, overlap); unpinned, two runs side by side stepped at 0.68-0.78 s each. One persistent XLA
cache serves every process.

Statistics. A table row is a setting averaged over its seeds; a difference pairs seed k of one row with seed k
of the other on the same frames. Its interval (:func:`mindvla_jax.metrics.bootstrap.over_seeds`) adds the
frames' spread (the cluster-stratified bootstrap over sequences, one draw shared by every run) to the seeds'
(the variance of the per-seed differences / K), with Student's t at K - 1 degrees of freedom. The
verdict on each paper claim: *confirmed* when the interval excludes zero on the paper's side, *contradicted* on
the other side, *not resolved* otherwise, with the minimum detectable effect beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import functools
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# MINDVLA_STUDY_OUT moves every output (results, page, figures, README copy) under one folder (the tests).
_OUT = Path(os.environ["MINDVLA_STUDY_OUT"]) if os.environ.get("MINDVLA_STUDY_OUT") else None
RESULTS = (_OUT or ROOT / "experiments" / "results") / "study"
DOC = (_OUT / "results.md") if _OUT else ROOT / "docs" / "results.md"
FIGURES = (_OUT / "figures") if _OUT else ROOT / "docs" / "figures"
SUMMARY_JSON = (_OUT or ROOT / "experiments" / "results") / "study.json"
README = (_OUT / "README.md") if _OUT else ROOT / "README.md"
README_BEGIN, README_END = "<!-- study:begin (written by experiments/study.py --report) -->", "<!-- study:end -->"


# ------------------------------------------------------------------------------------------------ variants
@dataclasses.dataclass(frozen=True)
class Variant:
    """One trained configuration: a training preset plus model overrides (the changed part only)."""

    name: str
    preset: str
    overrides: tuple = ()
    label: str = ""


VARIANTS = {v.name: v for v in (
    Variant("vla", "synth-tiny", (), "MindVLA-U1 (streaming, MoT (V,L)+(M,S,A), Intent-CFG)"),
    Variant("va", "synth-tiny-va", (), "VA: same backbone, action_only, no language loss"),
    Variant("ego", "synth-tiny-ego", (), "ego-only MLP planner"),
    Variant("nointent", "synth-tiny-nointent", (), "trained without intent"),
    Variant("proto", "synth-tiny-proto", (), "prototype-grounded intent rows"),
    Variant("mot_vlms_a", "synth-tiny", (("mot", {"groups": ("VLMS", "A")}),), "MoT (V,L,M,S)+(A)"),
    Variant("dense", "synth-tiny", (("mot", {"groups": ("VLMSA",), "num_heads": (None,),
                                             "intermediate_size": (None,)}),), "dense backbone"),
    Variant("no_memory", "synth-tiny", (("memory", {"mode": "no_memory"}),), "streaming, no memory channel"),
    Variant("single_frame", "synth-tiny", (("memory", {"mode": "single_frame"}),), "chunk-wise, single frame"),
    Variant("detached", "synth-tiny", (("memory", {"mode": "detached"}),), "memory, gradient stopped at writes"),
)}
RL = "rl"            # the RL post-training of each seed's vla run (a run like the trained ones)


@functools.lru_cache(maxsize=None)
def run_default(run: str) -> tuple[str, str]:
    """(ordering, intent source) a run is evaluated with by default: its preset's."""
    if run == RL:
        return "vqa_first", "predicted"
    from mindvla_jax.train.config import get_train_config

    t = get_train_config(VARIANTS[run].preset)
    return t.eval_ordering, t.eval_intent_source


# Evaluations beyond each run's default, on the full model's checkpoint (one checkpoint, several paths).
EXTRA_EVALS = (("vla", "vqa_first", "trajectory"), ("vla", "vqa_first", "gt"), ("vla", "vqa_first", "none"),
               ("vla", "action_only", "none"), ("vla", "action_first", "none"), ("vla", "vqa_only", "none"))
FANOUT_RUNS = ("vla", "proto")
BASELINES = ("constant_velocity", "logged_future")     # scored on the frames of the vla runs
FANOUT_SCALES = (0.0, 1.0, 1.5, 3.0)


def _generator_version() -> int:
    from mindvla_jax.data.synthetic.generate import GENERATOR_VERSION

    return GENERATOR_VERSION


# Results written before their key held the generator's version were all made on version 3 (every model
# evaluation among them records it): a result without the field is read as made on it.
UNRECORDED_GENERATOR_VERSION = 3


MAIN_JOB_EVAL_SEQUENCES = 48          # synth-tiny's synth_eval_sequences: the val split of the main job's cache


def eval_data(settings: "Settings") -> Path | None:
    """The data root every eval task reads (None: each run's own cache, the main job's 48 sequences): for more
    sequences, the val split generated once, with the main job's rig and seed, into ``data_cache/study-val-<N>``
    (the scheduler writes it before any task starts, so two tasks never generate it side by side)."""
    if settings.eval_sequences == MAIN_JOB_EVAL_SEQUENCES:
        return None
    return ROOT / "data_cache" / f"study-val-{settings.eval_sequences}"


def ensure_eval_data(settings: "Settings") -> Path | None:
    """Generate :func:`eval_data` when it is missing or stale: the trainer's own synthetic cache, with the main
    job's rig and seed, its val split at ``settings.eval_sequences`` (``mindvla_jax.train.data``: the same
    staleness rule and writer lock)."""
    root = eval_data(settings)
    if root is None:
        return None
    from mindvla_jax.train.config import get_train_config
    from mindvla_jax.train.data import ensure_synthetic_data

    tcfg = get_train_config("synth-tiny").replace(cache_dir=str(root), synth_eval_sequences=settings.eval_sequences)
    return ensure_synthetic_data(tcfg, splits=("val",))


@dataclasses.dataclass(frozen=True)
class Settings:
    """What every result depends on; a result made with other settings is stale and is redone. Bump
    ``version`` when a task's meaning changes. The synthetic generator's version is part of every key, so a
    new world (every run trains and is scored on it, the closed loop drives in it) redoes the whole study
    instead of pairing results on other data with these."""

    steps: int = 1000
    rl_steps: int = 100
    scenarios: int = 12
    fanout_frames: int = 24
    # val sequences every run is evaluated on: the main job's 48 (its own cache) or more, generated once into
    # data_cache/study-val-<N> (480: the benchmark's default split, docs/synthetic.md "Split sizes and power")
    eval_sequences: int = MAIN_JOB_EVAL_SEQUENCES
    version: int = 1
    generator_version: int = dataclasses.field(default_factory=_generator_version)

    def key(self, task: "Task") -> dict:
        """The settings ``task``'s result depends on: RL's step count only for the RL run and what reads it,
        so that changing it redoes the RL tasks and nothing else."""
        if task.kind == "baselines":      # expert and constant velocity: no model in them, but the world
            return {"version": self.version, "generator_version": self.generator_version,
                    "scenarios": self.scenarios}
        k = {"version": self.version, "generator_version": self.generator_version, "steps": self.steps}
        if task.kind == "rl" or task.name.split("/")[1] == RL:
            k["rl_steps"] = self.rl_steps
        if task.kind == "drive":
            k["scenarios"] = self.scenarios
        if task.kind == "fanout":
            k["fanout_frames"] = self.fanout_frames
        if task.kind == "eval" and self.eval_sequences != MAIN_JOB_EVAL_SEQUENCES:
            k["eval_sequences"] = self.eval_sequences      # absent at the default: results made before stand
        return k


# ---------------------------------------------------------------------------------------------------- tasks
@dataclasses.dataclass(frozen=True)
class Task:
    name: str                 # e.g. "train/vla/s0", "eval/vla/s0/vqa_first/predicted"
    kind: str                 # train | rl | eval | drive | fanout | baselines
    deps: tuple = ()

    @property
    def result(self) -> Path:
        return RESULTS / (self.name.replace("/", "__") + ".json")


def run_dir(workdir: Path, run: str, seed: int) -> Path:
    return workdir / f"{run}-s{seed}"


def tasks(seeds: int) -> list[Task]:
    """Every task of the study, in the order they are started: seed 0 of everything first, so that an
    interrupted study has every table at one seed before it has any at three."""
    out = [Task("drive/baselines", "baselines")]
    for s in range(seeds):
        seed = f"s{s}"
        trained = list(VARIANTS)
        for v in trained:
            out.append(Task(f"train/{v}/{seed}", "train"))
            o, i = run_default(v)
            out.append(Task(f"eval/{v}/{seed}/{o}/{i}", "eval", (f"train/{v}/{seed}",)))
        for v, o, i in EXTRA_EVALS:
            out.append(Task(f"eval/{v}/{seed}/{o}/{i}", "eval", (f"train/{v}/{seed}",)))
        out.append(Task(f"train/{RL}/{seed}", "rl", (f"train/vla/{seed}",)))
        o, i = run_default(RL)
        out.append(Task(f"eval/{RL}/{seed}/{o}/{i}", "eval", (f"train/{RL}/{seed}",)))
        for v in trained + [RL]:
            out.append(Task(f"drive/{v}/{seed}", "drive", (f"train/{v}/{seed}",)))
        for v in FANOUT_RUNS:
            out.append(Task(f"fanout/{v}/{seed}", "fanout", (f"train/{v}/{seed}",)))
        if s == 0:
            o, i = run_default("vla")
            for b in BASELINES:
                out.append(Task(f"eval/baseline/{b}", "eval", (f"eval/vla/s0/{o}/{i}",)))
    return out


def load_result(task: Task, settings: Settings) -> dict | None:
    """The task's finished result, or None (absent, unreadable, or made with other settings)."""
    if not task.result.is_file():
        return None
    try:
        doc = json.loads(task.result.read_text())
    except (OSError, ValueError):
        return None
    made = {"generator_version": UNRECORDED_GENERATOR_VERSION, **(doc.get("settings") or {})}
    # current when every setting the task depends on matches (a result may record more than it needs)
    return doc if all(made.get(k) == v for k, v in settings.key(task).items()) else None


def _write_json(path: Path, doc: dict) -> None:
    from mindvla_jax.metrics.report import jsonable

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(jsonable(doc), indent=None, separators=(",", ":")) + "\n")
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------- per-frame encoding
def _encode(a) -> object:
    """A per-frame array as compact JSON: a bool mask as a '0'/'1' string, numbers rounded to 3 decimals
    (RFS 0-10, metres: a thousandth, far below any effect), NaN as null."""
    a = np.asarray(a)
    if a.dtype == bool:
        return "".join("1" if x else "0" for x in a.reshape(-1))
    if a.ndim == 2:
        return [[None if not math.isfinite(float(x)) else round(float(x), 3) for x in row] for row in a]
    return [None if not math.isfinite(float(x)) else round(float(x), 3) for x in a.reshape(-1)]


def _decode(v) -> np.ndarray:
    if isinstance(v, str):
        return np.frombuffer(v.encode(), np.uint8) == ord("1")
    return np.asarray([np.nan if x is None else x for x in v] if v and not isinstance(v[0], list)
                      else [[np.nan if x is None else x for x in row] for row in v], np.float64)


# The per-frame statistics a table needs (report.frame_statistics keys); the top/min rater ADEs are left out.
_PER_KEYS = ("rfs", "valid", "in_trust_region", "score_3s", "score_5s", "gt_valid", "gt_ade_3s", "gt_ade_5s",
             "gt_fde_3s", "gt_fde_5s", "matched_valid", "matched_ade_3s", "matched_ade_5s", "matched_fde_3s",
             "matched_fde_5s")


def encode_statistics(stats: dict) -> dict:
    per = stats["per"]
    return {"per": None if per is None else {k: _encode(per[k]) for k in _PER_KEYS if k in per},
            "lang": {k: _encode(v) for k, v in stats["lang"].items()}}


def decode_statistics(doc: dict, index: dict) -> dict:
    """The :func:`mindvla_jax.metrics.report.frame_statistics` dict of a saved evaluation, on ``index``'s
    frames (clusters, probes)."""
    per = None if doc["per"] is None else {k: _decode(v) for k, v in doc["per"].items()}
    lang = {k: _decode(v) for k, v in doc["lang"].items()}
    if per is not None:
        per = {k: (v.astype(bool) if k.endswith("valid") or k == "in_trust_region" else v) for k, v in per.items()}
    for k in ("scored", "intent_known"):
        if k in lang:
            lang[k] = lang[k].astype(bool)
    return {"per": per, "lang": lang, "pred": None, "clusters": index["clusters"], "probes": index["probes"],
            "num_frames": len(index["frame_name"])}


# ------------------------------------------------------------------------------------------ running a task
def _cache_env(workdir: Path) -> dict:
    cache = str((workdir / "xla-cache").resolve())
    return {"MINDVLA_COMPILATION_CACHE": cache, "JAX_COMPILATION_CACHE_DIR": cache,
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}


def _parse(name: str) -> tuple[str, int]:
    _, run, seed = name.split("/")[:3]
    return run, int(seed[1:])


def _train_config(run: str, seed: int, settings: Settings):
    from mindvla_jax.train.config import get_train_config

    v = VARIANTS[run]
    base = get_train_config(v.preset)
    return base.replace(name=f"study-{run}", model_overrides=tuple(base.model_overrides) + tuple(v.overrides),
                        steps=settings.steps, seed=seed, eval_sequences=0)


def _loss_tail(workdir: Path, n: int = 10) -> dict:
    """Mean of the last ``n`` logged values of every loss (metrics.jsonl)."""
    path = workdir / "metrics.jsonl"
    if not path.is_file():
        return {}
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "loss" in r][-n:]
    keys = sorted({k for r in rows for k in r if "loss" in k or k in ("kl", "reward", "reward_mean")})
    return {k: float(np.mean([r[k] for r in rows if isinstance(r.get(k), (int, float))]))
            for k in keys if any(isinstance(r.get(k), (int, float)) for r in rows)}


def do_train(task: Task, workdir: Path, settings: Settings) -> dict:
    from mindvla_jax.train import trainer

    run, seed = _parse(task.name)
    wd = run_dir(workdir, run, seed)
    summary = trainer.train(_train_config(run, seed, settings), wd, progress=False)
    if summary.get("stopped") != "done":
        raise RuntimeError(f"training {wd} stopped: {summary.get('stopped')}")
    return {"workdir": str(wd), "step": summary["step"], "losses": _loss_tail(wd),
            "param_bytes": summary.get("param_bytes_total")}


def do_rl(task: Task, workdir: Path, settings: Settings) -> dict:
    from mindvla_jax.commands import rl as rl_cmd

    _, seed = _parse(task.name)
    sft, wd = run_dir(workdir, "vla", seed), run_dir(workdir, RL, seed)
    rc = rl_cmd.cli(["--from", str(sft), "--workdir", str(wd), "--config", "synth-tiny-rl",
                     "--steps", str(settings.rl_steps), "--no-progress", "--rl.seed", str(seed)])
    if rc != 0:
        raise RuntimeError(f"mindvla rl --from {sft} --workdir {wd} exited {rc}")
    return {"workdir": str(wd), "from": str(sft), "steps": settings.rl_steps, "losses": _loss_tail(wd)}


def frame_index(frames: dict, probes) -> dict:
    from mindvla_jax import evaluation

    inputs = evaluation.metric_inputs(frames, probes)
    return {"frame_name": np.asarray(frames["frame_name"]).astype(str).tolist(),
            "sequence_id": np.asarray(inputs["sequence_id"]).astype(str).tolist(),
            "cluster": [None if c is None else str(c) for c in np.asarray(inputs["cluster"], dtype=object).tolist()],
            "probes": {p: _encode(np.asarray(m, bool)) for p, m in (inputs.get("probes") or {}).items()}}


def do_eval(task: Task, workdir: Path, settings: Settings) -> dict:
    from mindvla_jax import evaluation
    from mindvla_jax.commands import compare
    from mindvla_jax.metrics import report

    def request(ordering: str, intent: str | None) -> argparse.Namespace:
        # what `mindvla compare W --frames rated` asks of a work directory (its saved frames are reused)
        data = eval_data(settings)
        return argparse.Namespace(split="val", step=None, ordering=ordering, intent_source=intent, cfg_scale=None,
                                  euler_steps=None, max_sequences=None, frames="rated",
                                  data=None if data is None else str(data), replicates=200, bootstrap_seed=0)

    parts = task.name.split("/")
    if parts[1] == "baseline":          # a reference planner on the frames the vla runs were scored on
        frames, probes, _ = compare.workdir_frames(str(run_dir(workdir, "vla", 0)), request(*run_default("vla")))
        inputs = evaluation.metric_inputs(frames, probes, baseline=parts[2])
        return {"baseline": parts[2], "index": frame_index(frames, probes),
                **encode_statistics(report.frame_statistics(inputs))}
    _, run, seed, ordering, intent = parts
    wd = run_dir(workdir, run, int(seed[1:]))
    ns = request(ordering, None if ordering == "vqa_only" else intent)
    frames, probes, meta = compare.workdir_frames(str(wd), ns)
    inputs = evaluation.metric_inputs(frames, probes)
    stats = report.frame_statistics(inputs)
    doc = report.compute_metrics(inputs)
    point = {k: doc.get(k) for k in ("rfs", "gt_ade_3s", "gt_ade_5s", "matched_ade_3s", "matched_ade_5s", "bleu4",
                                     "rouge_l", "intent_acc", "num_frames", "num_rated")}
    return {"workdir": str(wd), "ordering": ordering, "intent_source": ns.intent_source, "step": meta.get("step"),
            "index": frame_index(frames, probes), "point": point, **encode_statistics(stats)}


_DRIVE_KEYS = ("score", "route_completion", "route_completed", "collided", "red_light_runs", "yield_violations",
               "off_road_frac", "wrong_lane_m", "speeding_frac", "progress_ratio", "comfort", "max_abs_jerk",
               "max_abs_lat_acc", "left_route")


def _scenarios(doc: dict, policy: str) -> dict:
    ms = doc["per_scenario"][policy]
    return {"scenario": [m["scenario"] for m in ms], "cluster": [m["cluster"] for m in ms],
            **{k: [m[k] for m in ms] for k in _DRIVE_KEYS}}


def do_drive(task: Task, workdir: Path, settings: Settings) -> dict:
    from mindvla_jax.commands import drive as drive_cmd

    out = workdir / "drive" / task.name.replace("/", "__")
    args = ["--scenarios", str(settings.scenarios), "--out", str(out), "--no-figures", "--replicates", "200"]
    if task.kind == "baselines":
        args += ["--policies", "expert,constant_velocity"]
    else:
        run, seed = _parse(task.name)
        args += ["--workdir", str(run_dir(workdir, run, seed)), "--policies", "model"]
    if drive_cmd.cli(args) != 0:
        raise RuntimeError(f"mindvla drive {' '.join(args)} failed")
    doc = json.loads((out / "drive.json").read_text())
    names = list(doc["per_scenario"])
    if task.kind == "baselines":
        return {"policies": {n: _scenarios(doc, n) for n in names}}
    model = [n for n in names if n not in ("expert", "constant velocity")]
    return {"policy": model[0], "scenarios": _scenarios(doc, model[0]),
            "seconds_per_scenario": doc["rows"][model[0]]["seconds_per_scenario"]}


def do_fanout(task: Task, workdir: Path, settings: Settings) -> dict:
    from mindvla_jax.commands import fanout

    run, seed = _parse(task.name)
    wd = run_dir(workdir, run, seed)
    res = fanout.run(str(wd), frames="probe:intent", max_frames=settings.fanout_frames, scales=FANOUT_SCALES,
                     out=wd / "fanout" / "study", plot=False, replicates=200, log=lambda *_: None)
    speed = np.linalg.norm(res["frames"]["past_states"][:, -1, 2:4], axis=-1)
    vocab = {}
    for v, traj in res["trajectory"].items():
        hits, spread = fanout.intent_hits(v, traj, speed).mean(0).astype(np.float64), fanout.plan_spread(traj)
        # against the ground truth the data holds (fanout.ground_truth_scores): the gain over the unconditional
        # plan in ADE to each intent's own future, per scale and frame (NaN where a frame has none)
        gain = fanout.ground_truth_scores(traj, res["ground_truth"][v])["gain"]
        vocab[v] = {"intents": res["intents"][v][:-1], "hits": [_encode(h) for h in hits],
                    "spread_m": [_encode(s) for s in spread], "gt_gain_m": [_encode(g) for g in gain]}
    return {"workdir": str(wd), "frames": res["doc"]["frames"], "scales": list(FANOUT_SCALES),
            "sequence_id": np.asarray(res["frames"]["sequence_id"]).astype(str).tolist(),
            "cluster": [str(c) for c in np.asarray(res["frames"]["cluster"], dtype=object).tolist()],
            "vocabularies": vocab}


RUNNERS = {"train": do_train, "rl": do_rl, "eval": do_eval, "drive": do_drive, "baselines": do_drive,
           "fanout": do_fanout}


def run_task(task: Task, workdir: Path, settings: Settings) -> None:
    """Run one task in this process and write its result (the scheduler calls this in a subprocess)."""
    t0, c0 = time.perf_counter(), _cpu()
    doc = RUNNERS[task.kind](task, workdir, settings)
    doc.update(task=task.name, kind=task.kind, settings=settings.key(task),
               wall_s=round(time.perf_counter() - t0, 1), cpu_s=round(_cpu() - c0, 1),
               finished=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"))
    _write_json(task.result, doc)


def _cpu() -> float:
    self_, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return self_.ru_utime + self_.ru_stime + kids.ru_utime + kids.ru_stime


# ----------------------------------------------------------------------------------------------- scheduling
# Estimated minutes per task before one of its kind has finished (this machine, 2 jobs side by side).
DEFAULT_MINUTES = {"train": 9.5, "rl": 13.0, "eval": 2.0, "drive": 2.5, "baselines": 1.0, "fanout": 3.0}
LEDGER = RESULTS / "ledger.json"


def _ledger() -> dict:
    try:
        return json.loads(LEDGER.read_text())
    except (OSError, ValueError):
        return {"sittings": []}


def used_hours(ledger: dict) -> float:
    return sum(s["wall_s"] for s in ledger["sittings"]) / 3600.0


def _family(name: str) -> str:
    """A task's name without its seed: ``train/vla/s1`` -> ``train/vla`` (its seeds cost the same)."""
    return "/".join(p for p in name.split("/") if not (p[:1] == "s" and p[1:].isdigit()))


class Estimates:
    """Machine minutes of a task: the mean wall time of the finished tasks of its family (the same task at
    other seeds), else of its kind, else :data:`DEFAULT_MINUTES`; divided by the jobs that run side by side."""

    def __init__(self, done: dict[str, dict], jobs: int):
        self.jobs = max(jobs, 1)
        fam: dict[str, list] = {}
        kind: dict[str, list] = {}
        for name, doc in done.items():
            fam.setdefault(_family(name), []).append(doc["wall_s"] / 60.0)
            kind.setdefault(doc["kind"], []).append(doc["wall_s"] / 60.0)
        self.fam = {k: float(np.mean(v)) for k, v in fam.items()}
        self.kind = {**DEFAULT_MINUTES, **{k: float(np.mean(v)) for k, v in kind.items()}}

    def wall(self, task: Task) -> float:
        """Minutes the task itself runs."""
        return self.fam.get(_family(task.name), self.kind[task.kind])

    def __call__(self, task: Task) -> float:
        """Machine minutes it takes from the budget."""
        return self.wall(task) / self.jobs


def _git_commit(paths: list[Path], message: str) -> None:
    """Commit exactly ``paths`` (other staged or changed files are left alone); retried while another git
    process holds the index."""
    rel = [str(p.relative_to(ROOT)) for p in paths]
    for attempt in range(20):
        add = subprocess.run(["git", "-C", str(ROOT), "add", "--", *rel], capture_output=True, text=True)
        if add.returncode == 0:
            got = subprocess.run(["git", "-C", str(ROOT), "commit", "-q", "-m", message, "--", *rel],
                                 capture_output=True, text=True)
            if got.returncode == 0 or "nothing to commit" in got.stdout + got.stderr:
                return
            err = got.stderr
        else:
            err = add.stderr
        if "index.lock" not in err:
            print(f"[study] git commit of {rel} failed: {err.strip()}", flush=True)
            return
        time.sleep(3 + attempt)


def schedule(all_tasks: list[Task], workdir: Path, settings: Settings, *, jobs: int, budget_h: float,
             commit: bool, only: str = "") -> int:
    """Run every unfinished task (``only``: those whose name starts with it, and what they need), ``jobs`` at a
    time, dependencies first; stop starting tasks when the budget would be spent. Returns the failures."""
    import fcntl
    import signal

    workdir.mkdir(parents=True, exist_ok=True)
    lock = open(workdir / ".scheduler.lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise SystemExit(f"study: another scheduler runs on {workdir} (two would train the same run twice)")
    ledger = _ledger()
    sitting = {"started": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "wall_s": 0.0,
               "cpu_s": 0.0, "jobs": jobs, "tasks": []}
    ledger["sittings"].append(sitting)
    by_name = {t.name: t for t in all_tasks}
    done = {t.name: d for t in all_tasks if (d := load_result(t, settings)) is not None}
    wanted = [t for t in all_tasks if t.name.startswith(only)] if only else list(all_tasks)
    need: dict[str, Task] = {}

    def want(t: Task) -> None:
        if t.name in need or t.name in done:
            return
        for d in t.deps:
            want(by_name[d])
        need[t.name] = t

    for t in wanted:
        want(t)
    # A finished training whose checkpoint is gone (a fresh clone) is only redone if a task still needs it.
    for t in list(need.values()):
        for d in t.deps:
            if d in done and by_name[d].kind in ("train", "rl"):
                run, seed = _parse(d)
                if not (run_dir(workdir, run, seed) / "checkpoints").is_dir():
                    del done[d]
                    want(by_name[d])
    queue = [t for t in all_tasks if t.name in need]
    if any(t.kind == "eval" for t in queue):
        ensure_eval_data(settings)        # here, once, before any task could start writing it too
    logs = workdir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **_cache_env(workdir), "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    running: dict[str, tuple[subprocess.Popen, int]] = {}
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    pin = len(cpus) >= jobs > 1          # one core per job: measured 2.2x the throughput of unpinned pairs
    failed: list[str] = []
    t_start, c_start = time.perf_counter(), _cpu()
    print(f"[study] {len(done)} results kept, {len(queue)} tasks to run, {jobs} at a time; budget "
          f"{budget_h:.2f} h, {used_hours(ledger):.2f} h used before this sitting", flush=True)

    def save_ledger() -> None:
        sitting["wall_s"] = round(time.perf_counter() - t_start, 1)
        sitting["cpu_s"] = round(_cpu() - c_start, 1)
        _write_json(LEDGER, ledger)

    stop_reason = None

    def stop(signum, _frame):
        # Stop the tasks too, so that a restarted scheduler never finds an orphan still writing into a run
        # directory. A training saves a checkpoint at its next step on SIGTERM (the trainer's handler; after its
        # compile, up to ~2 min away) and resumes from it; a task that does not stop in time is killed.
        for proc, _ in running.values():
            proc.terminate()
        for proc, _ in running.values():
            try:
                proc.wait(timeout=150)
            except subprocess.TimeoutExpired:
                proc.kill()
        save_ledger()
        print(f"[study] stopped by signal {signum}; rerun to resume", flush=True)
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    while queue or running:
        for name, (proc, _) in list(running.items()):
            if proc.poll() is None:
                continue
            del running[name]
            task = by_name[name]
            doc = load_result(task, settings) if proc.returncode == 0 else None
            if doc is None:
                failed.append(name)
                print(f"[study] FAILED {name} (exit {proc.returncode}); see {logs / (name.replace('/', '__') + '.log')}",
                      flush=True)
                queue = [t for t in queue if not _depends_on(t, name, by_name)]
                continue
            done[name] = doc
            sitting["tasks"].append(name)
            save_ledger()
            print(f"[study] done {name} in {doc['wall_s'] / 60:.1f} min ({len(done)} results)", flush=True)
            if commit:
                _git_commit([task.result, LEDGER], f"study: {name} ({doc['wall_s'] / 60:.1f} min)")
        spent = used_hours(ledger) - sitting["wall_s"] / 3600.0 + (time.perf_counter() - t_start) / 3600.0
        est = Estimates(done, jobs)
        while queue and len(running) < jobs and stop_reason is None:
            ready = next((t for t in queue if all(d in done for d in t.deps)), None)
            if ready is None:
                break
            if spent + est(ready) / 60.0 > budget_h:
                stop_reason = f"the budget of {budget_h:.2f} h would be spent ({spent:.2f} h used)"
                print(f"[study] not starting more tasks: {stop_reason}", flush=True)
                break
            queue.remove(ready)
            log = open(logs / (ready.name.replace("/", "__") + ".log"), "w")
            cmd = [sys.executable, str(Path(__file__).resolve()), "--workdir", str(workdir), "--run-task", ready.name,
                   *settings_args(settings)]
            slot = min(set(range(jobs)) - {sl for _, sl in running.values()})
            pre = (lambda c=cpus[slot]: os.sched_setaffinity(0, {c})) if pin else None
            running[ready.name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT,
                                                    preexec_fn=pre), slot)
            print(f"[study] start {ready.name} (~{est.wall(ready):.1f} min)", flush=True)
        if stop_reason is not None and not running:
            break
        if not running and queue and not any(all(d in done for d in t.deps) for t in queue):
            print(f"[study] {len(queue)} tasks wait on failed ones: " + ", ".join(t.name for t in queue[:5]), flush=True)
            break
        time.sleep(2.0)
    save_ledger()
    if commit:
        _git_commit([LEDGER], "study: ledger")
    print(f"[study] sitting: {sitting['wall_s'] / 60:.1f} min wall, {sitting['cpu_s'] / 60:.1f} CPU-min; "
          f"{used_hours(ledger):.2f} h of {budget_h:.2f} h used; {len(failed)} failed", flush=True)
    return len(failed)


def _depends_on(t: Task, name: str, by_name: dict) -> bool:
    return any(d == name or _depends_on(by_name[d], name, by_name) for d in t.deps)


def settings_args(s: Settings) -> list[str]:
    return ["--steps", str(s.steps), "--rl-steps", str(s.rl_steps), "--scenarios", str(s.scenarios),
            "--fanout-frames", str(s.fanout_frames), "--eval-sequences", str(s.eval_sequences)]


def plan(all_tasks: list[Task], settings: Settings, jobs: int, budget_h: float) -> None:
    done = {t.name: d for t in all_tasks if (d := load_result(t, settings)) is not None}
    est = Estimates(done, jobs)
    left = [t for t in all_tasks if t.name not in done]
    ledger = _ledger()
    for t in all_tasks:
        d = done.get(t.name)
        print(f"  {'done' if d else 'todo':4}  {t.name:<44} " + (f"{d['wall_s'] / 60:5.1f} min" if d else
                                                               f"~{est.wall(t):4.1f} min"))
    need = sum(est(t) for t in left) / 60.0
    print(f"{len(done)} done, {len(left)} left: ~{need:.2f} h more at {jobs} jobs; {used_hours(ledger):.2f} h "
          f"used of the {budget_h:.2f} h budget")


# ------------------------------------------------------------------------------------------------- the report
@dataclasses.dataclass(frozen=True)
class Row:
    """One line of a table: a run (variant, ``rl`` or ``baseline:<name>``) under one ordering and intent source."""

    label: str
    run: str
    ordering: str = ""
    intent: str = ""
    paper_rfs: float | None = None
    paper_note: str = ""

    @property
    def key(self) -> tuple:
        if self.run.startswith("baseline:"):
            return (self.run,)
        o, i = (self.ordering, self.intent) if self.ordering else run_default(self.run)
        return (self.run, o, i)


@dataclasses.dataclass(frozen=True)
class Claim:
    """A paper claim: ``row`` minus ``ref`` of the table changes RFS by ``effect`` (its sign is the claim)."""

    text: str
    row: str
    effect: float


@dataclasses.dataclass(frozen=True)
class Table:
    key: str
    title: str
    paper: str
    ref: Row
    rows: tuple
    claims: tuple = ()
    note: str = ""


TABLES = (
    Table("main", "VLA vs VA vs the ego-only planner (main results)", "Table 1 (WOD-E2E val)",
          Row("MindVLA-U1 (VLA, Intent-CFG)", "vla", paper_rfs=7.92, paper_note="MindVLA-U1 + Intent-CFG"),
          (Row("VA (same backbone, action_only)", "va", paper_rfs=7.91, paper_note="RAP-DINO: a VA on another backbone"),
           Row("ego-only MLP", "ego"),
           Row("constant velocity", "baseline:constant_velocity"),
           Row("logged future (the human driver)", "baseline:logged_future", paper_rfs=8.13,
               paper_note="human driver")),
          note="The paper has no VA on its own backbone; its nearest VA row (RAP-DINO) is shown for scale, so the "
               "VLA-VA difference has no paper claim to test."),
    Table("intent", "Intent-CFG conditioning sources", "Table \"Intent-conditioned action diffusion\"",
          Row("trained without intent", "nointent", paper_rfs=7.83),
          (Row("trajectory-derived intent", "vla", "vqa_first", "trajectory", paper_rfs=7.81),
           Row("GT intent", "vla", "vqa_first", "gt", paper_rfs=7.83),
           Row("NTP-predicted intent (ours)", "vla", "vqa_first", "predicted", paper_rfs=7.92),
           Row("predicted intent, prototype rows", "proto", "vqa_first", "predicted", paper_rfs=7.92,
               paper_note="the paper's refined embedding"),
           Row("trained with intent, planned without", "vla", "vqa_first", "none")),
          (Claim("Intent-CFG with the predicted intent beats no intent", "NTP-predicted intent (ours)", 0.09),
           Claim("the trajectory-derived intent does not help", "trajectory-derived intent", -0.02),
           Claim("the GT intent does not help", "GT intent", 0.00))),
    Table("orderings", "Four orderings on one checkpoint (fast and slow paths)", "Table \"Inference latency\"",
          Row("vqa_first (slow), no intent", "vla", "vqa_first", "none", paper_rfs=7.83),
          (Row("action_only (fast)", "vla", "action_only", "none", paper_rfs=7.74),
           Row("action_first", "vla", "action_first", "none"),
           Row("vqa_first, predicted intent", "vla", "vqa_first", "predicted"),
           Row("vqa_only (language only)", "vla", "vqa_only", "none")),
          (Claim("the fast path costs a little RFS", "action_only (fast)", -0.09),)),
    Table("mot", "Dense vs the two MoT groupings", "Table \"MoT variant comparison\"",
          Row("dense", "dense", paper_rfs=7.83),
          (Row("MoT (V,L,M,S)+(A)", "mot_vlms_a", paper_rfs=8.01),
           Row("MoT (V,L)+(M,S,A) (the default)", "vla", paper_rfs=7.92)),
          (Claim("MoT (V,L,M,S)+(A) beats dense", "MoT (V,L,M,S)+(A)", 0.18),
           Claim("MoT (V,L)+(M,S,A) beats dense", "MoT (V,L)+(M,S,A) (the default)", 0.09)),
          note="The paper's MoT RFS are best-of-seeds; ours are means over seeds."),
    Table("memory", "Streaming memory", "Table \"Streaming training and memory channel ablation\"",
          Row("streaming + memory (the default)", "vla", paper_rfs=7.83),
          (Row("streaming, no memory channel", "no_memory", paper_rfs=7.73),
           Row("chunk-wise, single frame", "single_frame", paper_rfs=7.69),
           Row("memory, gradient stopped at writes", "detached", paper_note="not in the paper")),
          (Claim("the memory channel helps (no memory is worse)", "streaming, no memory channel", -0.10),
           Claim("streaming helps (single frame is worse)", "chunk-wise, single frame", -0.14))),
    Table("rl", "SFT vs RL post-training", "Table 1 (MindVLA-U1 vs + RL)",
          Row("SFT", "vla", paper_rfs=7.83),
          (Row("SFT + GRPO on RFS", RL, paper_rfs=8.20),),
          (Claim("RL on RFS raises RFS", "SFT + GRPO on RFS", 0.37),)),
)
TABLE_METRICS = (("rfs", "RFS", 2), ("gt_ade_3s", "GT ADE 3 s (m)", 2), ("gt_ade_5s", "GT ADE 5 s (m)", 2),
                 ("matched_ade_3s", "matched ADE 3 s (m)", 2), ("bleu4", "BLEU-4", 3), ("rouge_l", "ROUGE-L", 3),
                 ("intent_acc", "intent acc", 3))
PROBE_ROWS = ("probe intent", "probe memory", "probe occlusion")
REPLICATES = 2000


def _load_all(settings: Settings, seeds: int) -> dict[str, dict]:
    return {t.name: d for t in tasks(seeds) if (d := load_result(t, settings)) is not None}


class Evaluations:
    """Every saved evaluation's replicates on one shared resampler: ``get(key) -> {seed: {row: {metric:
    (point, reps)}}}`` for a :attr:`Row.key`."""

    def __init__(self, done: dict[str, dict]):
        from mindvla_jax.metrics import report

        evals = {n: d for n, d in done.items() if d["kind"] == "eval"}
        if not evals:
            raise SystemExit("study: no finished evaluation yet (run the study first)")
        first = next(iter(evals.values()))["index"]
        self.index = {"frame_name": first["frame_name"], "sequence_id": np.asarray(first["sequence_id"]),
                      "clusters": np.asarray(first["cluster"], dtype=object),
                      "probes": {p: _decode(m) for p, m in first["probes"].items()}}
        for n, d in evals.items():
            if d["index"]["frame_name"] != first["frame_name"]:
                raise SystemExit(f"study: {n} was evaluated on other frames than the rest; rerun it")
        self.rs = report.make_resampler(self.index["sequence_id"], self.index["clusters"], REPLICATES, 0)
        self.by_key: dict[tuple, dict[int, dict]] = {}
        for n, d in evals.items():
            parts = n.split("/")
            if parts[1] == "baseline":
                key, seed = (f"baseline:{parts[2]}",), -1
            else:
                key, seed = (parts[1], parts[3], parts[4]), int(parts[2][1:])
            stats = decode_statistics(d, self.index)
            self.by_key.setdefault(key, {})[seed] = report.replicate_rows(stats, self.rs)
        self.num_frames = len(first["frame_name"])
        with_traj = next((d for d in evals.values() if d.get("per")), None)
        self.num_rated = int(_decode(with_traj["per"]["valid"]).sum()) if with_traj else 0
        self.num_clusters = len({c for c in first["cluster"] if c})

    def get(self, key: tuple) -> dict[int, dict]:
        return self.by_key.get(key, {})


# The range of each metric's level (its mean, not a difference): the symmetric t interval of a mean over
# 2-4 seeds can reach past it (an accuracy above 1), so a level's interval is truncated to it, as any interval
# for a bounded parameter may be without losing coverage. Every level metric here is non-negative.
UPPER_BOUND = {"rfs": 10.0, "rfs_frame_mean": 10.0, "bleu4": 1.0, "rouge_l": 1.0, "intent_acc": 1.0,
               "score": 1.0, "collided": 1.0, "off_road_frac": 1.0, "route_completion": 1.0, "adherence": 1.0}


def seeds_value(got: dict[int, tuple], metric: str | None = None) -> dict | None:
    """:func:`~mindvla_jax.metrics.bootstrap.over_seeds` of ``{seed: (point, replicates)}`` (a deterministic
    baseline is seed -1, alone). With ``metric`` (a level, not a difference) the interval is truncated to the
    metric's range, ``[0, UPPER_BOUND.get(metric, inf)]``."""
    from mindvla_jax.metrics.bootstrap import over_seeds

    if not got:
        return None
    seeds = sorted(got)
    iv = over_seeds([got[s][0] for s in seeds], np.stack([got[s][1] for s in seeds]))
    if metric is not None and math.isfinite(iv.get("lo", float("nan"))):
        iv["lo"], iv["hi"] = max(iv["lo"], 0.0), min(iv["hi"], UPPER_BOUND.get(metric, math.inf))
    return iv


def seeds_difference(a: dict[int, tuple], b: dict[int, tuple]) -> dict | None:
    """Paired ``a - b`` over the seeds both have; a deterministic baseline (seed -1) pairs with every seed."""
    if not a or not b:
        return None
    if -1 in a and -1 not in b:
        a = {s: a[-1] for s in b}
    elif -1 in b and -1 not in a:
        b = {s: b[-1] for s in a}
    both = set(a) & set(b)
    return seeds_value({s: (a[s][0] - b[s][0], np.asarray(a[s][1]) - np.asarray(b[s][1])) for s in both}) if both else None


def _stat(runs: dict[int, dict], row: str, metric: str) -> dict[int, tuple]:
    return {s: r[row][metric] for s, r in runs.items() if row in r and metric in r[row]}


def value_of(ev: Evaluations, key: tuple, metric: str, row: str = "all") -> dict | None:
    return seeds_value(_stat(ev.get(key), row, metric), metric)


def difference(ev: Evaluations, key: tuple, ref: tuple, metric: str, row: str = "all") -> dict | None:
    """Paired ``key - ref`` on the same frames, seed by seed (:func:`seeds_difference`)."""
    return seeds_difference(_stat(ev.get(key), row, metric), _stat(ev.get(ref), row, metric))


def verdict(d: dict | None, effect: float) -> tuple[str, str]:
    """``(kind, text)`` of a claim whose paper effect is ``effect`` and whose measured difference is ``d``: the
    kind groups the claims of the summary sentence (:data:`VERDICT_KINDS`), the text goes in the table."""
    if d is None or not math.isfinite(d.get("lo", float("nan"))):
        return "unmeasured", "not measured yet"
    kind, text = _verdict(d, effect)
    if d.get("seeds", 0) < 2:
        text += " at 1 seed (training noise not in the interval yet)"
    return kind, text


# A "no effect" claim is only supported by an interval that excludes every effect the paper treats as real
# (an equivalence test): the smallest gain the paper credits to a component is Intent-CFG's +0.09 RFS.
EQUIVALENCE_MARGIN = 0.09
# kind -> how the summary sentence says it (in bold, then a gloss), in the order the sentences come
VERDICT_KINDS = {"confirmed": ("confirms", ""), "contradicted": ("contradicts", ""),
                 "consistent": ("agrees there is no effect", ""),
                 "size_ruled_out": ("rules out the paper's effect size",
                                    " (its interval excludes the paper's number, but not zero)"),
                 "unresolved": ("cannot resolve", ""), "unmeasured": ("has not measured yet", "")}


def _verdict(d: dict, effect: float) -> tuple[str, str]:
    if effect == 0.0:
        if d["lo"] > 0.0 or d["hi"] < 0.0:
            return "contradicted", f"contradicted ({'better' if d['lo'] > 0 else 'worse'} here)"
        if -EQUIVALENCE_MARGIN <= d["lo"] and d["hi"] <= EQUIVALENCE_MARGIN:
            return "consistent", f"consistent (no effect: the interval lies within +-{EQUIVALENCE_MARGIN:.2f})"
        return "unresolved", (f"not resolved (zero is inside the interval, but so are effects beyond "
                              f"+-{EQUIVALENCE_MARGIN:.2f})")
    if d["lo"] > 0.0 or d["hi"] < 0.0:
        return ("confirmed", "confirmed") if (d["lo"] > 0.0) == (effect > 0.0) else ("contradicted", "contradicted")
    if d["lo"] <= effect <= d["hi"]:
        return "unresolved", "not resolved (the paper's effect is inside the interval)"
    return "size_ruled_out", "not resolved (the paper's effect is outside the interval)"


def _fmt(iv: dict | None, digits: int = 2, signed: bool = False) -> str:
    if iv is None or not math.isfinite(iv.get("value", float("nan"))):
        return "--"
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    if not math.isfinite(iv.get("lo", float("nan"))):
        return f.format(iv["value"])
    return f"{f.format(iv['value'])} [{f.format(iv['lo'])}, {f.format(iv['hi'])}]"


def _seeds_of(ev: Evaluations, key: tuple) -> str:
    s = sorted(ev.get(key))
    return "1 (deterministic)" if s == [-1] else str(len(s)) if s else "--"


def build_tables(ev: Evaluations) -> list[dict]:
    out = []
    for t in TABLES:
        rows = []
        for r in (t.ref,) + t.rows:
            cells = {}
            for m, _, _ in TABLE_METRICS:
                v = value_of(ev, r.key, m)
                if v is None:
                    continue
                cells[m] = {"value": v, "difference": None if r is t.ref else difference(ev, r.key, t.ref.key, m)}
            probes = {p: {"value": value_of(ev, r.key, "rfs_frame_mean", p),
                          "difference": None if r is t.ref else difference(ev, r.key, t.ref.key, "rfs_frame_mean", p)}
                      for p in PROBE_ROWS}
            rows.append({"label": r.label, "key": list(r.key), "seeds": _seeds_of(ev, r.key), "paper_rfs": r.paper_rfs,
                         "paper_note": r.paper_note, "metrics": cells, "probes": probes})
        claims = []
        for c in t.claims:
            row = next(x for x in (t.ref,) + t.rows if x.label == c.row)
            d = difference(ev, row.key, t.ref.key, "rfs")
            claims.append({"text": c.text, "table": t.key, "row": c.row, "reference": t.ref.label,
                           "paper_effect": c.effect, "ours": d,
                           **dict(zip(("verdict_kind", "verdict"), verdict(d, c.effect)))})
        out.append({"key": t.key, "title": t.title, "paper": t.paper, "reference": t.ref.label, "note": t.note,
                    "rows": rows, "claims": claims})
    return out


# closed loop ------------------------------------------------------------------------------------------------
DRIVE_METRICS = (("score", "score", 3), ("collided", "collided", 2), ("red_light_runs", "red lights", 2),
                 ("yield_violations", "yield viol.", 2), ("off_road_frac", "off road", 2),
                 ("route_completion", "route", 2), ("progress_ratio", "progress / expert", 2))


def build_closed_loop(done: dict[str, dict], ev: Evaluations | None) -> dict | None:
    from mindvla_jax.closedloop import suite

    base = done.get("drive/baselines")
    runs: dict[str, dict[int, dict]] = {}
    for name, d in done.items():
        if d["kind"] == "drive":
            run, seed = _parse(name)
            runs.setdefault(run, {})[seed] = d["scenarios"]
    if base is None or not runs:
        return None
    ref_names = base["policies"]["expert"]["scenario"]
    rs = suite.resampler([{"scenario": n, "cluster": c} for n, c in
                          zip(ref_names, base["policies"]["expert"]["cluster"])], REPLICATES, 0)
    table: dict[str, dict] = {}

    def reps_of(sc: dict, m: str):
        if sc["scenario"] != ref_names:
            raise SystemExit("study: a drive result holds other scenarios than the baselines; rerun it")
        v = np.asarray([np.nan if x is None else x for x in sc[m]], np.float64)
        return rs.mean(np.nan_to_num(v), np.isfinite(v))

    series = {"expert": {-1: base["policies"]["expert"]}, "constant velocity": {-1: base["policies"]["constant velocity"]}}
    series.update({r: runs[r] for r in [*VARIANTS, RL] if r in runs})
    # {run: {metric: {seed: (point, replicates)}}}, each computed once
    stats = {run: {m: {s: reps_of(sc, m) for s, sc in by_seed.items()} for m, _, _ in DRIVE_METRICS}
             for run, by_seed in series.items()}
    for run, by_seed in series.items():
        row = {"seeds": "1 (deterministic)" if list(by_seed) == [-1] else str(len(by_seed)), "metrics": {}}
        for m, _, _ in DRIVE_METRICS:
            row["metrics"][m] = {"value": seeds_value(stats[run][m], m)}
            if run != "vla" and "vla" in runs:
                d = seeds_difference(stats[run][m], stats["vla"][m])
                if d is not None:
                    row["metrics"][m]["difference"] = d
        if ev is not None and (run in VARIANTS or run == RL):
            row["open_loop_rfs"] = value_of(ev, Row(run, run).key, "rfs")
        table[run] = row
    return {"scenarios": len(ref_names), "rows": table, "unit": "scenario (10 s, replanned every 1 s)"}


# fan-out ------------------------------------------------------------------------------------------------------
def build_fanout(done: dict[str, dict]) -> dict | None:
    from mindvla_jax.metrics.bootstrap import Resampler

    docs: dict[str, dict[int, dict]] = {}
    for name, d in done.items():
        if d["kind"] == "fanout":
            run, seed = _parse(name)
            docs.setdefault(run, {})[seed] = d
    if not docs:
        return None
    first = next(iter(next(iter(docs.values())).values()))
    rs = Resampler.make(first["sequence_id"], first["cluster"], REPLICATES, 0)
    out = {"frames": len(first["frames"]), "sequences": rs.num_sequences, "scales": first["scales"], "runs": {}}
    for run, by_seed in docs.items():
        for s, d in by_seed.items():
            if d["frames"] != first["frames"]:
                raise SystemExit(f"study: fanout/{run}/s{s} fanned out other frames; rerun it")
        per_voc = {}
        for voc in first["vocabularies"]:
            rows = []
            with_gt = all("gt_gain_m" in d["vocabularies"][voc] for d in by_seed.values())
            for j, scale in enumerate(first["scales"]):
                rows.append({"scale": scale, **{
                    out_key: seeds_value({s: rs.mean(_decode(d["vocabularies"][voc][key][j])) for s, d in by_seed.items()},
                                         out_key)
                    for out_key, key in (("adherence", "hits"), ("spread_m", "spread_m"))}})
                if with_gt:      # results written before the ground truth was stored have none
                    gains = {s: _decode(d["vocabularies"][voc]["gt_gain_m"][j]) for s, d in by_seed.items()}
                    rows[-1]["gt_gain_m"] = seeds_value({s: rs.mean(np.nan_to_num(g), np.isfinite(g))
                                                         for s, g in gains.items()})
            n = len(first["vocabularies"][voc]["intents"])
            per_voc[voc] = {"intents": n, "chance": 1.0 / n, "rows": rows, "seeds": len(by_seed)}
        out["runs"][run] = per_voc
    return out


# figures ------------------------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_effects(tables: list[dict], path: Path) -> Path:
    """Forest plot: every row's paired RFS difference from its table's reference, ours with its 95 % interval,
    the paper's (its RFS minus its reference's) as a cross."""
    plt = _plt()
    lines = []
    for t in tables:
        ref_paper = t["rows"][0]["paper_rfs"]
        for r in t["rows"][1:]:
            d = (r["metrics"].get("rfs") or {}).get("difference")
            if d is None:
                continue
            paper = None if r["paper_rfs"] is None or ref_paper is None or r["paper_note"] else r["paper_rfs"] - ref_paper
            lines.append((f"{t['key']}: {r['label']}", d, paper))
    if not lines:
        return path
    fig, ax = plt.subplots(figsize=(9.5, 0.42 * len(lines) + 1.8))
    for y, (label, d, paper) in enumerate(lines):
        ax.errorbar([d["value"]], [y], xerr=[[d["value"] - d["lo"]], [d["hi"] - d["value"]]], fmt="o", color="C0",
                    ms=5, capsize=3, label="this benchmark: mean over seeds, 95 % CI" if y == 0 else None)
        if paper is not None:
            ax.plot([paper], [y], "x", color="C3", ms=8, mew=2,
                    label="paper (WOD-E2E val)" if not any(p is not None for _, _, p in lines[:y]) else None)
    ax.axvline(0.0, color="black", lw=0.8, ls="--", label="no difference")
    ax.set_yticks(range(len(lines)))
    ax.set_yticklabels([x[0] for x in lines], fontsize=8)
    ax.set_ylim(len(lines) - 0.5, -0.5)
    ax.set_xlabel("RFS difference from the table's reference row (RFS points, scale 0-10)")
    ax.set_title("Paired RFS differences of every ablation (seed k vs seed k, the same rated val frames)",
                 fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_fanout(fan: dict, path: Path) -> Path:
    plt = _plt()
    vocs = list(next(iter(fan["runs"].values())))
    fig, axes = plt.subplots(1, len(vocs), figsize=(5.5 * len(vocs), 4.2), squeeze=False)
    for ax, voc in zip(axes[0], vocs):
        for j, (run, per) in enumerate(fan["runs"].items()):
            e = per[voc]
            x = [r["scale"] for r in e["rows"]]
            y = [r["adherence"]["value"] for r in e["rows"]]
            lo = [r["adherence"]["lo"] for r in e["rows"]]
            hi = [r["adherence"]["hi"] for r in e["rows"]]
            ax.plot(x, y, "o-", color=f"C{j}", label=f"{run} ({_n_seeds(e['seeds'])}), mean")
            ax.fill_between(x, lo, hi, color=f"C{j}", alpha=0.2, label=f"{run}: 95 % CI")
        chance = next(iter(fan["runs"].values()))[voc]["chance"]
        ax.axhline(chance, color="gray", ls="--", label=f"chance (1/{round(1 / chance)})")
        ax.set_xlabel("guidance scale s")
        ax.set_ylabel("adherence (share of the intents followed)")
        n = next(iter(fan["runs"].values()))[voc]["intents"]
        ax.set_title(f"{voc}: {n} intents, {fan['frames']} intent-probe frames")
        top = max(r["adherence"]["hi"] for per in fan["runs"].values() for r in per[voc]["rows"]
                  if math.isfinite(r["adherence"]["hi"]))
        ax.set_ylim(0, min(1.0, max(3 * chance, top + 0.05)))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Intent-CFG fan-out: does the plan follow the requested intent?", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_closed_loop(cl: dict, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    markers = "osD^v<>ph*XP"
    colours = plt.get_cmap("tab20").colors
    k = 0
    for run, row in cl["rows"].items():
        ol, sc = row.get("open_loop_rfs"), row["metrics"]["score"]["value"]
        if ol is None:
            continue
        ax.errorbar([ol["value"]], [sc["value"]], xerr=[[ol["value"] - ol["lo"]], [ol["hi"] - ol["value"]]],
                    yerr=[[sc["value"] - sc["lo"]], [sc["hi"] - sc["value"]]], fmt=markers[k % len(markers)],
                    color=colours[(2 * k) % 20 + (k >= 10)], capsize=3, label=f"{run} ({_n_seeds(row['seeds'])})")
        k += 1
    for name, style in (("expert", ":"), ("constant velocity", "--")):
        if name in cl["rows"]:
            ax.axhline(cl["rows"][name]["metrics"]["score"]["value"]["value"], color="gray", ls=style,
                       label=f"{name} (closed-loop score)")
    ax.set_xlabel("open-loop RFS on the rated val frames (0-10)")
    ax.set_ylabel(f"closed-loop score over {cl['scenarios']} scenarios (0-1)")
    ax.set_title("Open loop vs closed loop: each variant, mean over seeds with 95 % CIs", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# the page -----------------------------------------------------------------------------------------------------
def _n_seeds(n) -> str:
    return f"{n} seed" + ("" if str(n) == "1" else "s")


def _md_table(head: list[str], body: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] +
                     ["| " + " | ".join(r) + " |" for r in body])


def claims_table(tables: list[dict]) -> str:
    body = []
    for t in tables:
        for c in t["claims"]:
            d = c["ours"]
            body.append([c["text"], f"{c['row']} - {c['reference']}", f"{c['paper_effect']:+.2f}", _fmt(d, 2, True),
                         "--" if d is None else f"{d['mde']:.2f}", "--" if d is None else str(d["seeds"]), c["verdict"]])
    return _md_table(["paper claim", "difference", "paper", "ours [95 % CI]", "MDE", "seeds", "verdict"], body)


def render(tables, closed, fan, ev: Evaluations, settings: Settings, seeds: int, ledger: dict, done: dict) -> str:
    flag = _eval_flag(settings)
    cmd = f"python experiments/study.py --report{flag}"
    wall = used_hours(ledger)
    cpu = sum(s["cpu_s"] for s in ledger["sittings"]) / 3600.0
    n_train = sum(1 for d in done.values() if d["kind"] in ("train", "rl"))
    out = [f"# The paper's study on the embedded benchmark",
           "",
           f"Written by `{cmd}` from `experiments/results/study/*.json` (every number below is computed from those "
           f"files; edit the script, not this page). The study itself: `python experiments/study.py --seeds {seeds} "
           f"--steps {settings.steps}{flag} --jobs 2 --budget-hours 4 --commit` (resumable; `--plan` lists what is left).",
           "",
           f"- **Recipe:** every variant trains the README main job (`synth-tiny`, {settings.steps} steps, batch 8, "
           f"streaming windows of 2 frames 1 s apart) and changes only the named part; RL runs {settings.rl_steps} "
           f"GRPO steps (`synth-tiny-rl`) from each seed's full model. Seeds: training seeds 0-{seeds - 1} (init, data "
           f"order, noise); the data are the same for every run.",
           f"- **Frames:** {_eval_split(settings)} streamed where a frame is rated: {ev.num_frames} frames, "
           f"{ev.num_rated} with RFS, {ev.rs.num_sequences} sequences in {ev.num_clusters} clusters. Every row of a table is scored on "
           f"exactly these frames.",
           "- **Intervals:** 95 %, over sequences (cluster-stratified bootstrap, one draw shared by every run) *and* "
           "over training seeds (the variance of the per-seed differences / K), with Student's t at K - 1 degrees "
           "of freedom, which keeps the nominal coverage with 3 seeds whichever source dominates "
           "(`mindvla_jax.metrics.bootstrap.over_seeds`, tests/test_bootstrap.py). A difference pairs seed k with seed k "
           "on the same frames. A level's interval (not a difference's) is truncated to the metric's range (RFS 0-10, "
           "shares and scores 0-1, distances >= 0). MDE: the smallest effect this design detects with 80 % power.",
           f"- **Verdicts:** *confirmed* = our interval excludes zero on the paper's side; *contradicted* = on the "
           f"other side; *not resolved* = it contains zero. A claim of *no* effect is *consistent* only when the whole "
           f"interval lies within +-{EQUIVALENCE_MARGIN:.2f} RFS (the smallest gain the paper credits to a component, "
           f"Intent-CFG's), an equivalence test; an interval that holds zero and larger effects does not resolve it. "
           f"The paper's numbers are WOD-E2E val with a 2B backbone; "
           f"ours are a 7 M-parameter model on the procedural world, so only signs are comparable.",
           f"- **Cost so far:** {wall:.2f} h of machine time over {len(ledger['sittings'])} sittings ({cpu:.2f} CPU-hours "
           f"on 2 cores), {n_train} trained runs, {len(done)} results.",
           "",
           "## The paper's claims",
           "",
           claims_table(tables),
           "",
           verdict_summary(tables),
           "",
           main_rows_line(tables),
           "",
           "![every ablation's paired RFS difference](figures/study_effects.png)",
           ""]
    for t in tables:
        out += [f"## {t['title']}", "", f"Paper: {t['paper']}. Reference row: {t['reference']}." +
                (f" {t['note']}" if t["note"] else ""), ""]
        head = ["row", "seeds", "paper RFS", "RFS", "RFS - ref", "GT ADE 3 s (m)", "GT ADE 3 s - ref", "GT ADE 5 s - ref",
                "BLEU-4", "intent acc"]
        body = []
        for r in t["rows"]:
            m = r["metrics"]
            g = lambda k, part="value", dg=2, sg=False: _fmt((m.get(k) or {}).get(part), dg, sg)
            paper = "--" if r["paper_rfs"] is None else f"{r['paper_rfs']:.2f}" + (f" ({r['paper_note']})" if r["paper_note"] else "")
            body.append([r["label"], r["seeds"], paper, g("rfs"), g("rfs", "difference", 2, True), g("gt_ade_3s"),
                         g("gt_ade_3s", "difference", 2, True), g("gt_ade_5s", "difference", 2, True),
                         g("bleu4", dg=3), g("intent_acc", dg=3)])
        out += [_md_table(head, body), ""]
        phead = ["row"] + [f"RFS on {p.split()[1]} frames - ref" for p in PROBE_ROWS]
        pbody = [[r["label"]] + [_fmt(r["probes"][p]["difference"], 2, True) for p in PROBE_ROWS] for r in t["rows"][1:]]
        out += ["Per probe (docs/synthetic.md: the frames whose decisive cue is an intent, a remembered sign, an "
                "occluded object):", "", _md_table(phead, pbody), ""]
    if closed is not None:
        out += ["## Closed loop (beyond the paper)", "",
                f"Each planner drives the {closed['scenarios']} held-out scenarios of `mindvla drive` (10 s each, "
                "replanning every 1 s, the other road users react; docs/closed_loop.md), next to its open-loop RFS. "
                "Intervals over scenarios (stratified by cluster) and seeds; differences are paired with the full "
                "model, scenario by scenario and seed by seed.", ""]
        head = ["planner", "seeds", "open-loop RFS"] + [h for _, h, _ in DRIVE_METRICS] + ["score - vla"]
        body = []
        for run, row in closed["rows"].items():
            m = row["metrics"]
            name = f"{run}: {VARIANTS[run].label}" if run in VARIANTS else ("rl: SFT + GRPO" if run == RL else run)
            body.append([name, row["seeds"], _fmt(row.get("open_loop_rfs"))] +
                        [_fmt(m[k]["value"], dg) for k, _, dg in DRIVE_METRICS] +
                        [_fmt(m["score"].get("difference"), 3, True)])
        out += [_md_table(head, body), "", "![open loop vs closed loop](figures/study_closed_loop.png)", ""]
    if fan is not None:
        out += ["## Intent-CFG fan-out adherence (beyond the paper)", "",
                f"Every intent of a vocabulary is requested on the same {fan['frames']} intent-probe frames "
                f"({fan['sequences']} sequences) at each guidance scale (`mindvla fanout`, action_only); adherence is "
                "the share of intents whose plan the trajectory labeller gives the requested class; spread is the "
                "mean end-point distance between the plans of two intents; gain vs GT is how much nearer (ADE, m) "
                "each intent's plan is than the unconditional one to the future the data holds for that intent (the "
                "logged future for the frame's own class, the synthetic world's alternative futures for others; "
                "docs/metrics.md, \"Against the ground truth\"; -- for results stored before it was).", ""]
        paper = min(range(len(fan["scales"])), key=lambda j: abs(fan["scales"][j] - 1.5))
        head = ["run", "vocabulary", "chance"] + [f"s = {s:g}" for s in fan["scales"]] + \
            [f"spread at s = {fan['scales'][-1]:g} (m)", f"gain vs GT at s = {fan['scales'][paper]:g} (m)"]
        body = []
        for run, per in fan["runs"].items():
            for voc, e in per.items():
                gain = e["rows"][paper].get("gt_gain_m")
                body.append([f"{run} ({_n_seeds(e['seeds'])})", f"{voc} ({e['intents']})", f"{e['chance']:.2f}"] +
                            [_fmt(r["adherence"], 2) for r in e["rows"]] + [_fmt(e["rows"][-1]["spread_m"], 1)] +
                            [_fmt(gain, 2, True) if gain else "--"])
        out += [_md_table(head, body), "", "![fan-out adherence against the guidance scale](figures/study_fanout.png)", ""]
    out += ["## Reproduce", "", "```", f"python experiments/study.py --seeds {seeds} --steps {settings.steps}{flag} --jobs 2 "
            "--budget-hours 4 --commit   # trains, evaluates, drives; resumes", f"python experiments/study.py --plan{flag}      "
            "# what is done and what is left", f"{cmd}    # this page, docs/figures/study_*.png, "
            "experiments/results/study.json", "```", ""]
    return "\n".join(out)


def verdict_summary(tables: list[dict]) -> str:
    """One sentence per verdict kind: which claims the benchmark confirms, contradicts, cannot resolve."""
    groups: dict[str, list[str]] = {}
    for t in tables:
        for c in t["claims"]:
            one_seed = c["verdict_kind"] != "unmeasured" and c["ours"].get("seeds", 0) < 2
            groups.setdefault(c["verdict_kind"], []).append(c["text"] + (" (1 seed so far)" if one_seed else ""))
    return " ".join(f"The benchmark **{said}**{gloss}: " + "; ".join(groups[k]) + "."
                    for k, (said, gloss) in VERDICT_KINDS.items() if k in groups)


def main_rows_line(tables: list[dict]) -> str:
    """The main table's paired RFS differences (no paper claim to test, but the title claim's evidence)."""
    t = next(x for x in tables if x["key"] == "main")
    parts = []
    for r in t["rows"][1:]:
        d = (r["metrics"].get("rfs") or {}).get("difference")
        if d is not None:
            parts.append(f"{r['label']} {_fmt(d, 2, True)} ({_n_seeds(d['seeds'])})")
    return (f"Against the full model ({t['reference']}), RFS differences: " + "; ".join(parts) + ".") if parts else ""


def _eval_split(settings: Settings) -> str:
    n = settings.eval_sequences
    return (f"the main job's {n} val sequences" if n == MAIN_JOB_EVAL_SEQUENCES else
            f"{n} val sequences (data_cache/study-val-{n}, `--eval-sequences {n}`)")


def _eval_flag(settings: Settings) -> str:
    n = settings.eval_sequences
    return "" if n == MAIN_JOB_EVAL_SEQUENCES else f" --eval-sequences {n}"


def headline(tables: list[dict], settings: Settings, seeds: int, num_rated: int) -> str:
    lines = [README_BEGIN, "",
             f"The paper's ablations as paired comparisons on {num_rated} rated frames of {_eval_split(settings)}, up to {seeds} "
             f"training seeds per variant at {settings.steps} steps (docs/results.md has every table, the closed-loop "
             "and fan-out results, and how the intervals are made):", "", claims_table(tables), "",
             verdict_summary(tables), "", main_rows_line(tables), "",
             f"Regenerate: `python experiments/study.py --seeds {seeds}{_eval_flag(settings)} --jobs 2 --budget-hours 4 "
             f"--commit` (resumable), then `python experiments/study.py --report{_eval_flag(settings)}`.", "", README_END]
    return "\n".join(lines)


def write_report(settings: Settings, seeds: int) -> int:
    from mindvla_jax.metrics.report import jsonable

    done = _load_all(settings, seeds)
    ev = Evaluations(done)
    tables = build_tables(ev)
    closed = build_closed_loop(done, ev)
    fan = build_fanout(done)
    ledger = _ledger()
    FIGURES.mkdir(parents=True, exist_ok=True)
    draw_effects(tables, FIGURES / "study_effects.png")
    if closed is not None:
        draw_closed_loop(closed, FIGURES / "study_closed_loop.png")
    if fan is not None:
        draw_fanout(fan, FIGURES / "study_fanout.png")
    DOC.write_text(render(tables, closed, fan, ev, settings, seeds, ledger, done))
    SUMMARY_JSON.write_text(json.dumps(jsonable({"settings": dataclasses.asdict(settings), "seeds": seeds,
                                                 "tables": tables, "closed_loop": closed, "fanout": fan,
                                                 "ledger": ledger}), indent=1))
    text = README.read_text()
    if README_BEGIN in text and README_END in text:
        a, b = text.index(README_BEGIN), text.index(README_END) + len(README_END)
        README.write_text(text[:a] + headline(tables, settings, seeds, ev.num_rated) + text[b:])
    print(claims_table(tables))
    print(f"wrote {DOC}, {SUMMARY_JSON}, {FIGURES}/study_*.png")
    return 0


# ----------------------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default=str(ROOT / "runs" / "study"), help="run directories, logs, XLA cache")
    ap.add_argument("--seeds", type=int, default=4, help="training seeds per variant (default 4: what the 4-hour "
                    "budget holds on this machine; the report pairs the seeds every row has)")
    ap.add_argument("--steps", type=int, default=Settings.steps, help="training steps of every variant")
    ap.add_argument("--rl-steps", type=int, default=Settings.rl_steps)
    ap.add_argument("--scenarios", type=int, default=Settings.scenarios, help="closed-loop scenarios")
    ap.add_argument("--fanout-frames", type=int, default=Settings.fanout_frames)
    ap.add_argument("--eval-sequences", type=int, default=MAIN_JOB_EVAL_SEQUENCES,
                    help="val sequences every run is scored on (default 48: the main job's; 480: the benchmark's "
                    "default split, generated once into data_cache/study-val-480)")
    ap.add_argument("--jobs", type=int, default=2, help="tasks run side by side")
    ap.add_argument("--budget-hours", type=float, default=4.0, help="machine time of the whole study, all sittings")
    ap.add_argument("--only", default="", help="run only the tasks whose name starts with this (and what they need)")
    ap.add_argument("--commit", action="store_true", help="git-commit each finished result at once")
    ap.add_argument("--plan", action="store_true", help="list the tasks and what is left, run nothing")
    ap.add_argument("--report", action="store_true", help="write docs/results.md etc. from the results, run nothing")
    ap.add_argument("--run-task", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    settings = Settings(steps=a.steps, rl_steps=a.rl_steps, scenarios=a.scenarios, fanout_frames=a.fanout_frames,
                        eval_sequences=a.eval_sequences)
    workdir = Path(a.workdir)
    all_tasks = tasks(a.seeds)
    if a.run_task:
        task = next((t for t in all_tasks if t.name == a.run_task), None)
        if task is None:
            raise SystemExit(f"study: unknown task {a.run_task!r}")
        run_task(task, workdir, settings)
        return 0
    if a.plan:
        plan(all_tasks, settings, a.jobs, a.budget_hours)
        return 0
    if a.report:
        return write_report(settings, a.seeds)
    failed = schedule(all_tasks, workdir, settings, jobs=a.jobs, budget_h=a.budget_hours, commit=a.commit, only=a.only)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
