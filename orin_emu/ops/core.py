"""Core operators: views, pointwise math, data movement, reductions, norms, matmuls, attention.

nn-Meter's lesson is that each operator knows its own shape and its own cost; the trace builder
(``onnx_trace``) hands a cost function a :class:`NodeView` whose tensors already carry exact
shapes, dtypes and byte counts (packed 4-bit weights are uint8 tensors of their packed size, so
their bytes are exact by construction).

FLOPs of pointwise ops count arithmetic per output element with a small per-op weight
(transcendentals ~4, GELU ~8). These ops are memory bound on every Orin, so the weights hardly
move a latency; they exist so that FLOPs are never silently zero.
"""

from __future__ import annotations

import math
from typing import Any

from orin_emu.ir import TensorUse
from orin_emu.ops.base import MS, Cost, CostFn, NodeView, attr_str, need, numel, register

# ---- views: shape-only ops cost nothing (they alias their input or are folded at build time)
VIEW_OPS = (
    "Reshape",
    "Squeeze",
    "Unsqueeze",
    "Flatten",
    "Shape",
    "Size",
    "Constant",
    "Identity",
    "Dropout",
    "ConstantOfShape",
    "EyeLike",
    "BitCast",
)


@register(*VIEW_OPS)
def _view(node: NodeView) -> Cost:
    return Cost("view")


# ---- pointwise ops: FLOPs per output element
POINTWISE_FLOPS: dict[str, float] = {
    **dict.fromkeys(
        "Add Sub Mul Div Pow Sqrt Reciprocal Neg Abs Relu Max Min Where Clip Equal Less Greater "
        "LessOrEqual GreaterOrEqual Not And Or Xor IsNaN IsInf Floor Ceil Round Sign Mod "
        "BitShift PRelu LeakyRelu ThresholdedRelu BitwiseAnd BitwiseOr BitwiseXor BitwiseNot "
        "Sum Mean OneHot".split(),
        1.0,
    ),
    **dict.fromkeys(
        "Tan Asin Acos Atan Sinh Cosh Asinh Acosh Atanh Celu Softsign Swish".split(), 4.0
    ),
    "Shrink": 2.0,
    "SwiGLU": 6.0,  # SiLU (sigmoid ~4, a multiply) times the gate
    **dict.fromkeys("HannWindow HammingWindow BlackmanWindow MelWeightMatrix".split(), 4.0),
    **dict.fromkeys("Cast CastLike".split(), 0.0),
    **dict.fromkeys("Exp Log Erf Tanh Sigmoid Sin Cos Softplus Elu Selu HardSwish".split(), 4.0),
    "HardSigmoid": 3.0,
    "Mish": 8.0,
    "Gelu": 8.0,
    "BatchNormalization": 2.0,  # inference-mode per-channel affine: folds into the producer
}
MS_POINTWISE_FLOPS = {"FastGelu": 8.0, "Gelu": 8.0, "BiasGelu": 9.0, "QuickGelu": 5.0}


def _pointwise(table: dict[str, float]) -> CostFn:
    def cost(node: NodeView) -> Cost:
        return Cost("elementwise", table[node.op_type] * numel(node.out()))

    return cost


register(*POINTWISE_FLOPS)(_pointwise(POINTWISE_FLOPS))
register(*MS_POINTWISE_FLOPS, domains=(MS,))(_pointwise(MS_POINTWISE_FLOPS))


@register("RotaryEmbedding", domains=("", MS))
def _rotary(node: NodeView) -> Cost:
    return Cost("elementwise", 3.0 * numel(node.out()))


@register("Range", "CumSum", "CumProd")
def _range(node: NodeView) -> Cost:
    return Cost("elementwise", float(numel(node.out())))


# ---- data movement: no math, bytes as read
COPY_OPS = (
    "Transpose Concat Split Expand Tile Pad Trilu DepthToSpace SpaceToDepth ReverseSequence "
    "Compress MaxUnpool Col2Im CenterCropPad ConcatFromSequence"
).split()


@register(*COPY_OPS)
def _copy(node: NodeView) -> Cost:
    return Cost("copy")


def whole_sequence_shape(x_shape: tuple[int, ...], attrs: dict[str, Any]) -> tuple[int, ...]:
    """A SplitToSequence's pieces together hold its input: priced as one tensor of its shape."""
    return x_shape


register("SplitToSequence", output_shape=whole_sequence_shape)(_copy)


@register("Slice", "SequenceAt")  # SequenceAt: one piece of a SplitToSequence
def _slice(node: NodeView) -> Cost:
    return Cost("copy", reads={0: node.out().nbytes})


