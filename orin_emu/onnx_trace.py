"""ONNX graph -> per-node cost trace (``list[OpNode]``): validate, bind dims, shape-infer, price.

Steps: load without external data (paths are checked to stay inside the model's folder first;
weights are never read: tracing needs shapes only), classify graph inputs as weights or real
inputs, bind symbolic dims, run ONNX shape inference (strict where it can, with data
propagation so exporter-built Reshape targets resolve) and, where com.microsoft ops leave
tensors unshaped, onnxruntime's symbolic shape inference (after rewriting Constant nodes to
the one attribute form it reads); then every node is priced through the registry in ``ops``.

Weights vs activations (weightless graphs)
------------------------------------------
Initializers are weights. A 7B model exported on the meta device with
``include_initializers=False, keep_initializers_as_inputs=True`` declares its weights as graph
inputs without data; a graph input is taken as a weight when

1. the model's ``metadata_props`` has the key ``orin_emu.activation_inputs`` (comma-separated
   names of the real inputs, e.g. ``"hidden,cos,sin,past_key,past_value"``): every other graph
   input is a weight. This is the convention exporters should use; or, without that key,
2. the graph holds no float initializers (it is weightless) and the input's name is a
   parameter path (``layers.0.q_proj.weight``: the state-dict names torch exporters write; a
   dot, not ending in a number like torchscript's ``input.1``) with all dims static.

Constant subgraphs (a Transpose or Cast of a weight, Shape arithmetic, a mask built from
shapes) are folded as a runtime's builder would: such nodes become zero-cost ``view`` nodes and
their outputs are constants (``is_weight=True``).

Dims: ``dims`` maps a dim_param name (``{"seq": 280, "past": 0}``) or ``"<input>:<axis>"``
(for exporters' generated names such as ``s27``) to a value. Unused keys are ignored, so one
dict serves every segment.

Attribution: ``layer`` is the module index in a ``layers.N`` / ``blocks.N`` path in the node
name or the dynamo exporter's ``namespace`` metadata; ``segment`` comes from the node's or the
model's ``orin_emu.segment`` metadata, else the ``segment`` argument.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import re
from functools import cache
from pathlib import Path

import numpy as np
import onnx
from google.protobuf.message import DecodeError

from orin_emu import ops
from orin_emu.errors import EmuError
from orin_emu.formats import quantized_ops
from orin_emu.ir import DTYPE_BYTES, OpNode, TensorUse

ACTIVATION_INPUTS_KEY = "orin_emu.activation_inputs"
SEGMENT_KEY = "orin_emu.segment"
SHAPE_OPS = {"Shape", "Size"}
# folded ops that keep a weight's data (layout or dtype only): their output is that weight
SAME_DATA_OPS = {"Transpose", "Cast", "Reshape", "Identity", "Squeeze", "Unsqueeze", "Flatten"}
TYPE_ONLY_SECOND = {"CastLike"}  # the second input only lends its dtype
STRIP_ABOVE = 1024  # integer initializers up to this size keep their data (shape arithmetic)
# inputs whose values decide an output's shape: small ones keep their data whatever their type
# (Resize's float scales: ONNX shape inference needs them to shape the output)
SHAPE_INPUTS = {"Resize": (2, 3), "Upsample": (1,)}
_INT_TYPES = {2, 3, 4, 5, 6, 7, 12, 13}
_FLOAT_TYPES = {1, 10, 11, 16}
_ONNX_DTYPES = {
    1: "float32",
    2: "uint8",
    3: "int8",
    4: "uint16",
    5: "int16",
    6: "int32",
    7: "int64",
    9: "bool",
    10: "float16",
    11: "float64",
    12: "uint32",
    13: "uint64",
    16: "bfloat16",
    17: "float8",
    18: "float8",
    19: "float8",
    20: "float8",
    21: "uint4",
    22: "int4",
}
_EXTRA_BYTES = {"uint16": 2.0, "uint32": 4.0, "uint64": 8.0, "float8": 1.0}
_LAYER_RE = re.compile(r"(?:^|[^A-Za-z0-9])(?:layers|layer|blocks|block)[._](\d+)(?![0-9])")


def dtype_bytes(dtype: str) -> float:
    return DTYPE_BYTES.get(dtype) or _EXTRA_BYTES[dtype]


def tensor_bytes(shape: tuple[int, ...], dtype: str) -> int:
    return math.ceil(math.prod(shape) * dtype_bytes(dtype))


# ---------------------------------------------------------------- loading and validation
def load_model(model: str | Path | onnx.ModelProto) -> tuple[onnx.ModelProto, str, set[str]]:
    """Parse and validate a graph without reading any weight data.

    Returns (proto with weights as data-free inputs, label for messages, weight names)."""
    if isinstance(model, onnx.ModelProto):
        proto = onnx.ModelProto()
        proto.CopyFrom(model)
        label, folder = "<ModelProto>", None
    else:
        path = Path(model)
        label, folder = str(path), path.resolve().parent
        if not path.is_file():
            raise EmuError(f"ONNX file not found: {path}")
        try:
            proto = onnx.load_model_from_string(path.read_bytes())
        except (DecodeError, RuntimeError, ValueError) as exc:
            raise EmuError(f"malformed or truncated ONNX file {path}: {exc}") from None
    _check_external_data(proto, folder, label)
    weights = weight_inputs(proto)
    _strip_weights(proto)
    try:
        onnx.checker.check_model(proto)
    except onnx.checker.ValidationError as exc:
        raise EmuError(f"invalid ONNX graph {label}: {one_line(exc)}") from None
    return proto, label, weights


def one_line(exc: Exception) -> str:
    """The whole of an onnx/ORT message on one line: its first line alone is cut mid-sentence
    and leaves out the "==> Context: ... Name: <node>" that says where."""
    text = " ".join(line.strip().removeprefix("==> ") for line in str(exc).splitlines())
    return " ".join(text.split()) or type(exc).__name__


def _check_external_data(proto: onnx.ModelProto, folder: Path | None, label: str) -> None:
    """Every external-data location must resolve to an existing file inside the model's folder."""
    for init in proto.graph.initializer:
        if init.data_location != onnx.TensorProto.EXTERNAL:
            continue
        location = {e.key: e.value for e in init.external_data}.get("location", "")
        if folder is None:
            raise EmuError(
                f"initializer '{init.name}' in {label} has external data "
                f"'{location}' but the model was given without a folder"
            )
        target = (folder / location).resolve()
        if not location or Path(location).is_absolute() or not target.is_relative_to(folder):
            raise EmuError(
                f"initializer '{init.name}' in {label}: external data path "
                f"'{location}' leaves the model's folder {folder}"
            )
        if not target.is_file():
            raise EmuError(
                f"initializer '{init.name}' in {label}: external data file "
                f"'{location}' not found in {folder}"
            )


