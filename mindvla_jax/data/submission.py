"""WOD-E2E challenge submissions: sharded binary ``E2EDChallengeSubmission`` protos packed in a tar.gz.

Each shard ``<name>.binproto-XXXXX-of-YYYYY`` is one serialized ``waymo.open_dataset.E2EDChallengeSubmission``
holding a slice of the predictions and the full submission metadata (DESIGN.md section 4). A prediction is the
frame's ``context.name`` and 20 (x, y) waypoints from t + 0.25 s to t + 5 s in the frame's ego frame.

The leaderboard scores a submission against every frame of the test split; a frame missing or predicted
twice is a broken submission that is only discovered after the upload. :func:`check_coverage` therefore runs
*before* anything is written (``mindvla submit``), and :func:`verify_submission` reads the written archive
back with the protos and compares it with what was meant to be written.

``num_model_parameters`` (:func:`parse_num_model_parameters`): the proto asks for "an integer followed by a
multiplier suffix, e.g. 2B"; the official tutorial and past entries also write decimals ("1.5M"). Accepted:
a plain integer (``"2130000000"`` or an int), or a number with an optional decimal part followed by K, M, B
or T, case-insensitive, spaces ignored (``"2B"``, ``"1.5M"``, ``"300k"``, ``"2 B"``). It is stored with an
upper-case suffix and no spaces. Rejected: words ("2 billion"), exponents ("2e9"), signs, a decimal without a
suffix ("1.5"). :func:`format_num_parameters` turns a parameter count into that form (``mindvla submit``'s
default, counted from the checkpoint).
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import re
import tarfile
from collections import Counter
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from mindvla_jax.data.protos import end_to_end_driving_submission_pb2 as sub_pb2
from mindvla_jax.data.schema import NUM_FUTURE

_PARAMS = re.compile(r"^(\d+(\.\d+)?[KMBT]|\d+)$")
_SUFFIXES = (("T", 10 ** 12), ("B", 10 ** 9), ("M", 10 ** 6), ("K", 10 ** 3))


class SubmissionError(ValueError):
    """A submission is incomplete or holds an invalid prediction."""


@dataclasses.dataclass(frozen=True)
class SubmissionInfo:
    """The metadata fields of ``E2EDChallengeSubmission``; the two marked required by the challenge are checked."""

    account_name: str
    unique_method_name: str
    uses_public_model_pretraining: bool
    num_model_parameters: str               # e.g. "2B", "1.5M", "300K", "2130000000" (module doc)
    authors: tuple[str, ...] = ()
    affiliation: str = ""
    description: str = ""
    method_link: str = ""
    public_model_names: tuple[str, ...] = ()

    def validate(self) -> None:
        if not self.account_name or not self.unique_method_name:
            raise SubmissionError("account_name and unique_method_name must be set")
        if not _PARAMS.match(self.num_model_parameters):
            raise SubmissionError(f"num_model_parameters={self.num_model_parameters!r} must be an integer or a "
                                  "number followed by K, M, B or T (e.g. '2B', '1.5M', '300K')")


def parse_num_model_parameters(value: str | int) -> str:
    """The canonical ``num_model_parameters`` string of ``value`` (formats: module doc); SubmissionError
    naming the accepted forms otherwise."""
    if isinstance(value, bool):
        raise SubmissionError(f"num_model_parameters={value!r} is not a number")
    if isinstance(value, int):
        if value < 0:
            raise SubmissionError(f"num_model_parameters={value} is negative")
        return str(value)
    text = "".join(str(value).split()).upper()
    if not _PARAMS.match(text):
        raise SubmissionError(f"num_model_parameters={value!r} must be an integer (e.g. '2130000000') or a number "
                              "followed by K, M, B or T (e.g. '2B', '1.5M', '300K')")
    return text


def format_num_parameters(count: int) -> str:
    """A parameter count in the submission's form, three significant digits: 2_127_532_032 -> "2.13B",
    150_000 -> "150K", 999 -> "999"."""
    count = int(count)
    for suffix, scale in _SUFFIXES:
        if count >= scale:
            text = f"{count / scale:.3g}"
            if "e" in text:          # >= 1000 T: write the integer
                return str(count)
            return f"{text}{suffix}"
    return str(count)


def check_coverage(expected: Sequence[str], predicted: Sequence[str]) -> None:
    """Every frame of ``expected`` (the split's frame names) predicted exactly once, and nothing else.

    Raises SubmissionError naming the first few duplicate, missing and unexpected frames and their counts; run
    it before writing, so that a broken submission is never written."""
    expected, predicted = [str(n) for n in expected], [str(n) for n in predicted]
    seen: Counter = Counter(predicted)
    dup = sorted(n for n, c in seen.items() if c > 1)
    exp = set(expected)
    dup_expected = sorted(n for n, c in Counter(expected).items() if c > 1)
    missing = sorted(exp - set(seen))
    extra = sorted(set(seen) - exp)
    problems = []
    show = lambda names: ", ".join(repr(n) for n in names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5
                                                                  else "")
    if dup_expected:
        problems.append(f"{len(dup_expected)} frame name(s) occur twice in the split itself: {show(dup_expected)}")
    if dup:
        problems.append(f"{len(dup)} frame(s) predicted more than once: {show(dup)}")
    if missing:
        problems.append(f"{len(missing)} of {len(exp)} frame(s) not predicted: {show(missing)}")
    if extra:
        problems.append(f"{len(extra)} predicted frame(s) not in the split: {show(extra)}")
    if problems:
        raise SubmissionError("submission does not cover the split exactly once: " + "; ".join(problems))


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


def verify_submission(path: str | os.PathLike, predictions: Mapping[str, np.ndarray], info: SubmissionInfo) -> dict:
    """Read the written archive back (:func:`read_submission`, the project's protos) and check it against what
    was meant to be written: the same metadata, the same frame set, [20, 2] finite trajectories equal to
    ``predictions`` as float32 (the proto's precision). Returns a summary (frames, shards, bytes)."""
    got, got_info = read_submission(path)
    if got_info != info:
        raise SubmissionError(f"{path}: the metadata read back differs from the one written ({got_info} != {info})")
    check_coverage(list(predictions), list(got))
    for name, xy in predictions.items():
        want = np.asarray(xy, np.float64).astype(np.float32)
        if not np.array_equal(got[name], want):
            raise SubmissionError(f"{path}: frame {name!r} reads back as a different trajectory (max |diff| "
                                  f"{float(np.max(np.abs(got[name] - want))):.3g} m)")
    with tarfile.open(path, "r:gz") as tar:
        shards = sum(1 for m in tar.getmembers() if m.isfile())
    return {"frames": len(got), "shards": shards, "bytes": os.path.getsize(path)}
