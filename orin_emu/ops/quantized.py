"""Quantized operators (QOperator format): INT8 math on quantized tensors with their scales and
zero points as extra inputs, requantizing the output (2 FLOPs an output element: scale and
round). QLinearConv and the quantized pools live with their float forms in ``vision``.
"""

from __future__ import annotations

from orin_emu.ops.base import MS, Cost, NodeView, need, numel, register
from orin_emu.ops.core import gemm_cost, ms_attention_cost

REQUANT_FLOPS = 2.0
# per output element: dequantize both operands (2 each), the op, requantize
QLINEAR_POINTWISE = {"QLinearAdd": 7.0, "QLinearMul": 7.0, "QLinearSigmoid": 8.0,
                     "QLinearLeakyRelu": 6.0, "QLinearSoftmax": 9.0}  # fmt: skip


@register("QLinearMatMul", domains=("", MS))
def _qlinear_matmul(node: NodeView) -> Cost:
    """a, a_scale, a_zp, b, b_scale, b_zp, y_scale, y_zp."""
    a, b = need(node, node.inp(0), "A input"), need(node, node.inp(3), "B input")
    n = b.shape[-1] if len(b.shape) > 1 else 1
    return gemm_cost(node, a.shape[-1], n, "int8", REQUANT_FLOPS * numel(node.out()))


@register("QGemm", domains=(MS,))
def _qgemm(node: NodeView) -> Cost:
    """A, a_scale, a_zp, B, b_scale, b_zp, C, y_scale, y_zp (transA/transB as Gemm)."""
    a, out = need(node, node.inp(0), "A input"), need(node, node.out(), "output")
    k = a.shape[0] if node.attrs.get("transA", 0) else a.shape[-1]
    return gemm_cost(node, k, out.shape[-1], "int8", REQUANT_FLOPS * numel(out))


@register(*QLINEAR_POINTWISE, domains=(MS,))
def _qlinear_pointwise(node: NodeView) -> Cost:
    return Cost("elementwise", QLINEAR_POINTWISE[node.op_type] * numel(node.out()), "int8")


@register("QLinearConcat", "QLinearWhere", domains=(MS,))
def _qlinear_copy(node: NodeView) -> Cost:
    return Cost("copy", REQUANT_FLOPS * numel(node.out()), "int8")


@register("QAttention", domains=(MS,))
def _qattention(node: NodeView) -> Cost:
    """Attention with an INT8 QKV projection: past is input 8."""
    return ms_attention_cost(node, past_at=8, compute="int8")
