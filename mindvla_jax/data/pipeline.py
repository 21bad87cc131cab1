"""The grain input pipeline: windows of consecutive WOD-E2E frames -> batched ``SAMPLE_FIELDS`` dicts.

    WindowSource (random access over every window of the shards, via the cached record index)
      -> DecodeWindow (Map: protos -> numpy, JPEGs resized, poses/times, label sidecar merged)
      -> EncodePrompt (RandomMap: pick a QA pair with the per-record seeded RNG, tokenise)
      -> grain Batch

Under ``on_corrupt="skip"`` a frame whose JPEG (or proto) does not decode becomes an invalid padding frame and the
sample's ``skipped`` [W] str field holds its :class:`~mindvla_jax.data.skips.Skip` as JSON ("" for every other
frame): a plain array, so it survives grain's batching and its worker processes, where a Python list kept on
the transform would be lost (:func:`batch_skips` reads it back). Under ``"raise"`` the same failure raises the
:class:`~mindvla_jax.data.wod.FrameFormatError` naming ``shard:offset`` and the camera.

Decoding runs in grain worker processes when ``DataConfig.worker_count`` (or its ``None`` = auto,
:func:`resolve_workers`) says so: a 1920 x 1280 JPEG takes about 14 ms to decode and resize, so a 2B step
(64 rows x 4 frames x 8 views) is about 28 s of decoding, which must not run on the training thread.

``make_loader`` wires these into a ``grain.DataLoader`` with a seeded ``IndexSampler`` (shuffling is a function of
the seed and epoch only), sharded by JAX process, so every host reads a disjoint slice of the windows and a
restored iterator (``it.set_state(saved)``) yields exactly the batches the saved one would have. Every array of a
sample has a leading window axis W; a batch adds B in front: images [B, W, V, H, W_img, 3] uint8, etc. The
string metadata (``META_FIELDS``: frame names, questions, ...) rides along as numpy str arrays; drop it before
``jit``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
from typing import Sequence

import grain
import numpy as np

from mindvla_jax.data.labels import FrameLabels, find_labels, probe_names, read_labels
from mindvla_jax.data.prompt import DRIVING_QUESTION, PromptEncoder, driving_answer
from mindvla_jax.data.schema import CAMERA_NAMES, NUM_FUTURE, NUM_PAST, NUM_RATERS
from mindvla_jax.data.skips import BAD_JPEG, INVALID_FRAME, Skip
from mindvla_jax.data.streams import WindowIndex, frames_dir
from mindvla_jax.data.wod import FrameFormatError, camera_ids, decode_frame, frame_to_sample

QA_MODES = ("driving", "random", "mixed")
# "mixed": the share of frames that keep the driving question (the deployed question, which the action is
# conditioned on in vqa_first); the rest ask one of the frame's grounded questions.
MIXED_DRIVING_SHARE = 0.5


class WindowSource:
    """grain ``RandomAccessDataSource``: element i is the raw window i of a :class:`WindowIndex`, with the label
    sidecar entries of its frames (``labels.jsonl`` beside the shards unless ``labels`` names another file, or
    ``labels=False``)."""

    def __init__(self, data, *, window: int = 1, stride: int = 1, frame_step: int = 1, pad_short: bool = True,
                 on_corrupt: str = "raise", labels: str | os.PathLike | bool | None = None, frame_step_s: float = 0.0):
        self.index = WindowIndex(data, window=window, stride=stride, frame_step=frame_step, pad_short=pad_short,
                                 on_corrupt=on_corrupt, frame_step_s=frame_step_s)
        if labels is False:
            path = None
        elif labels is None or labels is True:
            path = find_labels(frames_dir(data))
        else:
            path = labels
        self.labels_path = str(path) if path else None
        self.labels: dict[str, FrameLabels] = read_labels(path) if path else {}
        self.probe_names = probe_names(self.labels)
        self._repr = (f"WindowSource(paths={[str(p) for p in self.index.paths]}, window={window}, stride={stride}, "
                      f"frame_step={self.index.frame_step}, pad_short={pad_short}, on_corrupt={on_corrupt!r}, "
                      f"labels={self.labels_path!r}, windows={len(self.index)})")

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        seq, positions = self.index.windows[int(i)]
        return self.window_at(seq, positions)

    def window_at(self, seq: int, positions) -> dict:
        """The raw window of sequence number ``seq`` at ``positions`` [W] (-1 = padding), with its frames'
        label sidecar entries: what the stream schedule and the evaluation streams read."""
        w = self.index.window_at(seq, positions)
        w["labels"] = [self.labels.get(n) if n else None for n in w["names"]]
        return w

    def __repr__(self) -> str:  # grain compares it when restoring an iterator state
        return self._repr


def _empty_frame(num_views: int, image_size: tuple[int, int]) -> dict[str, np.ndarray]:
    h, w = image_size
    return {
        "images": np.zeros((num_views, h, w, 3), np.uint8),
        "past_states": np.zeros((NUM_PAST, 6), np.float32),
        "future_xy": np.zeros((NUM_FUTURE, 2), np.float32),
        "has_future": np.bool_(False),
        "future_vel": np.zeros((NUM_FUTURE, 2), np.float32),
        "has_future_vel": np.bool_(False),
        "intent": np.int32(0),
        "rater_xy": np.zeros((NUM_RATERS, NUM_FUTURE, 2), np.float32),
        "rater_scores": np.full((NUM_RATERS,), -1.0, np.float32),
        "intrinsics": np.zeros((num_views, 9), np.float32),
        "extrinsics": np.zeros((num_views, 4, 4), np.float32),
        "frame_index": np.int32(-1),
    }


class DecodeWindow(grain.transforms.Map):
    """Raw window -> per-frame arrays stacked on a leading W axis, plus metadata and the QA candidates.

    ``on_corrupt="skip"``: a frame that fails to decode (a bad JPEG, a proto that parses badly) is replaced by
    an invalid padding frame (``valid`` False, so it carries no loss) and recorded in ``skipped``; training goes
    on. ``"raise"``: the :class:`FrameFormatError` propagates, naming ``shard:offset`` and the field (the
    camera, for an image)."""

    def __init__(self, cameras: Sequence[str | int], image_size: tuple[int, int], probe_names: Sequence[str] = (),
                 on_corrupt: str = "raise"):
        if on_corrupt not in ("raise", "skip"):
            raise ValueError(f"on_corrupt must be 'raise' or 'skip', got {on_corrupt!r}")
        self.cameras = camera_ids(cameras)
        self.image_size = tuple(image_size)
        self.probe_names = tuple(probe_names)
        self.on_corrupt = on_corrupt

    def _frame(self, data: bytes, src: str):
        """(decoded frame, sample) of one record, or (None, Skip) under the skip policy."""
        try:
            f = decode_frame(data, src)
            return f, frame_to_sample(f, self.cameras, self.image_size, src)
        except FrameFormatError as e:
            if self.on_corrupt == "raise":
                raise
            reason = BAD_JPEG if e.field.startswith("frame.images[") else INVALID_FRAME
            return None, Skip(shard=src.rsplit(":", 1)[0], reason=reason, source=src, message=str(e))

    def map(self, w: dict) -> dict:
        frames, meta = [], {k: [] for k in ("frame_name", "cluster", "probes", "probe_known", "intent20", "qa")}
        valid, skipped = np.array(w["valid"], bool), []
        for i, (data, src, labels) in enumerate(zip(w["records"], w["sources"], w["labels"])):
            f, out = self._frame(data, src) if data else (None, None)
            skipped.append(json.dumps(dataclasses.asdict(out)) if isinstance(out, Skip) else "")
            if f is None:
                frames.append(_empty_frame(len(self.cameras), self.image_size))
                meta["frame_name"].append("")
                intent, qa, labels = 0, (), None
                valid[i] = False
            else:
                frames.append(out)
                meta["frame_name"].append(f.name)
                intent, qa = f.intent, (labels.qa if labels else ())
            labels = labels or FrameLabels()
            meta["cluster"].append(labels.cluster or "")
            meta["probes"].append([bool(labels.probes.get(p, False)) for p in self.probe_names])
            meta["probe_known"].append([p in labels.probes for p in self.probe_names])
            meta["intent20"].append(-1 if labels.intent20 is None else labels.intent20)
            meta["qa"].append((tuple(qa), intent, f is not None))
        out = {k: np.stack([fr[k] for fr in frames]) for k in frames[0]}
        n = len(frames)
        out.update(
            # A skipped frame keeps its pose and time (they come from the index and are right); only its
            # content is gone, so it is invalid like padding.
            pose=np.asarray(w["pose"], np.float32), time=np.asarray(w["time"], np.float32), valid=valid,
            intent20=np.asarray(meta["intent20"], np.int32),
            frame_name=np.asarray(meta["frame_name"], dtype=str), sequence_id=np.asarray([w["sequence_id"]] * n),
            cluster=np.asarray(meta["cluster"], dtype=str),
            probes=np.asarray(meta["probes"], bool).reshape(n, len(self.probe_names)),
            probe_known=np.asarray(meta["probe_known"], bool).reshape(n, len(self.probe_names)),
            skipped=np.asarray(skipped, dtype=str), qa_candidates=meta["qa"])
        return out


def batch_skips(skipped) -> list[Skip]:
    """The :class:`Skip` records of a ``skipped`` field (any shape; "" = nothing skipped)."""
    return [Skip(**json.loads(s)) for s in np.asarray(skipped).ravel() if s]


# Below this many source pixels per JPEG, decoding costs less than shipping the decoded batch from a worker
# process (measured: `mindvla bench data --config synth-tiny`), so "auto" decodes on a thread of the main process.
AUTO_WORKER_MIN_PIXELS = 320 * 240
AUTO_MAX_WORKERS = 32


def source_image_pixels(source: "WindowSource", frames: int = 8) -> int:
    """Pixels of the shards' camera images: the first JPEG header that reads, among the first ``frames``
    frames (a corrupt one is passed over, so the skip policy never fails here), else their calibrations'
    width x height; 0 if there is none. Nothing is decoded."""
    from PIL import Image

    index = source.index
    sizes = []
    for seq in range(len(index.sequences)):
        for pos in range(min(frames, len(index.sequences[seq].names))):
            try:
                f = decode_frame(*index.frame_bytes(seq, pos))
            except (FrameFormatError, OSError):
                continue
            for jpeg in f.images.values():
                try:
                    w, h = Image.open(io.BytesIO(jpeg)).size
                    return int(w * h)
                except (OSError, ValueError, SyntaxError):
                    continue
            sizes += [c.width * c.height for c in f.calibrations]
        if sizes:
            break
    return int(max(sizes, default=0))


def resolve_workers(worker_count: int | None, source: "WindowSource", cpus: int | None = None) -> int:
    """The decode worker processes for ``source``: ``worker_count`` if given (0 = decode in the reading
    process), else *auto*: none when the shards' JPEGs are small (the synthetic world's 48 x 64: workers only add
    inter-process copies there), else half the machine's cores (the other half runs the training process: XLA's
    host threads, checkpointing), at least 1 and at most ``AUTO_MAX_WORKERS``."""
    if worker_count is not None:
        return int(worker_count)
    if source_image_pixels(source) <= AUTO_WORKER_MIN_PIXELS:
        return 0
    cpus = cpus or os.cpu_count() or 2
    return max(1, min(AUTO_MAX_WORKERS, cpus // 2))


def choose_qa(candidates: Sequence[tuple[str, str]], intent: int, mode: str,
              rng: np.random.Generator | None) -> tuple[str, str | None]:
    """One (question, answer) for a frame. ``"driving"``: the sidecar's driving-question pair if any, else the
    templated driving answer for the WOD intent (None for UNKNOWN). ``"random"``: a uniformly chosen sidecar pair
    (the driving default when there is none). ``"mixed"``: the driving pair for a share
    :data:`MIXED_DRIVING_SHARE` of the frames, otherwise a uniformly chosen grounded (non-driving) pair; so the
    grounded questions (light, lead vehicle, sign, pedestrian, ...) are trained while the deployed question,
    which conditions the action in ``vqa_first``, keeps half of the frames."""
    if mode == "random" and candidates:
        return candidates[int(rng.integers(len(candidates)))]
    if mode == "mixed" and candidates:
        grounded = [c for c in candidates if c[0] != DRIVING_QUESTION]
        if grounded and rng.uniform() >= MIXED_DRIVING_SHARE:
            return grounded[int(rng.integers(len(grounded)))]
    for q, a in candidates:
        if q == DRIVING_QUESTION:
            return q, a
    return DRIVING_QUESTION, driving_answer(intent)


class EncodePrompt(grain.transforms.RandomMap):
    """Choose a QA pair per frame (seeded RNG for ``qa_mode="random"`` and ``"mixed"``), keep the strings as metadata, and
    tokenise them with the passed :class:`PromptEncoder` (text ids are left out when it is None)."""

    def __init__(self, encoder: PromptEncoder | None, qa_mode: str = "driving"):
        if qa_mode not in QA_MODES:
            raise ValueError(f"qa_mode must be one of {QA_MODES}, got {qa_mode!r}")
        self.encoder, self.qa_mode = encoder, qa_mode

    def random_map(self, sample: dict, rng: np.random.Generator) -> dict:
        sample = dict(sample)
        questions, answers, enc = [], [], []
        intent20 = sample.get("intent20", np.full(len(sample["qa_candidates"]), -1))
        for (cands, intent, real), i20 in zip(sample.pop("qa_candidates"), intent20):
            q, a = choose_qa(cands, intent, self.qa_mode, rng) if real else ("", None)
            questions.append(q)
            answers.append(a or "")
            if self.encoder is not None:
                e = self.encoder.encode(q, a, int(i20))
                if not real:
                    e["question_mask"][:] = False
                    e["question_ids"][:] = self.encoder.tokens.pad_id
                enc.append(e)
        sample["question"] = np.asarray(questions, dtype=str)
        sample["answer"] = np.asarray(answers, dtype=str)
        for k in ("question_ids", "question_mask", "answer_ids", "answer_mask") if enc else ():
            sample[k] = np.stack([e[k] for e in enc])
        return sample


def _stack(samples):
    """Batch function: stack every field (numeric and str arrays alike) on a new leading axis."""
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


def default_cameras(num_views: int) -> tuple[str, ...]:
    if not 1 <= num_views <= len(CAMERA_NAMES):
        raise ValueError(f"num_views={num_views} must be in [1, {len(CAMERA_NAMES)}]")
    return tuple(CAMERA_NAMES)[:num_views]


def jax_shard_options(drop_remainder: bool = True) -> "grain.sharding.ShardOptions":
    """One shard per JAX process (``jax.process_index()`` of ``jax.process_count()``)."""
    import jax

    return grain.sharding.ShardOptions(shard_index=jax.process_index(), shard_count=jax.process_count(),
                                       drop_remainder=drop_remainder)


def make_loader(source: WindowSource, tokens, data_cfg, prompt_encoder: PromptEncoder | None = None,
                shard_options: "grain.sharding.ShardOptions | None" = None) -> grain.DataLoader:
    """A ``grain.DataLoader`` over ``source`` yielding batches of windows.

    ``tokens``: the model's ``TokenConfig`` (image size, number of views); ``data_cfg``: a
    :class:`~mindvla_jax.config.DataConfig` (batch size, seed, shuffling, epochs, cameras, QA mode, workers).
    ``shard_options`` defaults to :func:`jax_shard_options`. Iterate it with ``it = iter(loader)``; save
    ``it.get_state()`` next to the model checkpoint and resume with ``it.set_state(state)``.
    """
    cameras = data_cfg.cameras or default_cameras(tokens.num_views)
    if len(cameras) != tokens.num_views:
        raise ValueError(f"DataConfig.cameras has {len(cameras)} cameras but TokenConfig.num_views is "
                         f"{tokens.num_views}")
    shard_options = shard_options or jax_shard_options(drop_remainder=True)
    sampler = grain.samplers.IndexSampler(num_records=len(source), shard_options=shard_options,
                                          shuffle=data_cfg.shuffle, num_epochs=data_cfg.num_epochs,
                                          seed=data_cfg.seed)
    ops = [DecodeWindow(cameras, tokens.image_size, source.probe_names, data_cfg.on_corrupt),
           EncodePrompt(prompt_encoder, data_cfg.qa_mode),
           grain.transforms.Batch(data_cfg.batch_size, drop_remainder=data_cfg.drop_remainder, batch_fn=_stack)]
    return grain.DataLoader(data_source=source, sampler=sampler, operations=ops,
                            worker_count=resolve_workers(data_cfg.worker_count, source))


def make_source(data, data_cfg, labels=None) -> WindowSource:
    """The :class:`WindowSource` of ``data`` (a directory of shards or a list of shard paths) for ``data_cfg``."""
    return WindowSource(data, window=data_cfg.window, stride=data_cfg.stride, frame_step=data_cfg.frame_step,
                        pad_short=data_cfg.pad_short, on_corrupt=data_cfg.on_corrupt, labels=labels,
                        frame_step_s=data_cfg.frame_step_s)


