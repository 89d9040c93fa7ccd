"""A Llama-style decoder (RMSNorm, rotary embeddings, grouped-query attention, SwiGLU), and the
other decoder families' features that ``LlamaConfig`` switches on: LayerNorm and Gemma's
RMSNorm, GELU and plain MLPs, fused projections, qkv biases, learned positions, partial and
interleaved rotary, parallel residuals, sandwich norms, soft-capping, sliding windows.

Module and parameter names are HF's (``model.layers.N.self_attn.q_proj`` ...), all linears are
plain ``nn.Linear`` so peft LoRA and bitsandbytes replacement find them. The KV cache is passed
explicitly as tensors (no cache object), which keeps one layer exportable as an ONNX template
with inputs ``past_key``/``past_value`` and outputs the present key/value.
Attention is written as matmul-softmax-matmul (not SDPA) so the exported graph shows the
attention pattern with plain ONNX ops that every runtime and the emulator understand.
"""

from __future__ import annotations

import math
from functools import partial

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


class OffsetRMSNorm(RMSNorm):
    """Gemma's RMSNorm: x / rms(x) * (1 + weight), all in float32 (weight starts at zero)."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__(dim, eps)
        nn.init.zeros_(self.weight)

    def forward(self, x: Tensor) -> Tensor:
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return (h * (1.0 + self.weight.float())).to(x.dtype)


NORMS = {"rms": RMSNorm, "rms+1": OffsetRMSNorm, "layer": nn.LayerNorm}  # LlamaConfig.norm
ACTS = {"silu": F.silu, "gelu": F.gelu, "gelu_new": partial(F.gelu, approximate="tanh"),
        "gelu_pytorch_tanh": partial(F.gelu, approximate="tanh")}  # fmt: skip


def make_norm(cfg: LlamaConfig) -> nn.Module:
    return NORMS[cfg.norm](cfg.hidden_size, eps=cfg.rms_norm_eps)


def softcap(x: Tensor, cap: float | None) -> Tensor:
    """Gemma 2's soft-capping ``cap * tanh(x / cap)`` (identity without a cap)."""
    return x if cap is None else torch.tanh(x / cap) * cap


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


def _scale_longrope(inv_freq: Tensor, s: RopeScaling, long: bool = False) -> Tensor:
    """Phi-3: each frequency stretched by its own factor (the long ones past the original
    context)."""
    factors = s.long_factor if long else s.short_factor
    return inv_freq / torch.tensor(factors, dtype=torch.float32)


ROPE_SCALINGS = {"default": _scale_default, "linear": _scale_linear, "llama3": _scale_llama3,
                 "longrope": _scale_longrope}  # fmt: skip


def rope_inv_freq(cfg: LlamaConfig, long: bool = False) -> Tensor:
    """Inverse frequencies [rope_dim / 2] (float32), with the config's rope scaling applied;
    ``long``: longrope's frequencies for positions past the original context."""
    dim = cfg.rope_dim
    inv = 1.0 / (cfg.rope_theta ** (torch.arange(0, dim, 2, dtype=torch.int64).float() / dim))
    scaling = cfg.rope_scaling or RopeScaling()
    if long:
        return _scale_longrope(inv, scaling, long=True)
    return ROPE_SCALINGS[scaling.rope_type](inv, scaling)


def rope_gain(cfg: LlamaConfig) -> float:
    """longrope's cos/sin gain: sqrt(1 + ln(stretch) / ln(original context)), 1 otherwise."""
    s = cfg.rope_scaling
    if s is None or not s.long_factor:
        return 1.0
    if s.attention_factor is not None:
        return s.attention_factor
    stretch = cfg.max_position_embeddings / s.original_max_position_embeddings
    return 1.0 if stretch <= 1 else math.sqrt(1 + math.log(stretch) / math.log(
        s.original_max_position_embeddings))  # fmt: skip


