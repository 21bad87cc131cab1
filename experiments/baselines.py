"""What does the VLA add over its baselines? Paired differences on the same val frames, with 95 % intervals.

Streams each work directory's latest checkpoint over the validation split exactly as ``mindvla eval`` does,
under its default ordering (``vqa_first`` with predicted intent for the model, ``action_only`` for a VA run
and for the ego-only planner; ``--ref-ordering`` overrides the reference's), keeps the per-frame predictions
(``<cache>/<name>.npz``), and reports every run against the reference as ``run - reference`` on the same
frames: GT ADE 3 / 5 s over the frames with a logged future, RFS over the rated frames (frame mean). The
intervals come from :mod:`mindvla_jax.metrics.bootstrap`, resampling whole sequences (not stratified by
cluster: in the synthetic val split every cluster is one sequence, so a stratified bootstrap would have no
variance). One training seed per run: the interval covers evaluation sampling, not run-to-run noise.

    python experiments/baselines.py --ref runs/synth-tiny --run runs/synth-tiny-ego [--run runs/synth-tiny-va]
                                    [--cache runs/baselines-cache] [--ref-ordering action_only]
    python experiments/baselines.py --ref runs/synth-tiny --run runs/synth-tiny:action_only   # one model, two orderings

``--run DIR:ORDERING`` evaluates that run under that ordering instead of its default.

Meant to be replaced by ``mindvla compare`` (issue 14) once that reads per-frame outputs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mindvla_jax import evaluation  # noqa: E402
from mindvla_jax.metrics import bootstrap  # noqa: E402
from mindvla_jax.metrics.report import _frame_metrics, _init_speed  # noqa: E402
from mindvla_jax.train import checkpoint  # noqa: E402

METRICS = {"GT ADE 3 s (m)": ("gt_ade_3s", "gt_valid"), "GT ADE 5 s (m)": ("gt_ade_5s", "gt_valid"),
           "RFS (frame mean)": ("rfs", "valid")}
KEEP = ("pred_xy", "rater_xy", "rater_scores", "past_states", "future_xy", "has_future")


def predictions(workdir: Path, cache: Path, ordering: str | None) -> tuple[dict, dict]:
    """(per-frame arrays, eval settings) of the workdir's latest checkpoint on val, cached in ``cache``."""
    b = checkpoint.load_for_eval(workdir)
    trained = tuple(b.train_cfg.orderings)
    settings = evaluation.resolve_settings(b.model_cfg, ordering, trained_orderings=trained)
    settings["model_row"] = evaluation.model_row_name(b.model_cfg, trained)
    settings["step"] = int(b.step)
    path = cache / f"{workdir.resolve().name}-{b.step}-{settings['ordering']}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}, settings
    frames = evaluation.predict(b.params, b.model_cfg, b.data_dir, b.data_cfg, b.prompt_encoder,
                                ordering=settings["ordering"], trained_orderings=trained)
    keep = {k: frames[k] for k in KEEP}
    keep["sequence_id"] = np.asarray(frames["sequence_id"]).astype(str)
    keep["frame_name"] = np.asarray(frames["frame_name"]).astype(str)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, **keep)
    return keep, settings


def per_frame(f: dict) -> dict:
    b = len(f["pred_xy"])
    return _frame_metrics(np.asarray(f["pred_xy"], np.float64), f, _init_speed(f, b), b)


def compare(ref: dict, runs: dict[str, dict]) -> dict:
    res = bootstrap.Resampler.make(ref["sequence_id"])
    per_ref = per_frame(ref)
    out = {}
    for name, f in runs.items():
        bootstrap.same_frames(ref["frame_name"], f["frame_name"], f"{name} and the reference")
        per = per_frame(f)
        rows = {}
        for label, (key, valid) in METRICS.items():
            m = np.asarray(per_ref[valid], bool)
            a, r = res.mean(per[key], m), res.mean(per_ref[key], m)
            rows[label] = {"frames": int(m.sum()), "run": a[0], "reference": r[0],
                           "run - reference": bootstrap.paired(res, a, r)}
        out[name] = rows
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", required=True, help="the model's work directory (the reference)")
    ap.add_argument("--run", action="append", required=True, help="a baseline's work directory (repeatable)")
    ap.add_argument("--ref-ordering", default=None, help="the reference's ordering (default: its default)")
    ap.add_argument("--cache", default="runs/baselines-cache")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    a = ap.parse_args(argv)
    cache = Path(a.cache)
    ref, ref_settings = predictions(Path(a.ref), cache, a.ref_ordering)
    runs, settings = {}, {"reference": ref_settings}
    for spec in a.run:
        wd, _, ordering = spec.partition(":")
        f, s = predictions(Path(wd), cache, ordering or None)
        name = f"{s['model_row']} ({Path(wd).name}, {s['ordering']})"
        runs[name], settings[name] = f, s
    results = compare(ref, runs)
    n_seq = len(np.unique(ref["sequence_id"]))
    print(f"reference: {ref_settings['model_row']} {a.ref} step {ref_settings['step']}, {ref_settings['ordering']}"
          f" / intent {ref_settings['intent_source']}; {len(ref['frame_name'])} frames, {n_seq} sequences")
    for name, rows in results.items():
        print(f"{name}:")
        for label, r in rows.items():
            d = r["run - reference"]
            print(f"  {label:<18} N={r['frames']:>5}  run {r['run']:.3f}  reference {r['reference']:.3f}  "
                  f"run - reference {d['value']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]  (MDE {d['mde']:.3f})")
    if a.out:
        Path(a.out).write_text(json.dumps({"command": "python experiments/baselines.py " + " ".join(
            argv or sys.argv[1:]), "settings": settings, "results": results}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
