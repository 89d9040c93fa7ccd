"""trace_onnx + the op registry: exact FLOPs and bytes per node, weights, dims, bad input."""

from __future__ import annotations

import math

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from test_graphs import (
    F16,
    F32,
    attention_chain_model,
    bnb4_model,
    matmul_model,
    model,
    qdq_model,
    tiny_llama_onnx,
    weight,
)

from orin_emu.errors import EmuError
from orin_emu.onnx_trace import stored_weight_bytes, trace_onnx


def only(nodes, op_type):
    (node,) = [n for n in nodes if n.op_type == op_type]
    return node


def test_matmul_flops_and_bytes_exact():
    (node,) = trace_onnx(matmul_model(m=8, k=32, n=16))
    assert node.kind == "gemm" and node.gemm_mnk == (8, 16, 32)
    assert node.flops == 2 * 8 * 16 * 32
    x, w = node.inputs
    assert (x.nbytes, x.is_weight) == (8 * 32 * 2, False)
    assert (w.nbytes, w.is_weight) == (32 * 16 * 2, True)
    assert node.bytes_written == 8 * 16 * 2 and node.weight_bytes == 32 * 16 * 2


def test_gemm_transposed_with_bias():
    m = model(
        [helper.make_node("Gemm", ["a", "b", "c"], ["y"], name="g", transB=1)],
        [("a", F32, [4, 32])],
        [("y", F32, [4, 16])],
        [weight("b", (16, 32), np.float32), weight("c", (16,), np.float32)],
    )
    (node,) = trace_onnx(m)
    assert node.flops == 2 * 4 * 16 * 32 + 4 * 16
    assert node.gemm_mnk == (4, 16, 32) and node.compute_dtype == "fp32"
    assert node.weight_bytes == (16 * 32 + 16) * 4


def test_conv_flops_and_bytes():
    m = model(
        [helper.make_node("Conv", ["x", "w", "b"], ["y"], name="c", pads=[1, 1, 1, 1])],
        [("x", F16, [1, 3, 16, 16])],
        [("y", F16, [1, 8, 16, 16])],
        [weight("w", (8, 3, 3, 3)), weight("b", (8,))],
    )
    (node,) = trace_onnx(m)
    assert node.kind == "conv"
    assert node.flops == 2 * (8 * 16 * 16) * (3 * 9) + 8 * 16 * 16
    assert node.gemm_mnk == (256, 8, 27)
    assert node.bytes_read == (3 * 256 + 8 * 27 + 8) * 2 and node.bytes_written == 8 * 256 * 2


# Q [1,4,5,16], K/V [1,4,8,16]: QK^T 2*4*5*8*16, softmax 5*4*5*8, PV 2*4*5*8*16
ATTN_FLOPS = 2 * (2 * 4 * 5 * 8 * 16) + 5 * 4 * 5 * 8


def test_attention_chain_priced_as_its_nodes():
    nodes = trace_onnx(attention_chain_model())
    assert [n.kind for n in nodes] == ["copy", "gemm", "softmax", "gemm"]
    assert sum(n.flops for n in nodes) == ATTN_FLOPS
    assert only(nodes, "Softmax").bytes_read == 4 * 5 * 8 * 2


def test_attention_ops_match_the_chain():
    qkv = [("q", F16, [1, 4, 5, 16]), ("k", F16, [1, 4, 8, 16]), ("v", F16, [1, 4, 8, 16])]
    onnx_att = model(
        [helper.make_node("Attention", ["q", "k", "v"], ["y"], name="att")],
        qkv,
        [("y", F16, [1, 4, 5, 16])],
        opset=23,
    )
    mha = model(
        [
            helper.make_node(
                "MultiHeadAttention",
                ["q", "k", "v"],
                ["y"],
                name="mha",
                domain="com.microsoft",
                num_heads=4,
            )
        ],
        [("q", F16, [1, 5, 64]), ("k", F16, [1, 8, 64]), ("v", F16, [1, 8, 64])],
        [("y", F16, [1, 5, 64])],
        ms=True,
    )
    gqa = model(
        [
            helper.make_node(
                "GroupQueryAttention",
                ["q", "k", "v", "pk", "pv", "sl", "tl"],
                ["y", "ok", "ov"],
                name="gqa",
                domain="com.microsoft",
                num_heads=4,
                kv_num_heads=2,
            )
        ],
        [
            ("q", F16, [1, 5, 64]),
            ("k", F16, [1, 5, 32]),
            ("v", F16, [1, 5, 32]),
            ("pk", F16, [1, 2, 3, 16]),
            ("pv", F16, [1, 2, 3, 16]),
            ("sl", TensorProto.INT32, [1]),
            ("tl", TensorProto.INT32, []),
        ],
        [("y", F16, [1, 5, 64])],
        ms=True,
    )
    for graph in (onnx_att, mha, gqa):
        (node,) = trace_onnx(graph)
        assert node.kind == "attention" and node.flops == ATTN_FLOPS, node.op_type


