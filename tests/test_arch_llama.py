"""The Llama decoder layer computes what transformers' LlamaDecoderLayer computes (same weights)."""

import pytest
import torch
import transformers
from transformers.models.llama import modeling_llama as hf

from edgenav.arch.config import LlamaConfig, RopeScaling
from edgenav.arch.llama import LlamaBackbone, LlamaDecoderLayer, RotaryEmbedding, rope_inv_freq

ROPE_LLAMA3 = RopeScaling("llama3", 32.0, 1.0, 4.0, 64)


def small(kv_heads: int, rope: RopeScaling | None = None) -> LlamaConfig:
    return LlamaConfig(
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=kv_heads,
        vocab_size=50,
        rope_theta=10000.0,
        rope_scaling=rope,
        max_position_embeddings=256,
    )


def hf_config(cfg: LlamaConfig) -> transformers.LlamaConfig:
    rope = {"rope_type": "default", "rope_theta": cfg.rope_theta}
    if cfg.rope_scaling is not None:
        s = cfg.rope_scaling
        rope |= {
            "rope_type": s.rope_type,
            "factor": s.factor,
            "low_freq_factor": s.low_freq_factor,
            "high_freq_factor": s.high_freq_factor,
            "original_max_position_embeddings": s.original_max_position_embeddings,
        }
    return transformers.LlamaConfig(
        hidden_size=cfg.hidden_size,
        intermediate_size=cfg.intermediate_size,
        num_hidden_layers=cfg.num_hidden_layers,
        num_attention_heads=cfg.num_attention_heads,
        num_key_value_heads=cfg.num_key_value_heads,
        vocab_size=cfg.vocab_size,
        rms_norm_eps=cfg.rms_norm_eps,
        max_position_embeddings=cfg.max_position_embeddings,
        rope_parameters=rope,
        attn_implementation="eager",
    )


def hf_reference(cfg: LlamaConfig, seed: int = 0):
    """A transformers layer with random (non-trivial) weights, and ours loaded from it."""
    torch.manual_seed(seed)
    hc = hf_config(cfg)
    ref = hf.LlamaDecoderLayer(hc, layer_idx=0).eval()
    with torch.no_grad():
        for p in ref.parameters():
            p.copy_(torch.randn_like(p) * 0.1 + (1.0 if p.ndim == 1 else 0.0))
    ours = LlamaDecoderLayer(cfg).eval()
    ours.load_state_dict(ref.state_dict(), strict=True)
    return ref, ours, hf.LlamaRotaryEmbedding(hc)


def hf_forward(ref, rotary, x: torch.Tensor) -> torch.Tensor:
    t = x.shape[1]
    pos = torch.arange(t)[None]
    mask = torch.full((t, t), torch.finfo(x.dtype).min).triu(1)[None, None]
    return ref(x, attention_mask=mask, position_ids=pos, position_embeddings=rotary(x, pos))


@pytest.mark.parametrize("kv_heads", [4, 2, 1], ids=["mha", "gqa", "mqa"])
def test_decoder_layer_matches_transformers(kv_heads):
    cfg = small(kv_heads)
    ref, ours, rotary = hf_reference(cfg)
    x = torch.randn(2, 7, cfg.hidden_size, generator=torch.Generator().manual_seed(1))
    cos, sin = RotaryEmbedding(cfg)(torch.arange(7)[None].expand(2, 7))
    with torch.no_grad():
        expected = hf_forward(ref, rotary, x)
        got, key, value = ours(x, cos, sin)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    assert key.shape == value.shape == (2, kv_heads, 7, cfg.head_dim)


@pytest.mark.parametrize("kv_heads", [4, 2])
def test_kv_cache_continuation_matches_full_sequence(kv_heads):
    """Prefill 5 tokens, then 3 more with the cache == transformers on all 8 tokens."""
    cfg = small(kv_heads, ROPE_LLAMA3)
    ref, ours, rotary = hf_reference(cfg, seed=3)
    x = torch.randn(1, 8, cfg.hidden_size, generator=torch.Generator().manual_seed(2))
    rope = RotaryEmbedding(cfg)
    with torch.no_grad():
        expected = hf_forward(ref, rotary, x)
        _, k, v = ours(x[:, :5], *rope(torch.arange(5)[None]))
        got, k2, v2 = ours(x[:, 5:], *rope(torch.arange(5, 8)[None]), k, v)
    torch.testing.assert_close(got, expected[:, 5:], atol=1e-5, rtol=1e-5)
    assert k2.shape[2] == v2.shape[2] == 8


def test_llama3_rope_scaling_matches_transformers():
    cfg = small(2, RopeScaling("llama3", 32.0, 1.0, 4.0, 8192))
    hc = hf_config(cfg)
    inv_ref, _ = hf.ROPE_INIT_FUNCTIONS["llama3"](hc, "cpu")
    torch.testing.assert_close(rope_inv_freq(cfg), inv_ref.float(), atol=0, rtol=1e-6)
    assert not torch.allclose(rope_inv_freq(cfg), rope_inv_freq(small(2)))


def test_backbone_matches_transformers_model_and_early_stop():
    cfg = small(2)
    torch.manual_seed(0)
    ref = hf.LlamaModel(hf_config(cfg)).eval()
    ours = LlamaBackbone(cfg).eval()
    ours.load_state_dict(ref.state_dict(), strict=True)
    ids = torch.randint(0, cfg.vocab_size, (1, 6), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = ref(ids).last_hidden_state
        got, cache = ours(ids)
        h = ours.embed_tokens(ids)
        cos, sin = ours.rope(6)
        one, partial = ours.run_layers(h, cos, sin, 0, 1)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    assert partial[1] is None and partial[0][0].shape == (1, 2, 6, cfg.head_dim)
    assert not torch.allclose(ours.norm(one), got)  # stopping after layer 1 is not full depth
