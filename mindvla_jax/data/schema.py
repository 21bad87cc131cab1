"""The in-memory form of one WOD-E2E frame, shared by the reader, the writer and the synthetic world.

``DrivingFrame`` is what the TFRecord writer serialises into an ``E2EDFrame`` and what the reader decodes
back (before resizing and tokenisation). ``SAMPLE_FIELDS`` is the contract between the data pipeline and the
model: every training/eval example is a dict of numpy arrays with these keys, and a window of W consecutive
frames stacks each field along a new leading axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# WOD camera names (CameraName enum) in the fixed order the model sees them.
CAMERA_NAMES = {"FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5,
                "REAR_LEFT": 6, "REAR": 7, "REAR_RIGHT": 8}
# EgoIntent.Intent
INTENT_NAMES = {0: "UNKNOWN", 1: "GO_STRAIGHT", 2: "GO_LEFT", 3: "GO_RIGHT"}
NUM_PAST = 16      # (-4 s, 0] at 4 Hz
NUM_FUTURE = 20    # (0, 5 s] at 4 Hz
STATE_HZ = 4.0
NUM_RATERS = 3


@dataclass
class CameraCalibration:
    name: int
    intrinsic: np.ndarray          # [9] f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3
    extrinsic: np.ndarray          # [4, 4] camera -> vehicle, row-major
    width: int
    height: int


@dataclass
class DrivingFrame:
    """One E2EDFrame. Positions are metres in the frame's own ego frame (x forward, y left, origin at t=0)."""

    name: str                                   # "<sequence id>-<frame index>"
    timestamp_micros: int
    images: dict[int, bytes]                    # camera name -> JPEG bytes
    calibrations: list[CameraCalibration]
    past_states: np.ndarray                     # [16, 6] x, y, vx, vy, ax, ay; the last row is t = 0
    future_states: np.ndarray | None            # [20, 2] x, y; None on test frames
    intent: int                                 # EgoIntent.Intent
    preference_trajectories: list[tuple[np.ndarray, float]] = field(default_factory=list)  # ([20, 2], score)
    pose: np.ndarray | None = None              # optional [4, 4] vehicle -> world (Frame.pose), if known
    future_vel: np.ndarray | None = None        # optional [20, 2] vx, vy of the future (the official WOD-E2E
                                                # release logs positions only; the synthetic world writes them)

    @property
    def sequence_id(self) -> str:
        return self.name.rsplit("-", 1)[0]

    @property
    def frame_index(self) -> int:
        return int(self.name.rsplit("-", 1)[1])


# key: (dtype, shape with symbolic sizes) -- per frame; windows add a leading W axis, batches a leading B axis.
SAMPLE_FIELDS = {
    "images": ("uint8", ("V", "H", "W", 3)),       # chosen cameras in CAMERA order, resized
    "past_states": ("float32", (NUM_PAST, 6)),
    "future_xy": ("float32", (NUM_FUTURE, 2)),     # zeros where has_future is False
    "has_future": ("bool", ()),
    "future_vel": ("float32", (NUM_FUTURE, 2)),    # logged future vx, vy (ego frame); zeros where has_future_vel
    "has_future_vel": ("bool", ()),                # is False (no logged velocities: finite differences instead)
    "intent": ("int32", ()),                       # EgoIntent (0 unknown, 1 straight, 2 left, 3 right)
    "rater_xy": ("float32", (NUM_RATERS, NUM_FUTURE, 2)),
    "rater_scores": ("float32", (NUM_RATERS,)),    # -1 = no rating (padding)
    "question_ids": ("int32", ("Lq",)),
    "question_mask": ("bool", ("Lq",)),
    "answer_ids": ("int32", ("La",)),              # answer_start, answer tokens..., eos, then padding
    "answer_mask": ("bool", ("La",)),
    "pose": ("float32", (3,)),                     # x, y, yaw of this frame in the sequence's global frame
    "time": ("float32", ()),                       # seconds since the sequence start
    "valid": ("bool", ()),                         # False for padding frames of a short window
    "intrinsics": ("float32", ("V", 9)),           # f_u, f_v, c_u, c_v (rescaled to the resized image), k1..k3
    "extrinsics": ("float32", ("V", 4, 4)),        # camera -> vehicle
    "frame_index": ("int32", ()),                  # from context.name "<sequence id>-<frame index>"
    "intent20": ("int32", ()),                     # extended 20-class intent from the label sidecar, -1 if none
}

# Per-frame metadata carried next to SAMPLE_FIELDS for evaluation and reporting; not model inputs (strings
# cannot enter jit). ``P`` is the number of probe names of the data source (sorted union over its labels).
META_FIELDS = {
    "frame_name": ("str", ()),                     # context.name; "" for padding frames
    "sequence_id": ("str", ()),
    "cluster": ("str", ()),                        # scenario cluster from the label sidecar, "" if none
    "question": ("str", ()),
    "answer": ("str", ()),
    "probes": ("bool", ("P",)),                    # probe flags from the label sidecar
    "probe_known": ("bool", ("P",)),               # whether the frame's labels set that probe
}
