"""WOD-E2E frames: ``DrivingFrame`` <-> serialized ``waymo.open_dataset.E2EDFrame`` <-> numpy sample.

The same code reads the real WOD-E2E shards and the shards this project writes (the synthetic world calls
:func:`write_shard`). Layout of one record (DESIGN.md section 4): ``frame`` (context.name, calibrations,
timestamp, one JPEG per camera, optionally ``pose``), ``past_states`` (16 x [x, y, vx, vy, ax, ay] over
(-4 s, 0] at 4 Hz), ``future_states`` (20 x [x, y] over (0, 5 s], absent on test frames; optionally with 20
[vx, vy], which the official release leaves empty and the synthetic world fills), ``intent`` and up to three
``preference_trajectories`` (20 x [x, y] + a score in [0, 10], -1 meaning "no rating").

Every form of the release is read: unrated frames whose ``preference_trajectories`` are score-only
placeholders (``preference_score = -1`` and no positions, as the official proto comment and tutorial describe)
or absent -- a placeholder means "no rating" and is left out of ``DrivingFrame.preference_trajectories``;
test frames whose ``future_states`` is absent or empty; repeated scalars packed or unpacked; no ``Frame.pose``.
:func:`frame_to_proto` writes a placeholder for a ``(None, -1.0)`` entry, so tests can build such shards.

**Layouts** (:func:`split_shards`): ``ROOT/<split>/`` directories, or the official flat layout where every
split's shards lie in one folder and the split is the file-name prefix (``training_*.tfrecord-*``,
``val_*`` / ``validation_*``, ``test_*``). A folder whose shards belong to several splits is never read as one
data set: :func:`shard_paths` refuses it and names the prefixes it found.

Decoding validates everything the model relies on -- required fields present, state arrays of the right
length, finite numbers, known camera names, JPEG payloads -- and raises :class:`FrameFormatError` naming the
source (``"<shard>:<byte offset>"``) and the field. Repeated scalars are accepted packed or unpacked (the
protobuf runtime handles both wire encodings).
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
from google.protobuf.message import DecodeError

from mindvla_jax.data.protos import end_to_end_driving_data_pb2 as e2e_pb2
from mindvla_jax.data.schema import (CAMERA_NAMES, INTENT_NAMES, NUM_FUTURE, NUM_PAST, NUM_RATERS, CameraCalibration,
                                     DrivingFrame)
from mindvla_jax.data.tfrecord import ReadStats, TFRecordWriter, _check_policy, iter_tfrecord

_STATE_FIELDS = ("pos_x", "pos_y", "vel_x", "vel_y", "accel_x", "accel_y")
_CAMERA_IDS = frozenset(CAMERA_NAMES.values())
_CAMERA_BY_ID = {v: k for k, v in CAMERA_NAMES.items()}


class FrameFormatError(ValueError):
    """A frame is missing a required field or holds a value of the wrong shape, range or kind."""

    def __init__(self, source: str, field: str, msg: str):
        self.source, self.field, self.msg = source, field, msg
        super().__init__(f"{source}: field `{field}`: {msg}")

    def __reduce__(self):  # picklable with its fields, so it crosses from a grain worker process unchanged
        return type(self), (self.source, self.field, self.msg)


def parse_frame_name(name: str, source: str = "<frame>") -> tuple[str, int]:
    """``"<sequence id>-<frame index>"`` -> (sequence id, frame index)."""
    seq, sep, idx = name.rpartition("-")
    if not sep or not seq or not idx.isdigit():
        raise FrameFormatError(source, "frame.context.name",
                               f"{name!r} is not of the form '<sequence id>-<frame index>'")
    return seq, int(idx)


# ----------------------------------------------------------------------------------------------------- encode


def _finite(source: str, field: str, a: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise FrameFormatError(source, field, "contains NaN or infinite values")
    return a


def _shaped(source: str, field: str, value, shape: tuple[int, ...]) -> np.ndarray:
    if value is None:
        raise FrameFormatError(source, field, f"missing (expected shape {list(shape)})")
    a = np.asarray(value, np.float64)
    if a.shape != shape:
        raise FrameFormatError(source, field, f"shape {list(a.shape)}, expected {list(shape)}")
    return _finite(source, field, a)


def _set_xy(states, xy: np.ndarray) -> None:
    states.pos_x.extend(xy[:, 0].tolist())
    states.pos_y.extend(xy[:, 1].tolist())


def frame_to_proto(frame: DrivingFrame) -> e2e_pb2.E2EDFrame:
    """Validate a :class:`DrivingFrame` and build its ``E2EDFrame`` message."""
    src = f"frame {frame.name!r}"
    parse_frame_name(frame.name, src)
    msg = e2e_pb2.E2EDFrame()
    f = msg.frame
    f.context.name = frame.name
    f.timestamp_micros = int(frame.timestamp_micros)
    for cal in frame.calibrations:
        if int(cal.name) not in _CAMERA_IDS:
            raise FrameFormatError(src, "calibrations.name", f"unknown camera {cal.name}")
        c = f.context.camera_calibrations.add()
        c.name = int(cal.name)
        c.intrinsic.extend(_shaped(src, f"calibrations[{cal.name}].intrinsic", cal.intrinsic, (9,)).tolist())
        c.extrinsic.transform.extend(
            _shaped(src, f"calibrations[{cal.name}].extrinsic", cal.extrinsic, (4, 4)).reshape(-1).tolist())
        c.width, c.height = int(cal.width), int(cal.height)
    for cam in sorted(frame.images):
        if int(cam) not in _CAMERA_IDS:
            raise FrameFormatError(src, "images", f"unknown camera {cam}")
        img = f.images.add()
        img.name = int(cam)
        img.image = bytes(frame.images[cam])
    if frame.pose is not None:
        f.pose.transform.extend(_shaped(src, "pose", frame.pose, (4, 4)).reshape(-1).tolist())
    past = _shaped(src, "past_states", frame.past_states, (NUM_PAST, 6))
    for k, name in enumerate(_STATE_FIELDS):
        getattr(msg.past_states, name).extend(past[:, k].tolist())
    if frame.future_states is not None:
        _set_xy(msg.future_states, _shaped(src, "future_states", frame.future_states, (NUM_FUTURE, 2)))
        if frame.future_vel is not None:
            vel = _shaped(src, "future_vel", frame.future_vel, (NUM_FUTURE, 2))
            msg.future_states.vel_x.extend(vel[:, 0].tolist())
            msg.future_states.vel_y.extend(vel[:, 1].tolist())
    elif frame.future_vel is not None:
        raise FrameFormatError(src, "future_vel", "set on a frame without future_states")
    if int(frame.intent) not in INTENT_NAMES:
        raise FrameFormatError(src, "intent", f"{frame.intent} is not an EgoIntent.Intent {sorted(INTENT_NAMES)}")
    msg.intent = int(frame.intent)
    if len(frame.preference_trajectories) > NUM_RATERS:
        raise FrameFormatError(src, "preference_trajectories",
                               f"{len(frame.preference_trajectories)} trajectories, at most {NUM_RATERS}")
    for r, (xy, score) in enumerate(frame.preference_trajectories):
        t = msg.preference_trajectories.add()
        if xy is None:  # the release's score-only placeholder of an unrated frame
            if float(score) != -1.0:
                raise FrameFormatError(src, f"preference_trajectories[{r}]",
                                       f"a trajectory without points must have score -1, got {score}")
        else:
            _set_xy(t, _shaped(src, f"preference_trajectories[{r}]", xy, (NUM_FUTURE, 2)))
        t.preference_score = _check_score(src, r, float(score))
    return msg


def _check_score(source: str, r: int, score: float) -> float:
    if not (score == -1.0 or 0.0 <= score <= 10.0):
        raise FrameFormatError(source, f"preference_trajectories[{r}].preference_score",
                               f"{score} is neither in [0, 10] nor -1 (no rating)")
    return score


def encode_frame(frame: DrivingFrame) -> bytes:
    """Serialize a :class:`DrivingFrame` as an ``E2EDFrame`` (repeated floats packed, as upstream)."""
    return frame_to_proto(frame).SerializeToString(deterministic=True)


# ----------------------------------------------------------------------------------------------------- decode


def _required(source: str, msg, field: str, path: str):
    if not msg.HasField(field):
        raise FrameFormatError(source, path, "missing")
    return getattr(msg, field)


def _array(source: str, path: str, values, n: int) -> np.ndarray:
    a = np.asarray(values, np.float32)
    if a.shape != (n,):
        raise FrameFormatError(source, path, f"has {a.size} values, expected {n}")
    return _finite(source, path, a)


def _xy(source: str, path: str, states, n: int) -> np.ndarray:
    return np.stack([_array(source, f"{path}.pos_x", states.pos_x, n),
                     _array(source, f"{path}.pos_y", states.pos_y, n)], -1)


def decode_frame(data: bytes, source: str = "<bytes>") -> DrivingFrame:
    """Parse and validate one serialized ``E2EDFrame``; ``source`` (e.g. ``"shard:offset"``) goes into errors."""
    msg = e2e_pb2.E2EDFrame()
    try:
        msg.ParseFromString(data)
    except DecodeError as e:
        raise FrameFormatError(source, "E2EDFrame", f"not a valid serialized E2EDFrame ({e})") from None
    f = _required(source, msg, "frame", "frame")
    ctx = _required(source, f, "context", "frame.context")
    name = _required(source, ctx, "name", "frame.context.name")
    parse_frame_name(name, source)
    timestamp = _required(source, f, "timestamp_micros", "frame.timestamp_micros")

    images: dict[int, bytes] = {}
    for k, img in enumerate(f.images):
        cam = _required(source, img, "name", f"frame.images[{k}].name")
        if cam not in _CAMERA_IDS:
            raise FrameFormatError(source, f"frame.images[{k}].name", f"unknown camera {cam}")
        if cam in images:
            raise FrameFormatError(source, f"frame.images[{k}].name", f"camera {_CAMERA_BY_ID[cam]} appears twice")
        jpeg = _required(source, img, "image", f"frame.images[{k}].image")
        if not jpeg.startswith(b"\xff\xd8"):
            raise FrameFormatError(source, f"frame.images[{k}].image", "is not a JPEG (no SOI marker)")
        images[cam] = jpeg

    calibrations = []
    for k, c in enumerate(ctx.camera_calibrations):
        p = f"frame.context.camera_calibrations[{k}]"
        cam = _required(source, c, "name", f"{p}.name")
        if cam not in _CAMERA_IDS:
            raise FrameFormatError(source, f"{p}.name", f"unknown camera {cam}")
        intrinsic = np.asarray(c.intrinsic, np.float64)
        if intrinsic.shape != (9,):
            raise FrameFormatError(source, f"{p}.intrinsic", f"has {intrinsic.size} values, expected 9")
        ext = _required(source, c, "extrinsic", f"{p}.extrinsic")
        extrinsic = np.asarray(ext.transform, np.float64)
        if extrinsic.shape != (16,):
            raise FrameFormatError(source, f"{p}.extrinsic.transform", f"has {extrinsic.size} values, expected 16")
        width = _required(source, c, "width", f"{p}.width")
        height = _required(source, c, "height", f"{p}.height")
        if width <= 0 or height <= 0:
            raise FrameFormatError(source, f"{p}.width", f"image size {width}x{height} must be positive")
        calibrations.append(CameraCalibration(int(cam), _finite(source, f"{p}.intrinsic", intrinsic),
                                              _finite(source, f"{p}.extrinsic", extrinsic.reshape(4, 4)),
                                              int(width), int(height)))

    pose = None
    if f.HasField("pose"):
        pose = np.asarray(f.pose.transform, np.float64)
        if pose.shape != (16,):
            raise FrameFormatError(source, "frame.pose.transform", f"has {pose.size} values, expected 16")
        pose = _finite(source, "frame.pose", pose.reshape(4, 4))

    past_msg = _required(source, msg, "past_states", "past_states")
    past = np.stack([_array(source, f"past_states.{n}", getattr(past_msg, n), NUM_PAST) for n in _STATE_FIELDS], -1)
    future = future_vel = None
    # Test frames carry no future: the field absent, or present with no points (both read as "no future").
    if msg.HasField("future_states") and (len(msg.future_states.pos_x) or len(msg.future_states.pos_y)
                                          or len(msg.future_states.vel_x) or len(msg.future_states.vel_y)):
        fs = msg.future_states
        future = _xy(source, "future_states", fs, NUM_FUTURE)
        if len(fs.vel_x) or len(fs.vel_y):  # the official release has none; a partial set is malformed
            future_vel = np.stack([_array(source, "future_states.vel_x", fs.vel_x, NUM_FUTURE),
                                   _array(source, "future_states.vel_y", fs.vel_y, NUM_FUTURE)], -1)
    if not msg.HasField("intent"):
        raise FrameFormatError(source, "intent", "missing (or not a valid EgoIntent.Intent value)")

    prefs = []
    for r, t in enumerate(msg.preference_trajectories):
        p = f"preference_trajectories[{r}]"
        if r >= NUM_RATERS:
            raise FrameFormatError(source, "preference_trajectories",
                                   f"{len(msg.preference_trajectories)} trajectories, at most {NUM_RATERS}")
        score = float(t.preference_score) if t.HasField("preference_score") else None
        if not len(t.pos_x) and not len(t.pos_y):
            # The release's placeholder on unrated frames: a score of -1 (or none) and no positions. It says
            # "no rating", so it is left out; a real score with no trajectory to go with it is malformed.
            if score is None or score == -1.0:
                continue
            raise FrameFormatError(source, f"{p}.pos_x", f"has no points but a rating of {score}")
        if score is None:
            raise FrameFormatError(source, f"{p}.preference_score", "missing")
        prefs.append((_xy(source, p, t, NUM_FUTURE), _check_score(source, r, score)))

    return DrivingFrame(name=name, timestamp_micros=int(timestamp), images=images, calibrations=calibrations,
                        past_states=past, future_states=future, intent=int(msg.intent),
                        preference_trajectories=prefs, pose=pose, future_vel=future_vel)


# ----------------------------------------------------------------------------------------------------- shards


def write_shard(path: str | os.PathLike, frames: Iterable[DrivingFrame]) -> int:
    """Write frames to one TFRecord shard (atomically, with its ``.idx`` index); returns the number written."""
    with TFRecordWriter(path) as w:
        for frame in frames:
            w.write(encode_frame(frame))
        return len(w.offsets)


def read_shard(path: str | os.PathLike, on_corrupt: str = "raise",
               stats: ReadStats | None = None) -> Iterator[DrivingFrame]:
    """Iterate the frames of one shard in file order.

    ``on_corrupt="raise"`` raises :class:`~mindvla_jax.data.tfrecord.CorruptRecordError` on a damaged record
    and :class:`FrameFormatError` on an invalid frame. ``on_corrupt="skip"`` drops both and records
    ``(offset, reason)`` in ``stats.corrupt``.
    """
    _check_policy(on_corrupt)
    stats = stats if stats is not None else ReadStats()
    for offset, data in iter_tfrecord(path, on_corrupt, stats):
        try:
            yield decode_frame(data, f"{path}:{offset}")
        except FrameFormatError as e:
            if on_corrupt == "raise":
                raise
            stats.records -= 1
            stats.corrupt.append((offset, str(e)))


# ----------------------------------------------------------------------------------------------------- samples


def camera_ids(cameras: Sequence[str | int]) -> tuple[int, ...]:
    """Camera names ("FRONT", ...) or ids -> ids, validated."""
    out = []
    for c in cameras:
        cid = CAMERA_NAMES.get(c) if isinstance(c, str) else int(c)
        if cid not in _CAMERA_IDS:
            raise ValueError(f"unknown camera {c!r}; choose from {list(CAMERA_NAMES)}")
        out.append(cid)
    if len(set(out)) != len(out):
        raise ValueError(f"cameras {list(cameras)} contain duplicates")
    return tuple(out)


def decode_jpeg(jpeg: bytes, size: tuple[int, int], source: str = "<jpeg>", field: str = "image") -> np.ndarray:
    """JPEG bytes -> uint8 [H, W, 3] RGB resized (bilinear) to ``size = (H, W)``."""
    return decode_jpeg_sized(jpeg, size, source, field)[0]


def decode_jpeg_sized(jpeg: bytes, size: tuple[int, int], source: str = "<jpeg>",
                      field: str = "image") -> tuple[np.ndarray, tuple[int, int]]:
    """Like :func:`decode_jpeg`, also returning the JPEG's own ``(height, width)`` before any resizing (what
    the intrinsics are rescaled from)."""
    from PIL import Image

    h, w = size
    try:
        img = Image.open(io.BytesIO(jpeg))
        orig_w, orig_h = img.size  # from the JPEG header, before draft() downscales
        img.draft("RGB", (w, h))  # let the JPEG decoder downscale by a power of two first (much faster)
        img = img.convert("RGB")
        if img.size != (w, h):
            img = img.resize((w, h), Image.BILINEAR)
        return np.asarray(img, np.uint8), (int(orig_h), int(orig_w))
    except (OSError, ValueError, SyntaxError) as e:
        raise FrameFormatError(source, field, f"cannot decode JPEG ({e})") from None


def frame_to_sample(frame: DrivingFrame, cameras: Sequence[int], image_size: tuple[int, int],
                    source: str | None = None) -> dict[str, np.ndarray]:
    """The per-frame numeric fields of ``SAMPLE_FIELDS`` (pose, time, valid and text are added by the pipeline).

    ``images`` [V, H, W, 3] uint8 in ``cameras`` order; ``intrinsics`` [V, 9] rescaled to the resized image
    (f_u, c_u by W'/W_jpeg, f_v, c_v by H'/H_jpeg, the decoded JPEG's own size; distortion unchanged); ``extrinsics`` [V, 4, 4] camera to
    vehicle. Rated trajectories with score -1 are dropped; the rest are padded to 3 with score -1.
    """
    source = source or f"frame {frame.name!r}"
    h, w = image_size
    cals = {c.name: c for c in frame.calibrations}
    images, intrinsics, extrinsics = [], [], []
    for cam in cameras:
        if cam not in frame.images:
            raise FrameFormatError(source, "frame.images", f"camera {_CAMERA_BY_ID[cam]} missing")
        if cam not in cals:
            raise FrameFormatError(source, "frame.context.camera_calibrations",
                                   f"camera {_CAMERA_BY_ID[cam]} has no calibration")
        img, (jh, jw) = decode_jpeg_sized(frame.images[cam], (h, w), source, f"frame.images[{_CAMERA_BY_ID[cam]}]")
        images.append(img)
        c = cals[cam]
        k = np.asarray(c.intrinsic, np.float64).copy()
        # Scaled from the JPEG's own size, not the calibration's width/height: the intrinsics describe the
        # pixels of the image they ship with, and a release whose JPEGs were re-encoded at another size
        # keeps its stale width/height fields.
        k[[0, 2]] *= w / jw
        k[[1, 3]] *= h / jh
        intrinsics.append(k)
        extrinsics.append(np.asarray(c.extrinsic, np.float64))
    rated = [(np.asarray(xy), s) for xy, s in frame.preference_trajectories if s >= 0]
    rater_xy = np.zeros((NUM_RATERS, NUM_FUTURE, 2), np.float32)
    rater_scores = np.full((NUM_RATERS,), -1.0, np.float32)
    for r, (xy, s) in enumerate(rated):
        rater_xy[r], rater_scores[r] = xy, s
    has_future = frame.future_states is not None
    has_vel = has_future and frame.future_vel is not None
    return {
        "images": np.stack(images).astype(np.uint8),
        "past_states": np.asarray(frame.past_states, np.float32),
        "future_xy": (np.asarray(frame.future_states, np.float32) if has_future
                      else np.zeros((NUM_FUTURE, 2), np.float32)),
        "has_future": np.bool_(has_future),
        "future_vel": (np.asarray(frame.future_vel, np.float32) if has_vel
                       else np.zeros((NUM_FUTURE, 2), np.float32)),
        "has_future_vel": np.bool_(has_vel),
        "intent": np.int32(frame.intent),
        "rater_xy": rater_xy,
        "rater_scores": rater_scores,
        "intrinsics": np.stack(intrinsics).astype(np.float32),
        "extrinsics": np.stack(extrinsics).astype(np.float32),
        "frame_index": np.int32(frame.frame_index),
    }


# The split names a user gives, and the file-name prefixes (and directory names) that mean each split. The
# official release names its shards training_*, val_* (validation_* in some mirrors) and test_*; the
# synthetic world writes <split>-*-of-*.tfrecord.
SPLIT_ALIASES = {"train": ("train", "training"), "val": ("val", "validation"), "test": ("test", "testing")}
_SPLIT_OF = {alias: split for split, aliases in SPLIT_ALIASES.items() for alias in aliases}


def canonical_split(split: str) -> str:
    """``"training"`` -> ``"train"``, ``"validation"`` -> ``"val"``, ...; raises on an unknown split name."""
    got = _SPLIT_OF.get(split.lower())
    if got is None:
        raise ValueError(f"unknown split {split!r}; choose from {sorted(_SPLIT_OF)}")
    return got


def shard_split(path: str | os.PathLike) -> str | None:
    """The split a shard's file name declares by its prefix (``training_2025...tfrecord-00000-of-00263`` ->
    ``"train"``), or None for a name with no split prefix (``s.tfrecord``)."""
    m = re.match(r"[A-Za-z]+", Path(path).name)
    return _SPLIT_OF.get(m.group(0).lower()) if m else None


def list_shards(p: Path) -> list[Path]:
    """Every shard file in directory ``p`` (no index, temp or frame-table files), whatever its split."""
    return sorted(x for x in Path(p).glob("*.tfrecord*")
                  if x.is_file() and not any(t in x.name for t in (".idx", ".tmp", ".frames.npz")))


def _prefix_counts(paths: Sequence[Path]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for x in paths:
        m = re.match(r"[A-Za-z]+", x.name)
        key = m.group(0) if m else x.name
        counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items()))


def split_shards(root: str | os.PathLike, split: str | None = None) -> list[Path]:
    """The shards of one split of a data set root, whichever layout it has.

    * ``ROOT/<split>/`` (any alias of the split: ``ROOT/val/`` or ``ROOT/validation/``): every shard in it;
    * the official flat layout: the shards in ``ROOT`` whose file-name prefix names ``split``
      (``training_*`` for ``"train"``, ``val_*`` / ``validation_*`` for ``"val"``, ``test_*`` for ``"test"``);
    * ``split=None``: ``ROOT`` itself as one data set, which :func:`shard_paths` refuses if its shards belong
      to more than one split.

    So train and validation never leak into each other, whatever the layout. Raises ``FileNotFoundError``
    naming the prefixes present when the split has no shards.
    """
    root = Path(root)
    if split is None:
        return shard_paths(root)
    split = canonical_split(split)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a directory")
    for alias in SPLIT_ALIASES[split]:
        if (root / alias).is_dir():
            return shard_paths(root / alias)
    flat = list_shards(root)
    paths = [x for x in flat if shard_split(x) == split]
    if not paths:
        subdirs = sorted(d.name for d in root.iterdir() if d.is_dir())
        raise FileNotFoundError(
            f"{root}: no shards of split {split!r}: neither a directory {root}/<{'|'.join(SPLIT_ALIASES[split])}>/ "
            f"nor flat shards named {'_* / '.join(SPLIT_ALIASES[split])}_* (shard prefixes here: "
            f"{_prefix_counts(flat) or 'none'}; directories: {subdirs or 'none'})")
    return paths


def describe_data(data) -> str | list[str]:
    """A data argument (a directory, a file or a list of shards) as JSON for a results file: the path, or the
    shard paths themselves, so the exact frames a number came from are on record."""
    if isinstance(data, (str, os.PathLike)):
        return str(data)
    return [str(p) for p in data]


def shard_paths(data: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """A directory (every ``*.tfrecord*`` file in it that is not an index or temp file), or a list of files.

    A directory whose shards' file-name prefixes name more than one split (the official flat layout) raises
    ``ValueError`` listing the prefixes: pick one with :func:`split_shards`.
    """
    if isinstance(data, (str, os.PathLike)):
        p = Path(data)
        if p.is_dir():
            paths = list_shards(p)
            if not paths:
                raise FileNotFoundError(f"{p}: no *.tfrecord* shards found")
            splits = {shard_split(x) for x in paths} - {None}
            if len(splits) > 1:
                raise ValueError(f"{p} holds the shards of several splits (file-name prefixes "
                                 f"{_prefix_counts(paths)}); read one split with split_shards(root, split) "
                                 f"(--split {'/'.join(sorted(splits))}) instead of mixing them")
            return paths
        data = [p]
    paths = [Path(x) for x in data]
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"{p}: shard not found")
    return paths
