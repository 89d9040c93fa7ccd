"""TensorRT as an engine: CUDA-graph replay, the builder's fusions, QDQ and implicit INT8."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper
from test_graphs import F16, F32, I8, model, weight

from orin_emu.errors import EmuError
from orin_emu.formats import get_format
from orin_emu.hardware import KernelTable
from orin_emu.lowering import lower, reprice_weights
from orin_emu.onnx_trace import trace_onnx
from orin_emu.pricing import ChunkPricer, PassKernels
from orin_emu.profile import load_profile
from orin_emu.runtime import GRAPH_NODE_GAP_CYCLES, cpu_scale, get_runtime
from orin_emu.segments import SegmentedModel
from orin_emu.sim import SimConfig, run_workload
from orin_emu.workload import WorkloadOptions, build_plan

TRT = get_runtime("tensorrt")
STREAM = replace(TRT, graph_replay=False)  # the same engine enqueued kernel by kernel
C, HW = 16, 8  # channels and spatial size of the small conv graphs


@pytest.fixture(scope="module")
def agx():
    profile = load_profile("jetson-agx-orin-64gb")
    return profile, profile.mode("MAXN")


def save(m: onnx.ModelProto, tmp_path, name: str = "g.onnx"):
    path = tmp_path / name
    onnx.save(m, path)
    return path


def matmul_chain(n: int) -> onnx.ModelProto:
    """``n`` dependent small GEMMs: nothing fuses, so the engine launches ``n`` kernels."""
    nodes = [
        helper.make_node("MatMul", [f"h{i}", f"w{i}"], [f"h{i + 1}"], name=f"mm{i}")
        for i in range(n)
    ]
    inits = [weight(f"w{i}", (64, 64)) for i in range(n)]
    return model(nodes, [("h0", F16, [1, 8, 64])], [(f"h{n}", F16, [1, 8, 64])], inits)


def engine_units(path, runtime, profile, mode):
    """The single-pass chunk of a graph as enqueue units, at the mode's top clock."""
    sim_model = SegmentedModel.from_onnx(path)
    plan = build_plan("single-pass", sim_model, WorkloadOptions(steps=1))
    pricer = ChunkPricer(PassKernels(sim_model, plan, runtime, None, "bnb"), plan, profile, mode)
    kernels = sim_model.kernels("single", seq=1, runtime=runtime)
    return pricer.units(0, mode.gpu_max_mhz, 1.0), kernels


def test_cuda_graph_pays_one_launch_then_device_gaps(agx, tmp_path):
    """N small kernels in a replayed graph cost their roofline + 1 launch + (N-1) gaps."""
    profile, mode = agx
    n = 12
    path = save(matmul_chain(n), tmp_path)
    graph, kernels = engine_units(path, TRT, profile, mode)
    stream, _ = engine_units(path, STREAM, profile, mode)
    assert len(kernels) == n and len(graph.kernel_s) == len(stream.kernel_s) == n
    launch = KernelTable(kernels).components_s(profile, mode, mode.gpu_max_mhz)[0]
    roofline = stream.gpu_s.sum() - launch.sum()  # the stream pays every launch
    expected = roofline + launch[0] + (n - 1) * GRAPH_NODE_GAP_CYCLES / (mode.gpu_max_mhz * 1e6)
    assert math.isclose(graph.gpu_s.sum(), expected, rel_tol=1e-9)
    assert graph.gpu_s.sum() < stream.gpu_s.sum() - (n - 1) * (launch[1] - 2e-6)


def test_graph_enqueue_is_one_launch_whatever_the_kernel_count(agx, tmp_path):
    """The CPU enqueues a replayed engine with one graph launch, so the GPU starts after it, not
    after one driver call per kernel; kernel by kernel, the CPU cost grows with the count."""
    profile, mode = agx
    scale = cpu_scale(mode) * 1e-6
    one_launch = (TRT.segment_us + TRT.launch_us) * scale
    for n in (3, 24):
        units, _ = engine_units(save(matmul_chain(n), tmp_path, f"c{n}.onnx"), TRT, profile, mode)
        assert len(units.cpu_s) == 1 and math.isclose(units.cpu_s[0], one_launch)
        assert math.isclose(units.finish_s(1.0), one_launch + units.gpu_s.sum())
        stream, _ = engine_units(save(matmul_chain(n), tmp_path, f"s{n}.onnx"), STREAM,
                                 profile, mode)  # fmt: skip
        assert math.isclose(stream.cpu_s[0], (TRT.segment_us + n * TRT.launch_us) * scale)


