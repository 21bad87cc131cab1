"""Training presets: frozen dataclasses, like the model presets in :mod:`mindvla_jax.config`.

A :class:`TrainConfig` names its model preset (plus a few top-level model overrides such as ``remat`` or
``dtype``), the data source, the batch geometry and the paper's optimisation recipe (appendix
"Implementation details"): AdamW with lr 1e-4, weight decay 0.1, betas (0.9, 0.999), linear warmup over
1000 steps then cosine annealing to 0.1 x peak, gradient clipping at global norm 1.0.

Presets (``get_train_config(name)``):
  * ``tiny``           -- tests: the ``tiny`` model on an in-memory random source, a few steps.
  * ``synth-tiny``     -- the CPU main job: ``synth-tiny`` model on the embedded synthetic driving data,
                          generated into ``cache_dir`` on first use.
  * ``synth-tiny-nointent`` -- baseline: the paper's no-intent model, synth-tiny's data and schedule with the
                          ``synth-tiny-nointent`` model (no intent conditioning), evaluated unconditionally.
  * ``synth-tiny-proto`` -- ablation: synth-tiny with the prototype-grounded intent rows
                          (``action.intent_prototypes``), same data and schedule.
  * ``synth-tiny-ego`` -- baseline: the ego-only MLP (``synth-tiny-ego`` model) on the same data and schedule.
  * ``synth-tiny-va``  -- baseline: a VA model, the ``synth-tiny`` model trained with ``action_only`` alone (no
                          answer segment, so no language loss), evaluated with ``action_only``.
  * ``wod-qwen3vl-2b`` -- the paper's setting: Qwen3-VL-2B on WOD-E2E TFRecord shards, 8 devices, bf16.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace

from mindvla_jax.config import (INTENT_SOURCES, ORDERINGS, ConfigError, DataConfig, ModelConfig, get_model_config,
                                get_preset, runnable_orderings)

DATA_KINDS = ("random", "synthetic", "wod")
SHARDING_MODES = ("fsdp", "zero2")


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"train config field `{name}`: {msg}")


@dataclass(frozen=True)
class TrainConfig:
    name: str = "tiny"
    model: str = "tiny"                                   # model preset (mindvla_jax.config.MODEL_PRESETS)
    model_overrides: tuple[tuple[str, object], ...] = ()  # see model_config(), e.g. (("remat", "full"),)
    # Data.
    data: str = "random"              # "random" (in-memory, tests) | "synthetic" | "wod"
    data_dir: str = ""                # TFRecord shards (wod) or the synthetic cache (synthetic, if cache_dir empty)
    cache_dir: str = ""               # synthetic: generated here on first use
    synth_sequences: int = 0          # synthetic: train sequences to generate (0 = generator default)
    synth_eval_sequences: int = 0     # synthetic: eval-split sequences to generate (0 = generator default, 480 for val)
    synth_seed: int = 0               # synthetic: the world's seed (which sequences exist); `seed` is the training's
    eval_split: str = "val"
    frame_step_s: float = 0.5         # seconds between the frames a stream reads (training and evaluation)
    qa_mode: str = "driving"
    data_workers: int | None = None   # decode worker processes; None = auto (DataConfig.worker_count)
    on_corrupt: str = "raise"         # "skip": a corrupt record, frame, JPEG or sequence is dropped, counted, logged
    # Batch geometry: batch_size rows, each streaming one sequence; per optimizer step every row reads its
    # next `chain_windows` windows of `window` frames (frame_step_s apart), split into `microbatches`
    # gradient-accumulation slices. The memory channel is carried from window to window of a row's sequence
    # (train/step.py). Gradients flow through the channel inside a window; across the windows of a chain
    # only when truncate_bptt is False; never across steps (truncated backpropagation through time).
    batch_size: int = 8
    window: int = 2
    chain_windows: int = 1
    truncate_bptt: bool = True
    microbatches: int = 1
    orderings: tuple[str, ...] = ORDERINGS   # sampled across the samples of every batch
    shuffle_orderings: bool = True           # randomise which samples get which ordering at every step
    # Optimisation (paper appendix "Implementation details").
    steps: int = 6
    lr: float = 1e-4
    warmup_steps: int = 1000
    min_lr_ratio: float = 0.1
    weight_decay: float = 0.1
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    clip_norm: float = 1.0            # ours: the paper states no clipping for SFT (0.3 is its RL clip)
    seed: int = 0                     # the training's randomness (init, data order, noise), not the data (synth_seed)
    # Non-finite loss / gradient / update: never applied. "stop": freeze the state at the first bad step and stop
    # at the next log or checkpoint step, naming the last good checkpoint; "skip": drop the step, count it, go on.
    on_nonfinite: str = "stop"
    # "fsdp": parameters, gradients, Adam moments all sharded over the fsdp axis (ZeRO-3 style); "zero2":
    # parameters replicated over fsdp, gradients and Adam moments sharded (the paper's DeepSpeed ZeRO-2).
    sharding: str = "fsdp"
    # Action normalisation statistics: computed over this many training windows at the start.
    stats_windows: int = 64
    # Bookkeeping.
    log_every: int = 1
    checkpoint_every: int = 100
    keep_checkpoints: int = 3
    async_checkpointing: bool = True
    eval_every: int = 0               # 0 = only after training
    eval_sequences: int = 2           # whole eval sequences streamed per evaluation; 0 = no evaluation
    eval_frames: str = "all"          # "rated": only the eval streams holding a rated frame (evaluation.eval_streams)
    eval_ordering: str = "vqa_first"
    eval_intent_source: str = "predicted"
    mesh: str = ""                    # default mesh, e.g. "fsdp=8" (the CLI's --mesh overrides)
    # Initialisation from a Hugging Face Qwen3-VL directory (`mindvla train --init-from`, mindvla_jax.hf.init):
    # the directory read, and the tokenizer training encodes prompts with ("" = the data root's tokenizer/).
    init_from: str = ""
    tokenizer_dir: str = ""

    def __post_init__(self):
        # Nested overrides may be given as dicts; store them as sorted (key, value) tuples so the config
        # stays hashable (it is a static jit argument and an lru_cache key).
        fixed = tuple((k, tuple(sorted((a, tuple(b) if isinstance(b, list) else b) for a, b in v.items()))
                       if isinstance(v, dict) else v) for k, v in self.model_overrides)
        object.__setattr__(self, "model_overrides", fixed)
        self.validate()

    def validate(self) -> None:
        _check(self.data in DATA_KINDS, "data", f"one of {DATA_KINDS}, got {self.data!r}")
        for f in ("batch_size", "window", "chain_windows", "microbatches", "steps", "stats_windows", "log_every",
                  "keep_checkpoints"):
            _check(getattr(self, f) > 0, f, f"must be positive, got {getattr(self, f)}")
        _check(self.checkpoint_every >= 0 and self.eval_every >= 0 and self.eval_sequences >= 0,
               "checkpoint_every", "checkpoint_every, eval_every and eval_sequences must be >= 0 (0 = off)")
        _check(self.eval_frames in ("all", "rated"), "eval_frames", f"'all' or 'rated', got {self.eval_frames!r}")
        _check(self.synth_sequences >= 0 and self.synth_eval_sequences >= 0, "synth_sequences",
               "synth_sequences and synth_eval_sequences must be >= 0 (0 = the generator's default)")
        _check(self.eval_ordering in ORDERINGS, "eval_ordering", f"one of {ORDERINGS}, got {self.eval_ordering!r}")
        _check(self.batch_size % self.microbatches == 0, "microbatches",
               f"batch_size={self.batch_size} is not divisible by microbatches={self.microbatches}")
        _check(len(self.orderings) > 0 and all(o in ORDERINGS for o in self.orderings), "orderings",
               f"a non-empty subset of {ORDERINGS}, got {self.orderings}")
        _check(len(set(self.orderings)) == len(self.orderings), "orderings", f"duplicates in {self.orderings}")
        _check(self.micro_batch % len(self.orderings) == 0, "batch_size",
               f"each microbatch ({self.micro_batch} samples) must split evenly over the "
               f"{len(self.orderings)} orderings")
        _check(0 <= self.warmup_steps, "warmup_steps", f"must be >= 0, got {self.warmup_steps}")
        _check(0.0 <= self.min_lr_ratio <= 1.0, "min_lr_ratio", f"must be in [0, 1], got {self.min_lr_ratio}")
        _check(self.lr > 0 and self.clip_norm > 0, "lr", "lr and clip_norm must be positive")
        _check(self.data != "wod" or bool(self.data_dir), "data_dir", "the wod data source needs data_dir")
        _check(self.on_nonfinite in ("stop", "skip"), "on_nonfinite",
               f"'stop' or 'skip', got {self.on_nonfinite!r}")
        _check(self.sharding in SHARDING_MODES, "sharding", f"one of {SHARDING_MODES}, got {self.sharding!r}")
        _check(self.frame_step_s > 0, "frame_step_s", f"must be positive seconds, got {self.frame_step_s}")
        _check(self.on_corrupt in ("raise", "skip"), "on_corrupt", f"'raise' or 'skip', got {self.on_corrupt!r}")
        _check(self.eval_intent_source in INTENT_SOURCES, "eval_intent_source",
               f"one of {INTENT_SOURCES}, got {self.eval_intent_source!r}")
        planner = self.model_config().planner
        if planner == "ego_mlp":
            _check(self.orderings == ("action_only",), "orderings",
                   f"the ego-only planner has no answer segment and trains as ('action_only',), got {self.orderings}")
            _check(self.eval_intent_source == "none", "eval_intent_source",
                   f"the ego-only planner takes no intent; 'none', got {self.eval_intent_source!r}")
        if self.eval_sequences and self.data != "random":  # an evaluation will run: say now if it cannot
            ok = runnable_orderings(planner, self.orderings)
            _check(self.eval_ordering in ok, "eval_ordering",
                   f"a model trained with orderings {self.orderings} (planner {planner!r}) evaluates under {ok}, "
                   f"got {self.eval_ordering!r}")

    @property
    def frames_per_step(self) -> int:
        """Frames every row reads per optimizer step (the data window of the step)."""
        return self.window * self.chain_windows

    @property
    def micro_batch(self) -> int:
        return self.batch_size // self.microbatches

    def ordering_sizes(self) -> tuple[int, ...]:
        """Samples per ordering within one microbatch (an even split)."""
        return (self.micro_batch // len(self.orderings),) * len(self.orderings)

    def data_config(self, split: str = "train", batch_size: int | None = None) -> DataConfig:
        """The pipeline's DataConfig; ``batch_size`` is per process. Training repeats forever, shuffled; its
        window is the frames of one step, read ``frame_step_s`` apart (evaluation streams whole sequences at
        the same spacing). The QA mix (``qa_mode``) is a training choice: every other split asks the driving
        question, the one deployed, so the action a ``vqa_first`` evaluation scores is conditioned as at
        deployment (the grounded questions are scored by their own language pass)."""
        train = split == "train"
        f = self.frames_per_step
        return DataConfig(window=f, stride=f, frame_step_s=self.frame_step_s,
                          batch_size=batch_size or self.batch_size, drop_remainder=train, shuffle=train,
                          seed=self.seed, num_epochs=None if train else 1,
                          qa_mode=self.qa_mode if train else "driving",
                          worker_count=self.data_workers, on_corrupt=self.on_corrupt)

    def model_config(self) -> ModelConfig:
        """The model preset with ``model_overrides`` applied: ``(field, value)`` replaces a top-level field,
        ``(field, {sub: value})`` fields of a nested config, e.g. ``(("memory", {"mode": "no_memory"}),)``."""
        cfg = get_model_config(self.model)
        kw = {}
        for name, value in self.model_overrides:
            if not hasattr(cfg, name):
                raise ConfigError(f"train config field `model_overrides`: ModelConfig has no field {name!r}")
            if dataclasses.is_dataclass(getattr(cfg, name)) and isinstance(value, tuple):
                value = dict(value)  # the hashable form of a nested override
            if isinstance(value, dict):
                sub = getattr(cfg, name)
                bad = [k for k in value if not hasattr(sub, k)]
                if bad:
                    raise ConfigError(f"train config field `model_overrides`: {type(sub).__name__} has no "
                                      f"field(s) {bad}")
                value = replace(sub, **{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
            kw[name] = value
        return replace(cfg, **kw) if kw else cfg

    def replace(self, **kw) -> "TrainConfig":
        return replace(self, **kw)


# ------------------------------------------------------------------------------------ command-line overrides
# Not settable as `--train.<field>`: the preset's identity (chosen with --config) and the model's overrides,
# which are written as `--model.<section>.<field>` instead; `init_from` needs the resolution of --init-from.
_NOT_ON_CLI = ("name", "model", "model_overrides", "init_from")


def cli_overrides(tcfg: TrainConfig, argv: list[str], prog: str = "mindvla train") -> TrainConfig:
    """Apply ``--train.<field> VALUE`` and ``--model.<section>.<field> VALUE`` (any field of
    :class:`TrainConfig` and of the :class:`~mindvla_jax.config.ModelConfig` tree, e.g.
    ``--model.text.num_layers 4``) to ``tcfg``, parsed by tyro from the field types.

    Overrides start from the preset (its own ``model_overrides`` included); the configs validate on
    construction, so a bad value names its field. The model's changes are stored back as
    ``model_overrides`` relative to the model preset (:func:`mindvla_jax.config.model_overrides`), so the
    checkpoint's ``config.json`` rebuilds exactly this model. An unknown field is tyro's error naming it (with
    the nearest field names), a SystemExit(2) like argparse's.
    """
    if not argv:
        return tcfg
    import typing

    import tyro

    from mindvla_jax.config import ModelConfig
    from mindvla_jax.config import model_overrides as diff

    hints = typing.get_type_hints(TrainConfig)
    fields = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in _NOT_ON_CLI]
    train_cls = dataclasses.make_dataclass(
        "train", [(n, hints[n], dataclasses.field(default=getattr(tcfg, n))) for n in fields], frozen=True)
    cli_cls = dataclasses.make_dataclass("overrides", [("train", train_cls), ("model", ModelConfig)], frozen=True)
    default = cli_cls(train=train_cls(**{n: getattr(tcfg, n) for n in fields}), model=tcfg.model_config())
    # tyro reports a ConfigError raised while it builds a config as a usage error naming the field.
    # FlagConversionOff: a bool takes a value like every other field (`--model.vision.frozen False`).
    got = tyro.cli(cli_cls, args=list(argv), default=default, prog=prog, use_underscores=True,
                   config=(tyro.conf.FlagConversionOff,))
    changed = {n: getattr(got.train, n) for n in fields if getattr(got.train, n) != getattr(tcfg, n)}
    overrides = diff(get_model_config(tcfg.model), got.model)
    return replace(tcfg, model_overrides=overrides, **changed)


def _tiny() -> TrainConfig:
    # One ordering and one microbatch keep the test compiles affordable on CPU (each ordering is its own token
    # layout, i.e. its own backbone graph; accumulation is tested on its own); 8 rows split over 8 devices.
    return TrainConfig(name="tiny", model="tiny", data="random", batch_size=8, microbatches=1, window=2, steps=6,
                       lr=1e-3, warmup_steps=2, orderings=("vqa_first",), stats_windows=16, checkpoint_every=3,
                       log_every=1, eval_sequences=0)


def _synth_tiny() -> TrainConfig:
    # Stateful streaming (docs/training.md, "Streaming training"): 8 rows each stream whole 20 s sequences,
    # 2 frames 1 s apart per step (the cost of the former 2-frame window), the channel carried from window
    # to window: it is full from the second window on, spans 2 s of direct history, and a cue seen earlier
    # reaches later frames only by being re-written, which the carried state lets training learn.
    # The main job's budget (20 minutes from a fresh clone, docs/training.md "Main job budget"): 8 cameras
    # cost 1.26x a step and the two intent vocabularies 1.17x more (0.415 s/step), so 1000 steps (1500 ran
    # 20.3 min before issue 15, 1400 ran 22.1 min after it); the val split it generates and evaluates is 48
    # sequences (of the benchmark's 480), streamed only where a frame is rated (480 RFS frames, one stream in
    # ten at 1 s).
    return TrainConfig(name="synth-tiny", model="synth-tiny", data="synthetic", cache_dir="data_cache/synth-tiny",
                       batch_size=8, window=2, frame_step_s=1.0, steps=1000, lr=1e-3, warmup_steps=100,
                       qa_mode="mixed", synth_eval_sequences=48, eval_frames="rated",
                       stats_windows=256, log_every=10, checkpoint_every=250, eval_every=0, eval_sequences=48)


def _wod_qwen3vl_2b() -> TrainConfig:
    # 8 x H200 in the paper, with DeepSpeed ZeRO-2: `sharding="zero2"` is that scheme, and for 2B it is also the
    # cheaper one (one all-gather per step; lower dry-run peak, docs/training.md "Sharding"). A microbatch of
    # 32 windows puts one window of every ordering on each of the 8 devices.
    # Streaming: windows of 4 frames 0.5 s apart (gradient through 1.5 s of the channel), state carried over
    # the whole ~20 s segment.
    return TrainConfig(name="wod-qwen3vl-2b", model="qwen3vl-2b", data="wod", data_dir="data/wod_e2e",
                       batch_size=64, window=4, frame_step_s=0.5, microbatches=2, steps=50_000, lr=1e-4, warmup_steps=1000,
                       stats_windows=2048, log_every=20, checkpoint_every=1000, eval_every=5000,
                       eval_sequences=64, mesh="fsdp=8", sharding="zero2")


def _synth_tiny_ego() -> TrainConfig:
    # The ego-only baseline on synth-tiny's data stream, schedule and statistics (same rows, windows, frame
    # spacing, steps, lr): only the planner differs. It has one "ordering", action_only (no answer).
    return _synth_tiny().replace(name="synth-tiny-ego", model="synth-tiny-ego", orderings=("action_only",),
                                 eval_ordering="action_only", eval_intent_source="none", qa_mode="driving")


def _synth_tiny_va() -> TrainConfig:
    # A VA model: synth-tiny's model and recipe, every sample in action_only (memory, vision, ego state and
    # question in; no answer segment, so no language loss and no answer-conditioned action). All 8 rows train
    # the action (synth-tiny: 6, vqa_only has none). Evaluated unconditionally (intent none), as synth-tiny's
    # action_only row is. It reads the driving question only: with no answer there is nothing a grounded
    # question would train.
    return _synth_tiny().replace(name="synth-tiny-va", orderings=("action_only",), eval_ordering="action_only",
                                 eval_intent_source="none", qa_mode="driving")


def _synth_tiny_nointent() -> TrainConfig:
    # The paper's no-intent baseline: synth-tiny's recipe, data and schedule with the synth-tiny-nointent model
    # (its action head never sees an intent), evaluated unconditionally.
    return _synth_tiny().replace(name="synth-tiny-nointent", model="synth-tiny-nointent", eval_intent_source="none")


def _synth_tiny_proto() -> TrainConfig:
    # The prototype-grounded intent rows: synth-tiny's recipe, data and schedule with the synth-tiny-proto model.
    return _synth_tiny().replace(name="synth-tiny-proto", model="synth-tiny-proto")


TRAIN_PRESETS = {"tiny": _tiny, "synth-tiny": _synth_tiny, "synth-tiny-nointent": _synth_tiny_nointent,
                 "synth-tiny-proto": _synth_tiny_proto,
                 "synth-tiny-ego": _synth_tiny_ego,
                 "synth-tiny-va": _synth_tiny_va, "wod-qwen3vl-2b": _wod_qwen3vl_2b}


def get_train_config(name: str, **overrides) -> TrainConfig:
    return get_preset(TRAIN_PRESETS, name, "training", **overrides)


def to_dict(cfg: TrainConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["model_overrides"] = [[k, dict(v) if isinstance(v, tuple) else v] for k, v in cfg.model_overrides]
    return d


def from_dict(d: dict) -> TrainConfig:
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = set(d) - names
    if unknown:
        raise ConfigError(f"TrainConfig: unknown fields {sorted(unknown)}")
    d = dict(d)
    if "model_overrides" in d:
        d["model_overrides"] = tuple((k, v) for k, v in d["model_overrides"])
    if "orderings" in d:
        d["orderings"] = tuple(d["orderings"])
    return TrainConfig(**d)


# ------------------------------------------------------------------------------------------ RL post-training
RL_TRAINABLE = ("sft", "action_expert", "action_head")


def _rl_check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"RL config field `{name}`: {msg}")


@dataclass(frozen=True)
class RLConfig:
    """GRPO post-training on the RFS reward with Flow-GRPO SDE rollouts (paper "RL Post-Training" and its
    appendix; DESIGN.md section 6; :mod:`mindvla_jax.rl`). The defaults are the paper's recipe; fields the paper
    does not state say so."""

    name: str = "rl"
    # Rollouts: G per frame, B frames per step (the paper: 8 GPUs at batch size 1 each, 8 rollouts per sample).
    group_size: int = 8
    frames_per_step: int = 8
    # Optimizer updates per rollout round, each on B / minibatches frames; the first is on-policy, the others
    # off-policy (where the PPO clip acts). Not in the paper; Flow-GRPO makes two per sampling round.
    minibatches: int = 2
    noise_level: float = 0.7          # a of the SDE (not in the paper; Flow-GRPO's default)
    euler_steps: int = 0              # SDE steps per rollout; 0 = the model's deployed Euler steps
    cfg_scale: float | None = None    # Intent-CFG guidance of the rollouts; None = the model's
    ordering: str = "vqa_first"       # the deployed path: answer decoded, action conditioned on it
    intent_source: str = "predicted"
    # Objective.
    clip_eps: float = 0.2
    kl_beta: float = 0.008            # k3 KL against the frozen SFT copy
    adv_eps: float = 1e-4             # (r - mean) / (std + adv_eps) within a group
    # Optimiser: AdamW, constant lr, gradient clip 0.3 (paper appendix).
    lr: float = 5e-7
    weight_decay: float = 0.1
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    clip_norm: float = 0.3
    trainable: str = "sft"            # which parameters update (mindvla_jax.rl.grpo.trainable_mask)
    steps: int = 100                  # RL steps (rollout rounds)
    seed: int = 0
    # Frames: the rated frames of `split`, each streamed with the SFT model for its memory (mindvla_jax.rl.frames).
    split: str = "train"
    max_sequences: int = 0            # 0 = every sequence of the split
    on_nonfinite: str = "stop"
    sharding: str = "fsdp"
    mesh: str = ""
    log_every: int = 1
    checkpoint_every: int = 50
    keep_checkpoints: int = 3
    async_checkpointing: bool = True

    def __post_init__(self):
        for f in ("group_size", "frames_per_step", "minibatches", "steps", "log_every", "keep_checkpoints"):
            _rl_check(getattr(self, f) > 0, f, f"must be positive, got {getattr(self, f)}")
        _rl_check(self.group_size >= 2, "group_size", f"a group needs >= 2 rollouts to normalise, got {self.group_size}")
        _rl_check(self.frames_per_step % self.minibatches == 0, "minibatches",
               f"frames_per_step={self.frames_per_step} is not divisible by minibatches={self.minibatches}")
        _rl_check(self.noise_level > 0, "noise_level", f"must be > 0 (the SDE needs noise), got {self.noise_level}")
        _rl_check(self.euler_steps >= 0 and self.checkpoint_every >= 0 and self.max_sequences >= 0, "euler_steps",
               "euler_steps, checkpoint_every and max_sequences must be >= 0")
        _rl_check(self.cfg_scale is None or self.cfg_scale >= 0, "cfg_scale", f"must be >= 0, got {self.cfg_scale}")
        _rl_check(self.ordering in ORDERINGS and self.ordering != "vqa_only", "ordering",
               f"an ordering with an action, one of {tuple(o for o in ORDERINGS if o != 'vqa_only')}, got "
               f"{self.ordering!r}")
        _rl_check(self.intent_source in INTENT_SOURCES, "intent_source",
               f"one of {INTENT_SOURCES}, got {self.intent_source!r}")
        _rl_check(self.intent_source != "predicted" or self.ordering == "vqa_first", "intent_source",
               f"'predicted' needs the answer decoded before the action (vqa_first), not {self.ordering!r}")
        _rl_check(self.ordering != "action_first" or self.intent_source == "none", "intent_source",
               "action_first plans unconditionally: use 'none'")
        _rl_check(0 < self.clip_eps < 1 and self.kl_beta >= 0 and self.adv_eps > 0, "clip_eps",
               "clip_eps in (0, 1), kl_beta >= 0 and adv_eps > 0")
        _rl_check(self.lr > 0 and self.clip_norm > 0, "lr", "lr and clip_norm must be positive")
        _rl_check(self.trainable in RL_TRAINABLE, "trainable", f"one of {RL_TRAINABLE}, got {self.trainable!r}")
        _rl_check(self.on_nonfinite in ("stop", "skip"), "on_nonfinite", f"'stop' or 'skip', got {self.on_nonfinite!r}")
        _rl_check(self.sharding in SHARDING_MODES, "sharding", f"one of {SHARDING_MODES}, got {self.sharding!r}")

    def replace(self, **kw) -> "RLConfig":
        return replace(self, **kw)


def _rl() -> RLConfig:
    return RLConfig()


def _tiny_rl() -> RLConfig:
    # Tests: 4 frames x 8 rollouts, two updates per round; the lr of a learning test (the paper's 5e-7 moves a
    # random tiny model by nothing measurable in a few steps).
    return RLConfig(name="tiny-rl", frames_per_step=4, lr=1e-3, steps=3, checkpoint_every=2)


def _synth_tiny_rl() -> RLConfig:
    # After the synth-tiny main job, within 15 minutes on this machine (docs/rl.md "synth-tiny-rl"): 8 frames x 8
    # rollouts per step over the 480 rated train frames (2.5 passes). lr: the paper's 5e-7 is for a 2B model
    # trained at 1e-4; synth-tiny trains at 1e-3, and 1e-5 (1/100 of it) is what moved val RFS in 150 steps
    # (1e-4 diverged: KL 3.8 by step 15 and falling rewards; docs/departures.md).
    return RLConfig(name="synth-tiny-rl", lr=1e-5, steps=150, checkpoint_every=50, log_every=5)


RL_PRESETS = {"rl": _rl, "tiny-rl": _tiny_rl, "synth-tiny-rl": _synth_tiny_rl}


def get_rl_config(name: str, **overrides) -> RLConfig:
    return get_preset(RL_PRESETS, name, "RL", **overrides)


def rl_from_dict(d: dict) -> RLConfig:
    names = {f.name for f in dataclasses.fields(RLConfig)}
    unknown = set(d) - names
    if unknown:
        raise ConfigError(f"RLConfig: unknown fields {sorted(unknown)}")
    return RLConfig(**d)
