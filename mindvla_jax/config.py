"""The one config system: frozen dataclasses composed from small pieces, with named presets.

Every module reads its own piece (``cfg.text``, ``cfg.vision``, ``cfg.action``...). Configs are hashable, so
they can be static arguments of ``jax.jit``. ``validate()`` runs on construction of a :class:`ModelConfig`
and raises ``ConfigError`` with the field name and the offending value.

Presets (``get_model_config(name)``):
  * ``tiny``       -- unit tests; compiles in seconds.
  * ``synth-tiny`` -- the CPU main job on the embedded synthetic driving data.
  * ``synth-tiny-nointent`` -- the paper's no-intent baseline: ``synth-tiny`` whose action head is never
                      conditioned on an intent (``action.intent_conditioning=False``: every training sample and
                      every plan uses the unconditional row), at synth-tiny's cost.
  * ``synth-tiny-proto`` -- ``synth-tiny`` with the prototype-grounded intent rows
                      (``action.intent_prototypes``), for their ablation against the plain table.
  * ``synth-tiny-ego`` -- the ego-only baseline (``planner="ego_mlp"``): an MLP from the 16 past ego states to
                      the 20 future waypoints, no vision, language or memory (:mod:`mindvla_jax.model.ego`).
  * ``qwen3vl-2b`` -- the paper's dimensions (Qwen3-VL-2B text and vision sizes, 128 memory tokens, 20x6
                      action, action FFN width 1024, 4 action heads), the stock Qwen3-VL tokenizer's intent ids
                      and 128 answer slots; ``mindvla train --init-from`` takes text and vision sizes and token
                      ids from a Hugging Face checkpoint instead (mindvla_jax.hf.init).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace

ORDERINGS = ("vqa_first", "vqa_only", "action_first", "action_only")
INTENT_SOURCES = ("none", "trajectory", "gt", "predicted")
MEMORY_MODES = ("stream", "detached", "no_memory", "single_frame")
# What predicts the trajectory: "vla" the unified backbone (vision, language, memory, flow-matching action
# head); "ego_mlp" the ego-only baseline, an MLP over the past ego states (mindvla_jax.model.ego).
PLANNERS = ("vla", "ego_mlp")
# Modality letters used by the MoT grouping, as in the paper's "(V, L) + (M, S, A)":
#   M memory, V vision, S ego-state, L language (question and answer), A action. The token roles of
#   mindvla_jax.model.masks.ROLE_NAMES use the same letters with the same meaning (plus Q question, R response).
MODALITIES = "MVSLA"


def runnable_orderings(planner: str, trained: tuple[str, ...] = ORDERINGS) -> tuple[str, ...]:
    """The orderings a model trained under ``trained`` can be evaluated under: one with an answer needs a
    language head that some trained ordering taught (any but ``action_only``), one with an action an action
    head some trained ordering taught (any but ``vqa_only``). A VA model (``action_only`` alone) runs
    ``action_only`` only; the ego-only planner has no answer at all."""
    if planner == "ego_mlp":
        return ("action_only",)
    language = any(o != "action_only" for o in trained)
    action = any(o != "vqa_only" for o in trained)
    return tuple(o for o in ORDERINGS if (o == "action_only" or language) and (o == "vqa_only" or action))


def default_ordering(planner: str, trained: tuple[str, ...] = ORDERINGS) -> str:
    """``vqa_first`` (the paper's main setting) where the model can run it, else the first one it can."""
    ok = runnable_orderings(planner, trained)
    return "vqa_first" if "vqa_first" in ok else ok[0]


class ConfigError(ValueError):
    """A config field holds a value the model cannot run with."""


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"config field `{name}`: {msg}")