def test_graph_replay_needs_whole_segment_enqueue():
    with pytest.raises(EmuError, match="graph_replay needs whole_segment"):
        replace(get_runtime("torch-eager"), graph_replay=True)


def conv(name: str, x: str, y: str, w: str, cin: int = C, cout: int = C):
    node = helper.make_node("Conv", [x, w], [y], name=name, kernel_shape=[3, 3], pads=[1] * 4)
    return node, weight(w, (cout, cin, 3, 3), np.float32)


def bn(name: str, x: str, y: str):
    params = [weight(f"{name}.{p}", (C,), np.float32) for p in ("scale", "b", "mean", "var")]
    return helper.make_node("BatchNormalization", [x, *(p.name for p in params)], [y],
                            name=name), params  # fmt: skip


def conv_bn_relu_add() -> onnx.ModelProto:
    """ResNet's block tail: Conv -> BatchNormalization -> Add(identity) -> Relu."""
    c, w = conv("conv", "x", "c", "w")
    b, params = bn("bn", "c", "n")
    nodes = [c, b, helper.make_node("Add", ["n", "x"], ["a"], name="add"),
             helper.make_node("Relu", ["a"], ["y"], name="relu")]  # fmt: skip
    shape = [1, C, HW, HW]
    return model(nodes, [("x", F32, shape)], [("y", F32, shape)], [w, *params])


def test_conv_bn_add_relu_is_one_kernel_with_bn_folded_into_the_weights():
    nodes = reprice_weights(trace_onnx(conv_bn_relu_add()), get_format("fp16"))
    (kernel,) = lower(nodes, TRT)
    conv_node = next(n for n in nodes if n.kind == "conv")
    assert kernel.kind == "conv" and kernel.nodes == ("conv", "add", "relu")
    assert kernel.weight_bytes == conv_node.weight_bytes  # no BN parameters read at run time
    assert kernel.flops == conv_node.flops + 2 * C * HW * HW  # add + relu; BN costs nothing
    act = C * HW * HW * 2
    assert kernel.bytes_read == act + conv_node.weight_bytes and kernel.bytes_written == act
    eager = lower(nodes, get_runtime("torch-eager"))
    assert [k.kind for k in eager] == ["conv", "elementwise", "elementwise", "elementwise"]


def test_silu_epilogue_fuses_into_the_conv_on_tensorrt_only():
    """x * sigmoid(x) reads the conv output twice: TensorRT's builder fuses the fan-out."""
    c, w = conv("conv", "x", "c", "w")
    nodes = [c, helper.make_node("Sigmoid", ["c"], ["s"], name="sig"),
             helper.make_node("Mul", ["c", "s"], ["y"], name="mul")]  # fmt: skip
    shape = [1, C, HW, HW]
    trace = trace_onnx(model(nodes, [("x", F16, shape)], [("y", F16, shape)], [w]))
    (kernel,) = lower(trace, TRT)
    assert kernel.nodes == ("conv", "sig", "mul") and kernel.bytes_written == C * HW * HW * 2
    assert len(lower(trace, get_runtime("mlc"))) == 2  # TVM chains only: conv, sigmoid*mul


def encoder_block() -> onnx.ModelProto:
    """Decomposed LayerNorm (as torch exports it) -> MatMul + bias -> erf-GELU -> MatMul."""
    d, f = 32, 64

    def n(op, ins, out, **kw):
        return helper.make_node(op, ins, [out], name=out, **kw)

    consts = {k: numpy_helper.from_array(np.array(v, np.float16), k)
              for k, v in (("two", 2.0), ("eps", 1e-5), ("rt2", 2**0.5), ("one", 1.0),
                           ("half", 0.5))}  # fmt: skip
    nodes = [
        n("ReduceMean", ["x", "axes"], "mean"),
        n("Sub", ["x", "mean"], "xc"),
        n("Pow", ["xc", "two"], "sq"),
        n("ReduceMean", ["sq", "axes"], "var"),
        n("Add", ["var", "eps"], "ve"),
        n("Sqrt", ["ve"], "std"),
        n("Div", ["xc", "std"], "xn"),
        n("Mul", ["xn", "gamma"], "xg"),
        n("Add", ["xg", "beta"], "ln"),
        n("MatMul", ["ln", "w1"], "h"),
        n("Add", ["h", "b1"], "hb"),
        n("Div", ["hb", "rt2"], "hs"),
        n("Erf", ["hs"], "e"),
        n("Add", ["e", "one"], "e1"),
        n("Mul", ["hb", "e1"], "g"),
        n("Mul", ["g", "half"], "gelu"),
        n("MatMul", ["gelu", "w2"], "y"),
    ]
    inits = [numpy_helper.from_array(np.array([-1], np.int64), "axes"), *consts.values(),
             weight("gamma", (d,)), weight("beta", (d,)), weight("w1", (d, f)),
             weight("b1", (f,)), weight("w2", (f, d))]  # fmt: skip
    return model(nodes, [("x", F16, [1, 8, d])], [("y", F16, [1, 8, d])], inits, opset=18)


