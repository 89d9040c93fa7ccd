"""Pricing: the kernels of a plan's passes, and each chunk as enqueue units with their costs.

``PassKernels`` asks the model for each pass's kernels (interpolating long decodes between the
KV-length ends); ``ChunkPricer`` prices a chunk on a GPU clock and DRAM share as ``Units``: what
the CPU enqueues (one unit per segment for runtimes that enqueue whole segments, one per op for
eager) and the GPU time and dynamic energy of the kernels each unit holds. ``Units.finish_s`` is
the exact drain time of the CPU-enqueues-ahead / GPU-drains-in-order pipeline (see ``sim``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from orin_emu.formats import WeightFormat
from orin_emu.hardware import KernelTable
from orin_emu.ir import Kernel
from orin_emu.manifest import SimModel
from orin_emu.profile import PowerMode, Profile
from orin_emu.runtime import Runtime, cpu_scale
from orin_emu.workload import Chunk, Pass, StepPlan

INTERPOLATE_PASTS = 4  # more distinct KV lengths than this: interpolate kernels between the ends


@dataclass(frozen=True)
class Units:
    """A chunk as the pipeline sees it: enqueue units (CPU) and the kernels they hold (GPU)."""

    host_s: float  # CPU work before the first enqueue (at s = 1)
    cpu_s: np.ndarray  # [units] CPU time to enqueue each unit (at s = 1)
    gpu_s: np.ndarray  # [units] GPU time of each unit
    kernel_unit: np.ndarray  # [kernels] unit index of each launched kernel
    kernel_s: np.ndarray  # [kernels] GPU time of each launched kernel
    kernel_names: tuple[str, ...]  # readable labels (``kernel_labels``), not ONNX node names
    kernel_nodes: tuple[str, ...]  # the ONNX node each kernel is anchored at
    kernel_kinds: tuple[str, ...]
    kernel_flops: tuple[float, ...]
    kernel_bytes: tuple[float, ...]  # DRAM bytes after L2 reuse
    kernel_bounds: tuple[str, ...]  # "compute" | "memory": the larger leg of the roofline
    kernel_segments: tuple[str, ...]
    kernel_layers: tuple[int | None, ...]
    unit_labels: tuple[str, ...]  # what each enqueue is, for traces
    energy_j: float  # GPU dynamic energy of the chunk
    flops: float

    def finish_s(self, slowdown: float) -> float:
        """GPU drain time after the chunk starts: max_k (s * C_k + sum_{j>=k} G_j)."""
        enqueued = slowdown * (self.host_s + np.cumsum(self.cpu_s))
        tail = np.cumsum(self.gpu_s[::-1])[::-1]
        return float(np.max(enqueued + tail)) if len(tail) else slowdown * self.host_s


def _lerp_kernels(lo: list[Kernel], hi: list[Kernel], w: float) -> list[Kernel]:
    """Kernels between two KV lengths: costs are affine in ``past`` for a fixed graph."""

    def mix(a: float, b: float) -> float:
        return a + w * (b - a)

    out = []
    for a, b in zip(lo, hi, strict=True):
        mnk = a.gemm_mnk
        if a.gemm_mnk and b.gemm_mnk:
            mnk = tuple(round(mix(x, y)) for x, y in zip(a.gemm_mnk, b.gemm_mnk, strict=True))
        out.append(
            replace(
                a,
                flops=mix(a.flops, b.flops),
                bytes_read=mix(a.bytes_read, b.bytes_read),
                bytes_written=mix(a.bytes_written, b.bytes_written),
                weight_bytes=mix(a.weight_bytes, b.weight_bytes),
                gemm_mnk=mnk,
            )
        )
    return out


def kernel_labels(kernels: list[Kernel], segment: str, layer: int | None) -> list[str]:
    """Readable kernel names for traces and tables: kind, its ordinal among the pass's kernels
    of that kind, segment and layer (``gemm#2 decoder L3``), instead of ONNX node names."""
    seen: dict[str, int] = {}
    out = []
    for k in kernels:
        seen[k.kind] = seen.get(k.kind, 0) + 1
        at = layer if layer is not None else k.layer
        where = k.segment or segment
        out.append(f"{k.kind}#{seen[k.kind]} {where}" + ("" if at is None else f" L{at}"))
    return out


@dataclass(frozen=True)
class PricedPass:
    """One pass's kernels priced at one clock and DRAM share, with their roofline legs."""

    kernels: list[Kernel]
    labels: list[str]
    launched: np.ndarray  # [kernels] bool: "view" kernels are free and never launched
    time_s: np.ndarray  # [kernels] GPU time, runtime gap included (0 for views)
    energy_j: np.ndarray
    dram_bytes: np.ndarray  # after L2 reuse
    compute_bound: np.ndarray  # [kernels] bool: compute leg >= memory leg

    @property
    def bounds(self) -> list[str]:
        return ["compute" if c else "memory" for c in self.compute_bound.tolist()]


class PassKernels:
    """The kernels of every pass a plan runs, from the model (which caches them); a long decode's
    passes between the KV-length ends are interpolated (costs are affine in ``past``)."""

    def __init__(
        self,
        model: SimModel,
        plan: StepPlan,
        runtime: Runtime,
        precision: WeightFormat | None,
        nf4_kernel: str,
    ):
        self.model, self.runtime, self.precision, self.nf4_kernel = (
            model, runtime, precision, nf4_kernel,
        )  # fmt: skip
        self._kernels: dict[tuple[str, int, int], list[Kernel]] = {}
        pasts: dict[tuple[str, int], set[int]] = {}
        for chunk in plan.chunks:
            for p in chunk.passes:
                pasts.setdefault((p.segment, p.seq), set()).add(p.past)
        self._past_range = {
            k: (min(v), max(v)) for k, v in pasts.items() if len(v) > INTERPOLATE_PASTS
        }

    def _exact(self, segment: str, seq: int, past: int) -> list[Kernel]:
        key = (segment, seq, past)
        if key not in self._kernels:
            self._kernels[key] = self.model.kernels(
                segment,
                seq=seq,
                past=past,
                runtime=self.runtime,
                precision=self.precision,
                nf4_kernel=self.nf4_kernel,
            )
        return self._kernels[key]

    def __call__(self, p: Pass) -> list[Kernel]:
        """The kernels of one pass (interpolated between the KV ends for long decodes)."""
        span = self._past_range.get((p.segment, p.seq))
        if span is None or p.past in span:
            return self._exact(p.segment, p.seq, p.past)
        lo, hi = self._exact(p.segment, p.seq, span[0]), self._exact(p.segment, p.seq, span[1])
        if [k.name for k in lo] != [k.name for k in hi]:  # graph changed shape: price exactly
            return self._exact(p.segment, p.seq, p.past)
        return _lerp_kernels(lo, hi, (p.past - span[0]) / (span[1] - span[0]))


class ChunkPricer:
    """Chunk costs per (GPU clock, DRAM share) from the passes' kernel tables, all cached."""

    def __init__(self, kernels: PassKernels, plan: StepPlan, profile: Profile, mode: PowerMode):
        self.kernels, self.plan, self.profile, self.mode = kernels, plan, profile, mode
        self.runtime = kernels.runtime
        self.cpu_scale = cpu_scale(mode)
        self._tables: dict[tuple[str, int, int], tuple[KernelTable, np.ndarray]] = {}
        self._priced: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._units: dict[tuple, Units] = {}

    def _table(self, p: Pass) -> tuple[KernelTable, np.ndarray]:
        key = (p.segment, p.seq, p.past)
        if key not in self._tables:
            ks = self.kernels(p)
            launched = np.fromiter((k.kind != "view" for k in ks), dtype=bool, count=len(ks))
            self._tables[key] = (KernelTable(ks), launched)
        return self._tables[key]

    def _price(self, p: Pass, clock: float, share: float) -> tuple[np.ndarray, np.ndarray]:
        key = (p.segment, p.seq, p.past, clock, share)
        if key not in self._priced:
            table, launched = self._table(p)
            times = table.times_s(self.profile, self.mode, clock, share)
            launch, _, _ = table.components_s(self.profile, self.mode, clock, share)
            times = times + self.runtime.launch_delta_s(launch, launched, clock)  # graph replay
            energy = table.energy_j(self.profile, self.mode, clock, times)
            gap_s = self.runtime.gpu_gap_cycles / (clock * 1e6)  # GPU-side: cycles at the clock
            times = np.where(launched, times + gap_s, 0.0)
            self._priced[key] = (times, np.where(launched, energy, 0.0))
        return self._priced[key]

    def priced(self, p: Pass, clock: float, share: float = 1.0) -> PricedPass:
        """Pass ``p`` kernel by kernel (the breakdown table and the trace read this)."""
        table, launched = self._table(p)
        times, joules = self._price(p, clock, share)
        _, compute, memory = table.components_s(self.profile, self.mode, clock, share)
        ks = self.kernels(p)
        return PricedPass(
            ks,
            kernel_labels(ks, p.segment, p.layer),
            launched,
            times,
            joules,
            table.dram_bytes(self.profile, self.mode),
            compute >= memory,
        )

    def units(self, index: int, clock: float, share: float) -> Units:
        """Enqueue units of chunk ``index``: one per segment pass, or one per op (eager)."""
        key = (index, clock, share)
        if key not in self._units:
            self._units[key] = self._build(self.plan.chunks[index], clock, share)
        return self._units[key]

    def _build(self, chunk: Chunk, clock: float, share: float) -> Units:
        rt, scale = self.runtime, self.cpu_scale * 1e-6
        cpu, gpu, k_unit, k_time = [], [], [], []
        per_kernel: dict[str, list] = {k: [] for k in _KERNEL_FIELDS}
        labels: list[str] = []
        energy = flops = 0.0
        for p in chunk.passes:
            pp = self.priced(p, clock, share)
            launched, times, ks = pp.launched, pp.time_s, pp.kernels
            energy += float(pp.energy_j.sum())
            flops += float(self._table(p)[0].total_flops)
            if rt.whole_segment:
                per_op = [rt.unit_cpu_us(int(launched.sum()))]
                per_gpu = [float(times.sum())]
                owner = np.zeros(len(ks), dtype=np.int64)
            else:  # eager: every op is dispatched; only real kernels are launched
                per_op = list(rt.dispatch_us + rt.launch_us * launched)
                per_gpu = list(times)
                owner = np.arange(len(ks))
            base = len(cpu)
            where = p.segment if p.layer is None else f"{p.segment} L{p.layer}"
            labels += [f"enqueue {x}" for x in ([where] if rt.whole_segment else pp.labels)]
            cpu += [c * scale for c in per_op]
            gpu += per_gpu
            bounds = pp.bounds
            for i in np.flatnonzero(launched):
                k_unit.append(base + owner[i])
                k_time.append(times[i])
                k = ks[i]
                layer = p.layer if p.layer is not None else k.layer
                row = (pp.labels[i], k.name, k.kind, float(k.flops), float(pp.dram_bytes[i]),
                       bounds[i], p.segment, layer)  # fmt: skip
                for name, value in zip(_KERNEL_FIELDS, row, strict=True):
                    per_kernel[name].append(value)
        return Units(
            chunk.host_us * scale,
            np.asarray(cpu, dtype=np.float64),
            np.asarray(gpu, dtype=np.float64),
            np.asarray(k_unit, dtype=np.int64),
            np.asarray(k_time, dtype=np.float64),
            **{f"kernel_{name}": tuple(v) for name, v in per_kernel.items()},
            unit_labels=tuple(labels),
            energy_j=energy,
            flops=flops,
        )


# Units' per-kernel columns, in the order _build fills them
_KERNEL_FIELDS = ("names", "nodes", "kinds", "flops", "bytes", "bounds", "segments", "layers")
