"""Where the time goes inside one step: the kernels of one full-depth step on the roofline.

``step_breakdown`` prices the plan's deepest route (every chunk a step can run) at the run's
top GPU clock (the clock cap, before any thermal throttling), with the whole DRAM bandwidth
(no background load) and without jitter: the step as the pricing model sees it, kernel by
kernel, with the two legs of the roofline that ``hardware.KernelTable`` blends. Shares are of
the step's GPU time; the step's latency adds host work, enqueues and syncs on top.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from orin_emu.hardware import pipe_of
from orin_emu.pricing import ChunkPricer
from orin_emu.profile import COMPUTE_DTYPES
from orin_emu.workload import StepPlan


@dataclass(frozen=True)
class KernelCost:
    """One launched kernel of the step."""

    name: str  # readable: kind#ordinal segment Llayer (``pricing.kernel_labels``)
    node: str  # the ONNX node it is anchored at
    kind: str
    segment: str
    layer: int | None
    pipe: str  # the math pipe it runs on (COMPUTE_DTYPES)
    flops: float
    bytes: float  # DRAM bytes after L2 reuse
    bound: str  # "compute" | "memory": the larger leg of the roofline
    time_s: float
    share: float  # of the step's GPU time

    @property
    def intensity(self) -> float:
        """Arithmetic intensity, FLOPs per DRAM byte (inf for a kernel that moves nothing)."""
        return self.flops / self.bytes if self.bytes > 0 else float("inf")

    def to_dict(self) -> dict:
        out = asdict(self)
        out["intensity"] = self.intensity if self.bytes > 0 else None
        return out


@dataclass(frozen=True)
class LayerCost:
    """The kernels of one (segment, layer) added up; bound by where most of its time goes."""

    segment: str
    layer: int | None
    kernels: int
    flops: float
    bytes: float
    time_s: float
    share: float
    compute_share: float  # fraction of the layer's time in compute-bound kernels

    @property
    def bound(self) -> str:
        return "compute" if self.compute_share > 0.5 else "memory"

    @property
    def intensity(self) -> float:
        return self.flops / self.bytes if self.bytes > 0 else float("inf")

    def to_dict(self) -> dict:
        out = asdict(self)
        out |= {"bound": self.bound, "intensity": self.intensity if self.bytes > 0 else None}
        return out


@dataclass(frozen=True)
class StepBreakdown:
    """The step's kernels in launch order, and the roofs they are judged against."""

    kernels: tuple[KernelCost, ...]
    clock_mhz: float
    peak_flops_per_s: dict[str, float]  # per pipe: SMs online x FLOPs/SM/clock x clock
    dram_bytes_per_s: float  # the mode's peak DRAM bandwidth

    @property
    def gpu_s(self) -> float:
        return sum(k.time_s for k in self.kernels)

    def layers(self) -> list[LayerCost]:
        """Per (segment, layer), in the order the step first reaches them."""
        groups: dict[tuple[str, int | None], list[KernelCost]] = {}
        for k in self.kernels:
            groups.setdefault((k.segment, k.layer), []).append(k)
        out = []
        for (segment, layer), ks in groups.items():
            time = sum(k.time_s for k in ks)
            busy = sum(k.time_s for k in ks if k.bound == "compute")
            out.append(
                LayerCost(
                    segment,
                    layer,
                    len(ks),
                    sum(k.flops for k in ks),
                    sum(k.bytes for k in ks),
                    time,
                    sum(k.share for k in ks),
                    busy / time if time > 0 else 0.0,
                )
            )
        return out

    def to_dict(self) -> dict:
        """The --json keys: ``breakdown`` (kernels), ``breakdown_layers`` and ``roofline``."""
        return {
            "breakdown": [k.to_dict() for k in self.kernels],
            "breakdown_layers": [x.to_dict() for x in self.layers()],
            "roofline": {
                "clock_mhz": self.clock_mhz,
                "gpu_ms": self.gpu_s * 1e3,
                "peak_tflops": {d: v / 1e12 for d, v in self.peak_flops_per_s.items()},
                "dram_gbs": self.dram_bytes_per_s / 1e9,
            },
        }


def step_breakdown(pricer: ChunkPricer, plan: StepPlan, clock_mhz: float) -> StepBreakdown:
    """The kernels of the plan's deepest route at ``clock_mhz`` (see the module docstring)."""
    rows = []
    for index in plan.routes[-1]:
        for p in plan.chunks[index].passes:
            pp = pricer.priced(p, clock_mhz)
            bounds = pp.bounds
            for i, k in enumerate(pp.kernels):
                if not pp.launched[i]:
                    continue
                layer = p.layer if p.layer is not None else k.layer
                rows.append((pp.labels[i], k.name, k.kind, p.segment, layer, pipe_of(k), k.flops,
                             float(pp.dram_bytes[i]), bounds[i], float(pp.time_s[i])))  # fmt: skip
    total = sum(r[-1] for r in rows)
    kernels = tuple(KernelCost(*r, share=r[-1] / total if total > 0 else 0.0) for r in rows)
    profile, mode = pricer.profile, pricer.mode
    hz = clock_mhz * 1e6
    peak = {d: profile.flops_per_sm_per_clock[d] * mode.sm_online * hz for d in COMPUTE_DTYPES}
    return StepBreakdown(kernels, clock_mhz, peak, mode.dram_bw_gbs * 1e9)
