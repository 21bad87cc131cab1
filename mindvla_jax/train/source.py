"""Where training windows come from: one interface over the random test source and the data pipeline.

A *source* is an iterator of numpy window batches ``{field: [B_local, W, ...]}`` (the fields of
:data:`mindvla_jax.data.schema.SAMPLE_FIELDS`) with ``get_state()`` / ``set_state(state)`` so the trainer
can checkpoint exactly where it is in the data. Each process reads its own shard: ``B_local = B /
process_count`` rows of every global batch.

:class:`RandomSource` is deterministic and in memory: global batch ``i`` is a pure function of
``(seed, i)``, and process ``p`` returns rows ``[p * B_local, (p + 1) * B_local)`` of it, so a
multi-process run sees exactly the single-process data (the test of multi-host training relies on this).
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from mindvla_jax.config import ModelConfig
from mindvla_jax.data.schema import NUM_FUTURE, NUM_PAST, NUM_RATERS, SAMPLE_FIELDS, STATE_HZ

# The fields the train step reads (the rest of a pipeline batch -- camera calibrations, string metadata --
# stays on the host).
TRAIN_KEYS = ("images", "past_states", "future_xy", "future_vel", "has_future_vel", "has_future", "intent",
              "intent20", "question_ids", "question_mask", "answer_ids", "answer_mask", "pose", "time", "valid",
              "reset")
# ``reset`` [B] bool is per window, not per frame: the row starts a new sequence, so its carried memory
# channel is emptied before the window.
WINDOW_KEYS = ("reset",)


def _kinematic_window(rng: np.random.Generator, b: int, w: int):
    """Plausible ego motion: constant speed and yaw rate per sample, sampled every 0.5 s."""
    speed = rng.uniform(0.0, 12.0, (b, 1))
    yaw_rate = rng.uniform(-0.2, 0.2, (b, 1))
    dt = 1.0 / STATE_HZ
    t_past = (np.arange(NUM_PAST) - (NUM_PAST - 1)) * dt      # (-3.75 .. 0] s
    t_fut = (np.arange(NUM_FUTURE) + 1) * dt                  # (0 .. 5] s

    def arc(t):  # positions along a circular arc in the frame of t = 0
        yaw = yaw_rate * t
        small = np.abs(yaw_rate) < 1e-4
        r = np.where(small, 1.0, speed / np.where(small, 1.0, yaw_rate))
        x = np.where(small, speed * t, r * np.sin(yaw))
        y = np.where(small, 0.0, r * (1 - np.cos(yaw)))
        return np.stack([x, y], -1), yaw

    past_xy, past_yaw = arc(t_past)
    vel = np.stack([speed * np.cos(past_yaw), speed * np.sin(past_yaw)], -1)
    acc = np.stack([-speed * yaw_rate * np.sin(past_yaw), speed * yaw_rate * np.cos(past_yaw)], -1)
    past = np.concatenate([past_xy, vel, acc], -1).astype(np.float32)          # [b, 16, 6]
    fut, fut_yaw = arc(t_fut)
    fut_vel = np.stack([speed * np.cos(fut_yaw), speed * np.sin(fut_yaw)], -1)
    past = np.repeat(past[:, None], w, 1)
    fut = np.repeat(fut[:, None].astype(np.float32), w, 1)                    # [b, w, 20, 2]
    fut_vel = np.repeat(fut_vel[:, None].astype(np.float32), w, 1)            # logged, noise-free
    noise = rng.normal(0.0, 0.05, fut.shape).astype(np.float32)
    intent = np.where(yaw_rate[:, 0] > 0.08, 2, np.where(yaw_rate[:, 0] < -0.08, 3, 1)).astype(np.int32)
    return past, fut + noise, fut_vel, intent


def random_windows(cfg: ModelConfig, rng: np.random.Generator, b: int, w: int, t0=0.0) -> dict[str, np.ndarray]:
    """One random window batch ``[b, w, ...]`` with the shapes and special tokens of ``cfg``; frame times
    start at ``t0`` ([b] or scalar seconds) and are 0.5 s apart, poses 2 m apart along x."""
    tk = cfg.tokens
    h, wd = tk.image_size
    specials = {tk.pad_id, tk.vision_start_id, tk.vision_end_id, tk.image_pad_id, tk.answer_start_id, tk.eos_id,
                *tk.intent_token_ids, *tk.mindlabel_token_ids}
    words = np.asarray([i for i in range(cfg.text.vocab_size) if i not in specials], np.int32)
    past, fut, fut_vel, intent = _kinematic_window(rng, b, w)
    q_len = rng.integers(2, tk.question_len + 1, (b, w))
    question_mask = np.arange(tk.question_len) < q_len[..., None]
    question_ids = np.where(question_mask, rng.choice(words, (b, w, tk.question_len)), tk.pad_id)
    # Answer: <answer> <intent token> words... <eos> padding.
    a_len = rng.integers(3, tk.answer_len + 1, (b, w))
    answer_mask = np.arange(tk.answer_len) < a_len[..., None]
    answer_ids = rng.choice(words, (b, w, tk.answer_len))
    answer_ids[..., 0] = tk.answer_start_id
    if tk.intent_token_ids:
        answer_ids[..., 1] = np.asarray(tk.intent_token_ids)[intent - 1][:, None]
    np.put_along_axis(answer_ids, (a_len - 1)[..., None], tk.eos_id, axis=-1)
    answer_ids = np.where(answer_mask, answer_ids, tk.pad_id)
    times = np.broadcast_to(np.arange(w, dtype=np.float32) * 0.5, (b, w)) + np.asarray(t0, np.float32)[..., None]
    rater_xy = np.repeat(fut[:, :, None], NUM_RATERS, 2) + rng.normal(0, 0.3, (b, w, NUM_RATERS, NUM_FUTURE, 2))
    out = {
        "images": rng.integers(0, 256, (b, w, tk.num_views, h, wd, 3), dtype=np.uint8),
        "past_states": past,
        "future_xy": fut,
        "future_vel": fut_vel,
        "has_future_vel": np.ones((b, w), bool),
        "has_future": np.ones((b, w), bool),
        "intent": np.repeat(intent[:, None], w, 1),
        "rater_xy": rater_xy.astype(np.float32),
        "rater_scores": np.broadcast_to(np.asarray([9.0, 6.0, 3.0], np.float32), (b, w, NUM_RATERS)).copy(),
        "question_ids": question_ids.astype(np.int32),
        "question_mask": question_mask,
        "answer_ids": answer_ids.astype(np.int32),
        "answer_mask": answer_mask,
        "pose": np.concatenate([4.0 * times[..., None] + 2.0, np.zeros((b, w, 2))], -1).astype(np.float32),
        "time": np.ascontiguousarray(times),
        "valid": np.ones((b, w), bool),
    }
    # A MindLabel label on about half the rows (drawn last, so every earlier draw is as before); its token
    # follows the WOD intent token where the answer has room (the prompt encoder's format).
    intent20 = np.where(rng.random((b, 1)) < 0.5, rng.integers(0, max(cfg.action.mindlabel_intents, 1), (b, 1)), -1)
    out["intent20"] = np.repeat(intent20, w, 1).astype(np.int32)
    if tk.mindlabel_token_ids:
        room = (a_len >= 4) & (out["intent20"] >= 0)
        ml = np.asarray(tk.mindlabel_token_ids)[np.maximum(out["intent20"], 0)]
        out["answer_ids"][..., 2] = np.where(room, ml, out["answer_ids"][..., 2])
    return out


class RandomSource(Iterator[dict]):
    """Deterministic random windows; global batch ``i`` depends only on ``(seed, i)``.

    Rows stream pseudo-sequences of ``sequence_windows`` windows, staggered by row (row ``r`` starts a new
    one when ``(i + r) % sequence_windows == 0``: ``reset``), with times that continue across the windows of
    a pseudo-sequence, so the carried memory channel sees what a real stream would show it."""

    def __init__(self, cfg: ModelConfig, batch_size: int, window: int, seed: int = 0, process_index: int = 0,
                 process_count: int = 1, sequence_windows: int = 3):
        if batch_size % process_count:
            raise ValueError(f"batch_size={batch_size} is not divisible by {process_count} processes")
        self.cfg, self.batch_size, self.window, self.seed = cfg, batch_size, window, seed
        self.sequence_windows = sequence_windows
        self.local = batch_size // process_count
        self.lo = process_index * self.local
        self.index = 0

    def __next__(self) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.seed, self.index])
        k = (self.index + np.arange(self.batch_size)) % self.sequence_windows
        full = random_windows(self.cfg, rng, self.batch_size, self.window, t0=k * self.window * 0.5)
        full["reset"] = k == 0
        self.index += 1
        return {k: full[k][self.lo:self.lo + self.local] for k in TRAIN_KEYS}

    def get_state(self) -> dict:
        return {"index": self.index, "seed": self.seed}

    def set_state(self, state: dict) -> None:
        if state.get("seed", self.seed) != self.seed:
            raise ValueError(f"data state was saved with seed {state['seed']}, this run uses {self.seed}")
        self.index = int(state["index"])


def _error_as_data(e: BaseException) -> np.ndarray:
    """An exception as a uint8 array that rides in the row, so the training process raises it at the step
    that needed the row (not when a worker happens to decode it ahead). The data errors pickle with their
    fields (``FrameFormatError.__reduce__``, ``CorruptRecordError.__reduce__``); anything that does not pickle
    keeps its class name and message."""
    import pickle

    try:
        data = pickle.dumps(e)
    except Exception:  # noqa: BLE001 -- an exception that cannot be pickled: keep what it said
        data = pickle.dumps(RuntimeError(f"{type(e).__qualname__}: {e}"))
    return np.frombuffer(data, np.uint8)


def _error_from_data(data: np.ndarray) -> BaseException:
    import pickle

    return pickle.loads(np.asarray(data, np.uint8).tobytes())


class StepLoader:
    """Element ``k = step * B_local + j`` -> row ``j`` of this process's rows at ``step``, decoded: what a grain
    worker process runs. :meth:`collate` stacks ``B_local`` consecutive elements into the step's batch.

    The unit is a row, not a step, so that N workers share every step (worker i decodes elements i, i + N,
    ...): a 2B step (64 rows of 4 x 8 images of 1920 x 1280) is ready after 1/N of its decode time, and what a
    worker holds in flight is a few rows (~6 MB each), not a few whole batches (~350 MB each, in shared memory).

    A plain picklable object (the window source, the schedule's constructor and the two transforms; grain's
    worker processes are spawned and receive it by pickle), so that decoding never needs the iterator that
    owns it. The schedule itself (it caches visits behind a thread lock, which does not pickle) is rebuilt in
    each process on first use; it is a pure function of its arguments, so every copy plans the same.
    Beside the train fields a row carries ``skipped`` [W] str (its decode skips, see
    :func:`mindvla_jax.data.pipeline.batch_skips`) and ``decoded_by`` (the pid that decoded it): small fields
    that bring a worker's bookkeeping back to the training process; :class:`StreamSource` pops them."""

    def __init__(self, windows, make_schedule, decode, prompt, seed: int, rows: int):
        self.windows, self.make_schedule, self.decode, self.prompt, self.seed = (windows, make_schedule, decode,
                                                                                prompt, seed)
        self.rows = rows
        self._schedule = self._plan = None

    @property
    def schedule(self):
        if self._schedule is None:
            self._schedule = self.make_schedule()
        return self._schedule

    def __getstate__(self):
        return dict(self.__dict__, _schedule=None, _plan=None)

    def _plan_of(self, step: int) -> list[dict]:
        if self._plan is None or self._plan[0] != step:  # a worker meets the rows of one step one after another
            self._plan = (step, self.schedule.plan(step))
        return self._plan[1]

    def __call__(self, k: int) -> dict:
        try:
            return self._row(k)
        except Exception as e:  # noqa: BLE001 -- carried to the training process and raised there
            return {"error": _error_as_data(e), "element": np.int64(k)}

    def _row(self, k: int) -> dict:
        import os

        step, j = divmod(int(k), self.rows)
        entry = self._plan_of(step)[j]
        # the schedule streams gap-free runs (a row's memory never bridges missing frames): run -> sequence
        seq, first, _ = self.windows.index.runs[entry["sequence"]]
        positions = np.where(entry["positions"] >= 0, entry["positions"] + first, -1)
        sample = self.decode.map(self.windows.window_at(seq, positions))
        # The prompt's randomness is keyed by (seed, step, row): the same in whichever process decodes it.
        sample = self.prompt.random_map(sample, np.random.default_rng([self.seed, step, entry["row"]]))
        # (without a prompt encoder the text ids are absent: ``mindvla bench data`` on data with no tokenizer)
        row = {f: sample[f] for f in (*TRAIN_KEYS, "skipped") if f in sample}
        row["reset"] = np.bool_(entry["start"])
        row["decoded_by"] = np.int64(os.getpid())
        row["element"] = np.int64(k)
        return row

    def step(self, step: int) -> dict:
        """The whole batch of ``step``: what in-process decoding maps over (per-row elements only pay where
        workers share a step; here they would add grain's per-element overhead to the main job's pipeline)."""
        return self.collate([self(int(step) * self.rows + j) for j in range(self.rows)])

    @staticmethod
    def collate(rows) -> dict:
        """The step's batch from its rows, in order (``decoded_by`` becomes [B_local] pids)."""
        elements = [int(r["element"]) for r in rows]
        if elements != list(range(elements[0], elements[0] + len(rows))):
            raise RuntimeError(f"stream source: rows {elements} do not form one step (a pipeline ordering bug)")
        for r in rows:
            if "error" in r:
                return {"error": r["error"]}
        return {f: np.stack([r[f] for r in rows]) for f in rows[0] if f != "element"}