class RotaryEmbedding(nn.Module):
    """position ids [B, T] -> (cos, sin) [B, T, rope_dim]: HF's half-split layout, or GPT-J's
    interleaved one (each frequency twice in a row)."""

    def __init__(self, cfg: LlamaConfig):
        super().__init__()
        self.interleaved, self.gain = cfg.rope_interleaved, rope_gain(cfg)
        s = cfg.rope_scaling
        self.long_from = s.original_max_position_embeddings if s and s.long_factor else None
        self.register_buffer("inv_freq", rope_inv_freq(cfg), persistent=False)
        if self.long_from is not None:
            self.register_buffer("long_inv_freq", rope_inv_freq(cfg, True), persistent=False)

    def forward(self, position_ids: Tensor, dtype: torch.dtype = torch.float32):
        inv = self.inv_freq
        if self.long_from is not None and int(position_ids.max()) + 1 > self.long_from:
            inv = self.long_inv_freq
        freqs = position_ids[..., None].float() * inv.to(position_ids.device)
        if self.interleaved:
            emb = freqs.repeat_interleave(2, dim=-1)
        else:
            emb = torch.cat((freqs, freqs), dim=-1)
        return (emb.cos() * self.gain).to(dtype), (emb.sin() * self.gain).to(dtype)


def rotate_half(x: Tensor) -> Tensor:
    half = x.shape[-1] // 2  # slices, not chunk(): chunk exports as an ONNX sequence op
    return torch.cat((-x[..., half:], x[..., :half]), dim=-1)


def rotate_every_two(x: Tensor) -> Tensor:
    """GPT-J: (x0, x1, x2, x3, ...) -> (-x1, x0, -x3, x2, ...)."""
    return torch.stack((-x[..., 1::2], x[..., ::2]), dim=-1).flatten(-2)


def apply_rotary(x: Tensor, cos: Tensor, sin: Tensor, interleaved: bool = False) -> Tensor:
    """x [B, H, T, hd]; cos/sin [B, T, rope_dim] broadcast over heads. Only the first rope_dim
    dims rotate (GPT-J's partial rotary), the rest pass."""
    cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
    rot = cos.shape[-1]
    turn = rotate_every_two if interleaved else rotate_half
    if rot == x.shape[-1]:
        return x * cos + turn(x) * sin
    x_rot, x_pass = x[..., :rot], x[..., rot:]
    return torch.cat((x_rot * cos + turn(x_rot) * sin, x_pass), dim=-1)


# ----------------------------------------------------------------------------- attention


def attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    mask: Tensor | None = None,
    scale: float | None = None,
    cap: float | None = None,
) -> Tensor:
    """softmax(softcap(q k^T scale) + mask) v with q [B,H,T,d], k/v [B,H,S,d]; mask True =
    keep; ``scale`` defaults to 1 / sqrt(d)."""
    scale = 1.0 / math.sqrt(q.shape[-1]) if scale is None else scale
    scores = softcap(torch.matmul(q, k.transpose(-1, -2)) * scale, cap)
    if mask is not None:
        scores = scores.masked_fill(~mask, torch.finfo(scores.dtype).min)
    probs = torch.softmax(scores.float(), dim=-1).to(q.dtype)
    return torch.matmul(probs, v)


def causal_mask(seq: int, past: int, device: torch.device, window: int | None = None) -> Tensor:
    """[seq, past + seq] bool: query i (position past + i in the cache) sees keys j <= past + i,
    and with a sliding ``window`` only the last ``window`` of them (itself included)."""
    q_pos = torch.arange(seq, device=device) + past
    k_pos = torch.arange(past + seq, device=device)
    keep = k_pos[None, :] <= q_pos[:, None]
    return keep if window is None else keep & (k_pos[None, :] > q_pos[:, None] - window)


