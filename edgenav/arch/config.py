"""Architecture configs: frozen dataclasses read from HF-style config.json files.

Built-in architectures are the JSON files in ``edgenav/configs`` (name = file stem). A user's
``config.json`` (one saved by transformers for any ``model_type`` in ``FAMILIES``: llama,
mistral, qwen2, phi3, gemma, gemma2, gpt2, gptj) loads the same way: its family maps its key
names onto ``LlamaConfig`` and switches on the features it computes. Keys that do not change
cost (token ids, dtype, dropout, a disabled window ...) are accepted and logged at DEBUG level
("ignored config keys", shown by ``edgenav --debug``); keys that would change it and are not
modelled (mixture of experts, a window on a family without one, an unknown rope type) and keys
nobody knows are refused by name, so a config that silently means something else never loads.

Every numeric field is range-checked when the config is built (``RANGES``: the largest published
models' values with headroom), and a model whose weights could not fit the largest Orin module
even at 4 bits is refused, all before anything is built or exported: a 10^6-layer config used
to build for minutes and die in a SystemError, zero heads in a ZeroDivisionError.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from edgenav.errors import EdgeNavError
from orin_emu.manifest import MAX_LAYERS, MAX_TOKENS
from orin_emu.registry import Registry

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

# HF keys that do not change the forward computation (or that we check elsewhere).
HARMLESS_KEYS = frozenset(
    {
        "architectures", "model_type", "torch_dtype", "dtype", "transformers_version",
        "_name_or_path", "bos_token_id", "eos_token_id", "pad_token_id", "initializer_range",
        "pretraining_tp", "use_cache", "attention_dropout", "mlp_dropout", "hidden_dropout",
        "output_attentions", "output_hidden_states", "return_dict", "is_decoder",
        "tokenizer_class", "auto_map", "quantization_config", "name", "cache_implementation",
        "embd_pdrop", "resid_pdrop", "attn_pdrop", "use_return_dict", "torchscript",
    }
)  # fmt: skip
# Keys that change what each token computes or reads, refused by name when set: mixture of
# experts (a router and k of n expert MLPs per token).
REFUSED_KEYS = {
    k: "mixture-of-experts layers are not modelled"
    for k in ("num_local_experts", "num_experts", "num_experts_per_tok", "n_routed_experts",
              "moe_intermediate_size", "shared_expert_intermediate_size")
}  # fmt: skip
ROPE_ALIASES = {"su": "longrope"}  # Phi-3's first configs called longrope "su"
log = logging.getLogger(__name__)
ROPE_TYPES = ("default", "linear", "llama3", "longrope")
# hidden_act -> what the MLP computes (GELU's tanh form is gelu_new / gelu_pytorch_tanh)
DECODER_ACTS = ("silu", "gelu", "gelu_new", "gelu_pytorch_tanh")
NORMS = ("rms", "rms+1", "layer")  # RMSNorm, Gemma's RMSNorm x (1 + w), LayerNorm with bias
MLPS = ("gated", "plain")  # down(act(gate) * up) (SwiGLU/GeGLU), or down(act(up)) (GPT-2/J)
POSITIONS = ("rope", "learned")  # rotary, or a learned absolute table added to embeddings
VIT_ACTS = ("gelu", "gelu_pytorch_tanh")
PROJECTOR_TYPES = ("linear", "gelu-mlp", "fused-gelu-mlp")
POOL_MODES = ("mean", "concat")
MIN_BYTES_PER_PARAM = 0.5  # 4-bit codes: the smallest stored format orin_emu prices (NF4, W4A16)
EPS = (1e-12, 0.1)  # norm epsilons: HF uses 1e-6..1e-5; below 1e-12 is no epsilon
# field -> (lowest, highest) per config class; the sources are the largest published models
RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "RopeScaling": {
        "factor": (1e-6, 1024.0),  # Llama 3.1: 8
        "low_freq_factor": (1e-6, 1024.0),  # Llama 3.1: 1
        "high_freq_factor": (1e-6, 1024.0),  # Llama 3.1: 4
        "original_max_position_embeddings": (1, 1 << 24),
        "attention_factor": (1e-6, 1024.0),
    },
    "LlamaConfig": {
        "hidden_size": (1, 65536),  # Llama 3.1 405B: 16384
        "intermediate_size": (1, 262144),  # Llama 3.1 405B: 53248
        "num_hidden_layers": (1, MAX_LAYERS),  # orin_emu's bound (Llama 3.1 405B: 126)
        "num_attention_heads": (1, 1024),  # Llama 3.1 405B: 128
        "num_key_value_heads": (1, 1024),
        "head_dim": (2, 1024),  # Llama: 128, Gemma 2: 256
        "vocab_size": (1, 1 << 20),  # Gemma: 256,000
        "max_position_embeddings": (1, 1 << 24),  # Llama 4 Scout: 10M tokens
        "rms_norm_eps": EPS,
        "rope_theta": (1.0, 1e9),  # Llama 3: 5e5, Qwen2.5-1M: 1e7
        "sliding_window": (1, 1 << 24),  # Mistral 7B v0.1: 4096 keys
        "sliding_window_period": (1, MAX_LAYERS),  # Gemma 2: every 2nd layer slides
        "query_pre_attn_scalar": (1.0, 1e6),  # Gemma 2: 256 (= head_dim) or 144
        "attn_logit_softcapping": (1e-3, 1e6),  # Gemma 2: 50
        "final_logit_softcapping": (1e-3, 1e6),  # Gemma 2: 30
    },
    "ViTConfig": {
        "hidden_size": (1, 16384),  # ViT-22B: 6144
        "num_hidden_layers": (1, MAX_LAYERS),  # ViT-22B: 48
        "num_attention_heads": (1, 1024),  # ViT-22B: 48
        "intermediate_size": (1, 65536),  # ViT-22B: 24576
        "image_size": (1, 4096),  # pixels: SigLIP 384, high-resolution encoders 1024-2048
        "patch_size": (1, 4096),
        "num_channels": (1, 64),  # RGB 3, RGB-D 4, multispectral ~13
        "layer_norm_eps": EPS,
        "register_tokens": (0, 1024),  # DINOv2-reg: 4
        "pool_grid": (0, 4096),
    },
    "ProjectorConfig": {"input_dim": (1, 1 << 20), "output_dim": (1, 1 << 20)},
    "VLAConfig": {"n_action_bins": (1, 65536)},  # OpenVLA: 256
}


@dataclass(frozen=True)
class RopeScaling:
    """HF ``rope_scaling``: how inverse frequencies are stretched for long contexts."""

    rope_type: str = "default"
    factor: float = 1.0
    low_freq_factor: float = 1.0
    high_freq_factor: float = 4.0
    original_max_position_embeddings: int = 8192
    short_factor: tuple[float, ...] = ()  # longrope (Phi-3): per-frequency stretch, short prompts
    long_factor: tuple[float, ...] = ()  # longrope: beyond original_max_position_embeddings
    attention_factor: float | None = None  # longrope: cos/sin gain (None: from the stretch)

    def __post_init__(self):
        _check_choice("rope_type", self.rope_type, ROPE_TYPES)
        _check_ranges(self)
        if self.rope_type == "llama3" and self.high_freq_factor <= self.low_freq_factor:
            raise EdgeNavError("rope_scaling.high_freq_factor must exceed low_freq_factor")
        if (self.rope_type == "longrope") != bool(self.short_factor and self.long_factor):
            raise EdgeNavError("rope_scaling: short_factor and long_factor go with longrope")


@dataclass(frozen=True)
class LlamaConfig:
    """A decoder-only transformer in HF ``LlamaConfig`` field names; the defaults are Llama's
    (RMSNorm, RoPE, SwiGLU, GQA) and the other fields switch on what other families compute
    (``FAMILIES`` maps each ``model_type``'s keys onto them)."""

    hidden_size: int
    intermediate_size: int
    num_hidden_layers: int
    num_attention_heads: int
    vocab_size: int
    num_key_value_heads: int | None = None  # None = multi-head attention (HF default)
    head_dim: int | None = None  # None = hidden_size // num_attention_heads
    max_position_embeddings: int = 4096
    rms_norm_eps: float = 1e-5
    rope_theta: float = 10000.0
    rope_scaling: RopeScaling | None = None
    tie_word_embeddings: bool = False
    hidden_act: str = "silu"
    attention_bias: bool = False  # biases on q, k, v and o
    mlp_bias: bool = False
    qkv_bias: bool = False  # Qwen2: biases on q, k, v only
    fused_qkv: bool = False  # Phi-3: one qkv_proj matmul, split after
    fused_gate_up: bool = False  # Phi-3: one gate_up_proj matmul
    norm: str = "rms"  # NORMS; rms_norm_eps is LayerNorm's epsilon too
    mlp: str = "gated"  # MLPS
    position_embedding: str = "rope"  # POSITIONS
    rotary_dim: int | None = None  # GPT-J: the first 64 of 256 head dims rotate; None = all
    rope_interleaved: bool = False  # GPT-J: rotate (even, odd) pairs, not the two halves
    embedding_scale: bool = False  # Gemma: embeddings x sqrt(hidden_size)
    parallel_residual: bool = False  # GPT-J: h + attn(ln(h)) + mlp(ln(h))
    sandwich_norms: bool = False  # Gemma 2: norms after attention and MLP as well as before
    query_pre_attn_scalar: float | None = None  # Gemma 2: scores / sqrt(this), not head_dim
    attn_logit_softcapping: float | None = None  # Gemma 2: scores = c tanh(scores / c)
    final_logit_softcapping: float | None = None  # Gemma 2: logits = c tanh(logits / c)
    sliding_window: int | None = None  # keys a query attends to (itself included); None = all
    sliding_window_period: int = 1  # layers i (0-based) with i % period == 0 slide
    lm_head_bias: bool = False  # GPT-J
    name: str = "custom"

    def __post_init__(self):
        _check_ranges(self, ("num_attention_heads", "hidden_size"))  # before dividing by them
        if self.num_key_value_heads is None:
            object.__setattr__(self, "num_key_value_heads", self.num_attention_heads)
        if self.head_dim is None:
            object.__setattr__(self, "head_dim", self.hidden_size // self.num_attention_heads)
        if self.sliding_window is not None and self.sliding_window >= self.max_position_embeddings:
            object.__setattr__(self, "sliding_window", None)  # never reached: full attention
        _check_ranges(self)
        _check_choice("hidden_act", self.hidden_act, DECODER_ACTS)
        _check_choice("norm", self.norm, NORMS)
        _check_choice("mlp", self.mlp, MLPS)
        _check_choice("position_embedding", self.position_embedding, POSITIONS)
        if not 0 < self.rope_dim <= self.head_dim and self.position_embedding == "rope":
            raise EdgeNavError(f"rotary_dim={self.rotary_dim} outside 1..head_dim={self.head_dim}")
        if self.num_attention_heads % self.num_key_value_heads:
            raise EdgeNavError(
                f"num_attention_heads={self.num_attention_heads} is not a multiple of "
                f"num_key_value_heads={self.num_key_value_heads}"
            )
        if self.rope_dim % 2:
            raise EdgeNavError(f"rotary dims={self.rope_dim} must be even for rotary embeddings")
        s = self.rope_scaling
        if s is not None:
            bad = [n for n in ("short_factor", "long_factor")
                   if getattr(s, n) and len(getattr(s, n)) != self.rope_dim // 2]  # fmt: skip
            if bad:
                raise EdgeNavError(f"rope_scaling.{bad[0]} needs one factor per rotary "
                                   f"frequency ({self.rope_dim // 2})")  # fmt: skip
        _check_fits(self)

    @property
    def rope_dim(self) -> int:
        """Head dims that rotate (0 with learned positions): the width of the cos/sin inputs."""
        if self.position_embedding != "rope":
            return 0
        return self.head_dim if self.rotary_dim is None else self.rotary_dim

    def layer_window(self, layer: int) -> int | None:
        """Keys layer ``layer`` (0-based) attends to: the sliding window, or None (all)."""
        return self.sliding_window if layer % self.sliding_window_period == 0 else None


@dataclass(frozen=True)
class ViTConfig:
    """A pre-norm ViT encoder (timm layout) whose patch features of one layer are used."""

    hidden_size: int
    num_hidden_layers: int
    num_attention_heads: int
    intermediate_size: int
    image_size: int = 224
    patch_size: int = 14
    num_channels: int = 3
    layer_norm_eps: float = 1e-6
    hidden_act: str = "gelu"
    layerscale: bool = False  # DINOv2: per-channel gains on both residual branches
    class_token: bool = False
    register_tokens: int = 0  # DINOv2-reg: extra learned tokens, dropped from the output
    feature_layer: int = -1  # which block's output is used: 1-based, or -1 = last, -2 = ...
    qkv_bias: bool = True
    pool_grid: int = 0  # >0: patch features merged to pool_grid x pool_grid tokens
    pool_mode: str = "mean"  # "mean" (average) or "concat" (Qwen2-VL's patch merger)
    name: str = "vit"

    def __post_init__(self):
        _check_ranges(self)
        _check_choice("hidden_act", self.hidden_act, VIT_ACTS)
        if self.hidden_size % self.num_attention_heads:
            raise EdgeNavError(f"hidden_size={self.hidden_size} not divisible by heads")
        if self.image_size % self.patch_size:
            raise EdgeNavError(f"image_size={self.image_size} not a multiple of patch_size")
        if not 1 <= self.used_layers <= self.num_hidden_layers:
            n = self.num_hidden_layers
            raise EdgeNavError(f"feature_layer={self.feature_layer} outside 1..{n} or -{n}..-1")
        if self.num_patches + self.num_prefix_tokens > MAX_TOKENS:
            raise EdgeNavError(
                f"image_size={self.image_size} / patch_size={self.patch_size}: "
                f"{self.num_patches} patches, more than the {MAX_TOKENS} tokens of a pass"
            )
        side = self.image_size // self.patch_size
        if self.pool_grid and side % self.pool_grid:
            raise EdgeNavError(
                f"pool_grid={self.pool_grid} must be 0 or divide the {side}x{side} patch grid"
            )
        _check_choice("pool_mode", self.pool_mode, POOL_MODES)

    @property
    def used_layers(self) -> int:
        """Blocks that run: the output does not depend on blocks after the feature layer."""
        fl = self.feature_layer
        return fl if fl > 0 else self.num_hidden_layers + 1 + fl

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_tokens(self) -> int:
        """Output tokens: the patches, or the merged grid (token merging keeps a small LLM's
        sequence short: Uni-NaVid averages frame tokens, Qwen2-VL concatenates 2x2 patches)."""
        return self.pool_grid**2 if self.pool_grid else self.num_patches

    @property
    def out_dim(self) -> int:
        """Width of an output token: hidden, or hidden x patches merged when concatenating."""
        if not self.pool_grid or self.pool_mode == "mean":
            return self.hidden_size
        return self.hidden_size * self.num_patches // self.pool_grid**2

    @property
    def num_prefix_tokens(self) -> int:
        return int(self.class_token) + self.register_tokens


@dataclass(frozen=True)
class ProjectorConfig:
    """Prismatic's vision-to-LLM projector (``arch_specifier`` suffix)."""

    type: str
    input_dim: int
    output_dim: int

    def __post_init__(self):
        _check_choice("projector.type", self.type, PROJECTOR_TYPES)
        _check_ranges(self)

    @property
    def dims(self) -> list[int]:
        """Widths of the linear chain, input first (Prismatic's fused MLP widens 4x first)."""
        i, o = self.input_dim, self.output_dim
        return {"linear": [i, o], "gelu-mlp": [i, o, o], "fused-gelu-mlp": [i, 4 * i, o, o]}[
            self.type
        ]


@dataclass(frozen=True)
class VLAConfig:
    """A Prismatic/OpenVLA model: vision encoder(s) -> projector -> Llama backbone -> lm_head.

    ``map_vision`` + ``map_projector`` (optional): a second image input (a navigation agent's
    egocentric map) with its own encoder, whose tokens follow the frame's in the sequence.
    """

    vision: tuple[ViTConfig, ...]
    projector: ProjectorConfig
    text: LlamaConfig
    n_action_bins: int = 256
    map_vision: ViTConfig | None = None
    map_projector: ProjectorConfig | None = None
    name: str = "custom-vla"

    def __post_init__(self):
        _check_ranges(self)
        if not self.vision:
            raise EdgeNavError("vision_configs: at least one vision encoder is required")
        if len({v.num_tokens for v in self.vision}) != 1:
            raise EdgeNavError("vision_configs: encoders must produce the same number of tokens")
        _check_projector("projector", self.projector, sum(v.out_dim for v in self.vision),
                         self.text.hidden_size)  # fmt: skip
        if (self.map_vision is None) != (self.map_projector is None):
            raise EdgeNavError("map_vision_config and map_projector_config come together")
        if self.map_vision is not None:
            _check_projector("map_projector", self.map_projector, self.map_vision.out_dim,
                             self.text.hidden_size)  # fmt: skip
        if self.vision_tokens > MAX_TOKENS:
            raise EdgeNavError(f"{self.vision_tokens} vision tokens: a pass has at most "
                               f"{MAX_TOKENS}")  # fmt: skip
        _check_fits(self)

    @property
    def num_patches(self) -> int:
        """Frame tokens per encoder (after any pooling)."""
        return self.vision[0].num_tokens

    @property
    def map_tokens(self) -> int:
        return 0 if self.map_vision is None else self.map_vision.num_tokens

    @property
    def vision_tokens(self) -> int:
        """Tokens the vision segment hands the backbone: the frame's, then the map's."""
        return self.num_patches + self.map_tokens

    @property
    def image_size(self) -> int:
        return self.vision[0].image_size


ArchConfig = LlamaConfig | VLAConfig


# ----------------------------------------------------------------------------- validation


def _check_projector(name: str, proj: ProjectorConfig, width: int, hidden: int) -> None:
    if proj.input_dim != width:
        raise EdgeNavError(f"{name} input_dim={proj.input_dim} != encoder width {width}")
    if proj.output_dim != hidden:
        raise EdgeNavError(f"{name} output_dim must equal text_config.hidden_size ({hidden})")


def _check_ranges(cfg: Any, names: tuple[str, ...] | None = None) -> None:
    """The fields ``names`` (default: all in RANGES) within their physical range (None: an
    optional feature that is off)."""
    ranges = RANGES[type(cfg).__name__]
    for n in names or ranges:
        lo, hi = ranges[n]
        v = getattr(cfg, n)
        if v is not None and not lo <= v <= hi:  # also refuses NaN
            raise EdgeNavError(f"{n}={v!r} is outside {lo}..{hi}")


@cache
def largest_module_bytes() -> float:
    """DRAM of the largest Jetson Orin profile orin_emu ships."""
    from orin_emu.profile import list_profiles, load_profile

    return max(load_profile(name).dram_gb for name in list_profiles()) * 1e9


def _check_fits(cfg: ArchConfig) -> None:
    """Refuse a model whose 4-bit weights alone exceed the largest Orin module's DRAM."""
    need = total_params(cfg) * MIN_BYTES_PER_PARAM
    if need > largest_module_bytes():
        raise EdgeNavError(
            f"{cfg.name}: {total_params(cfg):.3g} parameters need {need / 1e9:.0f} GB even at "
            f"4 bits, more than the largest Orin module's {largest_module_bytes() / 1e9:.0f} GB"
        )


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise EdgeNavError(f"{name}={value!r} is not one of {', '.join(allowed)}")


def _typed(key: str, value: Any, annotation: str) -> Any:
    """Check a JSON value against a dataclass field annotation (bool is not an int here)."""
    kinds = {"int": int, "float": (int, float), "bool": bool, "str": str}
    if annotation == "tuple[float, ...]" and isinstance(value, list):
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            return tuple(float(v) for v in value)
    for part in annotation.replace(" ", "").split("|"):
        if part == "None" and value is None:
            return value
        kind = kinds.get(part)
        if kind and isinstance(value, kind) and not (part != "bool" and isinstance(value, bool)):
            return float(value) if part == "float" else value
    raise EdgeNavError(f"{key}={value!r} has the wrong type (expected {annotation})")


def _build(cls: type, raw: dict, where: str, nested: dict | None = None) -> Any:
    """Build dataclass ``cls`` from the JSON object ``raw``; ``nested`` gives pre-built fields."""
    if not isinstance(raw, dict):
        raise EdgeNavError(f"{where}: expected a JSON object, got {type(raw).__name__}")
    nested = nested or {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields) - set(nested) - HARMLESS_KEYS - _CONSUMED)
    unknown = [k for k in unknown if not k.startswith("_")]  # HF-private / provenance notes
    if unknown:
        raise EdgeNavError(f"{where}: unknown key {unknown[0]!r} (not modelled by edgenav)")
    kwargs = dict(nested)
    for name, f in fields.items():
        if name in nested:
            continue
        if name in raw:
            kwargs[name] = _typed(f"{where}: {name}", raw[name], str(f.type))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise EdgeNavError(f"{where}: missing required key {name!r}")
    try:
        return cls(**kwargs)
    except EdgeNavError as e:
        raise EdgeNavError(f"{where}: {e}") from None


# Keys read by the loaders below rather than mapped onto a field of the same name.
_CONSUMED = frozenset(
    {"rope_parameters", "text_config", "vision_configs", "projector_config", "arch_specifier",
     "map_vision_config", "map_projector_config",
     "vision_backbone_id", "llm_backbone_id", "use_fused_vision_backbone", "image_sizes",
     "timm_model_ids", "timm_override_act_layers", "image_resize_strategy", "llm_max_length",
     "pad_to_multiple_of", "norm_stats", "output_projector_states"}
)  # fmt: skip


def _rope(raw: dict, where: str) -> tuple[dict, dict]:
    """Split HF rope fields (old ``rope_theta``/``rope_scaling`` or v5 ``rope_parameters``)."""
    params = raw.get("rope_parameters") or {}
    scaling = raw.get("rope_scaling") or (
        params if params.get("rope_type", "default") != "default" else None
    )
    extra = {}
    if "rope_theta" not in raw and "rope_theta" in params:
        extra["rope_theta"] = _typed(f"{where}: rope_theta", params["rope_theta"], "float")
    if scaling is None:
        extra["rope_scaling"] = None
        return extra, raw
    scaling = {("rope_type" if k == "type" else k): v for k, v in scaling.items()}
    scaling = {k: v for k, v in scaling.items() if k != "rope_theta"}
    if "rope_type" in scaling:
        scaling["rope_type"] = ROPE_ALIASES.get(scaling["rope_type"], scaling["rope_type"])
    extra["rope_scaling"] = _build(RopeScaling, scaling, f"{where}: rope_scaling")
    return extra, {k: v for k, v in raw.items() if k != "rope_scaling"}


@dataclass(frozen=True)
class Family:
    """One HF ``model_type`` read as a ``LlamaConfig``: its key names, the features it switches
    on, the keys of its configs that do not change cost, and whether it slides a window."""

    name: str
    keys: dict[str, str] = field(default_factory=dict)  # HF key -> LlamaConfig field
    features: dict[str, Any] = field(default_factory=dict)  # defaults of this family's fields
    ignored: frozenset[str] = frozenset()  # accepted, listed with --debug
    sliding_window: bool = False  # an enabled ``sliding_window`` is modelled (else refused)
    prepare: Callable[[dict, str], dict] | None = None  # family-specific rewrite of raw keys

    def read(self, raw: dict, where: str) -> tuple[dict, list[str]]:
        """(LlamaConfig keys, ignored keys) of an HF config of this family."""
        raw = self.prepare(raw, where) if self.prepare else dict(raw)
        for key, why in REFUSED_KEYS.items():
            if raw.get(key):
                raise EdgeNavError(f"{where}: {key}={raw[key]!r}: {why}")
        if raw.get("sliding_window") is not None and not self.sliding_window:
            raise EdgeNavError(f"{where}: sliding_window={raw['sliding_window']!r}: {self.name} "
                               "has no sliding-window attention (not modelled for it)")  # fmt: skip
        drop = (HARMLESS_KEYS | self.ignored) - {"name", "model_type"}
        ignored = sorted(k for k in raw if k in drop or (k == "sliding_window" and raw[k] is None))
        kept = {self.keys.get(k, k): v for k, v in raw.items() if k not in ignored}
        kept = {k: v for k, v in kept.items() if v is not None or k in ("rope_scaling",)}
        return {**self.features, **kept}, ignored


FAMILIES: Registry[Family] = Registry("model_type")


def _no_key(raw: dict, key: str, where: str, when: Callable[[Any], bool], why: str) -> dict:
    """``raw`` without ``key``; refused by name when ``when(value)`` (it would change cost)."""
    if key in raw and when(raw[key]):
        raise EdgeNavError(f"{where}: {key}={raw[key]!r}: {why}")
    return raw


def _qwen2(raw: dict, where: str) -> dict:
    """Qwen2 ships window keys with ``use_sliding_window: false``: then they change nothing."""
    _no_key(raw, "use_sliding_window", where, bool,
            "Qwen2's windowed layers (from max_window_layers on) are not modelled")  # fmt: skip
    _no_key(raw, "layer_types", where, lambda v: set(v) != {"full_attention"},
            "Qwen2 with sliding-window layers is not modelled")  # fmt: skip
    return {k: v for k, v in raw.items() if k not in ("sliding_window", "layer_types")} | {
        "sliding_window": None
    }


def _phi3(raw: dict, where: str) -> dict:
    """Phi-3 keeps rope's original context at the top level; rope_scaling reads it there."""
    raw = dict(raw)
    orig = raw.get("original_max_position_embeddings")
    scaling = raw.get("rope_scaling")
    if isinstance(scaling, dict) and orig is not None:
        raw["rope_scaling"] = {"original_max_position_embeddings": orig, **scaling}
    return raw


def _gemma2(raw: dict, where: str) -> dict:
    """transformers 5 writes the alternating layer pattern out as ``layer_types``."""
    if "layer_types" in raw:
        n = raw.get("num_hidden_layers", 0)
        alternating = ["sliding_attention" if i % 2 == 0 else "full_attention" for i in range(n)]
        _no_key(raw, "layer_types", where, lambda v: v != alternating,
                "only Gemma 2's alternating sliding/full layers are modelled")  # fmt: skip
    return {k: v for k, v in raw.items() if k != "layer_types"}


def _gpt(raw: dict, where: str) -> dict:
    """GPT-2/J: ``n_inner: null`` means 4 x n_embd; features HF's GPT2 builds are refused."""
    for key in ("add_cross_attention", "scale_attn_by_inverse_layer_idx"):
        _no_key(raw, key, where, bool, "not modelled (changes what attention computes)")
    _no_key(raw, "rotary", where, lambda v: v is False, "GPT-J without rotary is not modelled")
    if raw.get("n_inner") is None and isinstance(raw.get("n_embd"), int):
        raw = {**raw, "n_inner": 4 * raw["n_embd"]}
    return raw


_GPT_KEYS = {"n_embd": "hidden_size", "n_layer": "num_hidden_layers",
             "n_head": "num_attention_heads", "n_positions": "max_position_embeddings",
             "n_inner": "intermediate_size", "layer_norm_epsilon": "rms_norm_eps",
             "activation_function": "hidden_act"}  # fmt: skip
# GPT-2/J configs carry the sequence-summary head of the classification models (not built
# for causal LM), dropout, and flags of the attention implementation.
_GPT_IGNORED = frozenset({"n_ctx", "summary_activation", "summary_first_dropout",
                          "summary_proj_to_labels", "summary_type", "summary_use_proj",
                          "task_specific_params", "scale_attn_weights", "reorder_and_upcast_attn",
                          "add_cross_attention", "scale_attn_by_inverse_layer_idx",
                          "gradient_checkpointing", "rotary"})  # fmt: skip
_GEMMA = {"norm": "rms+1", "embedding_scale": True, "tie_word_embeddings": True,
          "hidden_act": "gelu_pytorch_tanh"}  # fmt: skip
for _family in (
    # SmolLM2's nanotron flags: HF's Llama ignores both
    Family("llama", ignored=frozenset({"is_llama_config", "rope_interleaved"})),
    Family("mistral", sliding_window=True),
    Family("qwen2", features={"qkv_bias": True}, sliding_window=True, prepare=_qwen2,
           ignored=frozenset({"use_sliding_window", "max_window_layers"})),
    Family("phi3", features={"fused_qkv": True, "fused_gate_up": True}, sliding_window=True,
           prepare=_phi3, ignored=frozenset({"original_max_position_embeddings"})),
    # HF's Gemma reads hidden_activation (GELU, tanh form) and ignores hidden_act
    Family("gemma", keys={"hidden_activation": "hidden_act"}, features=_GEMMA,
           ignored=frozenset({"hidden_act"})),
    Family("gemma2", keys={"hidden_activation": "hidden_act"}, sliding_window=True,
           features={**_GEMMA, "sandwich_norms": True, "sliding_window_period": 2},
           ignored=frozenset({"hidden_act", "sliding_window_size"}), prepare=_gemma2),
    Family("gpt2", keys=_GPT_KEYS, ignored=_GPT_IGNORED, prepare=_gpt,
           features={"norm": "layer", "mlp": "plain", "position_embedding": "learned",
                     "attention_bias": True, "mlp_bias": True, "tie_word_embeddings": True,
                     "hidden_act": "gelu_new", "max_position_embeddings": 1024}),
    Family("gptj", keys={**_GPT_KEYS}, ignored=_GPT_IGNORED, prepare=_gpt,
           features={"norm": "layer", "mlp": "plain", "parallel_residual": True,
                     "rope_interleaved": True, "mlp_bias": True, "lm_head_bias": True,
                     "hidden_act": "gelu_new", "max_position_embeddings": 2048}),
):  # fmt: skip
    FAMILIES.register(_family)


def llama_from_dict(raw: dict, where: str, name: str = "custom") -> LlamaConfig:
    """A decoder config of any family in ``FAMILIES`` (``model_type``; none = llama)."""
    family = FAMILIES.get(raw.get("model_type", "llama"))
    fields, ignored = family.read(raw, where)
    if ignored:
        log.debug("%s: ignored config keys (they do not change cost): %s", where,
                  ", ".join(ignored))  # fmt: skip
    extra, rest = _rope(fields, where)
    return _build(LlamaConfig, {"name": name, **rest}, where, extra)


def vla_from_dict(raw: dict, where: str, name: str = "custom-vla") -> VLAConfig:
    for key in ("vision_configs", "projector_config", "text_config"):
        if key not in raw:
            raise EdgeNavError(f"{where}: missing required key {key!r}")
    if not isinstance(raw["vision_configs"], list):
        raise EdgeNavError(f"{where}: vision_configs must be a list of objects")
    vision = tuple(
        _build(ViTConfig, v, f"{where}: vision_configs[{i}]")
        for i, v in enumerate(raw["vision_configs"])
    )
    projector = _build(ProjectorConfig, raw["projector_config"], f"{where}: projector_config")
    text = llama_from_dict(raw["text_config"], f"{where}: text_config", f"{name}-llm")
    nested = {"vision": vision, "projector": projector, "text": text}
    if "map_vision_config" in raw:
        nested["map_vision"] = _build(ViTConfig, raw["map_vision_config"],
                                      f"{where}: map_vision_config")  # fmt: skip
    if "map_projector_config" in raw:
        nested["map_projector"] = _build(ProjectorConfig, raw["map_projector_config"],
                                         f"{where}: map_projector_config")  # fmt: skip
    return _build(VLAConfig, {"name": name, **raw}, where, nested)


# model_type -> loader (every decoder family, and the VLAs); none given is read as Llama.
LOADERS = dict.fromkeys(FAMILIES.names(), llama_from_dict) | {
    "openvla": vla_from_dict,
    "prismatic": vla_from_dict,
}


def list_archs() -> list[str]:
    """Built-in architecture names (the JSON stems in edgenav/configs)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def load_arch(name_or_path: str | Path) -> ArchConfig:
    """A built-in name (see ``list_archs``) or a path to an HF-style config.json."""
    path = Path(name_or_path)
    if path.suffix != ".json" and not path.exists():
        path = CONFIG_DIR / f"{name_or_path}.json"
        if not path.exists():
            raise EdgeNavError(
                f"unknown arch {str(name_or_path)!r}: use one of {', '.join(list_archs())} "
                "or a path to a config.json"
            )
    if path.is_dir():
        path = path / "config.json"
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise EdgeNavError(f"{path}: no such config file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise EdgeNavError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise EdgeNavError(f"{path}: expected a JSON object")
    model_type = raw.get("model_type", "llama")
    if model_type not in LOADERS:
        raise EdgeNavError(f"{path}: model_type {model_type!r} is not one of {', '.join(LOADERS)}")
    name = path.stem if path.parent == CONFIG_DIR else str(raw.get("name", path.parent.name))
    return LOADERS[model_type](raw, str(path), name)


def to_dict(cfg: ArchConfig) -> dict:
    """Plain-JSON form of a config (used for content hashes and manifests)."""
    return dataclasses.asdict(cfg)


# ----------------------------------------------------------------------------- parameters


def llama_params(cfg: LlamaConfig) -> dict[str, int]:
    """Parameters per segment instance: embed, one decoder layer, final norm + lm_head."""
    d, hd, m = cfg.hidden_size, cfg.head_dim, cfg.intermediate_size
    q, kv = cfg.num_attention_heads * hd, cfg.num_key_value_heads * hd
    attn = d * q + 2 * d * kv + q * d
    attn += (q + 2 * kv if cfg.attention_bias or cfg.qkv_bias else 0) + (
        d if cfg.attention_bias else 0
    )
    mats = 3 if cfg.mlp == "gated" else 2  # gate, up, down / up, down
    mlp = mats * d * m + ((mats - 1) * m + d if cfg.mlp_bias else 0)
    norm = 2 * d if cfg.norm == "layer" else d  # LayerNorm has a bias
    norms = 1 if cfg.parallel_residual else 4 if cfg.sandwich_norms else 2
    embed = cfg.vocab_size * d
    embed += cfg.max_position_embeddings * d if cfg.position_embedding == "learned" else 0
    head = norm + (0 if cfg.tie_word_embeddings else cfg.vocab_size * d)
    head += cfg.vocab_size if cfg.lm_head_bias else 0
    return {"embed": embed, "decoder": attn + mlp + norms * norm, "lm_head": head}


def vit_params(cfg: ViTConfig) -> int:
    """Parameters the encoder's used blocks, embeddings and prefix tokens hold."""
    d, m = cfg.hidden_size, cfg.intermediate_size
    block = 4 * d * d + (3 * d if cfg.qkv_bias else 0) + d + 2 * d * m + m + d + 4 * d
    block += 2 * d if cfg.layerscale else 0
    patch = cfg.num_channels * cfg.patch_size**2 * d + d
    return patch + (cfg.num_patches + cfg.num_prefix_tokens) * d + cfg.used_layers * block


def projector_params(cfg: ProjectorConfig) -> int:
    dims = cfg.dims
    return sum(a * b + b for a, b in zip(dims, dims[1:], strict=False))


def segment_params(cfg: ArchConfig) -> dict[str, int]:
    """Parameters of one instance of each built-in segment (decoder = one layer)."""
    if isinstance(cfg, LlamaConfig):
        return llama_params(cfg)
    vision = sum(vit_params(v) for v in cfg.vision) + projector_params(cfg.projector)
    return {"vision": vision, **llama_params(cfg.text)}


def total_params(cfg: ArchConfig) -> int:
    """Whole-model parameter count (decoder counted once per layer)."""
    seg = segment_params(cfg)
    text = cfg if isinstance(cfg, LlamaConfig) else cfg.text
    return sum(seg.values()) + (text.num_hidden_layers - 1) * seg["decoder"]


__all__ = [
    "ArchConfig", "LlamaConfig", "ViTConfig", "ProjectorConfig", "VLAConfig", "RopeScaling",
    "FAMILIES", "Family",
    "load_arch", "list_archs", "to_dict", "llama_params", "vit_params", "projector_params",
    "segment_params", "total_params",
]  # fmt: skip