# ---------------------------------------------------------------- weights, folding, dims
def weight_inputs(proto: onnx.ModelProto) -> set[str]:
    """Names of graph inputs that are weights (see the module docstring for the convention)."""
    graph = proto.graph
    inits = {i.name for i in graph.initializer}
    meta = {p.key: p.value for p in proto.metadata_props}
    if ACTIVATION_INPUTS_KEY in meta:
        real = {n.strip() for n in meta[ACTIVATION_INPUTS_KEY].split(",") if n.strip()}
        return {i.name for i in graph.input if i.name not in real} | inits
    weightless = not any(i.data_type in _FLOAT_TYPES for i in graph.initializer)
    guessed = {i.name for i in graph.input if weightless and _looks_like_param(i)}
    return guessed | inits


def _looks_like_param(vi: onnx.ValueInfoProto) -> bool:
    """A state-dict path (``layers.0.q_proj.weight``), not torchscript's ``input.1``."""
    dims = vi.type.tensor_type.shape.dim
    last = vi.name.rsplit(".", 1)[-1]
    static = all(d.HasField("dim_value") for d in dims)
    return "." in vi.name and not last.isdigit() and static


def constant_tensors(proto: onnx.ModelProto, weights: set[str]) -> tuple[set[str], set[str]]:
    """(constant tensor names, names of nodes folded at build time): structure only, no shapes."""
    const = set(weights) | {""}
    folded: set[str] = set()
    never_fold = quantized_ops()  # they define how weights are stored
    for idx, node in enumerate(proto.graph.node):
        data = node.input[:1] if node.op_type in TYPE_ONLY_SECOND else node.input
        foldable = node.op_type not in never_fold and (
            node.op_type in SHAPE_OPS or all(i in const for i in data)
        )
        if foldable:
            const.update(node.output)
            folded.add(_node_name(node, idx))
    return const, folded


