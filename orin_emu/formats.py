"""Weight formats: how a GEMM/Conv weight is stored, which ONNX operators carry it, how it runs.

Each ``WeightFormat`` in ``FORMATS`` knows its stored tensors as the emulator re-prices a plain
weight into it (``stored``), whether it covers convolutions, whether the GEMM's activations are
INT8 too, the ONNX operators a graph already quantized to it holds (``onnx_ops``; the union is
``quantized_ops()``: such graphs are priced as stored and never constant-folded), and the bytes
of one [N, K] linear in that ONNX form (``onnx_linear_bytes``, for exporters' cross-checks).
``--precision`` choices, manifest validation and the README's table read this registry.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from orin_emu.ir import TensorUse
from orin_emu.registry import Registry

W4_GROUP = 128  # w4a16: one FP16 scale per 128 weights along K (AWQ/GPTQ default group)
NF4_BLOCK, NF4_BLOCK2 = 64, 256  # bitsandbytes blocksize and the double-quant block of absmax
INT8_OPS = frozenset(
    {
        "QuantizeLinear",
        "DequantizeLinear",
        "DynamicQuantizeLinear",
        "MatMulInteger",
        "MatMulIntegerToFloat",
        "DynamicQuantizeMatMul",
    }
)

Stored = Callable[[TensorUse, int, int, bool], tuple[TensorUse, ...]]


def _tensor(name: str, shape: tuple[int, ...], dtype: str, nbytes: float) -> TensorUse:
    return TensorUse(name, shape, dtype, math.ceil(nbytes), True)


def _as_is(w: TensorUse, n: int, k: int, double_quant: bool) -> tuple[TensorUse, ...]:
    return (w,)


def _int8(scale_dtype: str, scale_bytes: int) -> Stored:
    """INT8 codes plus one scale per output channel (FP32 for TensorRT INT8, FP16 else)."""

    def stored(w: TensorUse, n: int, k: int, double_quant: bool) -> tuple[TensorUse, ...]:
        return (
            _tensor(w.name, w.shape, "int8", math.prod(w.shape)),
            _tensor(f"{w.name}.scale", (n,), scale_dtype, n * scale_bytes),
        )

    return stored


def _w4(w: TensorUse, n: int, k: int, double_quant: bool) -> tuple[TensorUse, ...]:
    groups = n * math.ceil(k / W4_GROUP)
    return (
        _tensor(w.name, w.shape, "int4", math.prod(w.shape) / 2),
        _tensor(f"{w.name}.scale", (groups,), "float16", groups * 2),
    )


def _nf4(w: TensorUse, n: int, k: int, double_quant: bool) -> tuple[TensorUse, ...]:
    params = math.prod(w.shape)
    blocks = math.ceil(params / NF4_BLOCK)
    packed = _tensor(w.name, w.shape, "nf4", params / 2)
    if not double_quant:
        return packed, _tensor(f"{w.name}.absmax", (blocks,), "float32", blocks * 4)
    blocks2 = math.ceil(blocks / NF4_BLOCK2)  # 8-bit absmax per block + FP32 absmax per 256
    return (
        packed,
        _tensor(f"{w.name}.absmax", (blocks,), "uint8", blocks),
        _tensor(f"{w.name}.absmax2", (blocks2,), "float32", blocks2 * 4),
    )


def _matmulnbits_bytes(n: int, k: int, fb: int) -> int:
    """MatMulNBits: K padded to whole groups of 4-bit codes, a scale and a 4-bit zero per group."""
    groups = math.ceil(k / W4_GROUP)
    return n * groups * W4_GROUP // 2 + fb * n * groups + n * math.ceil(groups / 2)


@dataclass(frozen=True)
class WeightFormat:
    """One stored weight format (see the module docstring)."""

    name: str
    description: str  # one line for docs and --help
    stored: Stored  # the tensors that store a plain [K, N] / [N, K] weight
    covers_conv: bool  # 4-bit kernels handle linear layers only; a conv stays FP16
    int8_activations: bool  # the GEMM's activation input is quantized too (INT8 math)
    onnx_ops: frozenset[str]  # ONNX operators of a graph already stored in this format
    # (n, k, float bytes of scales) -> bytes of one linear as those operators store it
    onnx_linear_bytes: Callable[[int, int, int], int] | None = None

    @property
    def quantized(self) -> bool:
        return self.stored is not _as_is


def _int8_qdq_bytes(n: int, k: int, fb: int) -> int:
    """QDQ INT8: codes, a scale and a zero point per output channel, one activation scale+zero."""
    return n * k + (fb + 1) * n + fb + 1


def _bnb4_bytes(n: int, k: int, fb: int) -> int:
    """MatMulBnb4: packed codes and one plain absmax per block (double quant undone)."""
    return math.ceil(n * k / 2) + fb * math.ceil(n * k / NF4_BLOCK)


FORMATS: Registry[WeightFormat] = Registry("precision")
FORMATS.register(
    WeightFormat("fp16", "FP16 weights and math", _as_is, covers_conv=True,
                 int8_activations=False, onnx_ops=frozenset(),
                 onnx_linear_bytes=lambda n, k, fb: 2 * n * k)
)  # fmt: skip
FORMATS.register(
    WeightFormat("w8a8", "INT8 weights (per-channel FP32 scale), INT8 activations",
                 _int8("float32", 4), covers_conv=True, int8_activations=True,
                 onnx_ops=INT8_OPS, onnx_linear_bytes=_int8_qdq_bytes)
)  # fmt: skip
FORMATS.register(
    WeightFormat("w8a16", "INT8 weights (per-channel FP16 scale), FP16 activations",
                 _int8("float16", 2), covers_conv=True, int8_activations=False,
                 onnx_ops=frozenset({"DequantizeLinear"}))
)  # fmt: skip
FORMATS.register(
    WeightFormat("w4a16", f"4-bit weights (GPTQ/AWQ), FP16 scale per {W4_GROUP}, FP16 math",
                 _w4, covers_conv=False, int8_activations=False,
                 onnx_ops=frozenset({"MatMulNBits"}), onnx_linear_bytes=_matmulnbits_bytes),
    aliases=("gptq4",),  # edgenav's quantizer and its checkpoints name it after the method
)  # fmt: skip
FORMATS.register(
    WeightFormat("nf4", f"bitsandbytes NF4, block {NF4_BLOCK}, double-quantized absmax", _nf4,
                 covers_conv=False, int8_activations=False, onnx_ops=frozenset({"MatMulBnb4"}),
                 onnx_linear_bytes=_bnb4_bytes)
)  # fmt: skip


def get_format(name: str) -> WeightFormat:
    return FORMATS.get(name)


def quantized_ops() -> frozenset[str]:
    """Every registered format's ONNX operators: a graph holding one is priced as stored."""
    return frozenset().union(*(f.onnx_ops for f in FORMATS))
