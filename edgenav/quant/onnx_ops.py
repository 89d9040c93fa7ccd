"""Rewrite an exported ONNX graph so quantized linears run as onnxruntime's quantized operators.

The torch exporter emits a linear as Gemm(x, W, b) (transB=1), as MatMul(x, Transpose(W)) [+ Add],
or, after constant folding, as MatMul(x, Wt) with a pre-transposed initializer. We find the
MatMul/Gemm whose B operand is a given weight (initializer or declared graph input) and replace
it by the scheme's operators (registry `ONNX_SCHEMES`):
  nf4   -> com.microsoft.MatMulBnb4 (bitsandbytes bytes as they are, float absmax)
  gptq4 -> com.microsoft.MatMulNBits (bits 4, low nibble first, scales + packed zero points)
  w8a8  -> QuantizeLinear/DequantizeLinear around MatMul (static QDQ, the TensorRT form)
  w8a8-dynamic -> DynamicQuantizeLinear + MatMulInteger (ORT's quantize_dynamic form, U8U8)
Weightless graphs get the same operators with the quantized tensors declared as graph inputs
(shape + dtype, no data), matching how the weightless exporter declares float weights.
LoRA adapters are not targets (their lora_A/lora_B MatMuls stay float, low rank).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np
import onnx
import torch
from onnx import helper, numpy_helper

from edgenav.errors import EdgeNavError

MS_DOMAIN = "com.microsoft"
Spec = dict[str, tuple[np.dtype, tuple[int, ...]]]  # tensor suffix -> (dtype, shape)


@dataclass(frozen=True)
class OnnxScheme:
    """How one quantization scheme appears in ONNX.

    spec(N, K, act_dtype, attrs) -> declared tensors; arrays(weight, act_dtype) -> their data;
    nodes(a, y, names, N, K, attrs) -> operator nodes computing y = a @ W^T.
    """

    spec: Callable[[int, int, np.dtype, dict], Spec]
    arrays: Callable[[object, np.dtype], dict[str, np.ndarray]]
    nodes: Callable[[str, str, dict[str, str], int, int, dict], list[onnx.NodeProto]]
    attrs: Callable[[object | None, int, int], dict]  # scheme attributes, from weight or defaults


ONNX_SCHEMES: dict[str, OnnxScheme] = {}


def register_scheme(name: str, scheme: OnnxScheme) -> None:
    ONNX_SCHEMES[name] = scheme


# ----------------------------------------------------------------------------- NF4 (MatMulBnb4)
def _bnb4_attrs(w, n, k):
    return {"block_size": w.blocksize if w is not None else 64}


def _bnb4_spec(n, k, dt, attrs):
    bs = attrs["block_size"]
    return {"B": (np.dtype(np.uint8), ((n * k + 1) // 2,)), "absmax": (dt, (-(-n * k // bs),))}


def _bnb4_arrays(w, dt):
    return {"B": w.packed.numpy(), "absmax": w.absmax.numpy().astype(dt)}


def _bnb4_nodes(a, y, names, n, k, attrs):
    return [
        helper.make_node(
            "MatMulBnb4",
            [a, names["B"], names["absmax"]],
            [y],
            name=f"{y}_MatMulBnb4",
            domain=MS_DOMAIN,
            K=k,
            N=n,
            block_size=attrs["block_size"],
            quant_type=1,  # 1 = NF4 (0 = FP4)
        )
    ]


register_scheme("nf4", OnnxScheme(_bnb4_spec, _bnb4_arrays, _bnb4_nodes, _bnb4_attrs))


# ----------------------------------------------------------------------------- GPTQ (MatMulNBits)
def _nbits_attrs(w, n, k):
    """block_size = the GPTQ group (a power of 2 >= 16); per-row (-1) maps to one block >= K."""
    group = w.group_size if w is not None else 128
    bs = max(16, 1 << (group - 1).bit_length())
    if w is not None and bs != group and w.num_groups != 1:
        raise EdgeNavError(
            f"quantize_onnx_linears: MatMulNBits needs a power-of-2 group, got {group}"
        )
    return {"block_size": bs, "k_blocks": -(-k // bs)}


def _nbits_spec(n, k, dt, attrs):
    bs, kb = attrs["block_size"], attrs["k_blocks"]
    return {
        "B": (np.dtype(np.uint8), (n, kb, bs // 2)),
        "scales": (dt, (n, kb)),
        "zero_points": (np.dtype(np.uint8), (n, (kb + 1) // 2)),
    }


def _nbits_arrays(w, dt):
    n, k = w.shape
    bs = _nbits_attrs(w, n, k)["block_size"]
    codes = torch.nn.functional.pad(w.codes(), (0, (-k) % bs))  # pad K up to whole blocks
    packed = codes[:, 0::2] | (codes[:, 1::2] << 4)  # low nibble first (the opposite of bnb)
    return {
        "B": packed.reshape(n, -1, bs // 2).numpy(),
        "scales": w.scales.float().numpy().astype(dt),
        "zero_points": w.qzeros.numpy(),
    }


def _nbits_nodes(a, y, names, n, k, attrs):
    return [
        helper.make_node(
            "MatMulNBits",
            [a, names["B"], names["scales"], names["zero_points"]],
            [y],
            name=f"{y}_MatMulNBits",
            domain=MS_DOMAIN,
            K=k,
            N=n,
            bits=4,
            block_size=attrs["block_size"],
        )
    ]


register_scheme("gptq4", OnnxScheme(_nbits_spec, _nbits_arrays, _nbits_nodes, _nbits_attrs))


# ----------------------------------------------------------------------------- INT8 (QDQ)
def _int8_attrs(w, n, k):
    return {}


def _int8_spec(n, k, dt, attrs):
    i8 = np.dtype(np.int8)
    return {"W": (i8, (k, n)), "w_scale": (dt, (n,)), "w_zero": (i8, (n,)),
            "x_scale": (dt, ()), "x_zero": (i8, ())}  # fmt: skip


def _int8_arrays(w, dt):
    return {
        "W": np.ascontiguousarray(w.qweight.numpy().T),
        "w_scale": w.w_scale.numpy().astype(dt),
        "w_zero": np.zeros(w.shape[0], np.int8),
        "x_scale": np.array(w.act_scale, dt),
        "x_zero": np.array(0, np.int8),
    }


def _qdq_nodes(a, y, names, n, k, attrs):
    """Static QDQ: Q/DQ on the activation, DQ (per output channel) on the int8 weight."""
    xs, xz = names["x_scale"], names["x_zero"]
    return [
        helper.make_node("QuantizeLinear", [a, xs, xz], [f"{y}_xq"], name=f"{y}_Q"),
        helper.make_node("DequantizeLinear", [f"{y}_xq", xs, xz], [f"{y}_xdq"], name=f"{y}_DQx"),
        helper.make_node(
            "DequantizeLinear",
            [names["W"], names["w_scale"], names["w_zero"]],
            [f"{y}_wdq"],
            name=f"{y}_DQw",
            axis=1,
        ),  # fmt: skip
        helper.make_node("MatMul", [f"{y}_xdq", f"{y}_wdq"], [y], name=f"{y}_MatMul"),
    ]


U8_ZERO = 128  # the int8 codes shifted into uint8: same values, U8U8 integer matmul


def _dyn_spec(n, k, dt, attrs):
    u8 = np.dtype(np.uint8)
    return {"W": (u8, (k, n)), "w_zero": (u8, (n,)), "w_scale": (np.dtype(np.float32), (n,))}


def _dyn_arrays(w, dt):
    """uint8 codes + zero point 128 (U8U8): onnxruntime's U8S8 kernels on x86 CPUs without VNNI
    (AVX2 vpmaddubsw) saturate int16 pair sums, which its docs warn of; U8U8 is exact there."""
    codes = w.qweight.numpy().T.astype(np.int16) + U8_ZERO
    return {
        "W": np.ascontiguousarray(codes.astype(np.uint8)),
        "w_zero": np.full(w.shape[0], U8_ZERO, np.uint8),
        "w_scale": w.w_scale.numpy(),
    }


def _dyn_nodes(a, y, names, n, k, attrs):
    """ORT quantize_dynamic's form: uint8 activations quantized per call, integer matmul."""
    f32 = onnx.TensorProto.FLOAT
    cast = attrs["dtype"] != np.float32  # DynamicQuantizeLinear takes float32 only
    xf, yf = (f"{y}_xf", f"{y}_yf") if cast else (a, y)
    xq, xs, xz, acc = f"{y}_xq", f"{y}_xs", f"{y}_xz", f"{y}_acc"
    nodes = [
        helper.make_node("DynamicQuantizeLinear", [xf], [xq, xs, xz], name=f"{y}_DQL"),
        helper.make_node(
            "MatMulInteger", [xq, names["W"], xz, names["w_zero"]], [acc], name=f"{y}_MMInt"
        ),
        helper.make_node("Cast", [acc], [f"{acc}_f"], name=f"{y}_CastAcc", to=f32),
        helper.make_node("Mul", [xs, names["w_scale"]], [f"{y}_s"], name=f"{y}_Scale"),
        helper.make_node("Mul", [f"{acc}_f", f"{y}_s"], [yf], name=f"{y}_Rescale"),
    ]
    if cast:
        nodes.insert(0, helper.make_node("Cast", [a], [xf], name=f"{y}_CastIn", to=f32))
        nodes.append(helper.make_node("CastLike", [yf, a], [y], name=f"{y}_CastOut"))
    return nodes