@register("Gather", "GatherElements", "GatherND")
def _gather(node: NodeView) -> Cost:
    """Reads only the gathered rows of the table (an embedding lookup does not stream the table)."""
    data = need(node, node.inp(0), "data input")
    return Cost("gather", reads={0: min(data.nbytes, node.out().nbytes)})


@register("ScatterND", "ScatterElements", "Scatter")
def _scatter(node: NodeView) -> Cost:
    """An in-place update (KV-cache write): reads and writes the updates, not the whole buffer."""
    updates = need(node, node.inp(2), "updates input")
    return Cost("copy", reads={0: updates.nbytes})


@register("TensorScatter")
def _tensor_scatter(node: NodeView) -> Cost:
    """KV-cache write (opset 24): the update's rows land in place in the cache."""
    update = need(node, node.inp(1), "update input")
    return Cost("copy", reads={0: update.nbytes})


# ---- reductions and normalisations
REDUCE_FLOPS = {
    **dict.fromkeys("ReduceMean ReduceSum ReduceMax ReduceMin ReduceProd ArgMax ArgMin".split(), 1),
    **dict.fromkeys(
        "ReduceSumSquare ReduceL2 ReduceL1 ReduceLogSum ReduceLogSumExp TopK Hardmax".split(), 2.0
    ),
}


@register(*REDUCE_FLOPS)
def _reduce(node: NodeView) -> Cost:
    return Cost("reduce", REDUCE_FLOPS[node.op_type] * numel(node.inp(0)))


NORM_FLOPS = {
    "LayerNormalization": 8.0,
    "RMSNormalization": 4.0,
    "SimplifiedLayerNormalization": 4.0,
    "SkipSimplifiedLayerNormalization": 5.0,
    "SkipLayerNormalization": 9.0,
    "GroupNormalization": 8.0,
    "InstanceNormalization": 8.0,
    "LpNormalization": 3.0,  # square, sum, divide
    "MeanVarianceNormalization": 7.0,
    "GroupNorm": 8.0,  # com.microsoft NHWC GroupNorm (diffusion UNets)
    "SkipGroupNorm": 9.0,
}


@register(*NORM_FLOPS, domains=("", MS))
def _norm(node: NodeView) -> Cost:
    return Cost("norm", NORM_FLOPS[node.op_type] * numel(node.inp(0)))


@register("LRN")
def _lrn(node: NodeView) -> Cost:
    """A square-sum over ``size`` neighbouring channels, then a pow and a divide per element."""
    return Cost("norm", (2.0 * int(node.attrs["size"]) + 6.0) * numel(node.inp(0)))


@register("Softmax", "LogSoftmax")
def _softmax(node: NodeView) -> Cost:
    return Cost("softmax", 5.0 * numel(node.inp(0)))  # max, sub, exp, sum, div per element