def test_encoder_layernorm_and_gelu_fuse():
    """TensorRT: one LayerNorm kernel, GEMM + bias + GELU, GEMM; eager: every node."""
    trace = trace_onnx(encoder_block())
    trt = lower(trace, TRT)
    assert [k.kind for k in trt] == ["reduce", "gemm", "gemm"]
    assert trt[1].nodes == ("h", "hb", "hs", "e", "e1", "g", "gelu")
    assert len(lower(trace, get_runtime("torch-eager"))) == 17


def qdq(x: str, scale: str, zp: str, name: str) -> list[onnx.NodeProto]:
    return [
        helper.make_node("QuantizeLinear", [x, scale, zp], [f"{name}.q"], name=f"{name}.Q"),
        helper.make_node("DequantizeLinear", [f"{name}.q", scale, zp], [f"{name}.dq"],
                         name=f"{name}.DQ"),
    ]  # fmt: skip


def qdq_resnet_block() -> onnx.ModelProto:
    """An INT8 input -> DQ -> conv -> Relu -> Q/DQ -> conv -> Q/DQ -> Add(DQ(input)) -> Relu
    -> Q/DQ, with per-channel INT8 weights behind DequantizeLinear: quantize_static's QDQ form."""
    inits = [numpy_helper.from_array(np.array(0.05, np.float32), "s"),
             numpy_helper.from_array(np.array(0, np.int8), "z")]  # fmt: skip
    nodes = [helper.make_node("DequantizeLinear", ["xq", "s", "z"], ["x"], name="x.DQ")]
    for i, (src, dst) in enumerate((("x", "c1"), ("r1.dq", "c2"))):
        inits += [weight(f"w{i}", (C, C, 3, 3), np.int8), weight(f"ws{i}", (C,), np.float32)]
        nodes += [
            helper.make_node("DequantizeLinear", [f"w{i}", f"ws{i}"], [f"wd{i}"],
                             name=f"w{i}.DQ", axis=0),
            helper.make_node("Conv", [src, f"wd{i}"], [dst], name=dst, kernel_shape=[3, 3],
                             pads=[1] * 4),
        ]  # fmt: skip
        if i == 0:
            nodes += [helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
                      *qdq("r1", "s", "z", "r1")]  # fmt: skip
    nodes += [
        *qdq("c2", "s", "z", "c2"),
        helper.make_node("Add", ["c2.dq", "x"], ["a"], name="add"),
        helper.make_node("Relu", ["a"], ["r2"], name="relu2"),
        *qdq("r2", "s", "z", "y"),
    ]
    shape = [1, C, HW, HW]
    return model(nodes, [("xq", I8, shape)], [("y.dq", F32, shape)], inits)


def test_qdq_resnet_block_lowers_to_int8_convs_without_q_dq_kernels():
    trace = reprice_weights(trace_onnx(qdq_resnet_block()), get_format("fp16"))
    trt = lower(trace, TRT)
    assert [(k.kind, k.compute_dtype) for k in trt] == [("conv", "int8"), ("conv", "int8")]
    act = C * HW * HW  # INT8: 1 byte per element
    w = C * C * 9 + 4 * C + 4 + 1  # codes, per-channel scale; the activation scale and zero
    assert trt[0].bytes_read == act + w and trt[0].bytes_written == act  # writes r1 in INT8
    assert trt[1].bytes_read == 2 * act + w  # r1 and the residual input, both INT8
    assert "add" in trt[1].nodes and "y.DQ" in trt[1].nodes
    eager = lower(trace, get_runtime("torch-eager"))
    assert sum(k.kind in ("quant", "dequant") for k in eager) == 9