class StreamSource(Iterator[dict]):
    """Stateful streaming windows from the data pipeline: row ``r`` of step ``i`` is the window that
    :class:`mindvla_jax.data.streams.StreamSchedule` assigns it, decoded by the pipeline's own transforms
    (:class:`~mindvla_jax.data.pipeline.DecodeWindow`, :class:`~mindvla_jax.data.pipeline.EncodePrompt`).

    Each batch carries ``reset`` [B_local] bool (the row starts a new sequence) beside the frame fields. The
    pipeline is a grain ``MapDataset`` over (step, row) elements (:class:`StepLoader`), decoded ahead by
    ``workers`` spawned processes (``mp_prefetch``: worker i decodes elements i, i + N, ... and grain
    interleaves them back in order; a thread of this process stacks each step and keeps ``prefetch`` steps
    ready), or with ``workers=0`` whole steps by ``threads`` prefetch threads of this process. A step's batch
    is a pure function of (seed, step), so it is the same with any number of workers, and the iterator state
    is just the next step index: restoring it rebuilds the pipeline from that step. :meth:`get_state` adds
    each row's position (sequence id, visit, window), which :meth:`set_state` checks against the plan so a
    checkpoint taken on other data is refused rather than silently resumed, and the decode skips so far. This
    process owns rows ``[p * B_local, (p + 1) * B_local)``.

    ``workers=None`` takes ``data_cfg.worker_count`` (``None`` there = auto,
    :func:`mindvla_jax.data.pipeline.resolve_workers`). :attr:`skips` holds what the skip policy dropped: the
    index's records and sequences, and the frames whose decoding failed in training so far (each once, however
    often it was read).
    """

    def __init__(self, data_dir, cfg: ModelConfig, data_cfg, prompt_encoder, *, global_batch: int,
                 process_index: int = 0, process_count: int = 1, threads: int = 1, workers: int | None = None,
                 prefetch: int = 2):
        import functools

        from mindvla_jax.data import pipeline
        from mindvla_jax.data.streams import StreamSchedule

        if global_batch % process_count:
            raise ValueError(f"batch_size={global_batch} is not divisible by {process_count} processes")
        self.windows = pipeline.make_source(data_dir, data_cfg)
        index = self.windows.index
        if not index.sequences:
            raise ValueError(f"no sequences in {data_dir}")
        local = global_batch // process_count
        # One stream per gap-free run of a sequence (``WindowIndex.runs``): where frames are missing, the row's
        # memory channel is reset rather than carried across the gap.
        make_schedule = functools.partial(StreamSchedule, [b - a for _, a, b in index.runs], global_batch,
                                          data_cfg.window, index.frame_step, seed=data_cfg.seed,
                                          rows=range(process_index * local, (process_index + 1) * local),
                                          shuffle=data_cfg.shuffle)
        self.schedule = make_schedule()
        self.seed = data_cfg.seed
        cameras = data_cfg.cameras or pipeline.default_cameras(cfg.tokens.num_views)
        self.local = local
        self.loader = StepLoader(self.windows, make_schedule,
                                 pipeline.DecodeWindow(cameras, cfg.tokens.image_size, self.windows.probe_names,
                                                       data_cfg.on_corrupt),
                                 pipeline.EncodePrompt(prompt_encoder, data_cfg.qa_mode), self.seed, local)
        self.workers = pipeline.resolve_workers(data_cfg.worker_count if workers is None else workers, self.windows)
        self.threads, self.prefetch = max(1, threads), max(1, prefetch)
        self.sequence_ids = [index.sequences[q].sequence_id if a == 0 else f"{index.sequences[q].sequence_id}@{a}"
                             for q, a, _ in index.runs]
        self.index_skips = list(getattr(index, "skips", []))
        self.decode_skips: dict[tuple[str, str, str], object] = {}
        self.decoded_by: set[int] = set()  # pids that decoded the batches read so far (tests, benchmarks)
        self.it = None  # built on the first read, so a restore does not start workers twice
        self.next_step = 0

    def _iterator(self, start: int):
        import grain

        b = self.local
        if self.workers == 0:
            ds = grain.MapDataset.range(start, 2 ** 40).map(self.loader.step)
            return iter(ds.to_iter_dataset(grain.ReadOptions(num_threads=self.threads,
                                                             prefetch_buffer_size=self.prefetch)))
        ds = grain.MapDataset.range(start * b, 2 ** 40).map(self.loader)
        # Each worker decodes one row while the next waits; the interleave brings the rows back in order, a
        # thread of this process stacks them (numpy copies release the GIL) and keeps `prefetch` steps ready.
        ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=1, prefetch_buffer_size=1))
        per_worker = max(1, -(-self.prefetch * b // self.workers))
        ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=self.workers,
                                                         per_worker_buffer_size=per_worker))
        ds = ds.batch(b, drop_remainder=True, batch_fn=StepLoader.collate)
        return iter(grain.experimental.ThreadPrefetchIterDataset(ds, prefetch_buffer_size=self.prefetch))

    def __next__(self) -> dict[str, np.ndarray]:
        from mindvla_jax.data.pipeline import batch_skips

        if self.it is None:
            self.it = self._iterator(self.next_step)
        batch = dict(next(self.it))
        if "error" in batch:
            raise _error_from_data(batch["error"])
        self.decoded_by.update(int(p) for p in batch.pop("decoded_by"))
        for s in batch_skips(batch.pop("skipped")):
            self.decode_skips.setdefault((s.shard, s.source, s.reason), s)
        self.next_step += 1
        return batch

    @property
    def skips(self) -> list:
        """Every :class:`~mindvla_jax.data.skips.Skip` so far: the index's, then the decoding's."""
        return self.index_skips + list(self.decode_skips.values())

    def skip_counts(self) -> dict:
        """:func:`~mindvla_jax.data.skips.count_skips` of :attr:`skips` (what the log and the summary print)."""
        from mindvla_jax.data.skips import count_skips

        return count_skips(self.skips)

    def close(self) -> None:
        """Stop the worker processes (they also stop when the source is garbage collected)."""
        if self.it is not None and hasattr(self.it, "close"):
            self.it.close()
        self.it = None

    def rows_at(self, step: int) -> list[dict]:
        """Each owned row's position at ``step``: row, sequence id, visit, window."""
        return [{"row": e["row"], "sequence_id": self.sequence_ids[e["sequence"]], "visit": e["visit"],
                 "window": e["window"]} for e in self.schedule.plan(step)]

    def get_state(self) -> dict:
        import dataclasses

        return {"next_step": self.next_step, "seed": self.seed, "rows": self.rows_at(self.next_step),
                "decode_skips": [dataclasses.asdict(s) for s in self.decode_skips.values()]}

    def set_state(self, state: dict) -> None:
        from mindvla_jax.data.skips import Skip

        if state.get("seed", self.seed) != self.seed:
            raise ValueError(f"data state was saved with seed {state['seed']}, this run uses {self.seed}")
        step = int(state["next_step"])
        if "rows" in state and state["rows"] != self.rows_at(step):
            raise ValueError(f"the checkpoint's stream positions at step {step} ({state['rows'][:2]} ...) do not "
                             f"match this data's schedule ({self.rows_at(step)[:2]} ...): the data changed since "
                             "the checkpoint was written")
        self.close()
        self.next_step = step
        skips = [Skip(**d) for d in state.get("decode_skips", [])]
        self.decode_skips = {(s.shard, s.source, s.reason): s for s in skips}


