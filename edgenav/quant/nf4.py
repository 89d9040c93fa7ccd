"""NF4 (QLoRA) weights through bitsandbytes: replace nn.Linear by a frozen Linear4bit, read the
exact stored bytes back for ONNX (MatMulBnb4) and count them.

bitsandbytes is the library the paper names, so the 4-bit codes come from it, not from us. Two
traps handled here: `quant_type` defaults to fp4 (we always pass "nf4"), and on CPUs with
AVX512-BF16 an eval no-grad forward repacks the weight in place into a bf16 layout whose inverse
is lossy (absmax goes through bf16) -- we switch that path off per module (`cpu_repack=False`),
which also keeps the forward an exact float32 dequantize + matmul.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import bitsandbytes as bnb
import bitsandbytes.functional as bnbf
import torch
from torch import nn

from edgenav.errors import EdgeNavError
from edgenav.quant.modules import replace_module, select_linears

# QLoRA's NormalFloat-4 codebook, index 0..15 (bitsandbytes `get_4bit_type("nf4")`).
NF4_CODE = (
    -1.0, -0.6961928009986877, -0.5250730514526367, -0.39491748809814453,
    -0.28444138169288635, -0.18477343022823334, -0.09105003625154495, 0.0,
    0.07958029955625534, 0.16093020141124725, 0.24611230194568634, 0.33791524171829224,
    0.44070982933044434, 0.5626170039176941, 0.7229568362236023, 1.0,
)  # fmt: skip
NESTED_BLOCKSIZE = 256  # bitsandbytes' fixed block for double-quantizing absmax


def nf4_linear(
    linear: nn.Linear, blocksize: int = 64, double_quant: bool = True, cpu_repack: bool = False
) -> bnb.nn.Linear4bit:
    """A frozen bitsandbytes NF4 Linear4bit holding `linear`'s weight (float32 compute)."""
    out_f, in_f = linear.weight.shape
    q = bnb.nn.Linear4bit(
        in_f,
        out_f,
        bias=linear.bias is not None,
        compute_dtype=torch.float32,
        compress_statistics=double_quant,
        quant_type="nf4",
        quant_storage=torch.uint8,
    )
    q.weight = bnb.nn.Params4bit(
        linear.weight.data.detach().float().contiguous().clone(),
        requires_grad=False,
        compress_statistics=double_quant,
        quant_type="nf4",
        blocksize=blocksize,
        quant_storage=torch.uint8,
        module=q,
    )
    if linear.bias is not None:
        q.bias = nn.Parameter(linear.bias.data.detach().float().clone(), requires_grad=False)
    q.support_avx512bf16_for_cpu = cpu_repack
    return q.to("cpu")  # moving to a device is what quantizes Params4bit


def quantize_model_nf4(
    model: nn.Module,
    targets: Iterable[str] | None = None,
    skip: Iterable[str] = (),
    blocksize: int = 64,
    double_quant: bool = True,
    cpu_repack: bool = False,
) -> nn.Module:
    """Replace the selected nn.Linear modules of `model` in place by frozen NF4 Linear4bit.

    Sets `model.is_loaded_in_4bit = True` so that peft wraps these layers with its
    bitsandbytes-aware LoRA layer (otherwise merging is wrong). Returns `model`.
    """
    chosen = select_linears(model, targets, skip)
    if not chosen:
        raise EdgeNavError(f"quantize_model_nf4: no nn.Linear matches targets={targets}")
    for name, lin in chosen:
        replace_module(model, name, nf4_linear(lin, blocksize, double_quant, cpu_repack))
    model.is_loaded_in_4bit = True
    return model


def nf4_stored_bytes(
    numel: int, blocksize: int = 64, double_quant: bool = True, tables: bool = False
) -> int:
    """Exact bytes bitsandbytes keeps for one NF4 tensor of `numel` elements.

    Packed codes: ceil(numel / 2). absmax: one float32 per block, or with double quant one
    uint8 per block + one float32 per 256 blocks + a float32 offset (about 0.127 bit/param at
    blocksize 64 instead of 0.5). `tables` adds the 16-entry NF4 map and the 256-entry
    nested code (float32), constant per tensor.
    """
    blocks = -(-numel // blocksize)
    packed = -(-numel // 2)
    if double_quant:
        stats = blocks + 4 * -(-blocks // NESTED_BLOCKSIZE) + 4
    else:
        stats = 4 * blocks
    extra = 4 * (16 + (NESTED_BLOCKSIZE if double_quant else 0)) if tables else 0
    return packed + stats + extra


@dataclass(frozen=True)
class NF4Weight:
    """An NF4 weight as ONNX's MatMulBnb4 wants it (double-quant absmax already float32)."""

    packed: torch.Tensor  # uint8 [(N*K+1)//2], element 2j in the high nibble
    absmax: torch.Tensor  # float32 [ceil(N*K / blocksize)]
    shape: tuple[int, int]  # (N, K) = (out_features, in_features)
    blocksize: int
    double_quant: bool
    scheme = "nf4"

    def dequantize(self) -> torch.Tensor:
        """Float32 [N, K] weight, the same numbers Linear4bit multiplies by."""
        codes = torch.stack([self.packed >> 4, self.packed & 0xF], dim=1).reshape(-1)
        n = self.shape[0] * self.shape[1]
        vals = torch.tensor(NF4_CODE)[codes[:n].long()]
        scale = self.absmax.repeat_interleave(self.blocksize)[:n]
        return (vals * scale).reshape(self.shape)

    def stored_bytes(self) -> int:
        return nf4_stored_bytes(self.shape[0] * self.shape[1], self.blocksize, self.double_quant)


def nf4_weight(module: bnb.nn.Linear4bit) -> NF4Weight:
    """Read the bitsandbytes bytes and float32 absmax of an NF4 Linear4bit (copies)."""
    qs = module.weight.quant_state
    if qs is None or qs.quant_type != "nf4":
        kind = getattr(qs, "quant_type", None)
        raise EdgeNavError(f"nf4_weight: module is not NF4-quantized (quant_type={kind})")
    if getattr(qs, "packing_format_for_cpu", False):
        raise EdgeNavError(
            "nf4_weight: weight was repacked in place by an AVX512-BF16 eval forward; "
            "quantize with cpu_repack=False (the default) to read exact bytes"
        )
    if qs.nested:
        absmax = bnbf.dequantize_blockwise(qs.absmax, qs.state2) + qs.offset
    else:
        absmax = qs.absmax
    return NF4Weight(
        packed=module.weight.data.detach().reshape(-1).clone(),
        absmax=absmax.detach().float().clone(),
        shape=tuple(qs.shape),
        blocksize=qs.blocksize,
        double_quant=bool(qs.nested),
    )


def nf4_module_bytes(module: bnb.nn.Linear4bit) -> int:
    """Bytes actually held for a Linear4bit weight (data + stats tensors), excluding tables."""
    qs = module.weight.quant_state
    total = module.weight.data.numel() * module.weight.data.element_size()
    total += qs.absmax.numel() * qs.absmax.element_size()
    if qs.nested:
        total += qs.state2.absmax.numel() * qs.state2.absmax.element_size() + 4  # + offset
    return total
