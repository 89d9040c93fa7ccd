"""Architecture configs: frozen dataclasses read from HF-style config.json files.

Built-in architectures are the JSON files in ``edgenav/configs`` (name = file stem). A user's
``config.json`` (e.g. one saved by transformers for ``LlamaForCausalLM``) loads the same way.
Keys we do not model are refused unless they are known not to change the computation (token ids,
dtype, init ranges, ...), so a config that silently means something else never loads.

Every numeric field is range-checked when the config is built (``RANGES``: the largest published
models' values with headroom), and a model whose weights could not fit the largest Orin module
even at 4 bits is refused, all before anything is built or exported: a 10^6-layer config used
to build for minutes and die in a SystemError, zero heads in a ZeroDivisionError.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from edgenav.errors import EdgeNavError
from orin_emu.manifest import MAX_LAYERS, MAX_TOKENS

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

# HF keys that do not change the forward computation (or that we check elsewhere).
HARMLESS_KEYS = frozenset(
    {
        "architectures", "model_type", "torch_dtype", "dtype", "transformers_version",
        "_name_or_path", "bos_token_id", "eos_token_id", "pad_token_id", "initializer_range",
        "pretraining_tp", "use_cache", "attention_dropout", "mlp_dropout", "hidden_dropout",
        "output_attentions", "output_hidden_states", "return_dict", "is_decoder",
        "tokenizer_class", "auto_map", "quantization_config", "name",
    }
)  # fmt: skip
ROPE_TYPES = ("default", "linear", "llama3")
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

    def __post_init__(self):
        _check_choice("rope_type", self.rope_type, ROPE_TYPES)
        _check_ranges(self)
        if self.rope_type == "llama3" and self.high_freq_factor <= self.low_freq_factor:
            raise EdgeNavError("rope_scaling.high_freq_factor must exceed low_freq_factor")


@dataclass(frozen=True)
class LlamaConfig:
    """A Llama-style decoder (RMSNorm, RoPE, SwiGLU, GQA); HF ``LlamaConfig`` field names."""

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
    attention_bias: bool = False
    mlp_bias: bool = False
    name: str = "custom"

    def __post_init__(self):
        _check_ranges(self, ("num_attention_heads", "hidden_size"))  # before dividing by them
        if self.num_key_value_heads is None:
            object.__setattr__(self, "num_key_value_heads", self.num_attention_heads)
        if self.head_dim is None:
            object.__setattr__(self, "head_dim", self.hidden_size // self.num_attention_heads)
        _check_ranges(self)
        _check_choice("hidden_act", self.hidden_act, ("silu",))
        if self.num_attention_heads % self.num_key_value_heads:
            raise EdgeNavError(
                f"num_attention_heads={self.num_attention_heads} is not a multiple of "
                f"num_key_value_heads={self.num_key_value_heads}"
            )
        if self.head_dim % 2:
            raise EdgeNavError(f"head_dim={self.head_dim} must be even for rotary embeddings")
        _check_fits(self)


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
    """The fields ``names`` (default: all in RANGES) within their physical range."""
    ranges = RANGES[type(cfg).__name__]
    for n in names or ranges:
        lo, hi = ranges[n]
        v = getattr(cfg, n)
        if not lo <= v <= hi:  # also refuses NaN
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
    extra["rope_scaling"] = _build(RopeScaling, scaling, f"{where}: rope_scaling")
    return extra, {k: v for k, v in raw.items() if k != "rope_scaling"}


def llama_from_dict(raw: dict, where: str, name: str = "custom") -> LlamaConfig:
    extra, rest = _rope(raw, where)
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


# model_type -> loader; a config.json without model_type is read as Llama.
LOADERS = {"llama": llama_from_dict, "openvla": vla_from_dict, "prismatic": vla_from_dict}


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
    d, hd = cfg.hidden_size, cfg.head_dim
    q, kv = cfg.num_attention_heads * hd, cfg.num_key_value_heads * hd
    attn = d * q + 2 * d * kv + q * d + (q + 2 * kv if cfg.attention_bias else 0)
    mlp = 3 * d * cfg.intermediate_size + (2 * cfg.intermediate_size + d if cfg.mlp_bias else 0)
    embed = cfg.vocab_size * d
    head = d + (0 if cfg.tie_word_embeddings else cfg.vocab_size * d)
    return {"embed": embed, "decoder": attn + mlp + 2 * d, "lm_head": head}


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
    "load_arch", "list_archs", "to_dict", "llama_params", "vit_params", "projector_params",
    "segment_params", "total_params",
]  # fmt: skip
