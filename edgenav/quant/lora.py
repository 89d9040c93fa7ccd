"""LoRA adapters through peft, on plain nn.Linear or on bitsandbytes NF4 bases (QLoRA).

`inject_adapter_in_model` modifies the model in place (its forward signature and module paths
stay those of the architecture code), marks only the adapters trainable, and picks peft's
bitsandbytes-aware layer for Linear4bit targets when `model.is_loaded_in_4bit` is set.
"""

from __future__ import annotations

from collections.abc import Iterable

from peft import LoraConfig, inject_adapter_in_model
from peft.tuners.lora import LoraLayer
from torch import nn

from edgenav.errors import EdgeNavError
from edgenav.quant.modules import replace_module


def add_lora(
    model: nn.Module,
    r: int = 64,
    alpha: float = 16,
    targets: Iterable[str] = ("q_proj", "v_proj"),
    dropout: float = 0.0,
) -> nn.Module:
    """Attach LoRA (scaling = alpha / r; B = 0 so the model is unchanged at init) in place."""
    targets = list(targets)
    if r <= 0 or alpha <= 0:
        raise EdgeNavError(f"add_lora: r and alpha must be positive (r={r}, alpha={alpha})")
    names = {n.rsplit(".", 1)[-1] for n, _ in model.named_modules()}
    missing = [t for t in targets if t not in names]
    if missing:
        raise EdgeNavError(f"add_lora: target modules {missing} not found in the model")
    cfg = LoraConfig(r=r, lora_alpha=alpha, target_modules=targets, lora_dropout=dropout)
    return inject_adapter_in_model(cfg, model)


def lora_layers(model: nn.Module) -> list[tuple[str, LoraLayer]]:
    """(qualified name, peft LoRA layer) pairs, in module order."""
    return [(n, m) for n, m in model.named_modules() if isinstance(m, LoraLayer)]


def merge_lora(model: nn.Module) -> nn.Module:
    """Fold every adapter into its base weight and put the base layer back, in place.

    Exact for plain nn.Linear bases; for NF4 bases peft dequantizes, adds and re-quantizes
    (lossy by construction), which is why the ONNX export keeps LoRA as its own MatMuls.
    """
    for name, layer in lora_layers(model):
        layer.merge()
        replace_module(model, name, layer.get_base_layer())
    return model
