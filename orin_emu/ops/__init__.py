"""Operator registry: (domain, op_type) -> an ``OpCost`` entry giving kind, FLOPs and DRAM reads.

An operator is added by one decorated cost function, here or in the caller's own module
(``@ops.register("MyOp", domains=("my.domain",))``), as ONNX's reference evaluator takes
``new_ops``: nothing else changes. An op that no shape inference knows brings its output shape
too (``output_shape=``). The registry and the memory-bound fallback for ops without a cost
function are in ``base``; the shipped cost functions by family in ``core`` (pointwise, data
movement, reductions, norms, matmuls, attention, QDQ), ``vision`` (convolutions, pooling,
resampling, detection), ``sequence`` (recurrent cells, spectral transforms), ``quantized``
(QLinear*) and ``msft`` (onnxruntime's com.microsoft fused transformer ops).
"""

from orin_emu.ops import core, msft, quantized, sequence, vision  # noqa: F401 (registers ops)
from orin_emu.ops.base import (
    FALLBACK_KIND,
    MS,
    REGISTRY,
    Cost,
    CostFn,
    NodeView,
    OpCost,
    fallback,
    is_priced,
    lookup,
    normalize_domain,
    numel,
    op_label,
    output_shape_rule,
    register,
    unpriced_error,
)

__all__ = [
    "FALLBACK_KIND", "MS", "REGISTRY", "Cost", "CostFn", "NodeView", "OpCost", "fallback",
    "is_priced", "lookup", "normalize_domain", "numel", "op_label", "output_shape_rule",
    "register", "unpriced_error",
]  # fmt: skip