def unpriced_nodes(proto: onnx.ModelProto, weights: set[str]) -> list[tuple[str, str]]:
    """(node name, op) of every executed node without a cost function, in graph order: the
    nodes the memory-bound fallback prices (``ops.fallback``). Structure only, no shapes."""
    _, folded = constant_tensors(proto, weights)
    return [
        (_node_name(node, idx), ops.op_label(node.op_type, node.domain))
        for idx, node in enumerate(proto.graph.node)
        if _node_name(node, idx) not in folded and not ops.is_priced(node.op_type, node.domain)
    ]


def fallback_ops(model: str | Path | onnx.ModelProto) -> list[tuple[str, str]]:
    """``unpriced_nodes`` of a graph file or proto (read without weights)."""
    proto, _, weights = load_model(model)
    return unpriced_nodes(proto, weights)


def _check_priceable(proto: onnx.ModelProto, weights: set[str]) -> None:
    """strict_ops: fail on an op without a cost function before shape inference runs."""
    for name, op in unpriced_nodes(proto, weights)[:1]:
        raise ops.unpriced_error(op, name)


def _fold_constants(proto: onnx.ModelProto) -> onnx.ModelProto:
    """Fold shape arithmetic once dims are bound (onnxscript's constant folder, without its
    slow rewrite rules), so every Reshape target and reduction axis is a constant ONNX shape
    inference can use."""
    from onnxscript import ir
    from onnxscript.optimizer import fold_constants_ir, remove_unused_nodes

    try:
        model = ir.serde.deserialize_model(proto)
        fold_constants_ir(model)
        remove_unused_nodes(model)
        return ir.serde.serialize_model(model)
    except Exception:  # a folding failure only costs shape coverage; inference reports gaps
        return proto


def _node_name(node: onnx.NodeProto, idx: int) -> str:
    return node.name or f"{node.op_type}_{idx}"


def _strip_weights(proto: onnx.ModelProto) -> None:
    """Turn weights into data-free graph inputs: inference needs only their shapes, and the
    optimizer must not merge weights that happen to hold equal values. Small integer tensors
    (reshape targets, axes) and small SHAPE_INPUTS (Resize scales) keep their data."""
    graph = proto.graph
    declared = {i.name for i in graph.input}
    shaping = {
        node.input[i]
        for node in graph.node
        for i in SHAPE_INPUTS.get(node.op_type, ())
        if i < len(node.input)
    }
    keep = []
    for init in graph.initializer:
        external = init.data_location == onnx.TensorProto.EXTERNAL
        kept_type = init.data_type in _INT_TYPES or init.name in shaping
        if kept_type and math.prod(init.dims) <= STRIP_ABOVE and not external:
            keep.append(init)
            continue
        if init.name not in declared:
            graph.input.append(
                onnx.helper.make_tensor_value_info(init.name, init.data_type, list(init.dims))
            )
    del graph.initializer[:]
    graph.initializer.extend(keep)


