"""The procedural driving world: the project's embedded default data set, written as real WOD-E2E shards.

Generated deterministically from a seed on a CPU (``mindvla data synth``, :func:`generate`), read by the same
reader as the real data. Each sequence is a drive of the ego through a procedural road network (straights,
curves, crossings and T junctions, 1 or 2 lanes per direction) with lead vehicles that brake, cars cutting in,
oncoming and cross traffic, signals, crossing pedestrians, construction closures and speed-limit zones whose
signs go out of view long before the zone ends. The ego is driven by a planner (IDM + pure pursuit) that obeys
all of it and takes the route's turn at each junction; eight pinhole cameras are rendered with numpy.

Modules, in pipeline order:

================  ============================================================================================
``road``          the route (lane-0 centreline), boxes and branch paths, speed zones, crosswalks, closures
``scenario``      scenario clusters: which world and road users one sequence gets
``agents``        vehicles and pedestrians
``planner``       the shared driver model (IDM + preview braking, pure pursuit, lane changes) and rollouts
``simulate``      the joint 20 Hz simulation and its world-state log; collision checks
``texture``       the ground raster (roads, markings, stop lines, crosswalks)
``objects``       the boxes of a frame (road users, signs, signal heads, barriers)
``render``        the camera rig, ray casting, navigation cue, visibility record, calibrations
``rating``        the three rated trajectories and the scoring rule
``labels``        templated QA, the MindLabel intent from the simulation's state, the closed language corpus
``alternatives``  futures under other MindLabel intents (the fan-out's ground truth)
``frames``        one sequence end to end: frames, probes, sidecar labels
``tokenizer``     the byte-level BPE tokenizer of the synthetic language
``report``        reference numbers (constant velocity, logged future)
``generate``      shards + sidecar + tokenizer + report of a split
================  ============================================================================================

See ``docs/synthetic.md`` for the rules (probes, rated trajectories, intent classes) and reference numbers.
"""

from mindvla_jax.data.synthetic.frames import generate_sequence
from mindvla_jax.data.synthetic.generate import generate, generate_dataset

__all__ = ["generate", "generate_dataset", "generate_sequence"]