def fp32_resnet_blocks() -> onnx.ModelProto:
    """conv0 + relu -> h; h -> conv1 -> relu -> conv2 -> Add(h) -> relu -> conv3 (FP32)."""
    parts = [conv(f"conv{i}", x, y, f"w{i}") for i, (x, y) in
             enumerate((("x", "c0"), ("h", "c1"), ("r1", "c2"), ("r2", "c3")))]  # fmt: skip
    nodes = [
        parts[0][0],
        helper.make_node("Relu", ["c0"], ["h"], name="relu0"),
        parts[1][0],
        helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
        parts[2][0],
        helper.make_node("Add", ["c2", "h"], ["a"], name="add"),
        helper.make_node("Relu", ["a"], ["r2"], name="relu2"),
        parts[3][0],
    ]
    shape = [1, C, HW, HW]
    return model(nodes, [("x", F32, shape)], [("c3", F32, shape)], [p[1] for p in parts])


def test_implicit_int8_of_an_fp32_graph_gives_int8_convs_and_no_quantize_kernels():
    """``--precision w8a8`` on an FP32 graph: every conv INT8; each next-layer quantize is an
    epilogue output (h also feeds the residual Add in FP16), only the graph input is converted."""
    trace = reprice_weights(trace_onnx(fp32_resnet_blocks()), get_format("w8a8"))
    trt = lower(trace, TRT)
    assert [k.kind for k in trt] == ["quant", "conv", "conv", "conv", "conv"]
    assert trt[0].nodes == ("x.quantize",) and all(k.compute_dtype == "int8" for k in trt[1:])
    act = C * HW * HW
    assert trt[1].bytes_written == act * (2 + 1)  # h in FP16 for the Add, h in INT8 for conv1
    assert sum(k.kind == "quant" for k in lower(trace, get_runtime("mlc"))) == 2


def conv_net(channels: int = 256, hw: int = 28, depth: int = 3) -> onnx.ModelProto:
    parts = [conv(f"conv{i}", f"h{i}", f"h{i + 1}", f"w{i}", channels, channels)
             for i in range(depth)]  # fmt: skip
    shape = [1, channels, hw, hw]
    return model([p[0] for p in parts], [("h0", F32, shape)], [(f"h{depth}", F32, shape)],
                 [p[1] for p in parts])  # fmt: skip


def test_int8_engine_is_faster_than_fp16_on_a_compute_bound_conv_net(agx, tmp_path):
    profile, _ = agx
    sim_model = SegmentedModel.from_onnx(save(conv_net(), tmp_path))
    ms = {}
    for precision in ("fp16", "w8a8"):
        cfg = SimConfig(profile=profile, power_mode="MAXN", precision=precision, jitter=0.0,
                        thermal=False)  # fmt: skip
        result = run_workload(sim_model, "single-pass", WorkloadOptions(steps=1), cfg)
        ms[precision] = result.summary()["latency_ms"]["p50"]
    assert ms["w8a8"] < 0.75 * ms["fp16"]


def test_quantize_static_qdq_export_lowers_to_int8_convs(tmp_path):
    """A torch ResNet block through onnxruntime's quantize_static (QDQ, per-channel): TensorRT
    runs every conv in INT8 and no Q/DQ kernel but the FP32 input's conversion."""
    import torch
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, quantize_static
    from torch import nn

    class Block(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = nn.Sequential(nn.Conv2d(C, C, 3, padding=1), nn.BatchNorm2d(C),
                                      nn.ReLU(), nn.Conv2d(C, C, 3, padding=1),
                                      nn.BatchNorm2d(C))  # fmt: skip

        def forward(self, x):
            return torch.relu(self.body(x) + x)

    class Images(CalibrationDataReader):
        def __init__(self):
            rng = np.random.default_rng(0)
            self.data = iter([{"x": rng.standard_normal((1, C, HW, HW), np.float32)}] * 2)

        def get_next(self):
            return next(self.data, None)

    fp32, qdq_path = tmp_path / "block.onnx", tmp_path / "block.qdq.onnx"
    torch.onnx.export(Block().eval(), (torch.randn(1, C, HW, HW),), str(fp32),
                      input_names=["x"], dynamo=False)  # fmt: skip
    quantize_static(str(fp32), str(qdq_path), Images(), quant_format=QuantFormat.QDQ,
                    per_channel=True)  # fmt: skip
    trace = reprice_weights(trace_onnx(qdq_path), get_format("fp16"))
    assert sum(n.op_type == "DequantizeLinear" for n in trace) >= 4
    trt = lower(trace, TRT)
    assert [(k.kind, k.compute_dtype) for k in trt[1:]] == [("conv", "int8")] * 2
    assert trt[0].kind == "quant" and trt[0].inputs[0].name == "x"