register_scheme("w8a8", OnnxScheme(_int8_spec, _int8_arrays, _qdq_nodes, _int8_attrs))
register_scheme("w8a8-dynamic", OnnxScheme(_dyn_spec, _dyn_arrays, _dyn_nodes, _int8_attrs))


# ----------------------------------------------------------------------------- graph rewrite
@dataclass
class _Site:
    """One linear in the graph: node computing y = a @ W^T (+ bias), W given by name."""

    node: onnx.NodeProto
    a: str
    weight: str
    w_is_nk: bool  # True: the named tensor is [N, K] (torch layout); False: [K, N]
    bias: str | None
    transpose: onnx.NodeProto | None


def _find_sites(graph: onnx.GraphProto, names: set[str]) -> list[_Site]:
    producer = {o: n for n in graph.node for o in n.output}
    sites = []
    for node in graph.node:
        if node.op_type == "Gemm" and node.input[1] in names:
            at = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            if at.get("transA", 0) or at.get("alpha", 1.0) != 1.0 or at.get("beta", 1.0) != 1.0:
                raise EdgeNavError(f"quantize_onnx_linears: Gemm {node.name} has unsupported attrs")
            bias = node.input[2] if len(node.input) > 2 and node.input[2] else None
            sites.append(
                _Site(node, node.input[0], node.input[1], bool(at.get("transB")), bias, None)
            )
        elif node.op_type == "MatMul":
            b = node.input[1]
            if b in names:
                sites.append(_Site(node, node.input[0], b, False, None, None))
                continue
            t = producer.get(b)
            if t is not None and t.op_type == "Transpose" and t.input[0] in names:
                perm = [helper.get_attribute_value(a) for a in t.attribute if a.name == "perm"]
                if perm and list(perm[0]) != [1, 0]:
                    continue
                sites.append(_Site(node, node.input[0], t.input[0], True, None, t))
    return sites


