"""The emulator's IR: ONNX nodes as costed ops, and the kernels they fuse into.

Data flow: ONNX graph -> ``list[OpNode]`` (one per graph node, with exact FLOPs and bytes per
tensor) -> runtime lowering/fusion -> ``list[Kernel]`` (what the GPU actually launches) -> priced
by the hardware model. Pricing kernels rather than nodes is what nn-Meter taught: a fused
RMSNorm+MatMul epilogue costs one launch and one activation round trip, not two.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# Bytes per element of each stored dtype. Packed sub-byte formats count exactly (0.5 B for 4-bit).
DTYPE_BYTES: dict[str, float] = {
    "float64": 8.0,
    "float32": 4.0,
    "float16": 2.0,
    "bfloat16": 2.0,
    "int64": 8.0,
    "int32": 4.0,
    "int16": 2.0,
    "int8": 1.0,
    "uint8": 1.0,
    "bool": 1.0,
    "int4": 0.5,
    "uint4": 0.5,
    "nf4": 0.5,
}


@dataclass(frozen=True)
class TensorUse:
    """One tensor read or written by an op, with its exact stored size."""

    name: str
    shape: tuple[int, ...]
    dtype: str
    nbytes: int
    is_weight: bool = False  # an initializer (or a declared weight input of a weightless graph)


@dataclass(frozen=True)
class OpNode:
    """One ONNX node with its cost. ``kind`` says which kernel family would execute it."""

    name: str
    op_type: str
    domain: str
    # gemm | attention | softmax | norm | elementwise | gather | conv | (de)quant | reduce | view
    kind: str
    flops: float  # a multiply-add counts 2
    inputs: tuple[TensorUse, ...]
    outputs: tuple[TensorUse, ...]
    compute_dtype: str = "fp16"  # which pipe does the math: fp16 | int8 | fp32
    segment: str = ""  # model segment the node belongs to (e.g. "decoder", "vision")
    layer: int | None = None  # decoder layer index when the graph names it
    gemm_mnk: tuple[int, int, int] | None = None  # (M, N, K) for matmul-like ops

    @property
    def bytes_read(self) -> int:
        return sum(t.nbytes for t in self.inputs)

    @property
    def bytes_written(self) -> int:
        return sum(t.nbytes for t in self.outputs)

    @property
    def weight_bytes(self) -> int:
        return sum(t.nbytes for t in self.inputs if t.is_weight)


@dataclass(frozen=True)
class Kernel:
    """One GPU kernel launch: one or more fused nodes, with the DRAM traffic left after fusion."""

    name: str
    kind: str  # as OpNode.kind of the anchor node; "view" kernels are free and never launched
    flops: float
    bytes_read: float  # DRAM bytes read (weights + activations not kept on chip by fusion)
    bytes_written: float
    weight_bytes: float  # the part of bytes_read that is weights (stored format)
    compute_dtype: str = "fp16"
    gemm_mnk: tuple[int, int, int] | None = None
    launch_class: str = "default"  # gemm | attention | default: selects launch latency
    nodes: tuple[str, ...] = field(default_factory=tuple)  # ONNX node names fused here
    segment: str = ""
    layer: int | None = None
    outputs: tuple[TensorUse, ...] = field(default_factory=tuple)  # for activation liveness
    inputs: tuple[TensorUse, ...] = field(default_factory=tuple)