class LlamaAttention(nn.Module):
    """Grouped-query attention; ``qkv_proj`` when the config fuses q/k/v into one matmul."""

    def __init__(self, cfg: LlamaConfig, layer_idx: int = 0):
        super().__init__()
        self.layer_idx = layer_idx
        self.num_heads, self.num_kv = cfg.num_attention_heads, cfg.num_key_value_heads
        self.head_dim, self.interleaved = cfg.head_dim, cfg.rope_interleaved
        self.window, self.cap = cfg.layer_window(layer_idx), cfg.attn_logit_softcapping
        scalar = cfg.query_pre_attn_scalar
        self.scale = None if scalar is None else scalar**-0.5
        d, bias = cfg.hidden_size, cfg.attention_bias or cfg.qkv_bias
        q, kv = self.num_heads * self.head_dim, self.num_kv * self.head_dim
        self.widths = (q, kv, kv)
        if cfg.fused_qkv:
            self.qkv_proj = nn.Linear(d, q + 2 * kv, bias=bias)
        else:
            self.q_proj = nn.Linear(d, q, bias=bias)
            self.k_proj = nn.Linear(d, kv, bias=bias)
            self.v_proj = nn.Linear(d, kv, bias=bias)
        self.o_proj = nn.Linear(q, d, bias=cfg.attention_bias)

    def _heads(self, x: Tensor, n: int) -> Tensor:
        b, t, _ = x.shape
        return x.view(b, t, n, self.head_dim).transpose(1, 2)

    def _projections(self, hidden: Tensor) -> tuple:
        """The q, k, v projections as callables (slices of one matmul when fused), so that
        each is computed where the unfused graph computes it."""
        if not hasattr(self, "qkv_proj"):
            return self.q_proj, self.k_proj, self.v_proj
        qkv, (q, kv, _) = self.qkv_proj(hidden), self.widths  # slices: split() is a sequence op
        return (
            (lambda _: qkv[..., :q]),
            (lambda _: qkv[..., q : q + kv]),
            (lambda _: qkv[..., q + kv :]),
        )

    def _rotary(self, x: Tensor, cos: Tensor | None, sin: Tensor | None) -> Tensor:
        return x if cos is None else apply_rotary(x, cos, sin, self.interleaved)

    def forward(
        self,
        hidden: Tensor,
        cos: Tensor | None,
        sin: Tensor | None,
        past_key: Tensor | None = None,
        past_value: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Returns (output, key, value); key/value [B, n_kv, past + T, hd] are the new cache.
        ``cos``/``sin`` None: no rotary (learned positions)."""
        b, t, _ = hidden.shape
        proj_q, proj_k, proj_v = self._projections(hidden)
        q = self._rotary(self._heads(proj_q(hidden), self.num_heads), cos, sin)
        k = self._rotary(self._heads(proj_k(hidden), self.num_kv), cos, sin)
        v = self._heads(proj_v(hidden), self.num_kv)
        if past_key is not None:
            k, v = torch.cat([past_key, k], dim=2), torch.cat([past_value, v], dim=2)
        groups = self.num_heads // self.num_kv
        mask = causal_mask(t, k.shape[2] - t, hidden.device, self.window)
        out = attention(
            q,
            k.repeat_interleave(groups, dim=1),
            v.repeat_interleave(groups, dim=1),
            mask,
            self.scale,
            self.cap,
        )
        return self.o_proj(out.transpose(1, 2).reshape(b, t, -1)), k, v


class LlamaMLP(nn.Module):
    """Gated: down(act(gate(x)) * up(x)) (SwiGLU, GeGLU; Phi-3 fuses gate and up into one
    matmul); plain: down(act(up(x))) (GPT-2/J)."""

    def __init__(self, cfg: LlamaConfig):
        super().__init__()
        d, m, bias = cfg.hidden_size, cfg.intermediate_size, cfg.mlp_bias
        self.act, self.gated, self.width = ACTS[cfg.hidden_act], cfg.mlp == "gated", m
        if not self.gated:
            self.up_proj = nn.Linear(d, m, bias=bias)
        elif cfg.fused_gate_up:
            self.gate_up_proj = nn.Linear(d, 2 * m, bias=bias)
        else:
            self.gate_proj = nn.Linear(d, m, bias=bias)
            self.up_proj = nn.Linear(d, m, bias=bias)
        self.down_proj = nn.Linear(m, d, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        if not self.gated:
            return self.down_proj(self.act(self.up_proj(x)))
        if hasattr(self, "gate_up_proj"):
            both, m = self.gate_up_proj(x), self.width
            return self.down_proj(self.act(both[..., :m]) * both[..., m:])
        return self.down_proj(self.act(self.gate_proj(x)) * self.up_proj(x))


class LlamaDecoderLayer(nn.Module):
    """Pre-norm residual block; GPT-J's parallel form (attention and MLP read one norm) and
    Gemma 2's sandwich (attention and MLP outputs normed too) when the config says so."""

    def __init__(self, cfg: LlamaConfig, layer_idx: int = 0):
        super().__init__()
        self.parallel, self.sandwich = cfg.parallel_residual, cfg.sandwich_norms
        self.self_attn = LlamaAttention(cfg, layer_idx)
        self.mlp = LlamaMLP(cfg)
        self.input_layernorm = make_norm(cfg)
        if not self.parallel:
            # Llama: the MLP's pre-norm; Gemma 2: the attention output's post-norm
            self.post_attention_layernorm = make_norm(cfg)
        if self.sandwich:
            self.pre_feedforward_layernorm = make_norm(cfg)
            self.post_feedforward_layernorm = make_norm(cfg)

    def forward(
        self,
        hidden: Tensor,
        cos: Tensor | None,
        sin: Tensor | None,
        past_key: Tensor | None = None,
        past_value: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        normed = self.input_layernorm(hidden)
        attn, key, value = self.self_attn(normed, cos, sin, past_key, past_value)
        if self.parallel:
            return hidden + attn + self.mlp(normed), key, value
        if self.sandwich:
            hidden = hidden + self.post_attention_layernorm(attn)
            out = self.mlp(self.pre_feedforward_layernorm(hidden))
            return hidden + self.post_feedforward_layernorm(out), key, value
        hidden = hidden + attn
        hidden = hidden + self.mlp(self.post_attention_layernorm(hidden))
        return hidden, key, value


KVCache = list[tuple[Tensor, Tensor] | None]  # one (key, value) per layer, None = empty


class LlamaBackbone(nn.Module):
    """HF ``LlamaModel``: embed_tokens, layers, norm (+ rotary tables, no weights; or a learned
    ``embed_positions`` table with GPT-2's absolute positions).

    ``run_layers(h, cos, sin, start, end)`` runs layers [start, end) only, so an early exit
    after layer k really skips the rest; ``forward`` is the full-depth composition.
    """

    def __init__(self, cfg: LlamaConfig):
        super().__init__()
        self.config = cfg
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.hidden_size)
        if cfg.position_embedding == "learned":
            self.embed_positions = nn.Embedding(cfg.max_position_embeddings, cfg.hidden_size)
        self.layers = nn.ModuleList(LlamaDecoderLayer(cfg, i) for i in range(cfg.num_hidden_layers))
        self.norm = make_norm(cfg)
        self.rotary_emb = RotaryEmbedding(cfg) if cfg.rope_dim else None

    def embed(self, input_ids: Tensor, past: int = 0) -> Tensor:
        """Token embeddings (x sqrt(hidden) for Gemma) plus learned positions past .. (GPT-2)."""
        h = self.embed_tokens(input_ids)
        if self.config.embedding_scale:  # HF rounds the gain to the activation dtype
            h = h * torch.tensor(self.config.hidden_size**0.5, dtype=h.dtype)
        if self.rotary_emb is None:
            pos = torch.arange(past, past + input_ids.shape[1], device=input_ids.device)
            h = h + self.embed_positions(pos)[None]
        return h

    def rope(self, seq: int, past: int = 0, batch: int = 1, dtype=torch.float32):
        """(cos, sin) for positions past .. past + seq - 1; (None, None) without rotary."""
        if self.rotary_emb is None:
            return None, None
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
        past = cache[0][0].shape[2] if cache and cache[0] is not None else 0
        h = self.embed(input_ids, past) if inputs_embeds is None else inputs_embeds
        cos, sin = self.rope(h.shape[1], past, h.shape[0], h.dtype)
        h, cache = self.run_layers(h, cos, sin, cache=cache)
        return self.norm(h), cache


class LlamaForCausalLM(nn.Module):
    """Backbone + lm_head (tied to embed_tokens when the config says so; logits soft-capped
    for Gemma 2); HF key layout."""

    def __init__(self, cfg: LlamaConfig):
        super().__init__()
        self.config = cfg
        self.model = LlamaBackbone(cfg)
        self.lm_head = make_lm_head(cfg, self.model)

    def forward(self, input_ids: Tensor, cache: KVCache | None = None) -> tuple[Tensor, KVCache]:
        h, cache = self.model(input_ids, cache=cache)
        return softcap(self.lm_head(h), self.config.final_logit_softcapping), cache


def make_lm_head(cfg: LlamaConfig, backbone: LlamaBackbone) -> nn.Linear:
    """The vocabulary projection (bias for GPT-J), its weight tied to the embedding if asked."""
    head = nn.Linear(cfg.hidden_size, cfg.vocab_size, bias=cfg.lm_head_bias)
    if cfg.tie_word_embeddings:
        head.weight = backbone.embed_tokens.weight
    return head
