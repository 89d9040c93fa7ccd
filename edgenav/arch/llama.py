"""A Llama-style decoder (RMSNorm, rotary embeddings, grouped-query attention, SwiGLU).

Module and parameter names are HF's (``model.layers.N.self_attn.q_proj`` ...), all linears are
plain ``nn.Linear`` so peft LoRA and bitsandbytes replacement find them. The KV cache is passed
explicitly as tensors (no cache object), which keeps one layer exportable as an ONNX template
with inputs ``past_key``/``past_value`` and outputs the present key/value.
Attention is written as matmul-softmax-matmul (not SDPA) so the exported graph shows the
attention pattern with plain ONNX ops that every runtime and the emulator understand.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from edgenav.arch.config import LlamaConfig, RopeScaling


class RMSNorm(nn.Module):
    """x / rms(x) * weight, computed in float32 like HF's LlamaRMSNorm."""

    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * h.to(x.dtype)


# ----------------------------------------------------------------------------- rotary


def _scale_default(inv_freq: Tensor, s: RopeScaling) -> Tensor:
    return inv_freq


def _scale_linear(inv_freq: Tensor, s: RopeScaling) -> Tensor:
    return inv_freq / s.factor


def _scale_llama3(inv_freq: Tensor, s: RopeScaling) -> Tensor:
    """Llama 3.1+: long wavelengths divided by ``factor``, short kept, a smooth ramp between."""
    low_wavelen = s.original_max_position_embeddings / s.low_freq_factor
    high_wavelen = s.original_max_position_embeddings / s.high_freq_factor
    wavelen = 2 * math.pi / inv_freq
    scaled = torch.where(wavelen > low_wavelen, inv_freq / s.factor, inv_freq)
    smooth = (s.original_max_position_embeddings / wavelen - s.low_freq_factor) / (
        s.high_freq_factor - s.low_freq_factor
    )
    smoothed = (1 - smooth) * scaled / s.factor + smooth * scaled
    medium = (wavelen >= high_wavelen) & (wavelen <= low_wavelen)
    return torch.where(medium, smoothed, scaled)


ROPE_SCALINGS = {"default": _scale_default, "linear": _scale_linear, "llama3": _scale_llama3}


def rope_inv_freq(cfg: LlamaConfig) -> Tensor:
    """Inverse frequencies [head_dim / 2] (float32), with the config's rope scaling applied."""
    dim = cfg.head_dim
    inv = 1.0 / (cfg.rope_theta ** (torch.arange(0, dim, 2, dtype=torch.int64).float() / dim))
    scaling = cfg.rope_scaling or RopeScaling()
    return ROPE_SCALINGS[scaling.rope_type](inv, scaling)


class RotaryEmbedding(nn.Module):
    """position ids [B, T] -> (cos, sin) [B, T, head_dim], HF's half-split layout."""

    def __init__(self, cfg: LlamaConfig):
        super().__init__()
        self.register_buffer("inv_freq", rope_inv_freq(cfg), persistent=False)

    def forward(self, position_ids: Tensor, dtype: torch.dtype = torch.float32):
        freqs = position_ids[..., None].float() * self.inv_freq.to(position_ids.device)
        emb = torch.cat((freqs, freqs), dim=-1)
        return emb.cos().to(dtype), emb.sin().to(dtype)


def rotate_half(x: Tensor) -> Tensor:
    half = x.shape[-1] // 2  # slices, not chunk(): chunk exports as an ONNX sequence op
    return torch.cat((-x[..., half:], x[..., :half]), dim=-1)


def apply_rotary(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """x [B, H, T, hd]; cos/sin [B, T, hd] broadcast over heads."""
    cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
    return x * cos + rotate_half(x) * sin


# ----------------------------------------------------------------------------- attention


def attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None) -> Tensor:
    """softmax(q k^T / sqrt(d) + mask) v with q [B,H,T,d], k/v [B,H,S,d]; mask True = keep."""
    scores = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(q.shape[-1]))
    if mask is not None:
        scores = scores.masked_fill(~mask, torch.finfo(scores.dtype).min)
    probs = torch.softmax(scores.float(), dim=-1).to(q.dtype)
    return torch.matmul(probs, v)


def causal_mask(seq: int, past: int, device: torch.device) -> Tensor:
    """[seq, past + seq] bool: query i (absolute position past + i) sees keys j <= past + i."""
    q_pos = torch.arange(seq, device=device) + past
    k_pos = torch.arange(past + seq, device=device)
    return k_pos[None, :] <= q_pos[:, None]