def _declared(graph: onnx.GraphProto) -> dict[str, tuple[np.dtype, tuple]]:
    """name -> (dtype, shape) of initializers and graph inputs (weightless weights)."""
    out = {}
    for vi in graph.input:
        tt = vi.type.tensor_type
        shape = tuple(d.dim_value if d.HasField("dim_value") else None for d in tt.shape.dim)
        out[vi.name] = (helper.tensor_dtype_to_np_dtype(tt.elem_type), shape)
    for init in graph.initializer:
        out[init.name] = (helper.tensor_dtype_to_np_dtype(init.data_type), tuple(init.dims))
    return out


def _select_names(declared, weights, targets, skip) -> set[str]:
    if weights is not None:
        missing = sorted(set(weights) - set(declared))
        if missing:
            raise EdgeNavError(f"quantize_onnx_linears: weights {missing[:3]} not in the graph")
        return set(weights)
    chosen = set()
    for name, (_, shape) in declared.items():
        if len(shape) != 2 or not name.endswith(".weight"):
            continue
        leaf = name[: -len(".weight")].removesuffix(".base_layer").rsplit(".", 1)[-1]
        path = name[: -len(".weight")]
        if targets is not None and leaf not in targets:
            continue
        if leaf in skip or any(path == s or path.startswith(s + ".") for s in skip):
            continue
        chosen.add(name)
    return chosen


