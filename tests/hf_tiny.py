"""Tiny random Hugging Face Qwen3-VL models built locally (no hub) for the parity tests.

Every parameter is re-drawn (norm scales around 1, biases non-zero) so that a swapped or missing tensor
cannot hide behind HF's ones/zeros initialisation.
"""

from __future__ import annotations

import numpy as np

# Two configurations that differ in GQA ratio, head dims, tying, biases, patch size and DeepStack depth.
CONFIGS = {
    "gqa2": dict(
        text_config=dict(vocab_size=160, hidden_size=64, intermediate_size=96, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16, rms_norm_eps=1e-6,
                         rope_parameters=dict(rope_type="default", rope_theta=10000.0, mrope_section=[4, 2, 2],
                                              mrope_interleaved=True)),
        vision_config=dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=8,
                           temporal_patch_size=2, spatial_merge_size=2, out_hidden_size=64,
                           num_position_embeddings=16, deepstack_visual_indexes=[0]),
        tie_word_embeddings=False,
    ),
    "gqa6_tied_bias": dict(
        text_config=dict(vocab_size=160, hidden_size=48, intermediate_size=80, num_hidden_layers=3,
                         num_attention_heads=6, num_key_value_heads=1, head_dim=8, attention_bias=True,
                         rope_parameters=dict(rope_type="default", rope_theta=50000.0, mrope_section=[2, 1, 1],
                                              mrope_interleaved=True)),
        vision_config=dict(depth=3, hidden_size=48, intermediate_size=40, num_heads=4, patch_size=4,
                           temporal_patch_size=2, spatial_merge_size=2, out_hidden_size=48,
                           num_position_embeddings=36, deepstack_visual_indexes=[0, 2]),
        tie_word_embeddings=True,
    ),
}
# Special ids inside the tiny vocabulary.
IDS = dict(image_token_id=150, video_token_id=151, vision_start_token_id=152, vision_end_token_id=153)


def build(name: str, seed: int = 0):
    """A randomised ``Qwen3VLForConditionalGeneration`` (fp32, eager attention, eval mode)."""
    import torch
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    torch.manual_seed(seed)
    cfg = Qwen3VLConfig(**CONFIGS[name], **IDS)
    cfg._attn_implementation = "eager"
    model = Qwen3VLForConditionalGeneration(cfg).eval()
    with torch.no_grad():
        for pname, p in model.named_parameters():
            if pname.endswith(".weight") and p.ndim == 1:  # LayerNorm / RMSNorm scales
                p.copy_(1.0 + 0.1 * torch.randn_like(p))
            elif pname.endswith("bias"):
                p.copy_(0.05 * torch.randn_like(p))
            else:
                p.copy_(0.08 * torch.randn_like(p))
    return model


def tokenizer(path, extra: int = 0) -> str:
    """A word-level tokenizer whose special tokens sit on the tiny models' ids (150..156), saved to ``path``.
    ``extra`` more words after them fill the vocabulary up, so that added tokens need new embedding rows."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    from mindvla_jax.hf import prompt

    words = ["[UNK]", "what", "should", "the", "car", "do", "?", "turn", "left", "slow", "down", "user",
             "assistant", "."]
    words += [f"w{i}" for i in range(150 - len(words))]
    specials = [prompt.IMAGE_PAD, prompt.VIDEO_PAD, prompt.VISION_START, prompt.VISION_END,
                prompt.PAD, prompt.ANSWER_START, prompt.EOS]
    vocab = {w: i for i, w in enumerate(words + specials + [f"x{i}" for i in range(extra)])}
    tk = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tk.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    tok = PreTrainedTokenizerFast(tokenizer_object=tk, unk_token="[UNK]", pad_token=prompt.PAD,
                                  eos_token=prompt.EOS, extra_special_tokens=specials)
    tok.save_pretrained(str(path))
    return str(path)


def save(model, path) -> str:
    model.save_pretrained(str(path))
    return str(path)


def hf_forward(model, input_ids, pixel_values=None, image_grid_thw=None, attention_mask=None):
    """Logits of the torch model, with the mm_token_type_ids the processor would give."""
    import torch

    ids = torch.as_tensor(np.asarray(input_ids), dtype=torch.long)
    kw = {}
    if pixel_values is not None:
        kw = dict(pixel_values=torch.as_tensor(np.asarray(pixel_values)),
                  image_grid_thw=torch.as_tensor(np.asarray(image_grid_thw), dtype=torch.long),
                  mm_token_type_ids=(ids == IDS["image_token_id"]).int())
    if attention_mask is not None:
        kw["attention_mask"] = torch.as_tensor(np.asarray(attention_mask), dtype=torch.long)
    with torch.no_grad():
        return model(input_ids=ids, **kw).logits.numpy()


def rel_err(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    return float(np.abs(ours - ref).max() / np.abs(ref).max())
