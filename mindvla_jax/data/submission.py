"""WOD-E2E challenge submissions: sharded binary ``E2EDChallengeSubmission`` protos packed in a tar.gz.

Each shard ``<name>.binproto-XXXXX-of-YYYYY`` is one serialized ``waymo.open_dataset.E2EDChallengeSubmission``
holding a slice of the predictions and the full submission metadata (DESIGN.md section 4). A prediction is the
frame's ``context.name`` and 20 (x, y) waypoints from t + 0.25 s to t + 5 s in the frame's ego frame.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import re
import tarfile
from pathlib import Path
from typing import Mapping

import numpy as np

from mindvla_jax.data.protos import end_to_end_driving_submission_pb2 as sub_pb2
from mindvla_jax.data.schema import NUM_FUTURE

_PARAMS = re.compile(r"^\d+[KMBT]$")


class SubmissionError(ValueError):
    """A submission is incomplete or holds an invalid prediction."""


@dataclasses.dataclass(frozen=True)
class SubmissionInfo:
    """The metadata fields of ``E2EDChallengeSubmission``; the two marked required by the challenge are checked."""

    account_name: str
    unique_method_name: str
    uses_public_model_pretraining: bool
    num_model_parameters: str               # integer + K/M/B/T, e.g. "2B"
    authors: tuple[str, ...] = ()
    affiliation: str = ""
    description: str = ""
    method_link: str = ""
    public_model_names: tuple[str, ...] = ()

    def validate(self) -> None:
        if not self.account_name or not self.unique_method_name:
            raise SubmissionError("account_name and unique_method_name must be set")
        if not _PARAMS.match(self.num_model_parameters):
            raise SubmissionError(f"num_model_parameters={self.num_model_parameters!r} must be an integer followed "
                                  "by K, M, B or T (e.g. '2B')")


def _check_prediction(name: str, xy) -> np.ndarray:
    a = np.asarray(xy, np.float64)
    if not name:
        raise SubmissionError("empty frame name")
    if a.shape != (NUM_FUTURE, 2):
        raise SubmissionError(f"frame {name!r}: trajectory shape {list(a.shape)}, expected [{NUM_FUTURE}, 2]")
    if not np.all(np.isfinite(a)):
        raise SubmissionError(f"frame {name!r}: trajectory contains NaN or infinite values")
    return a


def write_submission(path: str | os.PathLike, predictions: Mapping[str, np.ndarray], info: SubmissionInfo,
                     num_shards: int | None = None, max_per_shard: int = 10_000) -> list[str]:
    """Write ``{frame_name: [20, 2]}`` as a tar.gz of submission shards; returns the member names."""
    info.validate()
    names = sorted(predictions)
    if not names:
        raise SubmissionError("no predictions")
    checked = {n: _check_prediction(n, predictions[n]) for n in names}
    shards = num_shards or max(1, math.ceil(len(names) / max_per_shard))
    per = math.ceil(len(names) / shards)
    stem = Path(path).name.split(".")[0] or "submission"
    members = []
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tarfile.open(tmp, "w:gz") as tar:
        for s in range(shards):
            msg = sub_pb2.E2EDChallengeSubmission(
                submission_type=sub_pb2.E2EDChallengeSubmission.E2ED_SUBMISSION,
                account_name=info.account_name, unique_method_name=info.unique_method_name,
                authors=list(info.authors), affiliation=info.affiliation, description=info.description,
                method_link=info.method_link, uses_public_model_pretraining=info.uses_public_model_pretraining,
                num_model_parameters=info.num_model_parameters, public_model_names=list(info.public_model_names))
            for n in names[s * per:(s + 1) * per]:
                p = msg.predictions.add()
                p.frame_name = n
                p.trajectory.pos_x.extend(checked[n][:, 0].tolist())
                p.trajectory.pos_y.extend(checked[n][:, 1].tolist())
            data = msg.SerializeToString(deterministic=True)
            member = f"{stem}.binproto-{s:05d}-of-{shards:05d}"
            ti = tarfile.TarInfo(member)
            ti.size = len(data)
            tar.addfile(ti, io.BytesIO(data))
            members.append(member)
    os.replace(tmp, path)
    return members


def read_submission(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], SubmissionInfo]:
    """Read a submission tar.gz back: ({frame_name: float32 [20, 2]}, metadata). Checks consistency."""
    preds: dict[str, np.ndarray] = {}
    info = None
    with tarfile.open(path, "r:gz") as tar:
        for m in sorted(tar.getmembers(), key=lambda m: m.name):
            if not m.isfile():
                continue
            msg = sub_pb2.E2EDChallengeSubmission()
            msg.ParseFromString(tar.extractfile(m).read())
            where = f"{path}:{m.name}"
            if msg.submission_type != sub_pb2.E2EDChallengeSubmission.E2ED_SUBMISSION:
                raise SubmissionError(f"{where}: submission_type is not E2ED_SUBMISSION")
            shard_info = SubmissionInfo(
                account_name=msg.account_name, unique_method_name=msg.unique_method_name,
                uses_public_model_pretraining=msg.uses_public_model_pretraining,
                num_model_parameters=msg.num_model_parameters, authors=tuple(msg.authors),
                affiliation=msg.affiliation, description=msg.description, method_link=msg.method_link,
                public_model_names=tuple(msg.public_model_names))
            if info is not None and shard_info != info:
                raise SubmissionError(f"{where}: metadata differs from the other shards")
            info = shard_info
            for p in msg.predictions:
                if p.frame_name in preds:
                    raise SubmissionError(f"{where}: frame {p.frame_name!r} predicted twice")
                xy = np.stack([np.asarray(p.trajectory.pos_x, np.float32), np.asarray(p.trajectory.pos_y, np.float32)],
                              -1) if len(p.trajectory.pos_x) == len(p.trajectory.pos_y) else np.zeros((0,))
                _check_prediction(p.frame_name, xy)
                preds[p.frame_name] = xy
    if info is None:
        raise SubmissionError(f"{path}: no submission shards in the archive")
    return preds, info