def bind_dims(proto: onnx.ModelProto, dims: dict[str, int], label: str) -> None:
    """Give every symbolic input dim a value (in place); forget stale intermediate shapes."""
    for vi in proto.graph.input:
        if not vi.type.HasField("tensor_type"):
            continue
        for axis, dim in enumerate(vi.type.tensor_type.shape.dim):
            if dim.HasField("dim_value"):
                continue
            key = dim.dim_param
            value = (
                dims.get(key, dims.get(f"{vi.name}:{axis}"))
                if key
                else dims.get(f"{vi.name}:{axis}")
            )
            if value is None:
                shown = f"'{key}'" if key else "unnamed"
                raise EmuError(
                    f"{label}: input '{vi.name}' dim {axis} ({shown}) is symbolic; "
                    f"pass dims={{'{key or vi.name + ':' + str(axis)}': N}}"
                )
            if not isinstance(value, int) or value < 0:
                raise EmuError(
                    f"{label}: dim '{key or axis}' of input '{vi.name}' must be an "
                    f"integer >= 0, got {value!r}"
                )
            dim.dim_value = value
    del proto.graph.value_info[:]
    for vi in proto.graph.output:
        if vi.type.HasField("tensor_type"):
            vi.type.tensor_type.ClearField("shape")


# ---------------------------------------------------------------- shape inference
def _shape_map(proto: onnx.ModelProto) -> dict[str, tuple[tuple[int, ...], str]]:
    shapes: dict[str, tuple[tuple[int, ...], str]] = {}
    graph = proto.graph
    for vi in (*graph.input, *graph.value_info, *graph.output):
        tt = vi.type.tensor_type
        if not vi.type.HasField("tensor_type") or not tt.HasField("shape"):
            continue
        if tt.elem_type not in _ONNX_DTYPES:
            continue
        if all(d.HasField("dim_value") for d in tt.shape.dim):
            shapes[vi.name] = (tuple(d.dim_value for d in tt.shape.dim), _ONNX_DTYPES[tt.elem_type])
    for init in graph.initializer:
        if init.data_type in _ONNX_DTYPES:
            shapes[init.name] = (tuple(init.dims), _ONNX_DTYPES[init.data_type])
    for node in graph.node:  # Constant outputs: onnx infers them, but be robust
        if node.op_type == "Constant" and node.output[0] not in shapes:
            for attr in node.attribute:
                if attr.name == "value" and attr.t.data_type in _ONNX_DTYPES:
                    shapes[node.output[0]] = (tuple(attr.t.dims), _ONNX_DTYPES[attr.t.data_type])
    return shapes


def _needed(proto: onnx.ModelProto) -> set[str]:
    """Tensors that must be shaped: everything consumed by a node or returned by the graph."""
    used = {i for n in proto.graph.node for i in n.input}
    used.update(o.name for o in proto.graph.output)
    used.discard("")
    return used


def infer_shapes(proto: onnx.ModelProto, label: str) -> tuple[onnx.ModelProto, dict]:
    try:
        try:
            inferred = onnx.shape_inference.infer_shapes(proto, strict_mode=True, data_prop=True)
        except onnx.shape_inference.InferenceError:
            inferred = onnx.shape_inference.infer_shapes(proto, strict_mode=False, data_prop=True)
    except onnx.shape_inference.InferenceError as exc:
        raise EmuError(f"shape inference failed on {label}: {one_line(exc)}") from None
    shapes = _shape_map(inferred)
    if _needed(inferred) - shapes.keys() and _apply_known_shapes(inferred, shapes):
        return infer_shapes(inferred, label)
    if _needed(inferred) - shapes.keys():
        inferred = _symbolic_infer(inferred, label)
        shapes = _shape_map(inferred)
    return inferred, shapes


def _apply_known_shapes(proto: onnx.ModelProto, shapes: dict) -> bool:
    """Shape the outputs of ops only their registry entry knows; True if any was added.

    onnx may already have typed such an output with an unknown dimension (NonMaxSuppression's
    int64 [?, 3]): that entry is replaced, keeping its type, as the first one is what onnx reads
    when it infers the consumers (Gather of the selected indices) again."""
    added = False
    infos = proto.graph.value_info
    for node in proto.graph.node:
        rule = ops.output_shape_rule(node.op_type, node.domain)
        if rule is None or node.output[0] in shapes or node.input[0] not in shapes:
            continue
        a_shape, dtype = shapes[node.input[0]]
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        elem = next(k for k, v in _ONNX_DTYPES.items() if v == dtype)
        for i in reversed(range(len(infos))):
            if infos[i].name == node.output[0]:
                elem = infos[i].type.tensor_type.elem_type or elem
                del infos[i]
        infos.append(
            onnx.helper.make_tensor_value_info(node.output[0], elem, list(rule(a_shape, attrs)))
        )
        added = True
    return added