@pytest.mark.parametrize("n,k,bs", [(48, 64, 64), (7, 30, 64), (33, 100, 32)])
def test_matmul_bnb4_bytes_exact(n, k, bs):
    m = bnb4_model(n, k, bs)
    (node,) = trace_onnx(m, {"seq": 3})
    assert node.weight_bytes == math.ceil(n * k / 2) + 4 * math.ceil(n * k / bs)
    assert node.flops == 2 * 3 * n * k and node.gemm_mnk == (3, n, k)
    assert node.outputs[0].shape == (1, 3, n)


def test_matmul_nbits_bytes_exact_with_zero_points():
    k, n, bs = 96, 32, 32
    blocks = k // bs
    m = model(
        [
            helper.make_node(
                "MatMulNBits",
                ["x", "b", "s", "z"],
                ["y"],
                name="n4",
                domain="com.microsoft",
                K=k,
                N=n,
                bits=4,
                block_size=bs,
            )
        ],
        [("x", F16, [1, 2, k])],
        [("y", F16, [1, 2, n])],
        [
            weight("b", (n, blocks, bs * 4 // 8), np.uint8),
            weight("s", (n, blocks)),
            weight("z", (n * math.ceil(blocks * 4 / 8),), np.uint8),
        ],
        ms=True,
    )
    (node,) = trace_onnx(m)
    assert node.weight_bytes == n * k // 2 + n * blocks * 2 + n * math.ceil(blocks / 2)
    assert node.flops == 2 * 2 * n * k


def test_matmul_nbits_with_constant_ints_reshape():
    """As exporters write it: Constant(value_ints) Reshape targets next to a com.microsoft op
    (ORT's symbolic inference reads only Constant(value=tensor))."""
    k, n, bs, seq = 64, 32, 32, 3
    blocks = k // bs
    nbits = helper.make_node("MatMulNBits", ["x", "b", "s"], ["y"], name="n4",
                             domain="com.microsoft", K=k, N=n, bits=4, block_size=bs)  # fmt: skip
    m = model(
        [
            nbits,
            helper.make_node("Constant", [], ["target"], name="c", value_ints=[1, -1, 4, 8]),
            helper.make_node("Reshape", ["y", "target"], ["out"], name="r"),
        ],
        [("x", F16, [1, "seq", k])],
        [("out", F16, [1, "seq", 4, 8])],
        [weight("b", (n, blocks, bs * 4 // 8), np.uint8), weight("s", (n, blocks))],
        ms=True,
    )
    nodes = trace_onnx(m, {"seq": seq})
    mm, reshape = only(nodes, "MatMulNBits"), only(nodes, "Reshape")
    assert mm.outputs[0].shape == (1, seq, n) and mm.outputs[0].nbytes == seq * n * 2
    assert mm.weight_bytes == n * k // 2 + n * blocks * 2
    assert mm.flops == 2 * seq * n * k and mm.gemm_mnk == (seq, n, k)
    assert reshape.kind == "view" and reshape.outputs[0].shape == (1, seq, 4, 8)
    assert only(nodes, "Constant").outputs[0].shape == (4,)


def test_dynamic_int8_matmul_integer():
    zero = numpy_helper.from_array(np.array(0, np.int8), "wz")
    m = model(
        [
            helper.make_node("DynamicQuantizeLinear", ["x"], ["xq", "xs", "xz"], name="dq"),
            helper.make_node("MatMulInteger", ["xq", "w", "xz", "wz"], ["acc"], name="mmi"),
            helper.make_node("Cast", ["acc"], ["accf"], name="cast", to=TensorProto.FLOAT),
            helper.make_node("Mul", ["accf", "xs"], ["y"], name="scale"),
        ],
        [("x", F32, [1, 4, 32])],
        [("y", F32, [1, 4, 16])],
        [weight("w", (32, 16), np.int8), zero],
    )
    nodes = trace_onnx(m)
    mmi = only(nodes, "MatMulInteger")
    assert mmi.compute_dtype == "int8" and mmi.flops == 2 * 4 * 16 * 32
    assert mmi.weight_bytes == 32 * 16 + 1
    assert only(nodes, "DynamicQuantizeLinear").kind == "quant"
    assert only(nodes, "DynamicQuantizeLinear").bytes_written == 4 * 32 + 4 + 1


def test_qdq_weight_dequantize_is_not_folded():
    nodes = trace_onnx(qdq_model())
    assert [n.kind for n in nodes] == ["elementwise", "quant", "dequant", "dequant", "gemm"]
    assert only(nodes, "MatMul").weight_bytes == 0  # reads the tensor dequantized at run time
    assert nodes[3].weight_bytes == 32 * 16 + 16 * 4
    assert stored_weight_bytes(nodes) == 32 * 16 + 16 * 4 + 4 + 1


def test_views_are_zero_cost():
    shape = numpy_helper.from_array(np.array([4, 32], np.int64), "shape")
    axes = numpy_helper.from_array(np.array([0], np.int64), "axes")
    m = model(
        [
            helper.make_node("Reshape", ["x", "shape"], ["r"], name="r"),
            helper.make_node("Unsqueeze", ["r", "axes"], ["u"], name="u"),
            helper.make_node("Squeeze", ["u", "axes"], ["s"], name="s"),
            helper.make_node("Identity", ["s"], ["i"], name="i"),
            helper.make_node("Flatten", ["i"], ["y"], name="f"),
        ],
        [("x", F16, [1, 4, 32])],
        [("y", F16, [4, 32])],
        [shape, axes],
    )
    nodes = trace_onnx(m)
    assert nodes and {n.kind for n in nodes} == {"view"}  # the optimizer may drop no-op pairs
    assert sum(n.flops for n in nodes) == 0


def test_weight_transpose_folds_into_a_view():
    m = model(
        [
            helper.make_node("Transpose", ["w"], ["wt"], name="t", perm=[1, 0]),
            helper.make_node("MatMul", ["x", "wt"], ["y"], name="mm"),
        ],
        [("x", F16, [1, 4, 32])],
        [("y", F16, [1, 4, 16])],
        [weight("w", (16, 32))],
    )
    t, mm = trace_onnx(m)
    assert t.kind == "view" and mm.inputs[1].is_weight and mm.weight_bytes == 16 * 32 * 2


def test_gather_reads_rows_not_the_table():
    m = model(
        [helper.make_node("Gather", ["table", "ids"], ["y"], name="embed")],
        [("ids", TensorProto.INT64, [1, 6])],
        [("y", F16, [1, 6, 64])],
        [weight("table", (1000, 64))],
    )
    (node,) = trace_onnx(m)
    assert node.inputs[0].nbytes == 6 * 64 * 2
    assert stored_weight_bytes([node]) == 1000 * 64 * 2


def test_symbolic_dims_bound_by_name_and_by_input_axis():
    (node,) = trace_onnx(matmul_model(seq_param="seq"), {"seq": 5, "past": 9})
    assert node.flops == 2 * 5 * 16 * 32 and node.outputs[0].shape == (1, 5, 16)
    (node,) = trace_onnx(matmul_model(seq_param="s27"), {"x:1": 3})
    assert node.gemm_mnk == (3, 16, 32)
    with pytest.raises(EmuError, match="input 'x' dim 1 .'seq'. is symbolic"):
        trace_onnx(matmul_model(seq_param="seq"))
    with pytest.raises(EmuError, match="integer >= 0"):
        trace_onnx(matmul_model(seq_param="seq"), {"seq": -1})


def test_weightless_inputs_by_name_or_metadata():
    def weightless(wname, meta=None):
        return model(
            [helper.make_node("MatMul", ["x", wname], ["y"], name="mm")],
            [("x", F16, [1, "seq", 32]), (wname, F16, [32, 16])],
            [("y", F16, [1, "seq", 16])],
            meta=meta,
        )

    (node,) = trace_onnx(weightless("proj.weight"), {"seq": 4})
    assert node.inputs[1].is_weight and node.weight_bytes == 32 * 16 * 2
    (node,) = trace_onnx(weightless("w"), {"seq": 4})
    assert not node.inputs[1].is_weight
    (node,) = trace_onnx(weightless("w", {"orin_emu.activation_inputs": "x"}), {"seq": 4})
    assert node.inputs[1].is_weight
    (node,) = trace_onnx(weightless("input.1"), {"seq": 4})  # torchscript's input naming
    assert not node.inputs[1].is_weight


def test_unknown_custom_op_names_op_and_node():
    m = model(
        [helper.make_node("Frobnicate", ["x"], ["y"], name="frob_1", domain="my.ops")],
        [("x", F16, [1, 4])],
        [("y", F16, [1, 4])],
    )
    m.opset_import.append(helper.make_opsetid("my.ops", 1))
    with pytest.raises(EmuError, match=r"my\.ops::Frobnicate at node 'frob_1'"):
        trace_onnx(m)


def test_unresolvable_shape_names_tensor_and_node():
    m = model(
        [
            helper.make_node("Reshape", ["x", "shape"], ["r"], name="reshape_dyn"),
            helper.make_node("Relu", ["r"], ["y"], name="relu"),
        ],
        [("x", F16, [1, 4, 32]), ("shape", TensorProto.INT64, [2])],
        [("y", F16, ["a", "b"])],
    )
    with pytest.raises(EmuError, match="tensor 'r'"):
        trace_onnx(m)


def test_truncated_and_missing_files(tmp_path):
    path = tmp_path / "m.onnx"
    onnx.save(matmul_model(), path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(EmuError, match="malformed or truncated ONNX file .*m.onnx"):
        trace_onnx(path)
    with pytest.raises(EmuError, match="not found"):
        trace_onnx(tmp_path / "absent.onnx")


@pytest.mark.parametrize(
    "location,message",
    [
        ("../x.bin", "leaves the model's folder"),
        ("/etc/x.bin", "leaves the model's folder"),
        ("gone.bin", "not found"),
    ],
)
def test_external_data_paths_checked(tmp_path, location, message):
    m = matmul_model()
    init = m.graph.initializer[0]
    init.ClearField("raw_data")
    init.data_location = TensorProto.EXTERNAL
    for key, value in (("location", location), ("offset", "0"), ("length", "1024")):
        init.external_data.add(key=key, value=value)
    (tmp_path / "sub").mkdir()
    (tmp_path / "x.bin").write_bytes(b"\0" * 1024)
    path = tmp_path / "sub" / "m.onnx"
    onnx.save(m, path)
    with pytest.raises(EmuError, match=message):
        trace_onnx(path)


def test_external_data_inside_folder_is_fine(tmp_path):
    path = tmp_path / "m.onnx"
    onnx.save(
        matmul_model(),
        path,
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location="w.bin",
        size_threshold=0,
    )
    (node,) = trace_onnx(path)
    assert node.weight_bytes == 32 * 16 * 2


def test_dynamo_export_traced_with_layers(tmp_path):
    d, f, seq, past = 32, 64, 6, 3
    path = tiny_llama_onnx(tmp_path / "tiny.onnx", d=d, f=f)
    nodes = trace_onnx(path, {"seq": seq, "past": past})
    gemms = [n for n in nodes if n.kind == "gemm"]
    assert {n.layer for n in gemms} == {0, 1}
    weight_gemm = sum(n.flops for n in gemms if n.weight_bytes)
    assert weight_gemm == 2 * 2 * seq * (4 * d * d + 3 * d * f)
    attn = sum(n.flops for n in gemms if not n.weight_bytes)
    assert attn == 2 * 2 * (2 * seq * (seq + past) * d)
    assert stored_weight_bytes(nodes) >= 2 * (4 * d * d + 3 * d * f) * 4


def test_einsum_flops():
    m = model(
        [helper.make_node("Einsum", ["a", "b"], ["y"], name="e", equation="bij,bjk->bik")],
        [("a", F16, [2, 3, 4]), ("b", F16, [2, 4, 5])],
        [("y", F16, [2, 3, 5])],
    )
    (node,) = trace_onnx(m)
    assert node.flops == 2 * 2 * 3 * 4 * 5 and node.kind == "gemm"


def test_checker_errors_are_whole_and_name_the_node(tmp_path):
    bad = model(
        [helper.make_node("Relu", ["x", "x"], ["y"], name="my_relu")],
        [("x", F16, [1, 8])],
        [("y", F16, [1, 8])],
    )
    with pytest.raises(EmuError) as err:
        trace_onnx(bad)
    message = str(err.value)
    assert "\n" not in message and "input size 2 not in range" in message
    assert "Name: my_relu OpType: Relu" in message  # the checker's second line, cut before


def test_resize_with_float_scales_is_priced_as_onnxruntime_runs_it(tmp_path):
    import onnxruntime as ort

    scales = numpy_helper.from_array(np.array([1, 1, 2, 2], np.float32), "scales")
    graph = model(
        [helper.make_node("Resize", ["x", "", "scales"], ["r"], mode="nearest", name="up"),
         helper.make_node("Relu", ["r"], ["y"], name="relu")],
        [("x", F32, [1, 3, 8, 8])],
        [("y", F32, ["n", "c", "h", "w"])],
        [scales],
    )  # fmt: skip
    path = tmp_path / "resize.onnx"
    onnx.save(graph, path)
    ran = ort.InferenceSession(str(path)).run(None, {"x": np.ones((1, 3, 8, 8), np.float32)})
    up = only(trace_onnx(path), "Resize")
    assert up.outputs[0].shape == ran[0].shape == (1, 3, 16, 16)
    assert up.bytes_written == 3 * 16 * 16 * 4