def window_spec(cfg: ModelConfig, batch: int, window: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """Concrete ``{field: (shape, dtype)}`` of a window batch ``[batch, window, ...]`` for ``cfg``, from the
    symbolic shapes of :data:`SAMPLE_FIELDS` (V views, H x W images, Lq / La token slots)."""
    tk = cfg.tokens
    sizes = {"V": tk.num_views, "H": tk.image_size[0], "W": tk.image_size[1], "Lq": tk.question_len,
             "La": tk.answer_len}
    spec = {name: ((batch, window) + tuple(sizes.get(d, d) for d in SAMPLE_FIELDS[name][1]), SAMPLE_FIELDS[name][0])
            for name in TRAIN_KEYS if name not in WINDOW_KEYS}
    spec["reset"] = ((batch,), "bool")
    return spec


def check_windows(cfg: ModelConfig, batch: dict, window: int) -> dict:
    """The train step's input contract (``window_spec``), checked with chex on the host: every field present
    with its shape and dtype. Raises a ValueError naming the field; returns the batch."""
    import chex

    b = int(np.shape(batch["past_states"])[0]) if "past_states" in batch else 0
    for name, (shape, dtype) in window_spec(cfg, b, window).items():
        if name not in batch:
            raise ValueError(f"window batch is missing field `{name}` (expected {shape} {dtype})")
        try:
            chex.assert_shape(batch[name], shape)
            chex.assert_type(batch[name], np.dtype(dtype))
        except AssertionError as e:
            raise ValueError(f"window batch field `{name}`: {e}") from None
    return batch
