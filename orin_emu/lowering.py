"""Trace -> kernels: weight re-pricing per precision, and fusion that models each runtime.

``reprice_weights`` turns the plain MatMul/Gemm/Conv weights of a trace into a stored format
(a graph that already holds quantized operators is priced as it is). ``lower`` groups nodes into
the kernels a runtime launches:

* every fusing runtime (``Runtime.fuses``): pointwise epilogues (bias, activation, residual
  add, quantize, layout copies) fuse into their producer, pointwise+reduction chains
  (decomposed RMSNorm/softmax) into one kernel, QK^T-softmax-PV into one fused attention
  kernel, DequantizeLinear folds into the INT8 GEMM/conv that reads it, an inference
  BatchNormalization right after a conv/GEMM folds into its weights at build time (no cost), a
  KV Concat onto a graph input appends in place; views are free. ``mlc`` (TVM's operator
  fusion) stops here, with 4-bit dequantize always inside the GEMM.
* ``Runtime.engine_fusions`` (TensorRT's builder) adds the fusions whose producer output is
  also read elsewhere: a pointwise epilogue with fan-out (SiLU ``x * sigmoid(x)``, erf-GELU)
  fuses into the GEMM/conv with the whole pointwise subgraph; a QuantizeLinear (explicit, or
  the one implicit INT8, ``--precision w8a8``, puts before each GEMM/conv) becomes an extra INT8
  output of its producer's epilogue even when the FP16 value is read on (a residual); and a
  DequantizeLinear folds into every reader that is a GEMM/conv, pointwise, a reduction or a view
  (the reader reads INT8; any other activation DequantizeLinear is a pointwise epilogue), so a
  QDQ graph lowers to INT8 kernels with no standalone Q/DQ kernel.
* ``torch-eager``: no fusion, every non-view node is one kernel.

NF4 (bitsandbytes, ``nf4_kernel="bnb"``): one token (M == 1) runs the fused 4-bit GEMV on the
packed weight; more tokens dequantize to an FP16 copy (read 0.5 B/param + absmax, write
2 B/param) and run an FP16 GEMM on it (read 2 B/param). ``nf4_kernel="fused"`` models a runtime
that dequantizes inside the GEMM. Bytes after fusion: tensors between fused nodes never touch
DRAM; a kernel reads its external inputs once and writes what others (or the caller) read.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from orin_emu.formats import WeightFormat, quantized_ops
from orin_emu.ir import Kernel, OpNode, TensorUse
from orin_emu.runtime import Runtime

ANCHORS = {"gemm", "conv", "attention"}
REDUCTIONS = {"reduce", "norm", "softmax"}
POINTWISE = {"elementwise", "quant", "copy"}
WEIGHT_FOLDED = {"BatchNormalization"}  # per-channel affine folded into a producer's weights
# kernels of their own (nothing fuses into a producer through them; pointwise consumers fuse
# into them as an epilogue under tensorrt/mlc): pooling, depthwise stencils, resampling,
# gathers, sort/select, FFTs, standalone dequantize, and ops priced by ops.fallback
STANDALONE = {"pool", "stencil", "resample", "gather", "select", "fft", "dequant", "fallback"}
KINDS = ANCHORS | REDUCTIONS | POINTWISE | STANDALONE | {"view"}  # every kind lowering knows
# fused attention reads Q/K/V in any layout and slice of a packed QKV, and GQA heads natively
LAYOUT_OPS = {"Transpose", "Expand", "Gather", "Slice"}
LAUNCH_CLASS = {"gemm": "gemm", "conv": "gemm", "attention": "attention"}  # else "default"
_FLOAT = {"float32", "float64", "bfloat16", "float16"}


# ---------------------------------------------------------------- precision
def _fp16(t: TensorUse) -> TensorUse:
    if t.dtype not in _FLOAT or t.dtype == "float16":
        return t
    return dataclasses.replace(t, dtype="float16", nbytes=math.ceil(t.nbytes * 2 / _size(t)))


def _size(t: TensorUse) -> float:
    return {"float64": 8.0, "float32": 4.0, "bfloat16": 2.0}[t.dtype]


def reprice_weights(
    nodes: Sequence[OpNode], fmt: WeightFormat, *, double_quant: bool = True
) -> list[OpNode]:
    """Store every plain GEMM/Conv weight in ``fmt``; activations become FP16.

    4-bit formats apply to MatMul/Gemm weights only (bitsandbytes and weight-only 4-bit kernels
    handle linear layers; a conv patch embedding stays FP16, INT8 formats cover convs too).
    w8a8 also quantizes each GEMM's activation input once (a ``quant`` node the fused runtimes
    fold into the producer). A trace that already holds quantized operators keeps its weights.
    """
    stored_ops = quantized_ops()
    prequantized = any(n.op_type in stored_ops for n in nodes)
    nodes = [_to_fp16(n, weights=not prequantized) for n in nodes]
    if prequantized or not fmt.quantized:
        return nodes
    out: list[OpNode] = []
    quantized: dict[str, TensorUse] = {}
    for node in nodes:
        w = _plain_weight(node)
        if w is None or (node.kind == "conv" and not fmt.covers_conv):
            out.append(node)
            continue
        _, n, k = node.gemm_mnk
        stored = fmt.stored(w, n, k, double_quant)
        ins = [t for t in node.inputs if t.name != w.name]
        compute = node.compute_dtype
        if fmt.int8_activations:
            x = ins[0]
            if x.name not in quantized:
                quantized[x.name] = _quantize_node(x, node, out)
            ins[0], compute = quantized[x.name], "int8"
        out.append(
            dataclasses.replace(node, inputs=(ins[0], *stored, *ins[1:]), compute_dtype=compute)
        )
    return out


def _to_fp16(node: OpNode, weights: bool) -> OpNode:
    """FP16 activations (the emulated GPU's datapath); weights too unless already quantized."""

    def conv(t: TensorUse) -> TensorUse:
        return _fp16(t) if weights or not t.is_weight else t

    return dataclasses.replace(
        node,
        inputs=tuple(conv(t) for t in node.inputs),
        outputs=tuple(conv(t) for t in node.outputs),
        compute_dtype="fp16" if node.compute_dtype == "fp32" else node.compute_dtype,
    )


def _plain_weight(node: OpNode) -> TensorUse | None:
    """The weight operand of a MatMul/Gemm/Conv node (B or W), if it is a float weight.

    LoRA adapters (peft's ``lora_A``/``lora_B`` names) stay FP16, as QLoRA keeps them."""
    if node.kind not in ("gemm", "conv") or node.gemm_mnk is None or len(node.inputs) < 2:
        return None
    w = node.inputs[1]
    plain = w.is_weight and w.dtype in _FLOAT and len(w.shape) >= 2
    return w if plain and "lora_" not in w.name else None


def _quantize_node(x: TensorUse, consumer: OpNode, out: list[OpNode]) -> TensorUse:
    q = TensorUse(f"{x.name}.q", x.shape, "int8", math.prod(x.shape))
    out.append(
        OpNode(
            f"{x.name}.quantize",
            "QuantizeLinear",
            "",
            "quant",
            2.0 * math.prod(x.shape),
            (x,),
            (q,),
            "fp32",
            consumer.segment,
            consumer.layer,
        )
    )
    return q


# ---------------------------------------------------------------- lowering
@dataclass
class _Unit:
    """A node (or a strategy-expanded part of one) as the fusion pass sees it."""

    node: OpNode
    index: int
    group: int = -1
    consumers: set[int] = field(default_factory=set)


def lower(nodes: Sequence[OpNode], runtime: Runtime, nf4_kernel: str = "bnb") -> list[Kernel]:
    """Kernels ``runtime`` launches for the trace, in execution order (views are dropped)."""
    fused, split_nf4 = runtime.fuses, runtime.splits_nf4(nf4_kernel)
    engine = fused and runtime.engine_fusions
    units = _units(nodes, fused, split_nf4, engine)
    producers = {t.name: u.index for u in units for t in u.node.outputs}
    for u in units:
        for t in u.node.inputs:
            if t.name in producers:
                units[producers[t.name]].consumers.add(u.index)
    groups = _fuse(units, producers, engine) if fused else [[u.index] for u in units]
    return [_kernel([units[i] for i in g], producers, fused) for g in groups]


def _units(nodes: Sequence[OpNode], fused: bool, split_nf4: bool, engine: bool) -> list[_Unit]:
    alias: dict[str, str] = {}
    dq_inputs: dict[str, tuple[TensorUse, ...]] = {}
    out: list[OpNode] = []
    reader_kinds: dict[str, list[str]] = {}
    producer_kind = {t.name: n.kind for n in nodes for t in n.outputs}
    for node in nodes:
        for t in node.inputs:
            reader_kinds.setdefault(t.name, []).append(node.kind)
    dq_readers = {"gemm", "conv"} | (POINTWISE | REDUCTIONS | {"view"} if engine else set())
    for node in nodes:
        node = _rename(node, alias)
        if node.kind == "view" or _noop_cast(node) or (fused and _folds(node, producer_kind,
                                                                        reader_kinds)):  # fmt: skip
            if node.inputs and node.outputs and not node.inputs[0].is_weight:
                alias[node.outputs[0].name] = node.inputs[0].name
            continue
        readers = set(reader_kinds.get(node.outputs[0].name, ())) if node.outputs else set()
        if fused and node.op_type == "DequantizeLinear" and readers and readers <= dq_readers:
            dq_inputs[node.outputs[0].name] = node.inputs  # its readers read the INT8 tensor
            continue
        if engine and node.kind == "dequant" and not node.inputs[0].is_weight:
            node = dataclasses.replace(node, kind="elementwise")  # e.g. a graph output's DQ
        if fused and any(t.name in dq_inputs for t in node.inputs):
            node = _fold_dequant(node, dq_inputs)
        out.extend(_nf4_split(node) if split_nf4 and _is_nf4(node) else (node,))
    return [_Unit(n, i) for i, n in enumerate(out)]


def _folds(node: OpNode, producer_kind: dict[str, str], readers: dict[str, list[str]]) -> bool:
    """An inference BatchNormalization on the sole output use of a conv (depthwise too) or GEMM:
    the builder scales that op's weights and bias by it once, so it runs as nothing (the
    weights keep their size)."""
    if node.op_type not in WEIGHT_FOLDED or not node.inputs:
        return False
    x = node.inputs[0].name
    return producer_kind.get(x) in ("conv", "stencil", "gemm") and len(readers.get(x, ())) == 1


def _noop_cast(node: OpNode) -> bool:
    """A Cast to the dtype it already has (an FP32 island after re-pricing to FP16) is a view."""
    return (
        node.op_type in ("Cast", "CastLike")
        and bool(node.inputs)
        and bool(node.outputs)
        and node.inputs[0].dtype == node.outputs[0].dtype
    )


def _rename(node: OpNode, alias: dict[str, str]) -> OpNode:
    if not any(t.name in alias for t in node.inputs):
        return node
    ins = tuple(
        dataclasses.replace(t, name=alias[t.name]) if t.name in alias else t for t in node.inputs
    )
    return dataclasses.replace(node, inputs=ins)


def _fold_dequant(node: OpNode, dq_inputs: dict[str, tuple[TensorUse, ...]]) -> OpNode:
    """The GEMM reads the quantized tensors themselves; INT8 math when both operands are."""
    ins: list[TensorUse] = []
    for t in node.inputs:
        ins.extend(dq_inputs.get(t.name, (t,)))
    both = node.kind in ("gemm", "conv") and all(t.name in dq_inputs for t in node.inputs[:2])
    return dataclasses.replace(
        node, inputs=tuple(ins), compute_dtype="int8" if both else node.compute_dtype
    )


def _is_nf4(node: OpNode) -> bool:
    return node.kind == "gemm" and (
        node.op_type == "MatMulBnb4" or any(t.dtype == "nf4" for t in node.inputs)
    )


def _nf4_split(node: OpNode) -> tuple[OpNode, ...]:
    """bitsandbytes for M > 1: dequantize to FP16, then an FP16 GEMM (M == 1: fused GEMV)."""
    m, n, k = node.gemm_mnk
    if m <= 1:
        return (node,)
    stored = _nf4_tensors(node)
    packed = stored[0]
    fp16 = TensorUse(f"{packed.name}.fp16", (n, k), "float16", 2 * n * k, False)
    dequant = OpNode(
        f"{node.name}.dequantize",
        "dequantize_4bit",
        "bitsandbytes",
        "dequant",
        2.0 * n * k,
        stored,
        (fp16,),
        "fp16",
        node.segment,
        node.layer,
    )
    rest = tuple(t for t in node.inputs if t not in stored)  # activation (+ bias)
    gemm = dataclasses.replace(
        node, inputs=(rest[0], dataclasses.replace(fp16, is_weight=True), *rest[1:])
    )
    return dequant, gemm


def _nf4_tensors(node: OpNode) -> tuple[TensorUse, ...]:
    """Packed codes first, then their absmax (MatMulBnb4's B and absmax, or a re-priced set)."""
    if node.op_type == "MatMulBnb4":
        return node.inputs[1:3]
    suffixes = (".absmax", ".absmax2")
    return tuple(t for t in node.inputs if t.dtype == "nf4" or t.name.endswith(suffixes))


# ---- fusion
def _fuse(units: list[_Unit], producers: dict[str, int], engine: bool) -> list[list[int]]:
    members: dict[int, list[int]] = {}
    for group in _attention_groups(units, producers):
        _assign(units, members, group)
    for u in units:
        if u.group >= 0:
            continue
        merge = _mergeable(u, units, members, producers, engine)
        _assign(units, members, [i for g in merge for i in members.pop(g)] + [u.index])
    return sorted((sorted(g) for g in members.values()), key=max)


def _assign(units: list[_Unit], members: dict[int, list[int]], group: list[int]) -> None:
    gid = min(group)
    members[gid] = group
    for i in group:
        units[i].group = gid


def _role(units: list[_Unit], group: list[int]) -> str:
    kinds = {units[i].node.kind for i in group}
    if kinds & ANCHORS:
        return "anchor"
    if kinds & REDUCTIONS:
        return "reduce"
    return "pointwise" if kinds <= POINTWISE else "opaque"


def _mergeable(u: _Unit, units, members, producers, engine: bool) -> list[int]:
    """Producer groups ``u`` fuses into: together they must feed nothing but their own members
    and ``u`` (each on its own unless ``engine``: then a fan-out inside the merged set is fine,
    and a quantize joins its producer as an extra output whatever else reads the producer)."""
    kind = u.node.kind
    if kind in ANCHORS or not (kind in POINTWISE or kind in REDUCTIONS):
        return []
    groups = {units[producers[t.name]].group for t in u.node.inputs if t.name in producers}
    groups = sorted(g for g in groups if g >= 0)
    if engine and kind == "quant" and len(groups) == 1:
        return groups

    def closed(gs: list[int]) -> list[int]:
        return _closed(gs, u, units, members) if engine else [
            g for g in gs if _closed([g], u, units, members)
        ]  # fmt: skip

    candidates = closed(groups)
    roles = {g: _role(units, members[g]) for g in candidates}
    if kind in REDUCTIONS:  # prologue: pointwise or row-reduction chains, never after a GEMM
        return closed([g for g in candidates if roles[g] in ("pointwise", "reduce")])
    anchors = [g for g in candidates if roles[g] in ("anchor", "opaque")]
    if anchors:  # epilogue of the latest producer; other inputs are read by it from DRAM
        keep = max(anchors, key=lambda g: max(members[g]))
        return closed([keep] + [g for g in candidates if roles[g] == "pointwise"])
    return candidates


def _closed(groups: list[int], u: _Unit, units, members) -> list[int]:
    """The largest subset of ``groups`` whose members' consumers all lie in the subset or are
    ``u``: merging it with ``u`` leaves no edge out of and back into the fused kernel."""
    keep = list(groups)
    while True:
        inside = {u.index}.union(*(members[g] for g in keep))
        ok = [g for g in keep if all(c in inside for i in members[g] for c in units[i].consumers)]
        if ok == keep:
            return keep
        keep = ok


def _attention_groups(units: list[_Unit], producers: dict[str, int]) -> list[list[int]]:
    """QK^T -> (scale, mask, cast) -> Softmax -> PV chains, with their Q/K/V layout copies."""
    groups = []
    for s in units:
        if s.node.kind != "softmax":
            continue
        qk = _walk_back(s, units, producers)
        pv = _walk_forward(s, units)
        if qk is None or pv is None:
            continue
        chain = sorted({*qk, *pv, s.index})
        for i in (chain[0], chain[-1]):
            chain += _layout_inputs(units[i], units, producers)
        groups.append(sorted(set(chain)))
    return groups


def _is_act_matmul(u: _Unit) -> bool:
    return u.node.kind == "gemm" and not any(t.is_weight for t in u.node.inputs)


def _walk(s: _Unit, step, hops: int = 6) -> list[int] | None:
    """Units from ``s`` along ``step`` through pointwise ops to an activation x activation
    matmul (QK^T backwards, PV forwards); None when the chain is anything else."""
    path, cur = [], s
    for _ in range(hops):
        nxt = step(cur)
        if nxt is None:
            return None
        path.append(nxt.index)
        if _is_act_matmul(nxt):
            return path
        if nxt.node.kind != "elementwise":
            return None
        cur = nxt
    return None


def _walk_back(s: _Unit, units, producers) -> list[int] | None:
    def step(cur: _Unit) -> _Unit | None:
        """The score tensor: the largest single-use input (a shared mask is just an input)."""
        acts = [t for t in cur.node.inputs if t.name in producers]
        acts = [t for t in acts if len(units[producers[t.name]].consumers) == 1]
        return units[producers[max(acts, key=lambda t: t.nbytes).name]] if acts else None

    return _walk(s, step)


def _walk_forward(s: _Unit, units) -> list[int] | None:
    def step(cur: _Unit) -> _Unit | None:
        return units[next(iter(cur.consumers))] if len(cur.consumers) == 1 else None

    return _walk(s, step)


def _layout_inputs(u: _Unit, units, producers) -> list[int]:
    """Single-use Transpose/Expand copies feeding an attention matmul (read in place)."""
    found = []
    for t in u.node.inputs:
        p = producers.get(t.name)
        while (
            p is not None and units[p].node.op_type in LAYOUT_OPS and len(units[p].consumers) == 1
        ):
            found.append(p)
            src = units[p].node.inputs[0].name
            p = producers.get(src)
    return found


# ---- kernel construction
def _kernel(group: list[_Unit], producers: dict[str, int], fused: bool) -> Kernel:
    inside = {u.index for u in group}
    produced = {t.name for u in group for t in u.node.outputs}
    reads: dict[str, TensorUse] = {}
    skip_write = 0
    for u in group:
        for t in u.node.inputs:
            if t.name not in produced and t.name not in reads:
                reads[t.name] = t
        if fused and u.node.op_type == "Concat":
            skip_write += _append_in_place(u.node, producers, reads)
    writes = [
        t for u in group for t in u.node.outputs if not u.consumers or not u.consumers <= inside
    ]
    anchor = next((u for u in group if u.node.kind in ANCHORS), None)
    lead = anchor or next((u for u in group if u.node.kind in REDUCTIONS), group[0])
    kind = "attention" if len(group) > 1 and _is_attention(group) else lead.node.kind
    ins = tuple(reads.values())
    return Kernel(
        name=lead.node.name,
        kind=kind,
        flops=sum(u.node.flops for u in group),
        bytes_read=float(sum(t.nbytes for t in ins)),
        bytes_written=float(sum(t.nbytes for t in writes) - skip_write),
        weight_bytes=float(sum(t.nbytes for t in ins if t.is_weight)),
        compute_dtype=lead.node.compute_dtype,
        gemm_mnk=None if kind == "attention" else lead.node.gemm_mnk,
        launch_class=LAUNCH_CLASS.get(kind, "default"),
        nodes=tuple(u.node.name for u in group),
        segment=lead.node.segment,
        layer=lead.node.layer,
        outputs=tuple(writes),
        inputs=ins,
    )


def _is_attention(group: list[_Unit]) -> bool:
    kinds = [u.node.kind for u in group]
    return "softmax" in kinds and sum(_is_act_matmul(u) for u in group) == 2


def _append_in_place(concat: OpNode, producers: dict[str, int], reads: dict[str, TensorUse]) -> int:
    """A Concat onto the caller's KV cache (a graph input named past*/cache*) writes only the
    new rows: fused runtimes keep a preallocated cache and append in place."""
    for t in concat.inputs:
        cache = any(word in t.name.lower() for word in ("past", "cache"))
        if cache and t.name not in producers and not t.is_weight and t.name in reads:
            del reads[t.name]
            return t.nbytes
    return 0
