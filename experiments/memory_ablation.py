"""Does the streaming memory help, and does gradient through the scan matter? Paired, with intervals.

Trains the README main job's preset (``synth-tiny``) three ways, each in its own work directory (resumable:
a finished run is skipped, an interrupted one continues from its last checkpoint):

* ``stream``       -- the full model (the main job itself; ``--stream-workdir`` reuses a finished main job);
* ``detached``     -- the same streaming schedule and carried channel, gradient stopped at every write;
* ``single_frame`` -- no memory tokens at all (chunk-wise training).

Each is streamed over the validation split exactly as ``mindvla eval`` does (``vqa_first``, NTP-predicted
intent), the per-frame predictions are saved (``<workdir>/<variant>/eval_frames.npz``), and every metric is
compared *on the same frames* as a paired difference ``variant - stream`` with a 95 % bootstrap interval
over sequences (frames of one sequence are not independent, so whole sequences are resampled). Rows: all
frames, and the synthetic world's ``memory`` probe (the decisive cue is invisible now but was readable
earlier, docs/synthetic.md), plus ``intent`` and ``language`` for reference.

    python experiments/memory_ablation.py [--workdir runs/memory-ablation] [--stream-workdir runs/synth-tiny]
                                          [--steps 2000] [--only detached,single_frame]

Writes ``experiments/results/memory_ablation.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mindvla_jax import evaluation  # noqa: E402
from mindvla_jax.metrics import bootstrap  # noqa: E402
from mindvla_jax.metrics.report import _frame_metrics  # noqa: E402
from mindvla_jax.train import checkpoint, trainer  # noqa: E402
from mindvla_jax.train.config import get_train_config  # noqa: E402

VARIANTS = {
    "stream": (),
    "detached": (("memory", {"mode": "detached"}),),
    "single_frame": (("memory", {"mode": "single_frame"}),),
}
METRICS = {  # name -> (per-frame key, validity key, better)
    "GT ADE 3 s (m)": ("gt_ade_3s", "gt_valid", "lower"),
    "GT ADE 5 s (m)": ("gt_ade_5s", "gt_valid", "lower"),
    "RFS": ("rfs", "valid", "higher"),
    "intent acc": ("intent_ok", "intent_valid", "higher"),
}
SUBSETS = ("all", "memory", "intent", "language")


def train_variant(name: str, workdir: Path, steps: int) -> dict:
    tcfg = get_train_config("synth-tiny").replace(name=f"synth-tiny-{name}", model_overrides=VARIANTS[name],
                                                  steps=steps, eval_sequences=0)
    summary = workdir / "train_summary.json"
    if summary.is_file() and json.loads(summary.read_text()).get("step") == steps:
        return json.loads(summary.read_text())
    t0 = time.perf_counter()
    out = trainer.train(tcfg, workdir, progress=False)
    out["train_wall_s"] = round(time.perf_counter() - t0, 1)
    summary.write_text(json.dumps(out, indent=2))
    return out


def predictions(workdir: Path) -> dict:
    """Per-frame predictions of the workdir's latest checkpoint on val (cached in eval_frames.npz)."""
    cache = workdir / "eval_frames.npz"
    if cache.is_file():
        with np.load(cache, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    b = checkpoint.load_for_eval(workdir)
    frames = evaluation.predict(b.params, b.model_cfg, b.data_dir, b.data_cfg, b.prompt_encoder,
                                ordering="vqa_first", intent_source="predicted")
    inv = {tid: cls + 1 for cls, tid in enumerate(b.model_cfg.tokens.intent_token_ids)}
    keep = {k: frames[k] for k in ("pred_xy", "rater_xy", "rater_scores", "past_states", "future_xy",
                                   "has_future", "intent", "probes", "probe_known")}
    keep["intent_pred"] = np.asarray([inv.get(int(t), -1) for t in frames["intent_pred_token"]])
    keep["sequence_id"] = np.asarray(frames["sequence_id"]).astype(str)
    keep["frame_name"] = np.asarray(frames["frame_name"]).astype(str)
    src = evaluation.pipeline.make_source(b.data_dir, b.data_cfg)
    keep["probe_names"] = np.asarray(src.probe_names, dtype=str)
    np.savez(cache, **keep)
    return keep


def per_frame(f: dict) -> dict:
    per = _frame_metrics(np.asarray(f["pred_xy"], np.float64), f, _speed(f), len(f["pred_xy"]))
    per["intent_valid"] = np.asarray(f["intent"]) > 0
    per["intent_ok"] = (np.asarray(f["intent_pred"]) == np.asarray(f["intent"])).astype(np.float64)
    return per


def _speed(f):
    return np.linalg.norm(np.asarray(f["past_states"], np.float64)[:, -1, 2:4], axis=-1)


def compare(frames: dict[str, dict]) -> dict:
    ref = frames["stream"]
    names = list(ref["frame_name"])
    per = {}
    for v, f in frames.items():
        if list(f["frame_name"]) != names:
            raise ValueError(f"variant {v} was evaluated on other frames than stream")
        per[v] = per_frame(f)
    probe_names = list(ref["probe_names"])
    # one resampler for every variant and subset: the differences are paired replicate by replicate
    rs = bootstrap.Resampler.make(ref["sequence_id"], None, replicates=bootstrap.DEFAULT_REPLICATES, seed=0)
    out = {}
    for subset in SUBSETS:
        if subset == "all":
            mask = np.ones(len(names), bool)
        elif subset in probe_names:
            mask = np.asarray(ref["probes"])[:, probe_names.index(subset)].astype(bool)
        else:
            continue
        rows = {}
        for label, (key, valid, better) in METRICS.items():
            m = mask & np.asarray(per["stream"][valid], bool)
            if not m.any():
                continue
            row = {"frames": int(m.sum()), "sequences": int(len(np.unique(ref["sequence_id"][m]))),
                   "better": better}
            for v in frames:
                row[v] = float(np.mean(per[v][key][m]))
                if v != "stream":
                    d = bootstrap.paired(rs, rs.mean(per[v][key], m), rs.mean(per["stream"][key], m))
                    row[f"{v} - stream"] = {"mean": d["value"], "ci95": [d["lo"], d["hi"]], "mde": d["mde"]}
            rows[label] = row
        out[subset] = rows
    return out


def format_results(res: dict, variants: list[str]) -> str:
    others = [v for v in variants if v != "stream"]
    head = f"{'subset':<9} {'metric':<15} {'N':>5} {'seqs':>4} " + " ".join(f"{v:>12}" for v in variants)
    head += "  " + "  ".join(f"{v + ' - stream [95% CI]':>34}" for v in others)
    lines = [head]
    for subset, rows in res.items():
        for label, r in rows.items():
            s = f"{subset:<9} {label:<15} {r['frames']:>5} {r['sequences']:>4} "
            s += " ".join(f"{r[v]:>12.3f}" for v in variants)
            for v in others:
                d = r[f"{v} - stream"]
                s += f"  {d['mean']:>+10.3f} [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}]".rjust(36)
            lines.append(s)
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", default="runs/memory-ablation")
    ap.add_argument("--stream-workdir", default=None, help="a finished main job to use as the stream variant")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--only", default="", help="comma list of variants to train/evaluate besides stream")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "memory_ablation.json"))
    a = ap.parse_args(argv)
    root = Path(a.workdir)
    variants = ["stream"] + [v for v in (a.only.split(",") if a.only else VARIANTS) if v != "stream"]
    frames, summaries = {}, {}
    for v in variants:
        wd = Path(a.stream_workdir) if (v == "stream" and a.stream_workdir) else root / v
        if not (v == "stream" and a.stream_workdir):
            summaries[v] = train_variant(v, wd, a.steps)
        print(f"[{v}] evaluating {wd} ...", flush=True)
        frames[v] = predictions(wd)
    res = compare(frames)
    table = format_results(res, variants)
    print(table)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": "python experiments/memory_ablation.py " + " ".join(argv or sys.argv[1:]),
                               "steps": a.steps, "results": res, "table": table,
                               "train": {k: {kk: vv for kk, vv in s.items() if kk != "eval"}
                                         for k, s in summaries.items()}}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
