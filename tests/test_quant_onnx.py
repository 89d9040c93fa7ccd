"""ONNX rewrite: quantized linears become onnxruntime's quantized operators and match torch."""

import numpy as np
import onnx
import pytest
import torch
from test_quant_toys import export, inputs, op_types, rel_err, run_ort, toy, toy_graph
from torch import nn

from edgenav.errors import EdgeNavError
from edgenav.quant import (
    GPTQLinear,
    add_lora,
    calibrate,
    dequantized_copy,
    gptq_quantize_model,
    map_folded_weights,
    quantize_model_int8,
    quantize_model_nf4,
    quantize_onnx_linears,
    quantized_weights,
)


@pytest.mark.parametrize("shape", [(6, 128), (2, 5, 128)])  # Gemm / Transpose+MatMul patterns
def test_nf4_matmulbnb4_matches_bitsandbytes(shape):
    model = quantize_model_nf4(toy())
    x = torch.randn(*shape)
    with torch.no_grad():
        ref = model(x).numpy()
    graph = quantize_onnx_linears(export(dequantized_copy(model), x), quantized_weights(model))
    onnx.checker.check_model(graph)
    ops = op_types(graph)
    assert ops.count("MatMulBnb4") == 8 and "Gemm" not in ops and "Transpose" not in ops
    assert not [t for t in graph.graph.initializer if t.data_type == onnx.TensorProto.FLOAT
                and len(t.dims) == 2]  # fmt: skip
    out = run_ort(graph, {"x": x.numpy()})
    assert rel_err(out, ref) < 2e-5


def test_nf4_lora_kept_as_low_rank_matmuls():
    model = add_lora(quantize_model_nf4(toy()), r=8, alpha=16)
    torch.manual_seed(5)
    for name, p in model.named_parameters():
        if "lora_B" in name:
            nn.init.normal_(p, std=0.05)
    x = torch.randn(2, 5, 128)
    with torch.no_grad():
        ref = model(x).numpy()
    weights = quantized_weights(model)
    assert "q_proj.base_layer.weight" in weights
    graph = quantize_onnx_linears(export(dequantized_copy(model), x), weights)
    ops = op_types(graph)
    assert ops.count("MatMulBnb4") == 8 and ops.count("MatMul") == 4  # lora_A, lora_B on q, v
    assert rel_err(run_ort(graph, {"x": x.numpy()}), ref) < 2e-5


@pytest.mark.parametrize("group", [128, -1])
def test_gptq_matmulnbits_matches_torch_module(group):
    calib = [inputs(4, 16, 128, seed=s) for s in range(2)]
    method = "gptq" if group == 128 else "rtn"  # same GPTQWeight layout; GPTQ itself is slower
    model = gptq_quantize_model(toy(), calib, group_size=group, method=method)
    x = inputs(2, 5, 128, seed=7)
    with torch.no_grad():
        ref = model(x).numpy()
    weights = quantized_weights(model)
    assert len(weights) == 8 and all(isinstance(m, GPTQLinear) for m in [model.down_proj])
    graph = quantize_onnx_linears(toy_graph(2, 5, 128), weights)
    onnx.checker.check_model(graph)
    nodes = [n for n in graph.graph.node if n.op_type == "MatMulNBits"]
    assert len(nodes) == 8
    down = next(n for n in nodes if "down_proj" in n.input[1])
    attrs = {a.name: onnx.helper.get_attribute_value(a) for a in down.attribute}
    assert attrs == {"K": 384, "N": 128, "bits": 4, "block_size": 128 if group == 128 else 512}
    assert rel_err(run_ort(graph, {"x": x.numpy()}), ref) < 2e-5


