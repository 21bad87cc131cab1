"""Where the synthetic generator spends its time: a cProfile of a few val sequences, split by stage.

    python experiments/generation_profile.py [--sequences 3] [--cameras FRONT ...] [--image-size 32x48]

Issue 14 asks for the default val split (480 sequences, 8 cameras) in at most 10 minutes of this machine; it
takes 10:00 after the exact speed-ups (docs/synthetic.md, "Split sizes and power"). This prints
the share of one sequence's time spent in each stage of ``generate_sequence`` (cumulative time of the stage's
entry function over the profiled total), so a speed-up can aim at the largest one. The stages do not nest in
one another, except that the rollouts of several stages all run ``planner.ego_step``, which is printed as a
share of its own. The first sequence is run unprofiled (imports, caches) and not counted.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mindvla_jax.data.synthetic.frames import generate_sequence  # noqa: E402
from mindvla_jax.data.synthetic.generate import ALL_CAMERAS, DEFAULT_FRAMES  # noqa: E402
from mindvla_jax.data.synthetic.render import CameraRig  # noqa: E402

# (label, module file, function): the stages of frames.generate_sequence
STAGES = (
    ("ray-cast rendering", "render.py", "render"),
    ("counterfactual option rollouts", "frames.py", "_counterfactual"),
    ("raters' candidate rollouts", "rating.py", "rated_alternatives"),
    ("alternative futures (fan-out ground truth)", "alternatives.py", "alternative_futures"),
    ("simulation of the logged world", "simulate.py", "simulate"),
    ("occlusion check", "frames.py", "_occluded"),
    ("JPEG encoding", "frames.py", "jpeg"),
)
SHARED = ("planner.ego_step (inside the rollouts above)", "planner.py", "ego_step")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequences", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cameras", nargs="+", default=list(ALL_CAMERAS))
    p.add_argument("--image-size", type=lambda t: tuple(int(v) for v in t.lower().split("x")), default=(32, 48))
    p.add_argument("--supersample", type=int, default=2)
    a = p.parse_args(argv)
    rig = CameraRig(a.cameras, a.image_size, a.supersample)
    frames = DEFAULT_FRAMES["val"]
    generate_sequence(a.seed, "val", 0, rig, frames)
    prof = cProfile.Profile()
    t0 = time.process_time()
    prof.enable()
    for i in range(1, a.sequences + 1):
        generate_sequence(a.seed, "val", i, rig, frames)
    prof.disable()
    cpu = (time.process_time() - t0) / a.sequences
    stats = pstats.Stats(prof).stats
    top = max(ct for (_, _, _, ct, _) in stats.values())          # the top-level call's cumulative time

    def cum(fname: str, func: str) -> float:
        return sum(ct for (f, _, fn), (_, _, _, ct, _) in stats.items() if f.endswith(fname) and fn == func)

    print(f"val sequences 1-{a.sequences} of seed {a.seed}, {frames} frames, {len(a.cameras)} cameras at "
          f"{a.image_size[0]}x{a.image_size[1]} x{a.supersample}: {cpu:.2f} CPU-s per sequence under the profiler "
          f"(profiled total {top:.1f} s)")
    shown = 0.0
    for label, fname, func in STAGES:
        share = cum(fname, func) / top
        shown += share
        print(f"  {label:<45} {100 * share:5.1f} %")
    print(f"  {'the rest (labels, probes, bookkeeping)':<45} {100 * (1 - shown):5.1f} %")
    print(f"  {SHARED[0]:<45} {100 * cum(SHARED[1], SHARED[2]) / top:5.1f} %")


if __name__ == "__main__":
    main()