def quantize_onnx_linears(
    model: onnx.ModelProto,
    weights: Mapping[str, object] | None = None,
    *,
    scheme: str | None = None,
    targets: Iterable[str] | None = None,
    skip: Iterable[str] = (),
    weightless: bool = False,
) -> onnx.ModelProto:
    """Return a copy of `model` whose selected linears use `scheme`'s quantized operators.

    weights: graph tensor name (e.g. "layers.0.self_attn.q_proj.weight") -> quantized weight
        (NF4Weight, GPTQWeight, Int8Weight); each carries its own scheme. Required unless
        `weightless`, in which case linears are picked by `targets` (leaf module names, None = all
        2-D "*.weight" tensors) minus `skip`, and quantized tensors are declared without data.
    """
    if weightless == (weights is not None):
        raise EdgeNavError("quantize_onnx_linears: give weights, or weightless=True, not both")
    if weightless and scheme not in ONNX_SCHEMES:
        raise EdgeNavError(
            f"quantize_onnx_linears: unknown scheme {scheme!r} ({list(ONNX_SCHEMES)})"
        )
    model = onnx.ModelProto.FromString(model.SerializeToString())
    graph = model.graph
    declared = _declared(graph)
    names = _select_names(declared, weights, None if targets is None else set(targets), set(skip))
    sites = _find_sites(graph, names)
    done = {s.weight for s in sites}
    if weights is not None and set(weights) - done:
        left = sorted(set(weights) - done)[:3]
        raise EdgeNavError(f"quantize_onnx_linears: no MatMul/Gemm uses weights {left}")
    replaced, dropped = {}, set()
    for site in sites:
        w = None if weights is None else weights[site.weight]
        sname = scheme if w is None else w.scheme
        if sname not in ONNX_SCHEMES:
            raise EdgeNavError(f"quantize_onnx_linears: no ONNX form for scheme {sname!r}")
        new_nodes = _rewrite_site(graph, site, w, ONNX_SCHEMES[sname], declared, weightless)
        replaced[id(site.node)] = new_nodes
        if site.transpose is not None:
            dropped.add(id(site.transpose))
    nodes = []
    for node in graph.node:
        if id(node) in dropped:
            continue
        nodes.extend(replaced.get(id(node), [node]))
    del graph.node[:]
    graph.node.extend(nodes)
    _drop_unused(graph)
    if not any(op.domain == MS_DOMAIN for op in model.opset_import):
        model.opset_import.append(helper.make_opsetid(MS_DOMAIN, 1))
    return model


