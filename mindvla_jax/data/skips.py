"""What a read under ``on_corrupt="skip"`` left out, and why: one :class:`Skip` per dropped record, frame or sequence.

Every layer that can drop data under the skip policy (the TFRecord framing, frame decoding, JPEG decoding,
pose stitching of a whole sequence) appends a :class:`Skip`; :func:`count_skips` folds them into the counts by
reason and by shard that ``mindvla data stats``, the training log and ``train_summary.json`` print. Nothing is
dropped without a reason: under ``on_corrupt="raise"`` the same failures raise with the same message.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from typing import Iterable

# The reasons, from the byte level up.
CORRUPT_RECORD = "corrupt_record"                # TFRecord framing or CRC damaged
INVALID_FRAME = "invalid_frame"                  # the E2EDFrame proto parses badly or fails validation
BAD_JPEG = "bad_jpeg"                            # a camera image does not decode
INCONSISTENT_SEQUENCE = "inconsistent_sequence"  # a sequence's frames cannot be stitched into one pose chain
POSE_MISMATCH = "pose_mismatch"                  # Frame.pose disagrees with the stitched poses
REASONS = (CORRUPT_RECORD, INVALID_FRAME, BAD_JPEG, INCONSISTENT_SEQUENCE, POSE_MISMATCH)


@dataclasses.dataclass(frozen=True)
class Skip:
    """One dropped unit: ``shard`` (file path), ``reason`` (one of ``REASONS``), ``source`` (``"shard:offset"`` or
    ``"sequence <id>"``), ``message`` (the error that would have been raised) and ``frames`` (how many frames it
    removed; a skipped sequence removes all of its frames)."""

    shard: str
    reason: str
    source: str
    message: str
    frames: int = 1

    def __post_init__(self):
        if self.reason not in REASONS:
            raise ValueError(f"skip reason {self.reason!r} is not one of {REASONS}")


def count_skips(skips: Iterable[Skip]) -> dict:
    """``{"total": n, "frames": f, "by_reason": {reason: n}, "by_shard": {shard: {reason: n}}}`` (JSON-ready)."""
    skips = list(skips)
    by_shard: dict[str, Counter] = {}
    for s in skips:
        by_shard.setdefault(s.shard, Counter())[s.reason] += 1
    return {"total": len(skips), "frames": sum(s.frames for s in skips),
            "by_reason": dict(sorted(Counter(s.reason for s in skips).items())),
            "by_shard": {k: dict(sorted(v.items())) for k, v in sorted(by_shard.items())}}
