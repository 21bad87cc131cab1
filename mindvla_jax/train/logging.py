"""Run logging: a tqdm progress bar, ``<workdir>/metrics.jsonl`` and TensorBoard event files.

Only process 0 writes. ``metrics.jsonl`` holds one JSON object per logged step (``step`` = optimizer steps
completed, ``loss`` and every other scalar of the step's metrics, plus ``step_time_s`` and ``tokens_per_s``)
and evaluation records (``{"step", "eval": {...}}``). When the data source skips corrupt data
(``on_corrupt="skip"``), every logged step also carries ``skips``: the counts so far by reason and by shard
(:func:`mindvla_jax.data.skips.count_skips`), also written to TensorBoard (``skips/<reason>``), shown on the
bar, and printed as a line whenever they grow, so nothing is dropped without the run saying so. On resume
the lines of steps after the restored checkpoint are dropped first, so the file reads as one uninterrupted
run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax


def _scalar(v) -> float | None:
    f = float(v)
    return f if math.isfinite(f) else None


def truncate_jsonl(path: Path, last_step: int) -> None:
    """Drop records with ``step`` > last_step (steps a killed run logged after its last checkpoint)."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line torn by a kill
        if int(rec.get("step", 0)) <= last_step:
            keep.append(line)
    path.write_text("".join(k + "\n" for k in keep))


def read_jsonl(path: str | Path) -> list[dict]:
    path = Path(path)
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def skip_line(step: int, skips: dict) -> str:
    """One line for the log, e.g. ``step 20: skipped so far 3 (bad_jpeg 2, corrupt_record 1; 4 frames) in 2
    shard(s): a (2), b (1)``."""
    reasons = ", ".join(f"{r} {n}" for r, n in skips["by_reason"].items())
    shards = ", ".join(f"{Path(k).name} ({sum(v.values())})" for k, v in list(skips["by_shard"].items())[:5])
    more = f", ... {len(skips['by_shard']) - 5} more" if len(skips["by_shard"]) > 5 else ""
    return (f"step {step}: skipped so far {skips['total']} ({reasons}; {skips['frames']} frames) in "
            f"{len(skips['by_shard'])} shard(s): {shards}{more}")


class RunLogger:
    def __init__(self, workdir: str | Path, total_steps: int, start_step: int, tokens_per_step: int,
                 progress: bool = True):
        self.primary = jax.process_index() == 0
        self.workdir = Path(workdir)
        self.tokens_per_step = tokens_per_step
        self.bar = self.tb = self.jsonl = None
        self._skips_seen = 0
        if not self.primary:
            return
        self.workdir.mkdir(parents=True, exist_ok=True)
        path = self.workdir / "metrics.jsonl"
        truncate_jsonl(path, start_step)
        self.jsonl = path.open("a")
        from tensorboardX import SummaryWriter
        self.tb = SummaryWriter(str(self.workdir / "tb"))
        if progress:
            from tqdm import tqdm
            self.bar = tqdm(total=total_steps, initial=start_step, desc="train", dynamic_ncols=True)

    def step(self, step: int, metrics: dict, step_time: float | None, skips: dict | None = None) -> dict:
        """Record a logged step; returns the record. ``skips``: the source's skip counts so far, if any."""
        rec = {"step": int(step)}
        rec.update({k: _scalar(v) for k, v in sorted(metrics.items())})
        if step_time:
            rec["step_time_s"] = step_time
            if self.tokens_per_step:  # none for a planner without a backbone (the ego-only MLP)
                rec["tokens_per_s"] = self.tokens_per_step / step_time
        if skips is not None:
            rec["skips"] = skips
        if not self.primary:
            return rec
        self.jsonl.write(json.dumps(rec) + "\n")
        self.jsonl.flush()
        for k, v in rec.items():
            if k not in ("step", "skips") and v is not None:
                self.tb.add_scalar(f"train/{k}", v, step)
        if skips is not None:
            self.tb.add_scalar("skips/total", skips["total"], step)
            for reason, n in skips["by_reason"].items():
                self.tb.add_scalar(f"skips/{reason}", n, step)
            if skips["total"] > self._skips_seen:
                self._skips_seen = skips["total"]
                self.message(skip_line(step, skips))
        if self.bar is not None:
            post = {"loss": f"{rec['loss']:.4f}" if rec.get("loss") is not None else "nan"}
            if rec.get("lr") is not None:
                post["lr"] = f"{rec['lr']:.2e}"
            if step_time:
                post["step"] = f"{step_time:.3f}s"
                if "tokens_per_s" in rec:
                    post["tok/s"] = f"{rec['tokens_per_s']:.0f}"
            if skips and skips["total"]:
                post["skipped"] = skips["total"]
            self.bar.set_postfix(post, refresh=False)
        return rec

    def advance(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def eval(self, step: int, results: dict) -> None:
        if not self.primary:
            return
        self.jsonl.write(json.dumps({"step": int(step), "eval": results}) + "\n")
        self.jsonl.flush()
        for name, row in results.items():
            for k, v in (row.items() if isinstance(row, dict) else ()):
                if isinstance(v, (int, float)) and v is not None and not isinstance(v, bool):
                    self.tb.add_scalar(f"eval/{name}/{k}", v, step)

    def message(self, text: str) -> None:
        if not self.primary:
            return
        if self.bar is not None:
            self.bar.write(text)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.tb is not None:
            self.tb.close()
        if self.jsonl is not None:
            self.jsonl.close()