# ---- matrix products
def _matmul_mnk(node: NodeView, k: int, n: int) -> tuple[int, int, int]:
    out = need(node, node.out(), "output")
    return (numel(out) // max(n, 1), n, k)


def gemm_cost(node: NodeView, k: int, n: int, compute: str | None, extra: float = 0.0) -> Cost:
    m, n, k = _matmul_mnk(node, k, n)
    return Cost("gemm", 2.0 * m * n * k + extra, compute, (m, n, k))


@register("MatMul")
def _matmul(node: NodeView) -> Cost:
    a, b = need(node, node.inp(0), "A input"), need(node, node.inp(1), "B input")
    return gemm_cost(node, a.shape[-1], b.shape[-1] if len(b.shape) > 1 else 1, None)


@register("MatMulInteger", "MatMulIntegerToFloat", "DynamicQuantizeMatMul", domains=("", MS))
def _matmul_int8(node: NodeView) -> Cost:
    a, b = need(node, node.inp(0), "A input"), need(node, node.inp(1), "B input")
    return gemm_cost(node, a.shape[-1], b.shape[-1] if len(b.shape) > 1 else 1, "int8")


@register("Einsum")
def _einsum(node: NodeView) -> Cost:
    """2 FLOPs per point of the full index space (every letter's size multiplied)."""
    lhs = attr_str(node, "equation", "").replace(" ", "").split("->")[0]
    sizes: dict[str, int] = {}
    for term, t in zip(lhs.split(","), node.inputs, strict=False):
        letters = term.replace("...", "")
        dims = t.shape[len(t.shape) - len(letters) :] if t is not None else ()
        sizes.update(zip(letters, dims, strict=False))
    return Cost("gemm", 2.0 * math.prod(sizes.values()))


@register("Gemm")
def _gemm(node: NodeView) -> Cost:
    a = need(node, node.inp(0), "A input")
    k = a.shape[0] if node.attrs.get("transA", 0) else a.shape[-1]
    n = node.out().shape[-1]
    bias = numel(node.out()) if node.inp(2) is not None else 0
    return gemm_cost(node, k, n, None, float(bias))


def bnb4_output_shape(a_shape: tuple[int, ...], attrs: dict[str, Any]) -> tuple[int, ...]:
    """MatMulBnb4 output shape: neither onnx nor ORT's symbolic inference knows this op."""
    return (*a_shape[:-1], int(attrs["N"]))


@register("MatMulBnb4", domains=(MS,), output_shape=bnb4_output_shape)
@register("MatMulNBits", domains=(MS,))
def _matmul_4bit(node: NodeView) -> Cost:
    """Weight-only quantized GEMM: FP16 math on dequantized weights; packed bytes come from B."""
    return gemm_cost(node, int(node.attrs["K"]), int(node.attrs["N"]), "fp16")


# ---- attention operators: QK^T and PV products plus the softmax between them
def attention_flops(q_elems: int, y_elems: int, head_dim: int, total_seq: int) -> float:
    """2*T per Q element (QK^T) + 2*T per output element (PV) + 5 per score (softmax)."""
    return 2.0 * total_seq * (q_elems + y_elems) + 5.0 * total_seq * q_elems / head_dim


def _seq_of(t: TensorUse | None, axis: int) -> int:
    return t.shape[axis] if t is not None and len(t.shape) > abs(axis) else 0


@register("Attention")
def _onnx_attention(node: NodeView) -> Cost:
    """ONNX Attention (opset 23): Q/K/V 4-D [B, H, S, hd] or 3-D [B, S, H*hd], optional past."""
    q, k = need(node, node.inp(0), "Q input"), need(node, node.inp(1), "K input")
    if len(q.shape) == 4:
        head_dim, kv_seq = q.shape[-1], k.shape[2]
    else:
        head_dim, kv_seq = q.shape[-1] // int(node.attrs["q_num_heads"]), k.shape[1]
    total = kv_seq + _seq_of(node.inp(4), 2)
    return Cost("attention", attention_flops(numel(q), numel(node.out()), head_dim, total))


@register("MultiHeadAttention", domains=(MS,))
def _ms_mha(node: NodeView) -> Cost:
    q = need(node, node.inp(0), "query input")
    heads = int(node.attrs["num_heads"])
    head_dim = q.shape[-1] // heads if len(q.shape) == 3 else q.shape[-1]
    key = node.inp(1)
    total = _seq_of(node.out(1), 2) or _seq_of(key, 1 if key and len(key.shape) == 3 else 2)
    return Cost("attention", attention_flops(numel(q), numel(node.out()), head_dim, total))


@register("GroupQueryAttention", domains=(MS,))
def _ms_gqa(node: NodeView) -> Cost:
    """Total length = past + new tokens (with a shared max-length KV buffer as past this is the
    buffer length: an upper bound, as the kernel's cost then depends on seqlens_k data)."""
    q, y = need(node, node.inp(0), "query input"), node.out()
    heads = int(node.attrs["num_heads"])
    head_dim = y.shape[-1] // heads
    total = _seq_of(node.inp(3), 2) + q.shape[1]
    return Cost("attention", attention_flops(numel(y), numel(y), head_dim, total))


@register("Attention", domains=(MS,))
def _ms_attention(node: NodeView) -> Cost:
    return ms_attention_cost(node, past_at=4)


def ms_attention_cost(node: NodeView, past_at: int, compute: str | None = None) -> Cost:
    """com.microsoft Attention: the fused QKV projection (weights [in, 3*hidden]) + attention."""
    x, w = need(node, node.inp(0), "input"), need(node, node.inp(1), "weights input")
    y = node.out()
    heads = int(node.attrs["num_heads"])
    hidden = y.shape[-1]
    total = x.shape[1] + _seq_of(node.inp(past_at), 3)  # past is [2, B, N, P, H]
    tokens = numel(x) // x.shape[-1]
    proj = 2.0 * tokens * w.shape[0] * w.shape[1]
    flops = proj + attention_flops(numel(y), numel(y), hidden // heads, total)
    return Cost("attention", flops, compute, (tokens, w.shape[1], w.shape[0]))


# ---- quantize / dequantize
@register("QuantizeLinear", "DequantizeLinear", domains=("", MS))
def _qdq(node: NodeView) -> Cost:
    kind = "quant" if node.op_type == "QuantizeLinear" else "dequant"
    return Cost(kind, 2.0 * numel(node.out()), "fp32")


@register("DynamicQuantizeLinear")
def _dynamic_quant(node: NodeView) -> Cost:
    """min/max reduction over the tensor, then scale + round + clamp per element."""
    return Cost("quant", 4.0 * numel(node.inp(0)), "fp32")
