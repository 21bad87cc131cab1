"""Many scenarios x policies: the rollouts, their metrics, the table with 95 % intervals over scenarios, JSON.

Every policy drives the same held-out scenarios; the expert (the world's own driver) always drives first,
because each scenario's ego progress is measured against the expert's on it. Aggregates are means over
scenarios with 95 % percentile intervals from :mod:`mindvla_jax.metrics.bootstrap` (one "frame" per
scenario, so the resampling unit is the scenario), stratified by cluster when every cluster holds at least
two scenarios (a one-scenario stratum would contribute no variance) and unstratified otherwise. Paired
differences against the expert and, for a model, against constant velocity use the same replicate weights
(``bootstrap.paired``): the scenarios are shared, so their differences are paired.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from mindvla_jax.closedloop.loop import ExpertPolicy, Policy, Rollout, ScenarioSpec, run_scenario
from mindvla_jax.closedloop.metrics import SUMMARY, scenario_metrics
from mindvla_jax.data.synthetic.render import CameraRig
from mindvla_jax.metrics import bootstrap as B
from mindvla_jax.metrics.report import jsonable

EXPERT = ExpertPolicy.name
# Differences worth a paired interval: the score, progress and the safety rates.
PAIRED = ("score", "route_completion", "collided", "red_light_runs", "off_road_frac", "wrong_lane_m", "comfort")


def run_suite(specs: Sequence[ScenarioSpec], policies: Sequence[Policy], *, replan: int = 10,
              rig: CameraRig | None = None, progress: Callable[[str], None] | None = None):
    """Drive every scenario with the expert and every policy of ``policies``. Returns (rollouts
    {policy: [Rollout]}, metrics {policy: [dict]}), scenarios in ``specs`` order, the expert first."""
    names = [p.name for p in policies]
    if len(set(names)) != len(names):
        raise ValueError(f"closed loop: policy names must differ, got {names}")
    order = [p for p in policies if isinstance(p, ExpertPolicy)] or [ExpertPolicy()]
    order += [p for p in policies if not isinstance(p, ExpertPolicy)]
    rollouts: dict[str, list[Rollout]] = {p.name: [] for p in order}
    metrics: dict[str, list[dict]] = {p.name: [] for p in order}
    for i, spec in enumerate(specs):
        ref = None
        for p in order:
            r = run_scenario(spec, p, replan=replan, rig=rig if p.images else None)
            t0 = time.perf_counter()
            if ref is None:
                ref = scenario_metrics(r)["progress_m"]
            m = scenario_metrics(r, ref)
            m["seconds"]["metrics"] = round(time.perf_counter() - t0, 4)
            rollouts[p.name].append(r)
            metrics[p.name].append(m)
            if progress is not None:
                progress(f"[{i + 1}/{len(specs)}] {spec.name} ({spec.cluster}) {p.name}: score {m['score']:.3f}, "
                         f"route {m['route_completion']:.2f}, {_events(m)} ({r.seconds['total']:.1f} s)")
    return rollouts, metrics


def _events(m: dict) -> str:
    kinds = Counter(e["kind"] for e in m["events"])
    return ", ".join(f"{k} x{n}" for k, n in sorted(kinds.items())) or "no events"


def resampler(metrics: Sequence[dict], replicates: int, seed: int) -> B.Resampler:
    """One bootstrap over the scenarios (module docstring: stratified only where every cluster has two)."""
    names = [m["scenario"] for m in metrics]
    clusters = [m["cluster"] for m in metrics]
    stratify = min(Counter(clusters).values()) >= 2
    return B.Resampler.make(names, clusters if stratify else None, replicates=max(int(replicates), 1), seed=seed)


def aggregate(metrics: dict[str, list[dict]], *, replicates: int = B.DEFAULT_REPLICATES, seed: int = 0,
              models: Sequence[str] = ()) -> dict:
    """{"rows": {policy: {metric: interval}}, "differences": {policy: {"vs <ref>": {metric: paired}}},
    "bootstrap": {...}}. Every row is paired with the expert; each of ``models`` (learned planners) also
    with constant velocity, and every model after the first with the first."""
    ref_names = [m["scenario"] for m in metrics[EXPERT]]
    for name, ms in metrics.items():
        B.same_frames([m["scenario"] for m in ms], ref_names, f"closed-loop rows {name!r} and {EXPERT!r}")
    rs = resampler(metrics[EXPERT], replicates, seed)
    stats = {}
    for name, ms in metrics.items():
        vals = {k: np.asarray([m[k] for m in ms], np.float64) for k in SUMMARY}
        stats[name] = rs.means({k: (np.nan_to_num(v), np.isfinite(v)) for k, v in vals.items()})
    rows = {}
    for name, st in stats.items():
        row = {k: B.interval(*st[k]) if replicates > 0 else {"value": st[k][0]} for k in SUMMARY}
        ms = metrics[name]
        row["scenarios"] = len(ms)
        row["seconds_per_scenario"] = float(np.mean([m["seconds"]["total"] for m in ms]))
        rows[name] = row
    diffs: dict[str, dict] = {}
    models = [m for m in models if m in stats]
    for name in stats:
        refs = [EXPERT]
        if name in models:
            refs += [r for r in ("constant velocity", models[0]) if r in stats and r != name]
        for ref in refs:
            if name == ref:
                continue
            diffs.setdefault(name, {})[f"vs {ref}"] = {k: B.paired(rs, stats[name][k], stats[ref][k]) for k in PAIRED}
    if rs.num_sequences < 2:    # every replicate would hold the one scenario: a zero width nothing measured
        for part in [*rows.values(), *[d for by in diffs.values() for d in by.values()]]:
            for iv in part.values():
                if isinstance(iv, dict):
                    iv.update(lo=float("nan"), hi=float("nan"), half_width=float("nan"), se=float("nan"))
    boot = {"replicates": int(replicates), "seed": int(seed), "unit": "scenario", "num_scenarios": rs.num_sequences,
            "stratified_by_cluster": bool(len(set(rs.strata.tolist())) > 1)}
    return {"rows": rows, "differences": diffs, "bootstrap": boot}


_COLS = (("score", "score", 3), ("route_completion", "route", 2), ("collided", "coll", 2),
         ("red_light_runs", "red", 2), ("yield_violations", "yield", 2), ("off_road_frac", "offroad", 2),
         ("wrong_lane_m", "wrong m", 1), ("speeding_frac", "speed>", 2), ("comfort", "comfort", 2),
         ("max_abs_jerk", "jerk", 1), ("max_abs_lat_acc", "a_lat", 1))


def format_table(doc: dict) -> str:
    """The closed-loop table: one row per policy, each cell ``mean [lo, hi]`` over scenarios, then the paired
    differences."""
    def cell(iv: dict, digits: int) -> str:
        v = iv["value"]
        if not math.isfinite(v):
            return "-"
        if "lo" in iv and math.isfinite(iv.get("lo", float("nan"))):
            return f"{v:.{digits}f} [{iv['lo']:.{digits}f}, {iv['hi']:.{digits}f}]"
        return f"{v:.{digits}f}"

    rows = doc["rows"]
    head = ["policy", *[c[1] for c in _COLS], "s/scen"]
    table = [head]
    for name, row in rows.items():
        table.append([name, *[cell(row[k], d) for k, _, d in _COLS], f"{row['seconds_per_scenario']:.1f}"])
    widths = [max(len(r[i]) for r in table) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in table]
    n = doc["bootstrap"]["num_scenarios"]
    lines.insert(1, "-" * len(lines[0]))
    lines.append(f"(mean over {n} scenarios [95 % bootstrap interval over scenarios]; coll = share of scenarios "
                 "with a collision; red / yield = violations per scenario; offroad / speed> = share of time)")
    for name, by_ref in doc["differences"].items():
        for ref, d in by_ref.items():
            parts = [f"{k} {d[k]['value']:+.3f} [{d[k]['lo']:+.3f}, {d[k]['hi']:+.3f}]" for k in ("score",
                     "route_completion", "collided") if math.isfinite(d[k].get("lo", float("nan")))]
            if parts:
                lines.append(f"{name} {ref}: " + "; ".join(parts))
    return "\n".join(lines)


def write_results(out_dir, settings: dict, metrics: dict[str, list[dict]], doc: dict, table: str) -> Path:
    """``drive.json`` (settings, bootstrap, rows with intervals, paired differences, per-scenario metrics and
    events, time per scenario) and ``table.txt`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    full = {"drive": settings, **doc, "per_scenario": metrics}
    (out / "drive.json").write_text(json.dumps(jsonable(full), indent=1))
    (out / "table.txt").write_text(table + "\n")
    return out / "drive.json"


