"""Small ONNX graphs for the orin_emu tests, built with onnx.helper (shared by their modules)."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

F16, F32, U8, I8 = TensorProto.FLOAT16, TensorProto.FLOAT, TensorProto.UINT8, TensorProto.INT8
RNG = np.random.default_rng(0)


def weight(name: str, shape, dtype=np.float16) -> onnx.TensorProto:
    if np.issubdtype(dtype, np.integer):
        return numpy_helper.from_array(RNG.integers(0, 255, shape).astype(dtype), name)
    return numpy_helper.from_array(RNG.standard_normal(shape).astype(dtype), name)


def model(nodes, inputs, outputs, inits=(), opset=21, ms=False, meta=None) -> onnx.ModelProto:
    def vi(spec):
        return helper.make_tensor_value_info(*spec)

    graph = helper.make_graph(
        nodes, "g", [vi(i) for i in inputs], [vi(o) for o in outputs], list(inits)
    )
    opsets = [helper.make_opsetid("", opset)]
    if ms:
        opsets.append(helper.make_opsetid("com.microsoft", 1))
    m = helper.make_model(graph, opset_imports=opsets, ir_version=10)
    for key, value in (meta or {}).items():
        m.metadata_props.add(key=key, value=value)
    return m


def matmul_model(m=8, k=32, n=16, seq_param=None):
    dim = seq_param or m
    return model(
        [helper.make_node("MatMul", ["x", "w"], ["y"], name="mm")],
        [("x", F16, [1, dim, k])],
        [("y", F16, [1, dim, n])],
        [weight("w", (k, n))],
    )


def bnb4_model(n: int, k: int, bs: int) -> onnx.ModelProto:
    """One com.microsoft MatMulBnb4 (NF4) of an [N, K] weight, tokens on the symbolic 'seq'."""
    node = helper.make_node(
        "MatMulBnb4",
        ["x", "b", "absmax"],
        ["y"],
        name="q4",
        domain="com.microsoft",
        K=k,
        N=n,
        block_size=bs,
        quant_type=1,
    )
    inits = [
        weight("b", ((n * k + 1) // 2,), np.uint8),
        weight("absmax", ((n * k + bs - 1) // bs,), np.float32),
    ]
    return model([node], [("x", F16, [1, "seq", k])], [("y", F16, [1, "seq", n])], inits, ms=True)


def qdq_model() -> onnx.ModelProto:
    """Relu -> static QDQ on the activation, DequantizeLinear on a per-channel INT8 weight ->
    MatMul: the form quantize_static writes and TensorRT builds INT8 GEMMs from."""
    inits = [
        numpy_helper.from_array(np.array(0.1, np.float32), "xs"),
        numpy_helper.from_array(np.array(0, np.int8), "xz"),
        weight("wq", (32, 16), np.int8),
        weight("ws", (16,), np.float32),
    ]
    nodes = [
        helper.make_node("Relu", ["x"], ["h"], name="act"),
        helper.make_node("QuantizeLinear", ["h", "xs", "xz"], ["hq"], name="q"),
        helper.make_node("DequantizeLinear", ["hq", "xs", "xz"], ["hd"], name="dqx"),
        helper.make_node("DequantizeLinear", ["wq", "ws"], ["wd"], name="dqw", axis=1),
        helper.make_node("MatMul", ["hd", "wd"], ["y"], name="mm"),
    ]
    return model(nodes, [("x", F32, [1, 4, 32])], [("y", F32, [1, 4, 16])], inits)


def attention_chain_model(heads=4, seq=5, total=8, hd=16):
    """Q @ K^T -> Softmax -> @ V as plain nodes (what a torch export of SDPA-free code gives)."""
    return model(
        [
            helper.make_node("Transpose", ["k"], ["kt"], name="kt", perm=[0, 1, 3, 2]),
            helper.make_node("MatMul", ["q", "kt"], ["s"], name="qk"),
            helper.make_node("Softmax", ["s"], ["p"], name="sm", axis=-1),
            helper.make_node("MatMul", ["p", "v"], ["y"], name="pv"),
        ],
        [
            ("q", F16, [1, heads, seq, hd]),
            ("k", F16, [1, heads, total, hd]),
            ("v", F16, [1, heads, total, hd]),
        ],
        [("y", F16, [1, heads, seq, hd])],
    )


def tiny_llama_onnx(path, d=32, f=64, heads=4, layers=2, weightless=True):
    """A Llama-style stack (RMSNorm, q/k/v/o, softmax attention with a KV cache, SwiGLU MLP)
    exported with torch.onnx.export(dynamo=True); symbolic dims 'seq' and 'past'. The export
    is done once per process and shape (it dominates the OPS tests' time)."""
    path = Path(path)
    path.write_bytes(_tiny_llama_bytes(d, f, heads, layers, weightless))
    return path


@functools.cache
def _tiny_llama_bytes(d, f, heads, layers, weightless) -> bytes:
    import torch
    from torch import nn

    class Layer(nn.Module):
        def __init__(self):
            super().__init__()
            for name, (i, o) in dict(
                q_proj=(d, d),
                k_proj=(d, d),
                v_proj=(d, d),
                o_proj=(d, d),
                gate_proj=(d, f),
                up_proj=(d, f),
                down_proj=(f, d),
            ).items():
                setattr(self, name, nn.Linear(i, o, bias=False))
            self.input_norm = nn.Parameter(torch.ones(d))
            self.post_norm = nn.Parameter(torch.ones(d))

        @staticmethod
        def rms(x, w):
            return w * x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + 1e-6)

        def forward(self, x, past_k, past_v):
            b, t, _ = x.shape
            h = self.rms(x, self.input_norm)

            def split(y):
                return y.view(b, t, heads, d // heads).transpose(1, 2)

            q, k, v = split(self.q_proj(h)), split(self.k_proj(h)), split(self.v_proj(h))
            k, v = torch.cat([past_k, k], 2), torch.cat([past_v, v], 2)
            att = torch.softmax(q @ k.transpose(-1, -2) / (d // heads) ** 0.5, -1) @ v
            x = x + self.o_proj(att.transpose(1, 2).reshape(b, t, d))
            h = self.rms(x, self.post_norm)
            return x + self.down_proj(nn.functional.silu(self.gate_proj(h)) * self.up_proj(h))

    class Stack(nn.Module):
        def __init__(self):
            super().__init__()
            self.layers = nn.ModuleList([Layer() for _ in range(layers)])

        def forward(self, x, past_k, past_v):
            for layer in self.layers:
                x = layer(x, past_k, past_v)
            return x

    torch.manual_seed(0)
    stack = Stack().eval()
    args = (
        torch.randn(1, 5, d),
        torch.randn(1, heads, 3, d // heads),
        torch.randn(1, heads, 3, d // heads),
    )
    seq, past = torch.export.Dim("seq"), torch.export.Dim("past")
    program = torch.onnx.export(
        stack,
        args,
        dynamo=True,
        optimize=False,
        input_names=["x", "past_k", "past_v"],
        dynamic_shapes={"x": {1: seq}, "past_k": {2: past}, "past_v": {2: past}},
        verbose=False,
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "tiny.onnx"
        program.save(
            str(out), include_initializers=not weightless, keep_initializers_as_inputs=weightless
        )
        return out.read_bytes()
