"""The operator registry: (domain, op_type) -> how a node is priced, and the fallback.

A cost function receives a :class:`NodeView` (attributes, fully shaped tensors) and returns a
:class:`Cost`: the kernel family (``kind``) that runs the node, its FLOPs (a multiply-add
counts 2), the pipe that does the math, the (M, N, K) of matrix-like ops and, where an op reads
only part of an input, the bytes it really reads.

Fallback: an op without a cost function is priced as memory bound instead of refused: it reads
every input, writes every output and does 1 FLOP per output element (kind ``fallback``: its own
kernel on the CUDA cores, pointwise consumers may fuse into it as an epilogue, as any opaque
kernel). Callers count such nodes (``is_priced``; ``onnx_trace.unpriced_nodes``), and
``--strict-ops`` refuses them with ``unpriced_error``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from orin_emu.errors import EmuError
from orin_emu.ir import TensorUse

MS = "com.microsoft"
FALLBACK_KIND = "fallback"


@dataclass(frozen=True)
class NodeView:
    """What a cost function sees of an ONNX node: attributes and fully shaped tensors."""

    name: str
    op_type: str
    domain: str
    attrs: dict[str, Any]
    inputs: tuple[TensorUse | None, ...]  # None for an omitted optional input
    outputs: tuple[TensorUse, ...]

    def inp(self, i: int) -> TensorUse | None:
        return self.inputs[i] if i < len(self.inputs) else None

    def out(self, i: int = 0) -> TensorUse | None:
        return self.outputs[i] if i < len(self.outputs) else None


@dataclass(frozen=True)
class Cost:
    kind: str
    flops: float = 0.0
    compute_dtype: str | None = None  # None: derived from the float dtype of the tensors
    gemm_mnk: tuple[int, int, int] | None = None
    reads: dict[int, int] = field(default_factory=dict)  # input index -> bytes really read


CostFn = Callable[[NodeView], Cost]
ShapeFn = Callable[[tuple[int, ...], dict[str, Any]], tuple[int, ...]]


@dataclass(frozen=True)
class OpCost:
    """How one operator is priced: its cost function, and its output shape from the first
    input's shape and the attributes where neither onnx nor ORT's symbolic inference knows it."""

    cost: CostFn
    output_shape: ShapeFn | None = None


REGISTRY: dict[tuple[str, str], OpCost] = {}


def register(
    *op_types: str, domains: Sequence[str] = ("",), output_shape: ShapeFn | None = None
) -> Callable[[CostFn], CostFn]:
    """Decorator: price ``op_types`` (in each of ``domains``) with the decorated function."""

    def deco(fn: CostFn) -> CostFn:
        for domain in domains:
            for op in op_types:
                REGISTRY[(normalize_domain(domain), op)] = OpCost(fn, output_shape)
        return fn

    return deco


def normalize_domain(domain: str) -> str:
    return "" if domain in ("", "ai.onnx") else domain


def op_label(op_type: str, domain: str) -> str:
    """``MaxPool``, or ``com.microsoft::Foo`` outside the standard domain."""
    return f"{domain}::{op_type}" if normalize_domain(domain) else op_type


def is_priced(op_type: str, domain: str) -> bool:
    """Whether the op has a cost function (else the fallback prices it)."""
    return (normalize_domain(domain), op_type) in REGISTRY


def unpriced_error(op: str, node_name: str) -> EmuError:
    """The one-line refusal of an op (``op_label``) without a cost function."""
    return EmuError(
        f"cannot price op {op} at node '{node_name}': "
        "no cost function for it (--strict-ops refuses the memory-bound fallback)"
    )


def lookup(op_type: str, domain: str) -> CostFn:
    """The op's cost function, else the memory-bound ``fallback``."""
    entry = REGISTRY.get((normalize_domain(domain), op_type))
    return entry.cost if entry is not None else fallback


def fallback(node: NodeView) -> Cost:
    """Memory bound: every input read, every output written, 1 FLOP per output element."""
    return Cost(FALLBACK_KIND, float(sum(numel(t) for t in node.outputs)))


def output_shape_rule(op_type: str, domain: str) -> ShapeFn | None:
    """The registered output-shape rule of an op (None: shape inference knows it)."""
    entry = REGISTRY.get((normalize_domain(domain), op_type))
    return entry.output_shape if entry is not None else None


def numel(t: TensorUse | None) -> int:
    return math.prod(t.shape) if t is not None else 0


def need(node: NodeView, t: TensorUse | None, what: str) -> TensorUse:
    if t is None:
        raise EmuError(f"node '{node.name}' ({node.op_type}) has no {what}")
    return t


def attr_str(node: NodeView, name: str, default: str) -> str:
    """A string attribute (onnx returns bytes)."""
    value = node.attrs.get(name, default)
    return value.decode() if isinstance(value, bytes) else str(value)