@dataclass(frozen=True)
class TextConfig:
    """Qwen3-VL text decoder (names follow Hugging Face ``Qwen3VLTextConfig``)."""

    vocab_size: int = 151936
    hidden_size: int = 2048
    intermediate_size: int = 6144
    num_layers: int = 28
    num_heads: int = 16
    num_kv_heads: int = 8
    head_dim: int = 128
    rms_norm_eps: float = 1e-6
    rope_theta: float = 5_000_000.0
    # Interleaved M-RoPE: frequencies are split into (temporal, height, width) sections; must sum to head_dim/2.
    mrope_section: tuple[int, int, int] = (24, 20, 20)
    mrope_interleaved: bool = True
    tie_word_embeddings: bool = True
    attention_bias: bool = False

    def validate(self) -> None:
        for f in ("vocab_size", "hidden_size", "intermediate_size", "num_layers", "num_heads", "num_kv_heads",
                  "head_dim"):
            _check(getattr(self, f) > 0, f"text.{f}", f"must be positive, got {getattr(self, f)}")
        _check(self.num_heads % self.num_kv_heads == 0, "text.num_kv_heads",
               f"num_heads={self.num_heads} must be a multiple of num_kv_heads={self.num_kv_heads}")
        _check(self.head_dim % 2 == 0, "text.head_dim", f"must be even for RoPE, got {self.head_dim}")
        _check(len(self.mrope_section) == 3 and sum(self.mrope_section) == self.head_dim // 2,
               "text.mrope_section",
               f"must have 3 entries summing to head_dim/2={self.head_dim // 2}, got {self.mrope_section}")


