"""Quantized checkpoints as safetensors (no pickle): tensors + a JSON header that says which
linears are quantized how (and the LoRA config), so a float skeleton of the architecture can be
rebuilt into the same quantized model without re-quantizing anything."""

from __future__ import annotations

import json
from pathlib import Path

import bitsandbytes as bnb
import torch
from safetensors import SafetensorError, safe_open
from torch import nn

from edgenav.errors import EdgeNavError
from edgenav.quant.gptq import GPTQLinear
from edgenav.quant.int8 import QuantLinear
from edgenav.quant.lora import add_lora, lora_layers
from edgenav.quant.modules import replace_module
from edgenav.weights_io import read_state, save_checkpoint

META_KEY = "edgenav.quant"


def _describe(mod: nn.Module) -> dict | None:
    if isinstance(mod, bnb.nn.Linear4bit):
        return {"scheme": "nf4"}
    if isinstance(mod, GPTQLinear):
        return {"scheme": "gptq4", "group_size": mod.group_size}
    if isinstance(mod, QuantLinear):
        return {"scheme": "w8a8", "static": mod.act_scale is not None}
    return None


def _lora_config(model: nn.Module) -> dict | None:
    layers = lora_layers(model)
    if not layers:
        return None
    _, first = layers[0]
    return {
        "r": first.r["default"],
        "alpha": first.lora_alpha["default"],
        "targets": sorted({n.rsplit(".", 1)[-1] for n, _ in layers}),
    }


def save_quantized(model: nn.Module, path: str | Path) -> Path:
    """Write every tensor (packed codes, scales, quant states, adapters) + the layout header."""
    layout = {n: d for n, m in model.named_modules() if (d := _describe(m)) is not None}
    header = {"layers": layout, "lora": _lora_config(model)}
    return save_checkpoint(model, path, metadata={META_KEY: json.dumps(header)})


def _header(path: Path) -> dict:
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError) as err:
        raise EdgeNavError(f"checkpoint {path} is not a safetensors file: {err}") from None
    if META_KEY not in meta:
        raise EdgeNavError(f"checkpoint {path} has no {META_KEY} header (not a quantized model)")
    return json.loads(meta[META_KEY])


def _nf4_from_state(lin: nn.Linear, state: dict, key: str) -> bnb.nn.Linear4bit:
    q = bnb.nn.Linear4bit(lin.in_features, lin.out_features, bias=lin.bias is not None,
                          compute_dtype=torch.float32, quant_type="nf4")  # fmt: skip
    stats = {k[len(key) + 1 :]: v for k, v in state.items() if k.startswith(key + ".")}
    q.weight = bnb.nn.Params4bit.from_prequantized(state[key], stats, device="cpu", module=q)
    q.support_avx512bf16_for_cpu = False  # keep bytes readable (see nf4.py)
    return q


def _build(lin: nn.Linear, desc: dict, state: dict, name: str) -> nn.Module:
    bias = lin.bias is not None
    if desc["scheme"] == "nf4":
        return _nf4_from_state(lin, state, f"{name}.weight")
    if desc["scheme"] == "gptq4":
        return GPTQLinear.empty(lin.out_features, lin.in_features, desc["group_size"], bias)
    return QuantLinear.empty(lin.out_features, lin.in_features, desc["static"], bias)


def load_quantized(model: nn.Module, path: str | Path) -> nn.Module:
    """Turn a float skeleton `model` into the saved quantized model, in place.

    Every key must match (names and shapes); a checkpoint of another config is an error.
    """
    path = Path(path)
    header, state = _header(path), read_state(path)
    for name, desc in header["layers"].items():
        skeleton_name = name.removesuffix(".base_layer")
        try:
            lin = model.get_submodule(skeleton_name)
        except AttributeError:
            raise EdgeNavError(
                f"checkpoint {path}: model has no linear {skeleton_name!r}"
            ) from None
        if f"{name}.weight" not in state and f"{name}.qweight" not in state:
            raise EdgeNavError(f"checkpoint {path}: no tensors for {name!r}")
        replace_module(model, skeleton_name, _build(lin, desc, state, name))
    if any(d["scheme"] == "nf4" for d in header["layers"].values()):
        model.is_loaded_in_4bit = True
    if header["lora"]:
        add_lora(model, **header["lora"])
    nf4_keys = {k for k in state for n, d in header["layers"].items()
                if d["scheme"] == "nf4" and k.startswith(f"{n}.weight")}  # fmt: skip
    rest = {k: v for k, v in state.items() if k not in nf4_keys}
    expected = {k for k in model.state_dict() if k not in nf4_keys}
    if set(rest) != expected:
        diff = sorted(set(rest) ^ expected)
        raise EdgeNavError(f"checkpoint {path} does not match the model, e.g. key {diff[0]!r}")
    try:
        model.load_state_dict(rest, strict=False)
    except RuntimeError as err:
        first = str(err).strip().splitlines()[-1].strip()
        raise EdgeNavError(f"checkpoint {path} does not match the model: {first}") from None
    return model