# Constant attribute -> (numpy dtype, scalar?) of the equivalent ``value`` tensor
_CONSTANT_FORMS = {
    "value_int": (np.int64, True),
    "value_ints": (np.int64, False),
    "value_float": (np.float32, True),
    "value_floats": (np.float32, False),
}


def _constants_as_tensors(proto: onnx.ModelProto) -> None:
    """Rewrite Constant(value_ints=...) and friends as Constant(value=tensor), in place: same
    semantics, and ORT's symbolic inference reads only the ``value`` form (it crashes with
    "'NoneType' object has no attribute 'HasField'" on the others, which exporters emit)."""
    for node in proto.graph.node:
        if node.op_type != "Constant" or node.attribute[0].name not in _CONSTANT_FORMS:
            continue
        dtype, scalar = _CONSTANT_FORMS[node.attribute[0].name]
        value = np.asarray(onnx.helper.get_attribute_value(node.attribute[0]), dtype=dtype)
        tensor = onnx.numpy_helper.from_array(value.reshape(()) if scalar else value)
        del node.attribute[:]
        node.attribute.append(onnx.helper.make_attribute("value", tensor))


@cache
def _symbolic_shape_inference() -> type:
    """ORT's SymbolicShapeInference, loaded from its own file: importing it the usual way runs
    ``onnxruntime.tools/__init__.py``, which imports torch whenever it is installed (for PyTorch
    helpers the emulator never uses), and the emulator stays torch-free."""
    origin = importlib.util.find_spec("onnxruntime").origin
    path = Path(origin).parent / "tools" / "symbolic_shape_infer.py"
    spec = importlib.util.spec_from_file_location("orin_emu._ort_symbolic_shape_infer", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.SymbolicShapeInference


def _symbolic_infer(proto: onnx.ModelProto, label: str) -> onnx.ModelProto:
    _constants_as_tensors(proto)
    try:
        out = _symbolic_shape_inference().infer_shapes(proto, auto_merge=True)
    except Exception as exc:  # ORT raises bare Exceptions for unsupported graphs
        raise EmuError(f"symbolic shape inference failed on {label}: {exc}") from None
    return out if out is not None else proto


# ---------------------------------------------------------------- tracing
def trace_onnx(
    model: str | Path | onnx.ModelProto,
    dims: dict[str, int] | None = None,
    *,
    segment: str = "",
    strict_ops: bool = False,
) -> list[OpNode]:
    """Per-node cost trace of a graph with its symbolic dims bound to ``dims``; ops without a
    cost function are priced by ``ops.fallback`` (``strict_ops``: a one-line EmuError)."""
    proto, label, weights = load_model(model)
    if strict_ops:
        _check_priceable(proto, weights)
    bind_dims(proto, dict(dims or {}), label)
    try:
        inferred, shapes = infer_shapes(_fold_constants(proto), label)
    except EmuError:  # an op no one knows stops inference: say so rather than what failed
        custom = [(n, op) for n, op in unpriced_nodes(proto, weights) if "::" in op]
        if custom:
            raise _unshaped(label, *custom[0]) from None
        raise
    inits = {i.name for i in inferred.graph.initializer}
    const, folded = constant_tensors(inferred, weights | inits)
    meta = {p.key: p.value for p in proto.metadata_props}
    default_segment = meta.get(SEGMENT_KEY, segment)
    needed = _needed(inferred)
    nodes = [
        _trace_node(node, idx, shapes, const, folded, needed, default_segment, label)
        for idx, node in enumerate(inferred.graph.node)
    ]
    return _name_weights_by_origin(nodes)


def _name_weights_by_origin(nodes: list[OpNode]) -> list[OpNode]:
    """A GEMM reads ``Transpose(q_proj.weight)`` folded at build time: call that constant by
    the parameter's name, so precision rules can see it and weights count once by name."""
    origin: dict[str, str] = {}
    out = []
    for node in nodes:
        if node.kind == "view":
            src = node.inputs[0] if node.inputs else None
            if src is not None and src.is_weight and node.op_type in SAME_DATA_OPS:
                origin[node.outputs[0].name] = origin.get(src.name, src.name)
            out.append(node)
            continue
        if any(t.name in origin for t in node.inputs):
            ins = tuple(
                dataclasses.replace(t, name=origin[t.name]) if t.name in origin else t
                for t in node.inputs
            )
            node = dataclasses.replace(node, inputs=ins)
        out.append(node)
    return out


def _tensor(name: str, shapes: dict, const: set[str], node: str, label: str) -> TensorUse:
    if name not in shapes:
        raise EmuError(f"{label}: cannot resolve the shape of tensor '{name}' at node '{node}'")
    shape, dtype = shapes[name]
    return TensorUse(name, shape, dtype, tensor_bytes(shape, dtype), name in const)


def _trace_node(node, idx, shapes, const, folded, needed, segment, label) -> OpNode:
    name = _node_name(node, idx)
    meta = {p.key: p.value for p in node.metadata_props}
    seg = meta.get(SEGMENT_KEY, segment)
    match = _LAYER_RE.search(f"/{node.name}/ {meta.get('namespace', '')}")
    layer = int(match.group(1)) if match else None
    if name in folded:
        ins = tuple(_tensor(i, shapes, const, name, label) for i in node.input if i in shapes)
        outs = tuple(_tensor(o, shapes, const, name, label) for o in node.output if o in shapes)
        return OpNode(name, node.op_type, node.domain, "view", 0.0, ins, outs, "fp16", seg, layer)
    if not ops.is_priced(node.op_type, node.domain) and not all(
        o in shapes for o in node.output if o in needed
    ):
        raise _unshaped(label, name, ops.op_label(node.op_type, node.domain))
    ins_opt = tuple(_tensor(i, shapes, const, name, label) if i else None for i in node.input)
    outs = tuple(
        _tensor(o, shapes, const, name, label)
        for o in node.output
        if o and o in needed  # unused optional outputs (e.g. LayerNorm's mean) are not written
    )
    view = ops.NodeView(
        name,
        node.op_type,
        node.domain,
        {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute},
        ins_opt,
        outs,
    )
    cost = ops.lookup(node.op_type, node.domain)(view)
    ins = tuple(
        dataclasses.replace(t, nbytes=cost.reads[k]) if k in cost.reads else t
        for k, t in enumerate(ins_opt)
        if t is not None
    )
    compute = cost.compute_dtype or _compute_dtype(outs or ins)
    return OpNode(
        name,
        node.op_type,
        node.domain,
        cost.kind,
        float(cost.flops),
        ins,
        outs,
        compute,
        seg,
        layer,
        cost.gemm_mnk,
    )


def _unshaped(label: str, node: str, op: str) -> EmuError:
    return EmuError(
        f"{label}: op {op} at node '{node}' has no cost function and no shape inference "
        "knows its outputs; register one with orin_emu.ops.register(..., output_shape=...)"
    )


def _compute_dtype(tensors: tuple[TensorUse, ...]) -> str:
    dtype = tensors[0].dtype if tensors else "float16"
    return "fp16" if dtype in ("float16", "bfloat16") else "fp32"


def stored_weight_bytes(nodes: list[OpNode]) -> int:
    """Bytes the runtime stores for weights: unique constants read by executed (non-view) nodes."""
    seen: dict[str, int] = {}
    for node in nodes:
        if node.kind == "view":
            continue
        for t in node.inputs:
            if t.is_weight:
                seen[t.name] = tensor_bytes(t.shape, t.dtype)
    return sum(seen.values())