class LlamaAttention(nn.Module):
    def __init__(self, cfg: LlamaConfig, layer_idx: int = 0):
        super().__init__()
        self.layer_idx = layer_idx
        self.num_heads, self.num_kv = cfg.num_attention_heads, cfg.num_key_value_heads
        self.head_dim = cfg.head_dim
        d, bias = cfg.hidden_size, cfg.attention_bias
        q, kv = self.num_heads * self.head_dim, self.num_kv * self.head_dim
        self.q_proj = nn.Linear(d, q, bias=bias)
        self.k_proj = nn.Linear(d, kv, bias=bias)
        self.v_proj = nn.Linear(d, kv, bias=bias)
        self.o_proj = nn.Linear(q, d, bias=bias)

    def _heads(self, x: Tensor, n: int) -> Tensor:
        b, t, _ = x.shape
        return x.view(b, t, n, self.head_dim).transpose(1, 2)

    def forward(
        self,
        hidden: Tensor,
        cos: Tensor,
        sin: Tensor,
        past_key: Tensor | None = None,
        past_value: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Returns (output, key, value); key/value [B, n_kv, past + T, hd] are the new cache."""
        b, t, _ = hidden.shape
        q = apply_rotary(self._heads(self.q_proj(hidden), self.num_heads), cos, sin)
        k = apply_rotary(self._heads(self.k_proj(hidden), self.num_kv), cos, sin)
        v = self._heads(self.v_proj(hidden), self.num_kv)
        if past_key is not None:
            k, v = torch.cat([past_key, k], dim=2), torch.cat([past_value, v], dim=2)
        groups = self.num_heads // self.num_kv
        mask = causal_mask(t, k.shape[2] - t, hidden.device)
        out = attention(
            q, k.repeat_interleave(groups, dim=1), v.repeat_interleave(groups, dim=1), mask
        )
        return self.o_proj(out.transpose(1, 2).reshape(b, t, -1)), k, v


class LlamaMLP(nn.Module):
    """SwiGLU: down(silu(gate(x)) * up(x))."""

    def __init__(self, cfg: LlamaConfig):
        super().__init__()
        d, m, bias = cfg.hidden_size, cfg.intermediate_size, cfg.mlp_bias
        self.gate_proj = nn.Linear(d, m, bias=bias)
        self.up_proj = nn.Linear(d, m, bias=bias)
        self.down_proj = nn.Linear(m, d, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class LlamaDecoderLayer(nn.Module):
    def __init__(self, cfg: LlamaConfig, layer_idx: int = 0):
        super().__init__()
        self.self_attn = LlamaAttention(cfg, layer_idx)
        self.mlp = LlamaMLP(cfg)
        self.input_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.post_attention_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)

    def forward(
        self,
        hidden: Tensor,
        cos: Tensor,
        sin: Tensor,
        past_key: Tensor | None = None,
        past_value: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        attn, key, value = self.self_attn(
            self.input_layernorm(hidden), cos, sin, past_key, past_value
        )
        hidden = hidden + attn
        hidden = hidden + self.mlp(self.post_attention_layernorm(hidden))
        return hidden, key, value


KVCache = list[tuple[Tensor, Tensor] | None]  # one (key, value) per layer, None = empty


class LlamaBackbone(nn.Module):
    """HF ``LlamaModel``: embed_tokens, layers, norm (+ rotary tables, no weights).

    ``run_layers(h, cos, sin, start, end)`` runs layers [start, end) only, so an early exit
    after layer k really skips the rest; ``forward`` is the full-depth composition.
    """

    def __init__(self, cfg: LlamaConfig):
        super().__init__()
        self.config = cfg
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.hidden_size)
        self.layers = nn.ModuleList(LlamaDecoderLayer(cfg, i) for i in range(cfg.num_hidden_layers))
        self.norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.rotary_emb = RotaryEmbedding(cfg)

    def rope(self, seq: int, past: int = 0, batch: int = 1, dtype=torch.float32):
        """(cos, sin) for positions past .. past + seq - 1."""
        device = self.embed_tokens.weight.device
        pos = torch.arange(past, past + seq, device=device).expand(batch, seq)
        return self.rotary_emb(pos, dtype)

    def run_layers(
        self,
        hidden: Tensor,
        cos: Tensor,
        sin: Tensor,
        start: int = 0,
        end: int | None = None,
        cache: KVCache | None = None,
    ) -> tuple[Tensor, KVCache]:
        """Layers [start, end); ``cache`` (indexed by layer) is read and a new one returned."""
        end = len(self.layers) if end is None else end
        cache = list(cache) if cache is not None else [None] * len(self.layers)
        for i in range(start, end):
            past = cache[i] or (None, None)
            hidden, key, value = self.layers[i](hidden, cos, sin, *past)
            cache[i] = (key, value)
        return hidden, cache

    def forward(
        self,
        input_ids: Tensor | None = None,
        inputs_embeds: Tensor | None = None,
        cache: KVCache | None = None,
    ) -> tuple[Tensor, KVCache]:
        """Full depth; returns the final-normed hidden [B, T, d] and the updated cache."""
        h = self.embed_tokens(input_ids) if inputs_embeds is None else inputs_embeds
        past = cache[0][0].shape[2] if cache and cache[0] is not None else 0
        cos, sin = self.rope(h.shape[1], past, h.shape[0], h.dtype)
        h, cache = self.run_layers(h, cos, sin, cache=cache)
        return self.norm(h), cache


class LlamaForCausalLM(nn.Module):
    """Backbone + lm_head (tied to embed_tokens when the config says so); HF key layout."""

    def __init__(self, cfg: LlamaConfig):
        super().__init__()
        self.config = cfg
        self.model = LlamaBackbone(cfg)
        self.lm_head = nn.Linear(cfg.hidden_size, cfg.vocab_size, bias=False)
        if cfg.tie_word_embeddings:
            self.lm_head.weight = self.model.embed_tokens.weight

    def forward(self, input_ids: Tensor, cache: KVCache | None = None) -> tuple[Tensor, KVCache]:
        h, cache = self.model(input_ids, cache=cache)
        return self.lm_head(h), cache
