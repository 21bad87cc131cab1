"""Closed-loop driving in the procedural world (``mindvla drive``): the policy drives, the world reacts.

The paper evaluates open loop only (its limitation (i)): RFS scores logged futures, never the policy under
its own action distribution. The synthetic world is a simulator (road network, signals, signs, a driver model
for every other road user, a renderer), so here the loop is closed: the ego follows a policy's plans through a
tracking controller on the world's vehicle model, the others react, new frames are rendered from the new state.

This package is the simulator side and imports only the data and metrics layers; the model policy is composed
from above (:mod:`mindvla_jax.drive`), like evaluation composes the model with the data.

================  ============================================================================================
``control``       the tracking controller (pure pursuit + speed/position P-control) on the world's bicycle model
``loop``          scenarios (held-out val-cluster seeds), policies (expert, constant velocity), one rollout
``metrics``       per-scenario safety / progress / comfort metrics and the PDM-style score
``suite``         many scenarios x policies, the table with bootstrap intervals, JSON, timing
``figures``       the BEV strip (GIF + PNG) of a rollout and the failure snapshot
================  ============================================================================================

See ``docs/closed_loop.md`` for every metric and the score.
"""
