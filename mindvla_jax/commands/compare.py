"""``mindvla compare``: paired differences of runs on the same frames, with 95 % intervals and the MDE.

    mindvla compare W1 W2 [baseline:constant_velocity ...] [--split val] [--step N] [--data ROOT]
                    [--ordering vqa_first] [--intent-source ...] [--cfg-scale S] [--euler-steps K]
                    [--max-sequences N] [--replicates 2000] [--bootstrap-seed 0] [--out DIR] [--no-plot]

Each argument is a work directory, ``W:ORDERING`` (that work directory under that attention ordering, e.g.
``runs/synth-tiny:action_only`` beside ``runs/synth-tiny`` compares one checkpoint's two paths), or
``baseline:NAME`` (a reference planner, ``constant_velocity`` or ``logged_future``). A run without an ordering
takes ``--ordering``, else its own default (``vqa_first`` where it can run it; ``action_only`` for a VA or
ego-only baseline). The first is the reference: every other run's metric is reported as run - reference, per
metric and per row (all frames, each cluster, the frames without one, each probe), with a 95 % interval from
the cluster-stratified bootstrap over sequences, paired (the same replicate draws for every run), and the
minimum detectable effect (:func:`mindvla_jax.metrics.report.compare_runs`).

Why paired: two runs on the same frames share the frames' difficulty; the interval of the difference is much
narrower than the two separate intervals suggest, and a run compared with itself differs by exactly zero.
So the frames must be the same: a comparison of runs evaluated on different frames is refused with the first
differing frame named (:func:`mindvla_jax.metrics.bootstrap.same_frames`).

A work directory's per-frame predictions are read from ``W/eval/<split>/step_<N>/frames_<ordering>_<intent>.npz``
(written by ``mindvla eval``) when its recorded split, step, settings and data match the request; otherwise the
evaluation runs first (and writes that file). A baseline is scored on the frames of the first work directory
in the list, or, with only baselines, on ``--data ROOT/<split>/``. Writes ``--out/compare.json`` (default
``runs/compare/<split>/``), ``compare.txt`` and ``compare.png``: a forest plot of the differences with their
intervals, one panel per metric.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from mindvla_jax import evaluation
from mindvla_jax.commands.eval import add_bootstrap_args
from mindvla_jax.config import INTENT_SOURCES, ORDERINGS
from mindvla_jax.data.wod import describe_data, split_shards
from mindvla_jax.metrics import bootstrap, report

BASELINE_PREFIX = "baseline:"


def _tag(ordering: str, intent_source: str | None) -> str:
    """The evaluation's file tag without loading the model (the default intent source is the ordering's,
    :func:`mindvla_jax.evaluation.resolve_settings`)."""
    if ordering == "vqa_only":
        return "vqa_only_noaction"
    return f"{ordering}_{intent_source or ('predicted' if ordering == 'vqa_first' else 'none')}"


def latest_step(workdir) -> int:
    from mindvla_jax.train import checkpoint as ckpt

    directory = Path(workdir) / "checkpoints"
    if not directory.is_dir():
        raise FileNotFoundError(f"no checkpoints in {directory} (train first: mindvla train --workdir {workdir})")
    c = ckpt.Checkpointer(directory, async_save=False)
    try:
        step = c.latest_step()
    finally:
        c.close()
    if step is None:
        raise FileNotFoundError(f"no complete checkpoint in {directory}")
    return int(step)


def saved_frames_match(meta: dict, a, step: int, workdir: str | None = None) -> str | None:
    """Why a saved frames file does not answer the request (None: it does). Without a data flag the request
    is the run's own data (``workdir``'s training data), so a file saved by an evaluation on other data
    (``--data``) is not reused for it."""
    want = {"split": a.split, "step": step, "ordering": a.ordering}
    for k, v in want.items():
        if meta.get(k) != v:
            return f"{k} {meta.get(k)!r} != {v!r}"
    if a.intent_source is not None and meta.get("intent_source") != a.intent_source:
        return f"intent source {meta.get('intent_source')!r} != {a.intent_source!r}"
    req = meta.get("requested") or {}
    for k, v in (("cfg_scale", a.cfg_scale), ("euler_steps", a.euler_steps), ("max_sequences", a.max_sequences),
                 ("frames", a.frames)):
        if req.get(k, "all" if k == "frames" else None) != v:   # files from before --frames read "all"
            return f"{k} {req.get(k)!r} != {v!r}"
    if a.data:
        if meta.get("data") != describe_data(split_shards(a.data, a.split)):
            return "other data"
    elif workdir is not None:
        from mindvla_jax.train import checkpoint as ckpt

        try:
            _, train_cfg, _ = ckpt.load_run_configs(workdir, step)
            own = ckpt.run_data(train_cfg, workdir, a.split)
        except (FileNotFoundError, ValueError):   # the run's data is gone: the file is all there is
            own = None
        if own is not None and meta.get("data") != describe_data(own):
            return "other data than the run's own"
    return None


def workdir_frames(workdir: str, a) -> tuple[dict, list, dict]:
    """(frames, probe names, meta) of a work directory: the saved file if it matches, else a fresh eval."""
    step = a.step if a.step is not None else latest_step(workdir)
    if a.ordering is None:      # the run's own default (a VA or ego-only baseline runs action_only)
        from mindvla_jax.train import checkpoint as ckpt

        try:
            model_cfg, train_cfg, _ = ckpt.load_run_configs(workdir, step)
            ordering = evaluation.resolve_settings(model_cfg, None, a.intent_source, a.cfg_scale, a.euler_steps,
                                                   tuple(train_cfg.orderings))["ordering"]
        except FileNotFoundError:   # saved frames without their checkpoint: the VLA's default
            ordering = "vqa_first"
        a = argparse.Namespace(**{**vars(a), "ordering": ordering})
    path = Path(workdir) / "eval" / a.split / f"step_{step}" / f"frames_{_tag(a.ordering, a.intent_source)}.npz"
    why = "none saved"
    if path.is_file():
        frames, probes, meta = evaluation.load_frames(path)
        why = saved_frames_match(meta, a, step, workdir)
        if why is None:
            print(f"[{workdir}] reusing {path}", flush=True)
            return frames, probes, meta
    print(f"[{workdir}] evaluating step {step} ({why})", flush=True)
    from mindvla_jax.commands import eval as eval_cmd

    args = ["--workdir", workdir, "--split", a.split, "--step", str(step), "--ordering", a.ordering,
            "--replicates", str(a.replicates), "--bootstrap-seed", str(a.bootstrap_seed)]
    for flag, v in (("--data", a.data), ("--intent-source", a.intent_source), ("--cfg-scale", a.cfg_scale),
                    ("--euler-steps", a.euler_steps), ("--max-sequences", a.max_sequences),
                    ("--frames", a.frames)):
        if v is not None:
            args += [flag, str(v)]
    if eval_cmd.cli(args) != 0:
        raise ValueError(f"evaluating {workdir} failed (see above)")
    return evaluation.load_frames(path)


def split_spec(spec: str) -> tuple[str, str | None]:
    """``W:ORDERING`` -> (W, ORDERING); a spec without a known ordering after its last colon -> (spec, None)."""
    head, sep, tail = spec.rpartition(":")
    if sep and head and tail in ORDERINGS:
        return head, tail
    return spec, None


def _label(spec: str, used: set) -> str:
    if spec.startswith(BASELINE_PREFIX):
        name = spec
    else:
        workdir, ordering = split_spec(spec)
        name = os.path.basename(os.path.normpath(workdir)) or workdir
        name += f":{ordering}" if ordering else ""
    label, k = name, 2
    while label in used:
        label, k = f"{name} ({k})", k + 1
    used.add(label)
    return label


def collect(specs: list[str], a) -> tuple[dict, dict, dict]:
    """({label: compute_metrics input}, {label: frame names}, {label: description}) of every run."""
    loaded, used = {}, set()
    for spec in specs:
        label = _label(spec, used)
        if spec.startswith(BASELINE_PREFIX):
            name = spec[len(BASELINE_PREFIX):]
            if name not in evaluation.BASELINES:
                raise ValueError(f"unknown baseline {name!r} in {spec!r}; choose one of {sorted(evaluation.BASELINES)}")
            loaded[label] = ("baseline", name, None)
        else:
            workdir, ordering = split_spec(spec)
            if not Path(workdir).is_dir():
                raise FileNotFoundError(f"{workdir}: not a work directory (or write baseline:NAME, or "
                                        f"W:ORDERING with ORDERING one of {list(ORDERINGS)})")
            run_args = a if ordering is None else argparse.Namespace(**{**vars(a), "ordering": ordering})
            loaded[label] = ("workdir", workdir, workdir_frames(workdir, run_args))
    ref = next((v[2] for v in loaded.values() if v[0] == "workdir"), None)
    if ref is None:
        if not a.data:
            raise ValueError("only baselines to compare: pass --data ROOT (their frames are ROOT/<split>/)")
        data_dir = split_shards(a.data, a.split)
        src = evaluation.pipeline.make_source(data_dir, evaluation.DataConfig())
        frames = evaluation.read_frames(data_dir, max_sequences=a.max_sequences, source=src)
        ref = (frames, list(src.probe_names), {"split": a.split, "data": describe_data(data_dir)})
    inputs, names, info = {}, {}, {}
    for label, (kind, what, got) in loaded.items():
        frames, probes, meta = got if got is not None else ref
        if kind == "baseline":
            inputs[label] = evaluation.metric_inputs(frames, probes, baseline=what)
            info[label] = {"kind": "baseline", "baseline": what, "frames_from": ref[2]}
        else:
            inputs[label] = evaluation.metric_inputs(frames, probes)
            info[label] = {"kind": "workdir", "workdir": os.path.abspath(what), "eval": meta}
        names[label] = np.asarray(frames["frame_name"]).astype(str).tolist()
    return inputs, names, info


def _unit(metric: str) -> str:
    return report.COMPARE_METRICS.get(metric, metric)


def draw_forest(path, result: dict) -> Path:
    """Forest plot of :func:`report.compare_runs`: one panel per metric (its own unit on the x axis), one
    line per row (all frames, clusters, probes), a point and 95 % interval per compared run, a zero line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = result["reference"]
    others = [r for r in result["runs"] if r != ref]
    metrics = [m for m in report.COMPARE_METRICS
               if any(m in row and row[m]["differences"] for row in result["rows"].values())]
    row_keys = list(result["rows"])
    if not metrics or not others:
        raise ValueError("compare: nothing to plot (no metric that two runs share)")
    cols = min(3, len(metrics))
    nrows = math.ceil(len(metrics) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 0.9 + 0.32 * len(row_keys) * nrows + 1.2 * nrows),
                             squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, metric in enumerate(metrics):
        ax = axes[i // cols][i % cols]
        for j, run in enumerate(others):
            ys, xs, lo, hi = [], [], [], []
            for y, key in enumerate(row_keys):
                d = (result["rows"][key].get(metric) or {}).get("differences", {}).get(run)
                if d is None or d["value"] is None:
                    continue
                off = (j - (len(others) - 1) / 2) * 0.8 / max(len(others), 1)
                ys.append(y + off)
                xs.append(d["value"])
                lo.append(d["value"] - d["lo"] if d["lo"] is not None else 0.0)
                hi.append(d["hi"] - d["value"] if d["hi"] is not None else 0.0)
            ax.errorbar(xs, ys, xerr=[lo, hi], fmt="o", ms=4, capsize=3, color=colours[j % len(colours)],
                        label=f"{run} - {ref}")
        ax.axvline(0.0, color="black", lw=0.8, ls="--", label="no difference")
        ax.set_yticks(range(len(row_keys)))
        ax.set_yticklabels(row_keys, fontsize=8)
        ax.set_ylim(len(row_keys) - 0.5, -0.5)
        ax.set_xlabel(f"difference in {_unit(metric)}")
        ax.set_title(metric, fontsize=10)
        ax.grid(axis="x", alpha=0.3)
    for k in range(len(metrics), nrows * cols):
        axes[k // cols][k % cols].set_visible(False)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=9)
    b = result["bootstrap"]
    fig.suptitle(f"Paired differences vs {ref} on {result['num_frames']} frames (95 % bootstrap CI over "
                 f"{b['num_sequences']} sequences, {b['replicates']} replicates)", fontsize=11)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla compare", description="Paired differences of runs (work "
                                 "directories or baseline:NAME) on the same frames, vs the first, with 95 % "
                                 "bootstrap intervals over sequences and the MDE.")
    ap.add_argument("runs", nargs="+", help="work directories (W or W:ORDERING) or baseline:NAME; the first is "
                    "the reference")
    ap.add_argument("--split", default="val")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step of every work directory (default: each one's latest)")
    ap.add_argument("--data", default=None, help="data root holding ROOT/<split>/ (default: each work directory's data)")
    ap.add_argument("--ordering", default=None, choices=ORDERINGS,
                    help="every run's ordering unless its spec names one (W:ORDERING); default: each run's own "
                    "(vqa_first where it can run it, else action_only)")
    ap.add_argument("--intent-source", default=None, choices=INTENT_SOURCES)
    ap.add_argument("--frames", default="all", choices=("all", "rated"),
                    help="rated: only the streams holding a rated frame (what the main job evaluates)")
    ap.add_argument("--cfg-scale", type=float, default=None)
    ap.add_argument("--euler-steps", type=int, default=None)
    ap.add_argument("--max-sequences", type=int, default=None)
    ap.add_argument("--out", default=None, help="results folder (default runs/compare/<split>)")
    ap.add_argument("--no-plot", action="store_true", help="write the JSON and the table only (no compare.png)")
    add_bootstrap_args(ap)
    a = ap.parse_args(argv)
    if len(a.runs) < 2:
        print("mindvla compare: give at least two runs (the first is the reference)", file=sys.stderr)
        return 2
    if a.replicates < 2:
        print("mindvla compare: --replicates must be >= 2", file=sys.stderr)
        return 2
    try:
        inputs, names, info = collect(a.runs, a)
        labels = list(inputs)
        for label in labels[1:]:
            bootstrap.same_frames(names[labels[0]], names[label], what=f"{labels[0]!r} and {label!r}")
        result = report.compare_runs(inputs, replicates=a.replicates, seed=a.bootstrap_seed)
    except (ValueError, FileNotFoundError) as e:
        print(f"mindvla compare: {e}", file=sys.stderr)
        return 2
    result["runs_info"] = info
    result["request"] = {"split": a.split, "step": a.step, "data": a.data, "ordering": a.ordering,
                         "intent_source": a.intent_source, "cfg_scale": a.cfg_scale, "euler_steps": a.euler_steps,
                         "max_sequences": a.max_sequences}
    out = Path(a.out or os.path.join("runs", "compare", a.split))
    out.mkdir(parents=True, exist_ok=True)
    table = report.format_comparison(result)
    (out / "compare.json").write_text(json.dumps(result, indent=2))
    (out / "compare.txt").write_text(table + "\n")
    if not a.no_plot:
        draw_forest(out / "compare.png", result)
    print(table)
    print(f"results in {out}/compare.json, compare.txt" + ("" if a.no_plot else ", compare.png"))
    return 0
