"""onnxruntime's com.microsoft fused transformer operators (what its transformer optimizer and
the ORT GenAI builder emit), beside the attention, norm and GELU ops in ``core``.

Each is one kernel in onnxruntime, so each is one node here; the kinds say how a runtime that
re-fuses the graph would treat them (a fused GEMM stays an anchor, a fused embedding + norm is
a row reduction).
"""

from __future__ import annotations

from orin_emu.ops.base import MS, Cost, NodeView, attr_str, need, numel, register
from orin_emu.ops.core import attention_flops, gemm_cost

GELU_FLOPS = 8.0  # as core's Gelu
ACTIVATION_FLOPS = {"Relu": 1.0, "Gelu": GELU_FLOPS, "FastGelu": GELU_FLOPS, "Sigmoid": 4.0}


@register("EmbedLayerNormalization", domains=(MS,))
def _embed_layer_norm(node: NodeView) -> Cost:
    """Word + position (+ segment) embedding rows gathered, summed, layer-normalised: reads only
    the gathered rows of each table (inputs 2, 3, 4)."""
    out = need(node, node.out(), "output")
    rows = {i: min(t.nbytes, out.nbytes) for i in (2, 3, 4) if (t := node.inp(i)) is not None}
    return Cost("norm", (len(rows) - 1 + 8.0) * numel(out), reads=rows)


@register("BiasAdd", domains=(MS,))
def _bias_add(node: NodeView) -> Cost:
    return Cost("elementwise", 2.0 * numel(node.out()))  # X + bias + skip


@register("BiasSplitGelu", domains=(MS,))
def _bias_split_gelu(node: NodeView) -> Cost:
    """[.., 2C] + bias, split in halves, left * GELU(right): per output element 2 adds, a GELU,
    a multiply."""
    return Cost("elementwise", (2.0 + GELU_FLOPS + 1.0) * numel(node.out()))


@register("BiasSoftmax", domains=(MS,))
def _bias_softmax(node: NodeView) -> Cost:
    return Cost("softmax", 6.0 * numel(node.inp(0)))  # bias add + softmax's 5


def _k_n(node: NodeView, a_at: int, b_at: int) -> tuple[int, int]:
    a, b = need(node, node.inp(a_at), "A input"), need(node, node.inp(b_at), "B input")
    k = a.shape[-2] if node.attrs.get("transA", 0) else a.shape[-1]
    n = b.shape[-2] if node.attrs.get("transB", 0) else b.shape[-1]
    return k, n


@register("FusedMatMul", domains=(MS,))
def _fused_matmul(node: NodeView) -> Cost:
    """MatMul with transposes and alpha folded in."""
    return gemm_cost(node, *_k_n(node, 0, 1), None)


@register("FusedGemm", "GemmFastGelu", domains=(MS,))
def _fused_gemm(node: NodeView) -> Cost:
    """Gemm (+ bias) + an activation epilogue in one kernel."""
    k, _ = _k_n(node, 0, 1)
    out = need(node, node.out(), "output")
    act = "FastGelu" if node.op_type == "GemmFastGelu" else attr_str(node, "activation", "")
    extra = (ACTIVATION_FLOPS.get(act, 4.0 if act else 0.0) + 1.0) * numel(out)
    return gemm_cost(node, k, out.shape[-1], None, extra)


@register("QOrderedMatMul", domains=(MS,))
def _qordered_matmul(node: NodeView) -> Cost:
    """A (0), scale_A (1), B (2), ...: INT8 GEMM in the column-major orders cuBLASLt wants."""
    return gemm_cost(node, *_k_n(node, 0, 2), "int8")


@register("DecoderMaskedMultiHeadAttention", domains=(MS,))
def _decoder_masked_mha(node: NodeView) -> Cost:
    """One new token against a KV buffer [B, N, max_seq, hd] (inputs 6, 7; the buffer length
    is an upper bound of the attended length, as GQA's; the query may be packed QKV, so the
    output's size stands for Q's)."""
    y = need(node, node.out(), "output")
    heads = int(node.attrs["num_heads"])
    past = node.inp(6)
    total = past.shape[2] if past is not None and len(past.shape) == 4 else 1
    return Cost("attention", attention_flops(numel(y), numel(y), y.shape[-1] // heads, total))