def _rewrite_site(graph, site: _Site, w, sch: OnnxScheme, declared, weightless):
    dt, shape = declared[site.weight]
    n, k = shape if site.w_is_nk else shape[::-1]
    if w is not None and tuple(w.shape) != (n, k):
        raise EdgeNavError(f"quantize_onnx_linears: {site.weight} is {n}x{k} in the graph, "
                           f"quantized weight is {tuple(w.shape)}")  # fmt: skip
    attrs = {**sch.attrs(w, n, k), "dtype": dt}
    spec = sch.spec(n, k, dt, attrs)
    tnames = {s: f"{site.weight}.{s}" for s in spec}
    if weightless:
        for s, (sdt, sshape) in spec.items():
            elem = helper.np_dtype_to_tensor_dtype(sdt)
            graph.input.append(helper.make_tensor_value_info(tnames[s], elem, list(sshape)))
    else:
        for s, arr in sch.arrays(w, dt).items():
            if (arr.dtype, arr.shape) != spec[s]:
                raise EdgeNavError(f"quantize_onnx_linears: {tnames[s]} has {arr.dtype}{arr.shape}"
                                   f", expected {spec[s]}")  # fmt: skip
            graph.initializer.append(numpy_helper.from_array(arr, tnames[s]))
    y = site.node.output[0]
    mm_out = f"{y}_nobias" if site.bias else y
    nodes = sch.nodes(site.a, mm_out, tnames, n, k, attrs)
    if site.bias:
        nodes.append(helper.make_node("Add", [mm_out, site.bias], [y], name=f"{y}_bias"))
    return nodes


def _drop_unused(graph: onnx.GraphProto) -> None:
    """Remove initializers, inputs and value_infos nothing reads or produces any more."""
    used = {i for n in graph.node for i in n.input} | {o.name for o in graph.output}
    produced = {o for n in graph.node for o in n.output}
    keep_init = [t for t in graph.initializer if t.name in used]
    del graph.initializer[:]
    graph.initializer.extend(keep_init)
    keep_in = [v for v in graph.input if v.name in used]
    del graph.input[:]
    graph.input.extend(keep_in)
    keep_vi = [v for v in graph.value_info if v.name in used or v.name in produced]
    del graph.value_info[:]
    graph.value_info.extend(keep_vi)


def _digest(arr: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(arr, dtype=np.float32).tobytes()).hexdigest()


def map_folded_weights(
    model: onnx.ModelProto, float_weights: Mapping[str, torch.Tensor]
) -> dict[str, str]:
    """Map constant-folded initializer names (e.g. "val_0" = W^T) back to torch weight names.

    An optimizing exporter may pre-transpose a weight and lose its name; the folded tensor is
    bit-identical to W^T, so we match by content hash.
    """
    index = {}
    for name, w in float_weights.items():
        if w.dim() == 2:
            a = w.detach().cpu().float().numpy()
            index[_digest(a.T)] = name  # a MatMul B operand is [K, N] = W^T
    found = {}
    for init in model.graph.initializer:
        if len(init.dims) != 2 or init.name in float_weights:
            continue
        arr = numpy_helper.to_array(init)
        hit = index.get(
            hashlib.sha1(np.ascontiguousarray(arr.astype(np.float32)).tobytes()).hexdigest()
        )
        if hit is not None:
            found[init.name] = hit
    return found


def cpu_session(model: onnx.ModelProto | str, threads: int = 1):
    """An onnxruntime CPU session that runs QDQ graphs as written (DequantizeLinear + float
    MatMul: the int8 codes' exact products). ORT otherwise fuses QDQ into its U8S8/S8S8
    kernels, which saturate int16 pair sums on x86 CPUs without VNNI (up to 30% error on AVX2);
    the deployment target (TensorRT on Orin) runs the same QDQ graph in exact int8."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.log_severity_level = 3
    opts.add_session_config_entry("session.disable_quant_qdq", "1")
    source = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    return ort.InferenceSession(source, opts, providers=["CPUExecutionProvider"])