@dataclass(frozen=True)
class VisionConfig:
    """Qwen3-VL vision tower (names follow Hugging Face ``Qwen3VLVisionConfig``)."""

    depth: int = 24
    hidden_size: int = 1024
    intermediate_size: int = 4096
    num_heads: int = 16
    in_channels: int = 3
    patch_size: int = 16
    temporal_patch_size: int = 2
    spatial_merge_size: int = 2
    out_hidden_size: int = 2048
    num_position_embeddings: int = 2304
    deepstack_visual_indexes: tuple[int, ...] = (5, 11, 17)
    hidden_act: str = "gelu_pytorch_tanh"
    layer_norm_eps: float = 1e-6
    rope_theta: float = 10000.0  # base of the 2-D (axial) rotary embedding over patch rows and columns
    # Pixel normalisation after rescaling to [0, 1] (the Qwen3-VL checkpoints' preprocessor_config.json).
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    # Frozen ViT in training (pretrained backbones; the merger and DeepStack mergers train either way, as in the
    # paper); the CPU presets have no pretrained weights and train the whole tower.
    frozen: bool = True

    def validate(self) -> None:
        for f in ("depth", "hidden_size", "intermediate_size", "num_heads", "patch_size", "spatial_merge_size"):
            _check(getattr(self, f) > 0, f"vision.{f}", f"must be positive, got {getattr(self, f)}")
        _check(self.hidden_size % self.num_heads == 0, "vision.num_heads",
               f"hidden_size={self.hidden_size} not divisible by num_heads={self.num_heads}")
        _check((self.hidden_size // self.num_heads) % 4 == 0, "vision.num_heads",
               "head dim must be a multiple of 4 for the 2-D rotary embedding")
        side = int(round(self.num_position_embeddings ** 0.5))
        _check(side * side == self.num_position_embeddings, "vision.num_position_embeddings",
               f"must be a perfect square, got {self.num_position_embeddings}")
        for i in self.deepstack_visual_indexes:
            _check(0 <= i < self.depth, "vision.deepstack_visual_indexes",
                   f"index {i} outside the {self.depth} vision blocks")
        _check(self.hidden_act in ("gelu_pytorch_tanh", "gelu", "silu"), "vision.hidden_act",
               f"gelu_pytorch_tanh, gelu or silu, got {self.hidden_act!r}")
        _check(len(self.image_mean) == self.in_channels and len(self.image_std) == self.in_channels
               and all(s > 0 for s in self.image_std), "vision.image_std",
               f"image_mean/image_std need {self.in_channels} entries (std > 0), got {self.image_mean}, "
               f"{self.image_std}")


@dataclass(frozen=True)
class MoTConfig:
    """Mixture-of-Transformers grouping.

    ``groups`` lists modality strings; every modality letter of ``MODALITIES`` appears in exactly one group.
    Group 0 is the context group: it is the (pretrained) dense layer and inherits its widths. Other groups may
    be narrower: ``num_heads[g]`` query heads and ``intermediate_size[g]`` FFN width (``None`` = inherit).
    Dense is the special case of one group.
    """

    groups: tuple[str, ...] = ("VLMSA",)
    num_heads: tuple[int | None, ...] = (None,)
    intermediate_size: tuple[int | None, ...] = (None,)

    def validate(self, text: TextConfig) -> None:
        letters = "".join(self.groups)
        _check(sorted(letters) == sorted(MODALITIES), "mot.groups",
               f"every modality of {MODALITIES!r} must appear exactly once, got {self.groups}")
        _check(len(self.num_heads) == len(self.groups), "mot.num_heads",
               f"needs one entry per group ({len(self.groups)}), got {self.num_heads}")
        _check(len(self.intermediate_size) == len(self.groups), "mot.intermediate_size",
               f"needs one entry per group ({len(self.groups)}), got {self.intermediate_size}")
        for g in range(len(self.groups)):
            nq = self.group_heads(g, text)
            nkv = text.num_kv_heads
            _check(nq % nkv == 0 or nkv % nq == 0, f"mot.num_heads[{g}]",
                   f"{nq} query heads cannot share the {nkv} key/value heads (one must divide the other)")

    def group_of(self, modality: str) -> int:
        for g, letters in enumerate(self.groups):
            if modality in letters:
                return g
        raise ConfigError(f"config field `mot.groups`: modality {modality!r} is in no group")

    def group_heads(self, g: int, text: TextConfig) -> int:
        return self.num_heads[g] or text.num_heads

    def group_ffn(self, g: int, text: TextConfig) -> int:
        return self.intermediate_size[g] or text.intermediate_size


@dataclass(frozen=True)
class ActionConfig:
    """Flow-matching action head (paper: 20 waypoints x (x, y, vx, vy, ax, ay) at 4 Hz, 2 Euler steps)."""

    horizon: int = 20
    dim: int = 6
    num_past: int = 16
    # The two intent vocabularies of one checkpoint (mindvla_jax.intents; docs/architecture.md "Intent
    # rows"): the intent embedding has rows [0, num_intents) for WOD-E2E's 3 classes, then
    # [num_intents, num_intents + mindlabel_intents) for MindLabel's 20, then one unconditional row.
    num_intents: int = 3  # WOD-E2E: straight / left / right (the deployed vocabulary: the answer's first token)
    mindlabel_intents: int = 20  # MindLabel (mindvla_jax.intents.MINDLABEL_INTENTS); 0 = the WOD vocabulary only
    # Per training sample with a MindLabel label (``intent20 >= 0``), the chance that the action is conditioned
    # on its MindLabel row instead of its WOD row, so that the action head follows both vocabularies.
    mindlabel_prob: float = 0.5
    # False: the paper's no-intent baseline; the action head only ever sees the unconditional row.
    intent_conditioning: bool = True
    loss_weights: tuple[float, float, float] = (1.0, 0.5, 0.5)  # position, velocity, acceleration
    time_beta: tuple[float, float] = (1.5, 1.0)
    intent_dropout: float = 0.15
    euler_steps: int = 2
    cfg_scale: float = 1.5
    head_hidden: int = 0  # 0 = text hidden size
    # The prototype-grounded intent embedding (the paper names the refinement without details; this is the
    # project's design, docs/architecture.md "Prototype-grounded intent rows"): each class row adds a learned
    # projection of its class prototype, the mean normalised 20 x 6 action of the class's training frames.
    intent_prototypes: bool = False

    def validate(self) -> None:
        _check(self.dim == 6, "action.dim", f"the action is (x, y, vx, vy, ax, ay); got dim={self.dim}")
        _check(self.horizon > 0 and self.num_past > 0, "action.horizon", "horizon and num_past must be positive")
        _check(self.num_intents >= 1, "action.num_intents", f"must be >= 1, got {self.num_intents}")
        _check(0.0 <= self.intent_dropout < 1.0, "action.intent_dropout", f"must be in [0, 1), got {self.intent_dropout}")
        _check(self.mindlabel_intents >= 0, "action.mindlabel_intents", f"must be >= 0, got {self.mindlabel_intents}")
        _check(0.0 <= self.mindlabel_prob <= 1.0, "action.mindlabel_prob",
               f"must be in [0, 1], got {self.mindlabel_prob}")
        _check(self.euler_steps >= 1, "action.euler_steps", f"must be >= 1, got {self.euler_steps}")


@dataclass(frozen=True)
class EgoConfig:
    """The ego-only baseline planner (``ModelConfig.planner = "ego_mlp"``, :mod:`mindvla_jax.model.ego`): an MLP
    of ``hidden`` SiLU layers from the 16 past ego states (positions, velocities, accelerations in the ego
    frame, 96 numbers) to the normalised 20 x 6 action, regressed with the action head's per-channel L2."""

    hidden: tuple[int, ...] = (256, 256)

    def validate(self) -> None:
        _check(len(self.hidden) >= 1 and all(h > 0 for h in self.hidden), "ego.hidden",
               f"needs at least one positive width, got {self.hidden}")


@dataclass(frozen=True)
class MemoryConfig:
    """Streaming memory channel and propagation transformer (paper appendix, DESIGN.md section 3)."""

    enabled: bool = True
    num_entries: int = 2        # N_g
    num_tokens: int = 128       # N_m
    num_layers: int = 6         # Q-Former cross-attention layers
    num_heads: int = 16
    mlp_ratio: int = 4
    dt_scale: float = 1.0       # seconds; the normalised time offset is dt / dt_scale
    pos_scale: float = 10.0     # metres; the modulation feature's translation is (dx, dy) / pos_scale
    # Ablation switches of the paper's streaming table.
    # "stream" | "detached" (gradient stopped at every write) | "no_memory" (streaming schedule, empty
    # channel) | "single_frame" (no memory tokens); see mindvla_jax.memory.stream.
    mode: str = "stream"

    def validate(self, hidden: int) -> None:
        _check(self.num_entries >= 1 and self.num_tokens >= 1, "memory.num_tokens", "must be positive")
        _check(hidden % self.num_heads == 0, "memory.num_heads",
               f"hidden size {hidden} not divisible by {self.num_heads} heads")
        _check(self.mode in MEMORY_MODES, "memory.mode", f"must be one of {MEMORY_MODES}, got {self.mode!r}")
        _check(self.dt_scale > 0, "memory.dt_scale", f"must be positive seconds, got {self.dt_scale}")
        _check(self.pos_scale > 0, "memory.pos_scale", f"must be positive metres, got {self.pos_scale}")
        _check(self.num_layers >= 1 and self.mlp_ratio >= 1, "memory.num_layers",
               f"num_layers and mlp_ratio must be >= 1, got {self.num_layers}, {self.mlp_ratio}")


@dataclass(frozen=True)
class TokenConfig:
    """Sizes of the per-frame token segments and the special token ids the prompt format needs."""

    num_views: int = 8
    image_size: tuple[int, int] = (224, 256)  # (height, width) after resizing; multiple of patch * merge
    question_len: int = 48
    answer_len: int = 32
    num_state_tokens: int = 3  # position, velocity, acceleration MLPs
    # Special ids (Qwen3-VL defaults; the synthetic tokenizer overrides them).
    vision_start_id: int = 151652
    vision_end_id: int = 151653
    image_pad_id: int = 151655
    video_pad_id: int = 151656  # unused by the driving model; kept for the Hugging Face config round trip
    answer_start_id: int = 151644  # <|im_start|>: the answer segment's first slot, predicts the intent token
    eos_id: int = 151645  # <|im_end|>
    pad_id: int = 151643
    intent_token_ids: tuple[int, ...] = ()  # token id of each WOD intent class, in class order
    mindlabel_token_ids: tuple[int, ...] = ()  # token id of each MindLabel intent class, in class order

    def validate(self, vision: VisionConfig) -> None:
        unit = vision.patch_size * vision.spatial_merge_size
        h, w = self.image_size
        _check(h % unit == 0 and w % unit == 0, "tokens.image_size",
               f"{self.image_size} must be a multiple of patch_size*spatial_merge_size={unit}")
        _check(self.num_views >= 1, "tokens.num_views", f"must be >= 1, got {self.num_views}")
        _check(self.answer_len >= 2, "tokens.answer_len", "needs room for the answer-start token and one more")

    def tokens_per_view(self, vision: VisionConfig) -> int:
        unit = vision.patch_size * vision.spatial_merge_size
        return (self.image_size[0] // unit) * (self.image_size[1] // unit)


@dataclass(frozen=True)
class DataConfig:
    """Input pipeline (``mindvla_jax.data.pipeline``): windows of consecutive frames of WOD-E2E format shards.

    A window is ``window`` frames ``frame_step`` apart (positions in the index-sorted sequence; ``frame_step_s`` > 0
    gives the step in seconds instead), one window every
    ``stride`` positions; image size and number of views come from :class:`TokenConfig`.
    """

    cameras: tuple[str, ...] = ()  # WOD camera names in model order; () = the first tokens.num_views of CAMERA_NAMES
    window: int = 4
    stride: int = 4
    frame_step: int = 1
    frame_step_s: float = 0.0      # > 0: the frame step in seconds (overrides frame_step; see data.streams)
    pad_short: bool = True         # a sequence shorter than one window gives one padded window
    batch_size: int = 8
    drop_remainder: bool = True
    shuffle: bool = True
    seed: int = 0
    num_epochs: int | None = None  # None = repeat forever
    # "driving" (driving question) | "random" (any sidecar QA pair, seeded) | "mixed" (driving for half the
    # frames, a grounded question otherwise: data.pipeline.choose_qa)
    qa_mode: str = "driving"
    on_corrupt: str = "raise"      # "raise" | "skip" (drop and count corrupt records)
    # Decode worker processes (grain ``mp_prefetch``); 0 = decode on a prefetch thread of the reading process;
    # None = auto (``data.pipeline.resolve_workers``): none for small JPEGs (synthetic), half the cores for real shards.
    worker_count: int | None = None

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        for f in ("window", "stride", "frame_step", "batch_size"):
            _check(getattr(self, f) >= 1, f"data.{f}", f"must be >= 1, got {getattr(self, f)}")
        _check(self.frame_step_s >= 0, "data.frame_step_s", f"must be >= 0 seconds, got {self.frame_step_s}")
        _check(self.worker_count is None or self.worker_count >= 0, "data.worker_count",
               f"must be None (auto) or >= 0, got {self.worker_count}")
        _check(self.num_epochs is None or self.num_epochs >= 1, "data.num_epochs",
               f"must be None or >= 1, got {self.num_epochs}")
        _check(self.qa_mode in ("driving", "random", "mixed"), "data.qa_mode",
               f"must be 'driving', 'random' or 'mixed', got {self.qa_mode!r}")
        _check(self.on_corrupt in ("raise", "skip"), "data.on_corrupt",
               f"must be 'raise' or 'skip', got {self.on_corrupt!r}")
        _check(len(set(self.cameras)) == len(self.cameras), "data.cameras", f"duplicates in {self.cameras}")


@dataclass(frozen=True)
class ModelConfig:
    text: TextConfig = field(default_factory=TextConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    mot: MoTConfig = field(default_factory=MoTConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    tokens: TokenConfig = field(default_factory=TokenConfig)
    # "vla" (the model) or "ego_mlp" (the ego-only baseline; its text/vision/mot sections are not built, the
    # token and action sections still shape its data and targets). See PLANNERS.
    planner: str = "vla"
    ego: EgoConfig = field(default_factory=EgoConfig)
    # Compute dtype for activations and matmuls; parameters stay in `param_dtype` (fp32 master weights).
    dtype: str = "float32"
    param_dtype: str = "float32"
    # The one remat policy, applied to each layer body of the decoder and vision scans and nowhere else:
    # "none" | "full" | "dots" (see mindvla_jax.model.backbone.REMAT_POLICIES).
    remat: str = "none"
    # Run the stacked decoder / ViT layers with jax.lax.scan (one compiled layer). False unrolls them (and the
    # frame scan of training) into straight-line code: same numbers, long compiles, and XLA cost analysis that
    # counts every layer (it counts a while-loop body once).
    scan_layers: bool = True

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        self.text.validate()
        self.vision.validate()
        self.mot.validate(self.text)
        self.action.validate()
        self.memory.validate(self.text.hidden_size)
        self.tokens.validate(self.vision)
        self.ego.validate()
        _check(self.planner in PLANNERS, "planner", f"one of {PLANNERS}, got {self.planner!r}")
        _check(self.planner != "ego_mlp" or not self.memory.enabled, "memory.enabled",
               "the ego-only planner (planner='ego_mlp') has no streaming memory; set memory.enabled False")
        _check(self.vision.out_hidden_size == self.text.hidden_size, "vision.out_hidden_size",
               f"must equal text.hidden_size={self.text.hidden_size}, got {self.vision.out_hidden_size}")
        _check(self.dtype in ("float32", "bfloat16"), "dtype", f"float32 or bfloat16, got {self.dtype!r}")
        _check(self.param_dtype in ("float32", "bfloat16"), "param_dtype",
               f"float32 or bfloat16, got {self.param_dtype!r}")
        _check(self.remat in ("none", "full", "dots"), "remat", f"none, full or dots, got {self.remat!r}")
        if self.tokens.intent_token_ids:
            _check(len(self.tokens.intent_token_ids) == self.action.num_intents, "tokens.intent_token_ids",
                   f"needs one id per intent class ({self.action.num_intents}), got {self.tokens.intent_token_ids}")
        if self.tokens.mindlabel_token_ids:
            _check(len(self.tokens.mindlabel_token_ids) == self.action.mindlabel_intents, "tokens.mindlabel_token_ids",
                   f"needs one id per MindLabel class ({self.action.mindlabel_intents}), got "
                   f"{len(self.tokens.mindlabel_token_ids)} ids")
            both = tuple(self.tokens.intent_token_ids) + tuple(self.tokens.mindlabel_token_ids)
            _check(len(set(both)) == len(both), "tokens.mindlabel_token_ids",
                   f"the WOD and MindLabel intent token ids must all differ, got {both}")

    @property
    def hidden(self) -> int:
        return self.text.hidden_size

    def replace(self, **kw) -> "ModelConfig":
        return replace(self, **kw)


def _tiny() -> ModelConfig:
    text = TextConfig(vocab_size=128, hidden_size=64, intermediate_size=128, num_layers=2, num_heads=4,
                      num_kv_heads=2, head_dim=16, rope_theta=10000.0, mrope_section=(4, 2, 2))
    vision = VisionConfig(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=8,
                          out_hidden_size=64, num_position_embeddings=16, deepstack_visual_indexes=(0,),
                          frozen=False)
    tokens = TokenConfig(num_views=2, image_size=(32, 32), question_len=6, answer_len=5,
                         vision_start_id=120, vision_end_id=121, image_pad_id=122, answer_start_id=123,
                         eos_id=124, pad_id=0, intent_token_ids=(125, 126, 127),
                         mindlabel_token_ids=tuple(range(100, 120)))
    # 2 layers: unrolled compiles ~25% faster than scanned on CPU (measured; the scan pays off with depth).
    return ModelConfig(
        text=text, vision=vision, tokens=tokens,
        mot=MoTConfig(groups=("VL", "MSA"), num_heads=(None, 2), intermediate_size=(None, 64)),
        action=ActionConfig(),
        memory=MemoryConfig(num_entries=2, num_tokens=4, num_layers=2, num_heads=4),
        scan_layers=False,
    )


# The synthetic tokenizer's ids of the MindLabel intent tokens: data.prompt.SPECIAL_TOKENS appends them after
# the 9 original special tokens, so every earlier id (0..8) is unchanged.
SYNTH_MINDLABEL_TOKEN_IDS = tuple(range(9, 29))


def _synth_tiny() -> ModelConfig:
    # Sized so that a few thousand steps train in ~10 minutes on two CPU cores. Vocab matches the synthetic
    # tokenizer's size cap (mindvla_jax.data.synthetic), special ids are filled in from the tokenizer.
    text = TextConfig(vocab_size=512, hidden_size=128, intermediate_size=256, num_layers=3, num_heads=4,
                      num_kv_heads=2, head_dim=32, rope_theta=10000.0, mrope_section=(8, 4, 4))
    vision = VisionConfig(depth=2, hidden_size=64, intermediate_size=128, num_heads=2, patch_size=8,
                          out_hidden_size=128, num_position_embeddings=64, deepstack_visual_indexes=(0,),
                          frozen=False)
    # All 8 WOD cameras at 32 x 48 (6 merged tokens a view, 64 vision tokens): 1.26x the matmul FLOPs of the
    # former 3 views at 48 x 64 (9.5 vs 7.6 GFLOP a step, jaxpr count), where 8 views at 48 x 64 cost 2.05x
    # and would not fit the main job's 20 minutes (docs/training.md, "Main job budget").
    # 13 answer slots: answer start, WOD intent, MindLabel intent, up to 9 words, eos. With 12 the MindLabel
    # token cut the last word of 89 of 4800 sidecar answers (3 generated train sequences); with 13 none.
    tokens = TokenConfig(num_views=8, image_size=(32, 48), question_len=16, answer_len=13,
                         vision_start_id=1, vision_end_id=2, image_pad_id=3, answer_start_id=4, eos_id=5,
                         pad_id=0, intent_token_ids=(6, 7, 8), mindlabel_token_ids=SYNTH_MINDLABEL_TOKEN_IDS)
    return ModelConfig(
        text=text, vision=vision, tokens=tokens,
        mot=MoTConfig(groups=("VL", "MSA"), num_heads=(None, 2), intermediate_size=(None, 128)),
        action=ActionConfig(),
        memory=MemoryConfig(num_entries=2, num_tokens=8, num_layers=2, num_heads=4),
        scan_layers=False,
    )


# Ids the stock Qwen3-VL tokenizer gives the three intent tokens when they are added to it: its vocabulary
# ends at 151668 (``</think>``), so ``<|intent_straight|>``, ``<|intent_left|>``, ``<|intent_right|>`` become
# 151669, 151670, 151671, inside the 151936-row embedding table. ``mindvla train --init-from`` resolves them
# from the checkpoint's own tokenizer instead (mindvla_jax.hf.init), and the prompt encoder refuses a
# tokenizer that disagrees, so the ids are never silently wrong.
QWEN3VL_INTENT_TOKEN_IDS = (151669, 151670, 151671)
# The 20 MindLabel intent tokens are added after the WOD ones (151672..151691), still inside the 151936 rows.
QWEN3VL_MINDLABEL_TOKEN_IDS = tuple(range(151672, 151692))
# Answer slots of the 2B preset: the paper's answers average about 81 tokens (its latency table decodes
# "~81 tok"); 128 slots hold answer start + intent + ~125 words + eos, i.e. 1.5x the mean, so the long tail
# is rarely cut, and keep the segment a multiple of 128 for the accelerator's tiles.
QWEN3VL_ANSWER_LEN = 128


def _qwen3vl_2b() -> ModelConfig:
    # Qwen3-VL-2B: text 2048 wide, 28 layers, 16 q / 8 kv heads of 128; vision 24 blocks of 1024.
    return ModelConfig(
        text=TextConfig(),
        vision=VisionConfig(),
        mot=MoTConfig(groups=("VL", "MSA"), num_heads=(None, 4), intermediate_size=(None, 1024)),
        action=ActionConfig(),
        memory=MemoryConfig(),
        tokens=TokenConfig(answer_len=QWEN3VL_ANSWER_LEN, intent_token_ids=QWEN3VL_INTENT_TOKEN_IDS,
                           mindlabel_token_ids=QWEN3VL_MINDLABEL_TOKEN_IDS),
        dtype="bfloat16",
        remat="full",
    )


def _synth_tiny_ego() -> ModelConfig:
    # The synth-tiny token and action sections (so its data, targets and statistics are synth-tiny's exactly),
    # with the ego-only MLP as the planner. Two layers of 256 (~0.12 M parameters): small, as the input is 96
    # numbers (docs/training.md "Baselines").
    base = _synth_tiny()
    return base.replace(planner="ego_mlp", ego=EgoConfig(hidden=(256, 256)),
                        memory=replace(base.memory, enabled=False))


def _synth_tiny_nointent() -> ModelConfig:
    # The paper's no-intent baseline: synth-tiny exactly (same size, tokens and answer format, so the same
    # data and cost), but its action head is never conditioned on an intent.
    base = _synth_tiny()
    return base.replace(action=replace(base.action, intent_conditioning=False))


def _synth_tiny_proto() -> ModelConfig:
    # The prototype-grounded intent rows (action.intent_prototypes), otherwise synth-tiny exactly: its
    # ablation against the plain table (docs/architecture.md).
    base = _synth_tiny()
    return base.replace(action=replace(base.action, intent_prototypes=True))


MODEL_PRESETS = {"tiny": _tiny, "synth-tiny": _synth_tiny, "synth-tiny-nointent": _synth_tiny_nointent,
                 "synth-tiny-proto": _synth_tiny_proto, "synth-tiny-ego": _synth_tiny_ego,
                 "qwen3vl-2b": _qwen3vl_2b}


def get_preset(presets: dict, name: str, kind: str, **overrides):
    """Build preset ``name`` of a preset table, optionally with top-level fields replaced."""
    if name not in presets:
        raise ConfigError(f"unknown {kind} preset {name!r}; choose one of {sorted(presets)}")
    cfg = presets[name]()
    return replace(cfg, **overrides) if overrides else cfg


def get_model_config(name: str, **overrides) -> ModelConfig:
    """Return a named model preset, optionally with top-level fields replaced."""
    return get_preset(MODEL_PRESETS, name, "model", **overrides)


def model_overrides(base: ModelConfig, new: ModelConfig) -> tuple[tuple[str, object], ...]:
    """The difference ``new - base`` in the ``TrainConfig.model_overrides`` form: ``(field, value)`` for a
    changed top-level field, ``(field, {sub: value})`` with only the changed fields of a nested config.
    Applying it to ``base`` gives ``new`` again, so a config edited on the command line (or resolved from a
    Hugging Face checkpoint) is stored as its preset name plus these overrides."""
    out = []
    for f in dataclasses.fields(ModelConfig):
        a, b = getattr(base, f.name), getattr(new, f.name)
        if a == b:
            continue
        if dataclasses.is_dataclass(a):
            out.append((f.name, {g.name: getattr(b, g.name) for g in dataclasses.fields(a)
                                 if getattr(a, g.name) != getattr(b, g.name)}))
        else:
            out.append((f.name, b))
    return tuple(out)


def to_dict(cfg) -> dict:
    """Plain-dict form of any config dataclass (for JSON assets)."""
    return dataclasses.asdict(cfg)


def from_dict(cls, d: dict):
    """Inverse of :func:`to_dict` for nested config dataclasses; unknown keys are an error."""
    kwargs = {}
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(names)
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    for k, v in d.items():
        sub = names[k].type
        sub_cls = {"TextConfig": TextConfig, "VisionConfig": VisionConfig, "MoTConfig": MoTConfig,
                   "ActionConfig": ActionConfig, "MemoryConfig": MemoryConfig,
                   "TokenConfig": TokenConfig, "EgoConfig": EgoConfig}.get(
                       sub if isinstance(sub, str) else getattr(sub, "__name__", ""))
        if sub_cls is not None and isinstance(v, dict):
            v = from_dict(sub_cls, v)
        elif isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kwargs[k] = v
    return cls(**kwargs)
