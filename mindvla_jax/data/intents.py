"""The two intent vocabularies that one checkpoint serves (issue 15; paper: "Intent-CFG", appendix "Action
Dreaming").

* ``wod``: WOD-E2E's 3-class ego intent (``EgoIntent``: GO_STRAIGHT, GO_LEFT, GO_RIGHT). It is the deployed
  path: the answer's first token is this intent, learned by next-token prediction from WOD's label, and it
  steers the action head through classifier-free guidance.
* ``mindlabel``: the paper's 20-class MindLabel vocabulary. The paper lists 15 of its classes in its val/test
  intent table (accelerating ... u_turn) and names reversing and parking in its fan-out figure; the project
  completes the 20 with the two curve classes, creeping and pulling over (parking at the kerb). In the
  synthetic world the labels come from the simulation's own state (what the driver model is doing and why),
  not from trajectory geometry alone; on real data without such labels the trajectory-derived labeller
  stands in.

The class index of a name is its position in the tuple; the unconditional row of the intent embedding comes
after every class of both vocabularies. These tuples are public: changing an order changes what a
checkpoint's embedding rows mean.
"""

from __future__ import annotations

WOD_INTENTS = ("straight", "left", "right")
MINDLABEL_INTENTS = (
    "cruising", "accelerating", "decelerating", "stopping", "waiting", "starting", "following", "yielding",
    "braking", "avoiding_obstacle", "lane_change_left", "lane_change_right", "turning_left", "turning_right",
    "u_turn", "curve_left", "curve_right", "creeping", "pulling_over", "reversing",
)
VOCABULARIES = {"wod": WOD_INTENTS, "mindlabel": MINDLABEL_INTENTS}


def intent_index(vocabulary: str, name: str) -> int:
    """Class index of ``name`` in ``vocabulary`` ('wod' or 'mindlabel'); a clear error for an unknown one."""
    if vocabulary not in VOCABULARIES:
        raise ValueError(f"unknown intent vocabulary {vocabulary!r}; choose one of {sorted(VOCABULARIES)}")
    classes = VOCABULARIES[vocabulary]
    if name not in classes:
        raise ValueError(f"{name!r} is not a {vocabulary} intent; choose one of {list(classes)}")
    return classes.index(name)
