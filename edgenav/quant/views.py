"""Bridge between quantized torch models and ONNX export.

The torch exporter cannot trace bitsandbytes or our integer kernels into standard operators, so
the export path is: `dequantized_copy(model)` (same module names, each quantized linear becomes
an nn.Linear holding exactly the weight it multiplies by) -> torch.onnx.export ->
`quantize_onnx_linears(graph, quantized_weights(model))`, which swaps the float MatMuls for the
quantized operators fed with the stored bytes.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import bitsandbytes as bnb
import torch
from torch import nn

from edgenav.errors import EdgeNavError
from edgenav.quant.gptq import GPTQLinear, gptq_stored_bytes
from edgenav.quant.int8 import QuantLinear, int8_stored_bytes
from edgenav.quant.modules import replace_module
from edgenav.quant.nf4 import nf4_stored_bytes, nf4_weight

# module type -> function giving its quantized weight (NF4Weight, GPTQWeight, Int8Weight)
WEIGHT_READERS: dict[type, Callable[[nn.Module], object]] = {
    bnb.nn.Linear4bit: nf4_weight,
    GPTQLinear: lambda m: m.quantized,
    QuantLinear: lambda m: m.quantized,
}


# scheme -> stored bytes of an [n, k] weight (what a weightless graph's declared tensors hold)
STORED_BYTES: dict[str, Callable[..., int]] = {
    "fp16": lambda n, k: 2 * n * k,
    "nf4": lambda n, k, blocksize=64, double_quant=True: nf4_stored_bytes(
        n * k, blocksize, double_quant
    ),
    "gptq4": lambda n, k, group_size=128: gptq_stored_bytes(n, k, group_size),
    "w8a8": lambda n, k: int8_stored_bytes(n, k, static=True),
    "w8a8-dynamic": lambda n, k: int8_stored_bytes(n, k, static=False),
}


def stored_bytes(scheme: str, n: int, k: int, **options) -> int:
    """Stored bytes of one [n, k] linear weight under `scheme` (options: blocksize, group_size)."""
    if scheme not in STORED_BYTES:
        raise EdgeNavError(f"stored_bytes: unknown scheme {scheme!r} (known: {list(STORED_BYTES)})")
    return STORED_BYTES[scheme](n, k, **options)


def _reader(mod: nn.Module):
    return next((r for c, r in WEIGHT_READERS.items() if isinstance(mod, c)), None)


def quantized_weights(model: nn.Module) -> dict[str, object]:
    """ "<module path>.weight" -> quantized weight, for every quantized linear in `model`."""
    out = {}
    for name, mod in model.named_modules():
        reader = _reader(mod)
        if reader is not None:
            out[f"{name}.weight"] = reader(mod)
    return out


def model_weight_bytes(model: nn.Module) -> int:
    """Bytes the model's weights occupy as stored: quantized linears at their packed size
    (codes + scales/absmax + zero points), every other parameter/buffer at its dtype."""
    qw = quantized_weights(model)
    prefixes = tuple(k.removesuffix("weight") for k in qw)
    total = sum(w.stored_bytes() for w in qw.values())
    for name, t in [*model.named_parameters(), *model.named_buffers()]:
        quantized = name.startswith(prefixes) and name.rsplit(".", 1)[-1] != "bias"
        if not quantized:
            total += t.numel() * t.element_size()
    return total


def dequantized_copy(model: nn.Module) -> nn.Module:
    """A deep copy with every quantized linear replaced by the equivalent float nn.Linear."""
    qw = quantized_weights(model)
    model = copy.deepcopy(model)
    for key, w in qw.items():
        name = key.removesuffix(".weight")
        old = model.get_submodule(name)
        n, k = w.shape
        lin = nn.Linear(k, n, bias=old.bias is not None)
        with torch.no_grad():
            lin.weight.copy_(w.dequantize())
            if old.bias is not None:
                lin.bias.copy_(old.bias.detach().float())
        lin.requires_grad_(False)
        replace_module(model, name, lin)
    return model
