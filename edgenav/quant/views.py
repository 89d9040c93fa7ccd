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

from edgenav.quant.gptq import GPTQLinear
from edgenav.quant.int8 import QuantLinear
from edgenav.quant.nf4 import nf4_weight, replace_module

# module type -> function giving its quantized weight (NF4Weight, GPTQWeight, Int8Weight)
WEIGHT_READERS: dict[type, Callable[[nn.Module], object]] = {
    bnb.nn.Linear4bit: nf4_weight,
    GPTQLinear: lambda m: m.quantized,
    QuantLinear: lambda m: m.quantized,
}


def register_reader(cls: type, reader: Callable[[nn.Module], object]) -> None:
    WEIGHT_READERS[cls] = reader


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
