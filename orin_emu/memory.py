"""Peak memory of a run: weights as stored + live activations + KV cache + runtime reservations.

Orin's DRAM is unified, so everything competes for the same pool: what the OS keeps
(``os_reserved_gb``), the CUDA context and runtime workspace (``cuda_reserved_gb``), the weights
in their stored format (packed 4-bit codes with their scales/absmax, LoRA adapters, exit heads:
the exporter's graphs declare them, ``SegmentedModel.weight_bytes`` counts them), the KV cache
and the activations alive at the worst moment of the kernel order.

Activation liveness: a kernel's output is allocated when it runs and freed after its last reader
in the same segment pass; outputs nobody in the pass reads are the pass's results and stay alive
through the next pass (which consumes them). A decoder pass's ``present_key``/``present_value``
(the exporters' names for the new cache, [B, kv_heads, past + seq, head_dim]) are the KV cache
and counted as such, not as activations.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from orin_emu.formats import WeightFormat, get_format
from orin_emu.ir import Kernel
from orin_emu.manifest import SimModel
from orin_emu.pricing import PassKernels
from orin_emu.profile import Profile
from orin_emu.runtime import Runtime
from orin_emu.workload import StepPlan

GB = 1e9
KV_PREFIX = "present"  # present_key / present_value


@dataclass(frozen=True)
class MemoryReport:
    """Peak memory decomposition in bytes; ``total_bytes`` is their sum."""

    weights_bytes: int
    weights_by_segment: dict[str, int]
    activations_bytes: int
    kv_cache_bytes: int
    runtime_bytes: int  # CUDA context + runtime workspace (profile's cuda_reserved_gb)
    available_bytes: int  # DRAM minus what the OS reserves

    @property
    def total_bytes(self) -> int:
        return (
            self.weights_bytes + self.activations_bytes + self.kv_cache_bytes + self.runtime_bytes
        )

    @property
    def fits(self) -> bool:
        return self.total_bytes <= self.available_bytes

    def no_fit_text(self) -> str:
        return no_fit_text(self.total_bytes / GB, self.available_bytes / GB)

    def to_dict(self) -> dict:
        return {
            "peak_memory_gb": self.total_bytes / GB,
            "weights_gb": self.weights_bytes / GB,
            "activations_gb": self.activations_bytes / GB,
            "kv_cache_gb": self.kv_cache_bytes / GB,
            "runtime_reserved_gb": self.runtime_bytes / GB,
            "available_gb": self.available_bytes / GB,
            "fits": self.fits,
            "weights_by_segment_gb": {k: v / GB for k, v in self.weights_by_segment.items()},
        }


def no_fit_text(needs_gb: float, usable_gb: float) -> str:
    """The one line of a configuration a real module could not load."""
    return f"does not fit: needs {needs_gb:.2f} GB, module has {usable_gb:.2f} GB usable"


def kv_outputs(kernels: Sequence[Kernel]) -> list:
    """The present key/value tensors a decoder pass writes (see the module docstring)."""
    seen: dict[str, object] = {}
    for k in kernels:
        for t in k.outputs:
            if t.name.startswith(KV_PREFIX) and not t.is_weight:
                seen[t.name] = t
    return list(seen.values())


def activation_peak(passes: Sequence[Sequence[Kernel]], kv_passes: Sequence[bool]) -> int:
    """Most activation bytes alive at once over consecutive passes (see module docstring)."""
    peak = carried = 0
    for kernels, is_decoder in zip(passes, kv_passes, strict=True):
        last_read: dict[str, int] = {}
        for i, k in enumerate(kernels):
            for t in k.inputs:
                last_read[t.name] = i
        kv = {t.name for t in kv_outputs(kernels)} if is_decoder else set()
        live, results = carried, 0
        frees: dict[int, int] = {}
        for i, k in enumerate(kernels):
            for t in k.outputs:
                if t.is_weight or t.name in kv:
                    continue
                live += t.nbytes
                if t.name in last_read and last_read[t.name] >= i:
                    frees[last_read[t.name]] = frees.get(last_read[t.name], 0) + t.nbytes
                else:
                    results += t.nbytes
            peak = max(peak, live)
            live -= frees.pop(i, 0)
        carried = results  # this pass's results live through the next pass
    return peak


def peak_memory(
    *,
    weights_by_segment: dict[str, int],
    chunks: Sequence[tuple[Sequence[Sequence[Kernel]], Sequence[bool]]],
    kv_pass: Sequence[Kernel] | None,
    num_kv_layers: int,
    cuda_reserved_gb: float,
    dram_gb: float,
    os_reserved_gb: float,
) -> MemoryReport:
    """Decompose peak memory.

    ``chunks`` holds, per chunk (passes up to a sync), its kernel lists and which are decoder
    passes; between chunks only the KV cache persists, so the worst chunk sets the activations.
    ``kv_pass`` is one decoder pass at the run's longest context.
    """
    kv = sum(t.nbytes for t in kv_outputs(kv_pass)) * num_kv_layers if kv_pass else 0
    activations = max((activation_peak(p, flags) for p, flags in chunks), default=0)
    return MemoryReport(
        weights_bytes=int(sum(weights_by_segment.values())),
        weights_by_segment=dict(weights_by_segment),
        activations_bytes=int(activations),
        kv_cache_bytes=int(kv),
        runtime_bytes=int(cuda_reserved_gb * GB),
        available_bytes=int((dram_gb - os_reserved_gb) * GB),
    )


def _weights_by_instance(
    model: SimModel, plan: StepPlan, precision: WeightFormat | None, runtime: Runtime
) -> dict[str, int]:
    """Stored weight bytes of every segment instance the plan runs (decoder once per layer), in
    the format ``runtime`` stores them.

    Tied weights (``shares_weights_with``: lm_head = the embedding table) are stored once while
    both segments read the table in its stored form. The table is a gather's, and gathers keep
    FP16 under every format (``lowering.reprice_weights`` quantizes GEMM/conv weights only), so
    where the runtime quantizes the head (MLC's q4f16 covers lm_head, ``Runtime.fp16_roles``),
    the head's GEMM reads a quantized copy of its own every token: that copy is counted beside
    the FP16 table. TensorRT and torch-eager keep lm_head FP16: one copy.
    """
    per_segment = model.weight_bytes(precision, runtime=runtime)
    used = {p.segment for chunk in plan.chunks for p in chunk.passes}
    tied = [s for s in model.manifest.segments if s.shares_weights_with in used]
    as_table = model.weight_bytes(get_format("fp16"), runtime=runtime) if tied else {}
    out = {}
    for seg in model.manifest.segments:
        if seg in tied and per_segment[seg.name] == as_table[seg.name]:
            continue  # reads the owner's table as stored: no copy of its own
        if seg.name in used:
            out[seg.name] = int(per_segment.get(seg.name, 0)) * seg.copies
    return out


def plan_memory(
    model: SimModel,
    plan: StepPlan,
    runtime: Runtime,
    precision: WeightFormat | None,
    nf4_kernel: str,
    profile: Profile,
) -> MemoryReport:
    """Peak memory of the plan: weights used, worst chunk's activations, KV at the end.

    It needs the same kernels the simulator prices (``PassKernels``), not a run."""
    kernels = PassKernels(model, plan, runtime, precision, nf4_kernel)
    decoders = {s.name for s in model.manifest.by_role("decoder")}
    chunks, kv_pass = [], None
    for chunk in plan.chunks:
        passes = [kernels(p) for p in chunk.passes]
        chunks.append((passes, [p.segment in decoders for p in chunk.passes]))
        kv_pass = next(
            (ks for p, ks in zip(chunk.passes, passes, strict=True) if p.segment in decoders),
            kv_pass,
        )
    return peak_memory(
        weights_by_segment=_weights_by_instance(model, plan, precision, runtime),
        chunks=chunks,
        kv_pass=kv_pass,
        num_kv_layers=model.manifest.num_layers,
        cuda_reserved_gb=profile.cuda_reserved_gb,
        dram_gb=profile.dram_gb,
        os_reserved_gb=profile.os_reserved_gb,
    )
