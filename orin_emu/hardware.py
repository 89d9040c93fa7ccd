"""Kernel pricing: an LLMCompass-style roofline over the profile's SMs, clock and DRAM.

time = launch cycles(launch_class) / clock + smooth_max(compute time, memory time), where
  compute time = FLOPs / (flops_per_sm_per_clock[pipe] * sm_online * clock * eff[pipe] * q * x),
    q = tile quantisation x wave quantisation of a GEMM's output tiles over the SMs online;
    a GEMV (M <= gemv_m_max) runs on the FP32 CUDA cores with q = 1 (no tensor-core tiles);
    x = mixed_input_eff for a tensor-core GEMM whose FP16 math reads sub-16-bit weights
    (w4a16, fused NF4, w8a16: the weights are dequantized in the main loop), else 1;
  memory time = DRAM bytes / (dram_bw * dram_eff[class] * dram_share) + L2 bytes / L2 bandwidth,
    class "stream" for matrix kernels (tiled, many loads in flight), "default" for the rest.
The launch latency is GPU work (the front end fetching and starting the grid, the previous
grid draining), so it is counted in GPU cycles and grows as the GPU clock falls.
L2 reuse (assumption, documented in gpu_efficiency.json): activation inputs written by the
immediately preceding kernel are read from L2 when they fit in ``l2_reuse_frac`` of the L2.
Efficiencies come from orin_emu/data/gpu_efficiency.json (fitted by orin_emu.calibration).

Everything clock-independent is computed once per (table, profile, mode) and cached, so a
``times_s`` call on 1000 kernels is a handful of numpy operations.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from orin_emu.errors import EmuError
from orin_emu.ir import Kernel
from orin_emu.power import gpu_dynamic_scales
from orin_emu.profile import COMPUTE_DTYPES, PowerMode, Profile

EFFICIENCY_PATH = Path(__file__).resolve().parent / "data" / "gpu_efficiency.json"
LAUNCH_CLASSES = ("gemm", "attention", "default")
TENSOR_KINDS = frozenset({"gemm", "attention", "conv"})  # run on tensor cores (fp16/int8)
FREE_KINDS = frozenset({"view"})  # never launched
FP32_PIPE = COMPUTE_DTYPES.index("fp32")
FP16_PIPE = COMPUTE_DTYPES.index("fp16")
DRAM_CLASSES = ("stream", "default")  # matrix kernels (TENSOR_KINDS) | everything else


def pipes(tensor: np.ndarray, dtype: np.ndarray, m: np.ndarray, eff: GpuEfficiency) -> np.ndarray:
    """The math pipe (COMPUTE_DTYPES index) per kernel: matrix kinds on tensor cores in their
    compute dtype; GEMVs (1 <= M <= gemv_m_max) and everything else on the FP32 CUDA cores."""
    gemv = (m > 0) & (m <= eff.gemv_m_max)
    return np.where(tensor & ~gemv, dtype, FP32_PIPE)


def pipe_of(kernel: Kernel, eff: GpuEfficiency | None = None) -> str:
    """The math pipe of one kernel by the rule ``KernelTable`` prices by (``pipes``)."""
    m = kernel.gemm_mnk[0] if kernel.gemm_mnk else 0
    dtype = COMPUTE_DTYPES.index(kernel.compute_dtype)
    pipe = pipes(np.array(kernel.kind in TENSOR_KINDS), np.array(dtype), np.array(m),
                 eff or default_efficiency())  # fmt: skip
    return COMPUTE_DTYPES[int(pipe)]


@dataclass(frozen=True)
class GpuEfficiency:
    """sm_87 efficiencies shared by all Orin modules (same SM, same memory controller)."""

    compute_eff: tuple[float, ...]  # per COMPUTE_DTYPES: fraction of peak on a large aligned kernel
    dram_eff: tuple[float, ...]  # per DRAM_CLASSES: achieved / peak DRAM bandwidth
    launch_cycles: tuple[float, ...]  # per LAUNCH_CLASSES: GPU-side launch latency in GPU cycles
    mixed_input_eff: float  # compute factor of a tensor-core GEMM dequantizing its weights
    gemv_m_max: int  # GEMMs with at most this many rows run as CUDA-core GEMVs
    tile_m_min: int  # smallest CTA tile height a GEMM heuristic picks (M rounds up to it)
    tile_m_max: int
    tile_n: int
    overlap_p: float  # smooth max: (tc^p + tm^p)^(1/p); p -> inf is the hard roofline
    l2_reuse_frac: float  # share of L2 a producer's output may occupy and still hit

    @classmethod
    def from_json(cls, gpu: dict) -> GpuEfficiency:
        v = {k: e["value"] for k, e in gpu.items()}
        return cls(
            compute_eff=tuple(v[f"compute_eff.{d}"] for d in COMPUTE_DTYPES),
            dram_eff=tuple(v[f"dram_eff.{c}"] for c in DRAM_CLASSES),
            launch_cycles=tuple(v[f"launch_cycles.{c}"] for c in LAUNCH_CLASSES),
            mixed_input_eff=v["mixed_input_eff"],
            gemv_m_max=int(v["gemv_m_max"]),
            tile_m_min=int(v["tile_m_min"]),
            tile_m_max=int(v["tile_m_max"]),
            tile_n=int(v["tile_n"]),
            overlap_p=v["overlap_p"],
            l2_reuse_frac=v["l2_reuse_frac"],
        )


@cache
def default_efficiency() -> GpuEfficiency:
    return GpuEfficiency.from_json(json.loads(EFFICIENCY_PATH.read_text())["gpu"])


@dataclass(frozen=True)
class _Priced:
    """Clock-independent part of pricing one table on one (profile, mode)."""

    flops_per_cycle: np.ndarray  # achievable FLOPs per GPU clock cycle, per kernel
    dram_bytes: np.ndarray
    l2_bytes: np.ndarray
    launch_cycles: np.ndarray
    dram_bps: np.ndarray  # effective DRAM bytes/s at dram_share 1, per kernel
    l2_bytes_per_cycle: float
    pj_per_flop: np.ndarray


def _index(values: Sequence[str], allowed: tuple[str, ...], what: str, names: Sequence[str]):
    lookup = {v: i for i, v in enumerate(allowed)}
    for v, n in zip(values, names, strict=True):
        if v not in lookup:
            raise EmuError(f"kernel '{n}': unknown {what} '{v}'; allowed: {', '.join(allowed)}")
    return np.array([lookup[v] for v in values], dtype=np.int64)


class KernelTable:
    """Struct-of-arrays view of a kernel list, priced vectorised."""

    def __init__(self, kernels: Sequence[Kernel]):
        names = [k.name for k in kernels]
        self.names = names
        self.flops = np.array([k.flops for k in kernels], dtype=np.float64)
        self.bytes_read = np.array([k.bytes_read for k in kernels], dtype=np.float64)
        self.bytes_written = np.array([k.bytes_written for k in kernels], dtype=np.float64)
        self.weight_bytes = np.array([k.weight_bytes for k in kernels], dtype=np.float64)
        self.launched = np.array([k.kind not in FREE_KINDS for k in kernels], dtype=bool)
        self.dtype = _index(
            [k.compute_dtype for k in kernels], COMPUTE_DTYPES, "compute_dtype", names
        )
        self.tensor = np.array([k.kind in TENSOR_KINDS for k in kernels], dtype=bool)
        self.launch_class = _index(
            [k.launch_class for k in kernels], LAUNCH_CLASSES, "launch_class", names
        )
        mnk = np.array([k.gemm_mnk or (0, 0, 0) for k in kernels], dtype=np.float64).reshape(-1, 3)
        self.m, self.n, self.k = mnk.T
        # bits per stored weight element: under 16 means the GEMM dequantizes its weights
        # (an activation x activation product has no weight bytes and is not mixed-input)
        bits = 8.0 * self.weight_bytes / np.maximum(self.n * self.k, 1.0)
        self.sub16_weights = (self.m > 0) & (self.weight_bytes > 0) & (bits < 16.0)
        self.l2_candidate = _producer_bytes(kernels)
        self._priced: dict[tuple, _Priced] = {}

    def __len__(self) -> int:
        return len(self.flops)

    @property
    def total_flops(self) -> float:
        return float(self.flops.sum())

    @property
    def total_bytes(self) -> float:
        """DRAM-side bytes before L2 reuse (reads + writes)."""
        return float(self.bytes_read.sum() + self.bytes_written.sum())

    def times_s(
        self,
        profile: Profile,
        mode: PowerMode,
        clock_mhz: float,
        dram_share: float = 1.0,
        eff: GpuEfficiency | None = None,
    ) -> np.ndarray:
        """Per-kernel GPU time in seconds, including the GPU-side launch latency."""
        if not 0.0 < dram_share <= 1.0:
            raise EmuError(f"dram_share {dram_share} out of range; allowed: (0, 1]")
        if not clock_mhz > 0:
            raise EmuError(f"clock_mhz {clock_mhz} must be positive")
        eff = eff or default_efficiency()
        launch, compute, memory = self.components_s(profile, mode, clock_mhz, dram_share, eff)
        p = eff.overlap_p
        return launch + (compute**p + memory**p) ** (1.0 / p)

    def components_s(
        self,
        profile: Profile,
        mode: PowerMode,
        clock_mhz: float,
        dram_share: float = 1.0,
        eff: GpuEfficiency | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(launch, compute, memory) seconds per kernel, before the roofline blend."""
        pr = self._prepare(profile, mode, eff or default_efficiency())
        hz = clock_mhz * 1e6
        compute = self.flops / (pr.flops_per_cycle * hz)
        memory = pr.dram_bytes / (pr.dram_bps * dram_share) + pr.l2_bytes / (
            pr.l2_bytes_per_cycle * hz
        )
        return pr.launch_cycles / hz, compute, memory

    def energy_j(
        self,
        profile: Profile,
        mode: PowerMode,
        clock_mhz: float,
        times_s: np.ndarray,
        eff: GpuEfficiency | None = None,
    ) -> np.ndarray:
        """Dynamic energy per kernel: FLOPs and SM activity scale with V^2, DRAM bytes do not.

        Static, GPU-idle and CPU power are not in here (they are paid whether or not a kernel
        runs; power.module_power_w adds them), so sum(energy) / period is the dynamic power.
        """
        pr = self._prepare(profile, mode, eff or default_efficiency())
        v2, active_w = gpu_dynamic_scales(profile, mode, clock_mhz)
        return (
            self.flops * pr.pj_per_flop * v2 + pr.dram_bytes * profile.power.pj_per_dram_byte
        ) * 1e-12 + active_w * np.where(self.launched, times_s, 0.0)

    def dram_bytes(
        self, profile: Profile, mode: PowerMode, eff: GpuEfficiency | None = None
    ) -> np.ndarray:
        """Bytes that reach DRAM after L2 reuse (for bandwidth accounting by the simulator)."""
        return self._prepare(profile, mode, eff or default_efficiency()).dram_bytes

    def _prepare(self, profile: Profile, mode: PowerMode, eff: GpuEfficiency) -> _Priced:
        key = (profile.path, profile.name, mode.name, eff)
        if key not in self._priced:
            self._priced[key] = self._price_static(profile, mode, eff)
        return self._priced[key]

    def _price_static(self, profile: Profile, mode: PowerMode, eff: GpuEfficiency) -> _Priced:
        sm = mode.sm_online
        pipe = pipes(self.tensor, self.dtype, self.m, eff)
        on_tensor = self.tensor & (pipe != FP32_PIPE)  # tensor cores: tiles, mixed input
        peak = np.array([profile.flops_per_sm_per_clock[d] for d in COMPUTE_DTYPES])
        rate = peak[pipe] * sm * np.asarray(eff.compute_eff)[pipe]
        mixed = on_tensor & self.sub16_weights & (self.dtype == FP16_PIPE)
        rate = rate * np.where(on_tensor, self._quantisation(sm, eff), 1.0)
        rate = rate * np.where(mixed, eff.mixed_input_eff, 1.0)
        l2_hit = np.where(
            self.l2_candidate <= profile.l2_bytes * eff.l2_reuse_frac, self.l2_candidate, 0.0
        )
        pw = profile.power
        pj = np.array([pw.pj_per_flop_fp16, pw.pj_per_flop_int8, pw.pj_per_flop_fp32])
        return _Priced(
            flops_per_cycle=rate,
            dram_bytes=self.bytes_read - l2_hit + self.bytes_written,
            l2_bytes=l2_hit,
            launch_cycles=np.where(
                self.launched, np.asarray(eff.launch_cycles)[self.launch_class], 0.0
            ),
            dram_bps=mode.dram_bw_gbs * 1e9 * np.where(self.tensor, *eff.dram_eff),
            l2_bytes_per_cycle=profile.l2_bytes_per_sm_per_clock * sm,
            pj_per_flop=pj[pipe],
        )

    def _quantisation(self, sm: int, eff: GpuEfficiency) -> np.ndarray:
        """Useful fraction of the tensor pipe for GEMMs: partial tiles and partial last wave.

        Tile height follows M (cuBLAS/CUTLASS pick small tiles for skinny GEMMs) between
        tile_m_min and tile_m_max; the batch count is recovered from FLOPs / (2 M N K).
        """
        is_gemm = self.m > 0
        m = np.where(is_gemm, self.m, 1.0)
        n = np.where(is_gemm, self.n, 1.0)
        k = np.where(is_gemm, self.k, 1.0)
        tile_m = np.clip(2.0 ** np.ceil(np.log2(m)), eff.tile_m_min, eff.tile_m_max)
        tiles_m, tiles_n = np.ceil(m / tile_m), np.ceil(n / eff.tile_n)
        batch = np.maximum(1.0, np.round(self.flops / (2.0 * m * n * k)))
        tiles = tiles_m * tiles_n * batch
        tile_util = (m * n * batch) / (tiles * tile_m * eff.tile_n)
        wave_util = tiles / (np.ceil(tiles / sm) * sm)
        return np.where(is_gemm, tile_util * wave_util, 1.0)


def _producer_bytes(kernels: Sequence[Kernel]) -> np.ndarray:
    """Activation bytes each kernel reads that the kernel just before it wrote."""
    out = np.zeros(len(kernels))
    previous: set[str] = set()
    for i, k in enumerate(kernels):
        out[i] = sum(t.nbytes for t in k.inputs if not t.is_weight and t.name in previous)
        outputs = {t.name for t in k.outputs}
        previous = previous | outputs if k.kind in FREE_KINDS else outputs  # views alias
    return np.minimum(out, [k.bytes_read - k.weight_bytes for k in kernels]).clip(0.0)
