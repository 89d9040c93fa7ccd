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

from orin_emu.ir import Kernel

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