@pytest.mark.parametrize("static", [True, False])
def test_int8_qdq_and_matmulinteger_match_torch_module(static):
    calib = [inputs(4, 16, 128, seed=s) for s in range(2)]
    scales = calibrate(toy(), calib) if static else None
    model = quantize_model_int8(toy(), scales)
    x = inputs(2, 5, 128, seed=7)
    with torch.no_grad():
        ref = model(x).numpy()
    graph = quantize_onnx_linears(toy_graph(2, 5, 128), quantized_weights(model))
    onnx.checker.check_model(graph)
    ops = op_types(graph)
    if static:
        assert ops.count("QuantizeLinear") == 8 and ops.count("DequantizeLinear") == 16
    else:
        assert ops.count("DynamicQuantizeLinear") == 8 and ops.count("MatMulInteger") == 8
    w = {t.name: t for t in graph.graph.initializer}["down_proj.weight.W"]
    code = onnx.TensorProto.INT8 if static else onnx.TensorProto.UINT8  # dynamic: U8U8
    assert w.data_type == code and list(w.dims) == [384, 128]
    out = run_ort(graph, {"x": x.numpy()})
    # Same integer codes up to rare one-step rounding ties: int8 tolerance, not float's.
    assert rel_err(out, ref) < 1e-3
    assert np.mean(np.abs(out - ref) <= 1e-5 * np.abs(ref).max()) > 0.95


def test_folded_transposed_initializers():
    model = quantize_model_nf4(toy())
    flat = dequantized_copy(model)
    x = torch.randn(2, 5, 128)
    graph = export(flat, x, optimize=True)  # constant-folds Transpose(W) into "val_*"
    names = map_folded_weights(graph, dict(flat.named_parameters()))
    assert len(names) == 8 and all(k not in dict(flat.named_parameters()) for k in names)
    qw = quantized_weights(model)
    graph = quantize_onnx_linears(graph, {k: qw[v] for k, v in names.items()})
    assert op_types(graph).count("MatMulBnb4") == 8
    with torch.no_grad():
        ref = model(x).numpy()
    assert rel_err(run_ort(graph, {"x": x.numpy()}), ref) < 2e-5


def test_weightless_graph_same_operators_and_runs(tmp_path):
    x = torch.randn(2, 5, 128, device="meta")
    exported = torch.onnx.export(toy(device="meta"), (x,), dynamo=True, optimize=False)
    exported.save(tmp_path / "w.onnx", include_initializers=False, keep_initializers_as_inputs=True)
    graph = onnx.load(tmp_path / "w.onnx")
    assert not graph.graph.initializer
    q = quantize_onnx_linears(graph, weightless=True, scheme="nf4", skip=("down_proj",))
    ops = op_types(q)
    assert ops.count("MatMulBnb4") == 7 and ops.count("MatMul") == 1
    decl = {v.name: v for v in q.graph.input}
    b = decl["q_proj.weight.B"].type.tensor_type
    assert b.elem_type == onnx.TensorProto.UINT8 and [d.dim_value for d in b.shape.dim] == [8192]
    assert [d.dim_value for d in decl["up_proj.weight.absmax"].type.tensor_type.shape.dim] == [768]
    # The declared inputs are enough to run it: feed random bytes and scales.
    rng = np.random.default_rng(0)
    feeds = {}
    for v in q.graph.input:
        tt = v.type.tensor_type
        dims = [d.dim_value for d in tt.shape.dim]
        dt = onnx.helper.tensor_dtype_to_np_dtype(tt.elem_type)
        feeds[v.name] = (rng.integers(0, 255, dims) if dt == np.uint8 else rng.random(dims)).astype(
            dt
        )
    assert np.isfinite(run_ort(q, feeds)).all()


def test_bad_requests_are_errors():
    model = quantize_model_nf4(toy())
    graph = toy_graph(2, 5, 128)
    with pytest.raises(EdgeNavError, match="not in the graph"):
        quantize_onnx_linears(graph, {"nope.weight": quantized_weights(model)["q_proj.weight"]})
    with pytest.raises(EdgeNavError, match="is 128x384 in the graph"):
        quantize_onnx_linears(
            graph, {"down_proj.weight": quantized_weights(model)["q_proj.weight"]}
        )
    with pytest.raises(EdgeNavError, match="unknown scheme"):
        quantize_onnx_linears(graph, weightless=True, scheme="int3")
