"""Precision re-pricing and runtime lowering: fusion, fused attention, NF4 kernel strategies."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx import helper, numpy_helper
from test_graphs import (
    F16,
    F32,
    attention_chain_model,
    bnb4_model,
    matmul_model,
    model,
    qdq_model,
    tiny_llama_onnx,
)
from test_graphs import weight as make_weight

from orin_emu.errors import EmuError
from orin_emu.formats import get_format
from orin_emu.lowering import lower, reprice_weights
from orin_emu.onnx_trace import stored_weight_bytes, trace_onnx
from orin_emu.runtime import RUNTIMES, get_runtime

D, F, SEQ, PAST = 32, 64, 6, 3


@pytest.fixture(scope="module")
def llama_nodes(tmp_path_factory):
    path = tiny_llama_onnx(tmp_path_factory.mktemp("ops") / "tiny.onnx", d=D, f=F)
    return reprice_weights(trace_onnx(path, {"seq": SEQ, "past": PAST}), get_format("fp16"))


def dram(kernels):
    return sum(k.bytes_read + k.bytes_written for k in kernels)


def test_tensorrt_fuses_a_llama_block(llama_nodes):
    eager, trt = (
        lower(llama_nodes, get_runtime("torch-eager")),
        lower(llama_nodes, get_runtime("tensorrt")),
    )
    priced = [n for n in llama_nodes if n.kind != "view"]
    assert len(eager) == len(priced)
    assert len(trt) < len(eager) / 2 and dram(trt) < 0.8 * dram(eager)
    assert math.isclose(sum(k.flops for k in trt), sum(n.flops for n in priced))
    assert math.isclose(sum(k.flops for k in eager), sum(n.flops for n in priced))
    # weights are read once either way
    assert sum(k.weight_bytes for k in trt) == sum(k.weight_bytes for k in eager)


def test_fused_attention_kernel(llama_nodes):
    trt = lower(llama_nodes, get_runtime("tensorrt"))
    attn = [k for k in trt if k.kind == "attention"]
    assert len(attn) == 2 and all(k.launch_class == "attention" for k in attn)
    q = SEQ * D * 2
    kv = (SEQ + PAST) * D * 2
    # reads Q and the full K and V (past + new) plus the fp16 scale scalar; writes the output
    assert attn[0].bytes_read == q + 2 * kv + 2 and attn[0].bytes_written == q
    scores = 4 * SEQ * (SEQ + PAST)  # heads x queries x keys
    assert attn[0].flops == 2 * 2 * SEQ * (SEQ + PAST) * D + 5 * scores + scores  # + the scale
    eager = lower(llama_nodes, get_runtime("torch-eager"))
    assert not [k for k in eager if k.kind == "attention"]


def test_kv_concat_appends_in_place(llama_nodes):
    trt, eager = (
        lower(llama_nodes, get_runtime("tensorrt")),
        lower(llama_nodes, get_runtime("torch-eager")),
    )
    (k_trt,) = [k for k in trt if "node_cat" in k.nodes]
    (k_eager,) = [k for k in eager if "node_cat" in k.nodes]
    new, past = SEQ * D * 2, PAST * D * 2
    assert k_eager.bytes_read == new + past and k_eager.bytes_written == new + past
    assert "past_k" not in {t.name for t in k_trt.inputs}
    assert k_trt.outputs[0].shape == (1, 4, SEQ + PAST, D // 4)  # full present key for liveness
    # the k_proj GEMM writes just the new rows into the cache
    assert k_trt.bytes_written == new


def test_views_launch_no_kernels():
    shape = numpy_helper.from_array(np.array([4, 32], np.int64), "shape")
    m = model(
        [helper.make_node("Reshape", ["x", "shape"], ["y"], name="r")],
        [("x", F16, [1, 4, 32])],
        [("y", F16, [4, 32])],
        [shape],
    )
    for runtime in RUNTIMES:
        assert lower(trace_onnx(m), runtime) == []


def bnb4_nodes(m, n=48, k=64, bs=64):
    graph = bnb4_model(n, k, bs)
    return trace_onnx(graph, {"seq": m})


def test_nf4_bnb_strategy_splits_prefill():
    n, k = 48, 64
    packed, absmax = n * k // 2, 4 * n * k // 64
    (gemv,) = lower(bnb4_nodes(1), get_runtime("torch-eager"))
    assert gemv.weight_bytes == packed + absmax and gemv.kind == "gemm"
    dequant, gemm = lower(bnb4_nodes(5), get_runtime("torch-eager"))
    assert dequant.kind == "dequant" and dequant.bytes_read == packed + absmax
    assert dequant.bytes_written == 2 * n * k
    assert gemm.weight_bytes == 2 * n * k and gemm.gemm_mnk == (5, n, k)
    assert gemm.flops == 2 * 5 * n * k
    (fused,) = lower(bnb4_nodes(5), get_runtime("torch-eager"), nf4_kernel="fused")
    assert fused.weight_bytes == packed + absmax
    (mlc,) = lower(bnb4_nodes(5), get_runtime("mlc"))
    assert mlc.weight_bytes == packed + absmax


def test_reprice_to_nf4_bytes_per_param():
    n, k = 256, 512  # 131072 params: 2048 blocks of 64, 8 second-level blocks of 256
    nodes = trace_onnx(matmul_model(m=4, k=k, n=n))
    params = n * k
    (single,) = reprice_weights(nodes, get_format("nf4"), double_quant=False)
    assert single.weight_bytes == params // 2 + 4 * params // 64
    (nested,) = reprice_weights(nodes, get_format("nf4"))
    assert nested.weight_bytes == params // 2 + params // 64 + 4 * 8
    assert 0.5 < nested.weight_bytes / params < 0.5 + 0.13 / 8
    dequant, gemm = lower([nested], get_runtime("tensorrt"))
    assert dequant.bytes_read == nested.weight_bytes and gemm.weight_bytes == 2 * params
    assert stored_weight_bytes([nested]) == nested.weight_bytes


@pytest.mark.parametrize(
    "precision,per_param,extra",
    [("fp16", 2, 0), ("w8a16", 1, 2 * 16), ("w8a8", 1, 4 * 16), ("w4a16", 0.5, 2 * 16 * 1)],
)
def test_reprice_formats(precision, per_param, extra):
    (node,) = [
        n
        for n in reprice_weights(trace_onnx(matmul_model()), get_format(precision))
        if n.kind == "gemm"
    ]
    assert node.weight_bytes == 32 * 16 * per_param + extra
    assert node.compute_dtype == ("int8" if precision == "w8a8" else "fp16")


def test_w8a8_quantizes_activation_fused_into_producer():
    m = model(
        [
            helper.make_node("Relu", ["x"], ["h"], name="act"),
            helper.make_node("MatMul", ["h", "w"], ["y"], name="mm"),
        ],
        [("x", F32, [1, 8, 32])],
        [("y", F32, [1, 8, 16])],
        [make_weight("w", (32, 16), np.float32)],
    )
    nodes = reprice_weights(trace_onnx(m), get_format("w8a8"))
    assert [n.kind for n in nodes] == ["elementwise", "quant", "gemm"]
    trt = lower(nodes, get_runtime("tensorrt"))
    assert [k.kind for k in trt] == ["elementwise", "gemm"]
    assert trt[0].bytes_written == 8 * 32  # the producer writes INT8
    assert trt[1].compute_dtype == "int8" and trt[1].bytes_read == 8 * 32 + 32 * 16 + 4 * 16
    assert len(lower(nodes, get_runtime("torch-eager"))) == 3


def test_prequantized_graph_is_priced_as_is():
    nodes = bnb4_nodes(5)
    for precision in ("fp16", "nf4", "w8a8"):
        assert (
            reprice_weights(nodes, get_format(precision))[0].weight_bytes == nodes[0].weight_bytes
        )


def test_qdq_folds_into_int8_gemm():
    nodes = trace_onnx(qdq_model())
    trt = lower(nodes, get_runtime("tensorrt"))
    assert [k.kind for k in trt] == ["elementwise", "gemm"]
    gemm = trt[1]
    assert gemm.compute_dtype == "int8" and gemm.weight_bytes == 32 * 16 + 16 * 4 + 4 + 1
    assert gemm.bytes_read - gemm.weight_bytes == 4 * 32  # the INT8 activation
    assert len(lower(nodes, get_runtime("torch-eager"))) == 5


def test_attention_chain_fuses_into_one_kernel():
    nodes = trace_onnx(attention_chain_model())
    (kernel,) = lower(nodes, get_runtime("tensorrt"))
    assert kernel.kind == "attention" and kernel.flops == sum(n.flops for n in nodes)
    assert kernel.bytes_read == (4 * 5 * 16 + 2 * 4 * 8 * 16) * 2
    assert len(lower(nodes, get_runtime("torch-eager"))) == 4


def test_bad_names():
    nodes = trace_onnx(matmul_model())
    with pytest.raises(EmuError, match="unknown runtime 'onnxruntime'"):
        get_runtime("onnxruntime")
    with pytest.raises(EmuError, match="unknown precision 'int3'"):
        get_format("int3")
    with pytest.raises(EmuError, match="unknown nf4_kernel"):
        lower(nodes, get_runtime("tensorrt"), nf4_kernel="magic")


@settings(max_examples=15, deadline=None)
@given(m=st.integers(1, 64), k=st.integers(1, 96), n=st.integers(1, 96), n2=st.integers(1, 64))
def test_fusion_conserves_flops_and_saves_bytes(m, k, n, n2):
    """GEMM + bias + GELU + GEMM + residual-free: fused FLOPs equal eager FLOPs, fewer bytes."""
    g = model(
        [
            helper.make_node("MatMul", ["x", "w1"], ["a"], name="mm1"),
            helper.make_node("Add", ["a", "b1"], ["ab"], name="bias"),
            helper.make_node("Gelu", ["ab"], ["g"], name="gelu"),
            helper.make_node("MatMul", ["g", "w2"], ["y"], name="mm2"),
        ],
        [("x", F16, [1, m, k])],
        [("y", F16, [1, m, n2])],
        [make_weight("w1", (k, n)), make_weight("b1", (n,)), make_weight("w2", (n, n2))],
        opset=21,
    )
    nodes = trace_onnx(g)
    trt, eager = lower(nodes, get_runtime("tensorrt")), lower(nodes, get_runtime("torch-eager"))
    assert math.isclose(sum(x.flops for x in trt), sum(x.flops for x in eager))
    assert len(trt) == 2 and len(eager) == 4
    assert dram(eager) - dram(trt) == 4 * m * n * 2  # a, ab written and read once more each


def test_lora_adapters_stay_fp16_and_weights_keep_param_names(tmp_path):
    """The dynamo export reads Transpose(param); the trace names it after the parameter."""
    nodes = trace_onnx(tiny_llama_onnx(tmp_path / "t.onnx", d=D, f=F), {"seq": 2, "past": 1})
    names = {t.name for n in nodes if n.kind == "gemm" for t in n.inputs if t.is_weight}
    assert "layers.0.q_proj.weight" in names and "layers.1.down_proj.weight" in names
    lora = model(
        [
            helper.make_node("MatMul", ["x", "q.lora_A.weight"], ["a"], name="lora_a"),
            helper.make_node("MatMul", ["x", "q.weight"], ["y"], name="base"),
        ],
        [("x", F16, [1, 4, 32])],
        [("a", F16, [1, 4, 8]), ("y", F16, [1, 4, 16])],
        [make_weight("q.lora_A.weight", (32, 8)), make_weight("q.weight", (32, 16))],
    )
    a, base = reprice_weights(trace_onnx(lora), get_format("nf4"))
    assert a.weight_bytes == 32 * 8 * 2 and base.weight_bytes < 32 * 16


def test_nf4_split_keeps_the_bias_on_the_gemm():
    g = model(
        [helper.make_node("Gemm", ["a", "b", "c"], ["y"], name="g", transB=1)],
        [("a", F16, [8, 64])],
        [("y", F16, [8, 16])],
        [make_weight("b", (16, 64)), make_weight("c", (16,))],
    )
    dequant, gemm = lower(
        reprice_weights(trace_onnx(g), get_format("nf4")), get_runtime("tensorrt")
    )
    assert dequant.bytes_read == 16 * 64 // 2 + 16 * 64 // 64 + 4
    assert gemm.weight_bytes == 2 * 16 * 64 + 16 * 2
