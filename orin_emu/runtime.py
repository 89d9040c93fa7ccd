"""Inference runtimes as the CPU sees them: what a launch costs, how work reaches the GPU, syncs.

The GPU side of a kernel (its time, its GPU-side launch latency) is the hardware model's job
(``KernelTable``); this module prices the *host* side, which is where runtimes differ most:
TensorRT and MLC enqueue a whole prebuilt segment at once, while eager PyTorch walks Python and
the dispatcher for every op, so a slow or busy CPU can starve the GPU. A runtime with
``graph_replay`` replays each segment as a captured CUDA graph: the CPU pays one
``cudaGraphLaunch`` per segment whatever its kernel count, the GPU pays the launch latency once
(the graph's first kernel) and only the device-side gap ``GRAPH_NODE_GAP_CYCLES`` between the
others.

All CPU costs are for one Cortex-A78AE core at ``REF_CPU_MHZ`` (the fastest clock any Orin
profile runs its CPU at) and scale inversely with the power mode's CPU clock. No per-launch cost
is published for Orin; each value below is an assumption with its reasoning written next to it.
Parameters that the end-to-end calibration points do pin are fitted (``data/runtime_fit.json``,
written by ``orin_emu.runtime_fit``) and override the assumed defaults at load time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from functools import cache
from importlib import resources

import numpy as np

from orin_emu.errors import EmuError
from orin_emu.profile import PowerMode
from orin_emu.registry import Registry

# A78AE max clock of AGX Orin MAXN (nvpmodel: 12 cores @ 2201.6 MHz; orin.md). Per-op host
# costs below are stated at this clock.
REF_CPU_MHZ = 2201.6

FIT_FILE = "runtime_fit.json"

# Segment roles whose weights stay FP16 whatever --precision says, by default: bitsandbytes/
# transformers skip the output embedding when quantizing, and TensorRT-LLM/AWQ leave lm_head
# unquantized by default. A runtime that quantizes them too overrides ``Runtime.fp16_roles``.
FP16_ROLES = frozenset({"lm_head"})
# How bitsandbytes-style NF4 runs where a runtime leaves it to bitsandbytes: "bnb" = fused GEMV
# for one token, dequantize + FP16 GEMM for more; "fused" = dequantize inside every GEMM.
NF4_KERNELS = ("bnb", "fused")
# assumption: 1.0 us at 1300 MHz (AGX Orin MAXN's GPU clock) of GPU idle between dependent
# kernels of a replayed CUDA graph. NVIDIA's "Getting Started with CUDA Graphs" (A. Gray, NVIDIA
# developer blog, 2019) measures ~0.5 us per kernel of overhead left for back-to-back short
# kernels in a graph on a V100 (3.4 us vs 2.9 us of kernel time), against ~1 us un-captured;
# doubled for the Orin iGPU's lower clock and the drain of a dependent kernel's last wave. The
# gap is the GPU front end's work, so it is counted in GPU cycles like the launch latency and
# grows as the clock falls. The launch of the graph itself is priced as one kernel launch (the
# hardware model's launch latency for its first kernel).
GRAPH_NODE_GAP_CYCLES = 1.0 * 1300


@dataclass(frozen=True)
class Runtime:
    """Host-side behaviour of one inference runtime (times in microseconds at REF_CPU_MHZ; the
    one GPU-side number, ``gpu_gap_cycles``, in GPU cycles)."""

    name: str
    launch_us: float  # CPU time of one kernel launch (driver call) by this runtime
    dispatch_us: float  # extra per-op framework time before the launch (Python, dispatcher)
    segment_us: float  # fixed CPU cost of enqueueing one segment (engine/VM function call)
    whole_segment: bool  # True: the GPU sees a segment's kernels only once all are enqueued
    sync_us: float  # CPU cost of a device-to-host copy + stream sync of a few bytes
    fuses: bool  # fuses epilogues, norms, attention and QDQ (a prebuilt graph); else 1 op/kernel
    own_nf4_kernels: bool = False  # dequantizes 4-bit inside its own GEMMs (no bitsandbytes)
    # GPU idle between dependent kernels beyond the HW launch latency: GPU-side (the front end
    # resolving the dependency and ramping the next grid), so in GPU cycles, not microseconds
    gpu_gap_cycles: float = 0.0
    # host work per decoded token (sampling, stop check, detokenise, the sync), CPU-side: in
    # microseconds at REF_CPU_MHZ like every host cost here; its GPU kernels are in the graph
    token_us: float = 0.0
    fp16_roles: frozenset[str] = FP16_ROLES  # roles kept FP16 under any --precision
    graph_replay: bool = False  # each segment replays as one CUDA graph (see the docstring)
    # the builder's pattern fusions beyond single-consumer chains (orin_emu.lowering docstring):
    # fan-out epilogues (x * sigmoid(x)), the next layer's quantize as an extra INT8 output,
    # DequantizeLinear folded into pointwise readers
    engine_fusions: bool = False
    source: str = ""

    def __post_init__(self) -> None:
        if self.graph_replay and not self.whole_segment:
            raise EmuError(f"runtime {self.name!r}: graph_replay needs whole_segment enqueue")

    def unit_cpu_us(self, n_kernels: int) -> float:
        """CPU time to enqueue ``n_kernels`` kernels as one unit (one segment or one op): one
        graph launch for a replayed graph, else one launch (and dispatch) per kernel."""
        per_kernel = self.launch_us + self.dispatch_us
        return self.segment_us + (per_kernel if self.graph_replay else n_kernels * per_kernel)

    def launch_delta_s(
        self, launch_s: np.ndarray, launched: np.ndarray, clock_mhz: float
    ) -> np.ndarray:
        """What this runtime's launch model adds to each kernel of one segment pass, given the
        hardware's launch latency per kernel: nothing on a stream; in a replayed graph the first
        launched kernel keeps it (the graph launch), every later one pays the gap instead."""
        delta = np.zeros_like(launch_s)
        if self.graph_replay:
            later = np.flatnonzero(launched)[1:]
            delta[later] = GRAPH_NODE_GAP_CYCLES / (clock_mhz * 1e6) - launch_s[later]
        return delta

    def splits_nf4(self, nf4_kernel: str) -> bool:
        """Whether an NF4 GEMM of many tokens runs as dequantize + FP16 GEMM (bitsandbytes)."""
        if nf4_kernel not in NF4_KERNELS:
            raise EmuError(f"unknown nf4_kernel {nf4_kernel!r}; allowed: {', '.join(NF4_KERNELS)}")
        return nf4_kernel == "bnb" and not self.own_nf4_kernels


# Assumed host costs. Sources / reasoning:
# - cudaLaunchKernel costs ~2-3 us of CPU on a desktop x86 core (NVIDIA CUDA best-practices
#   guide quotes "a few microseconds"); an A78AE at 2.2 GHz has roughly half the single-thread
#   performance of a current desktop core (assumption), so ~5 us per launch.
# - TensorRT: an engine is captured once into a CUDA graph and replayed (trtexec --useCudaGraph,
#   the deployment the published Jetson benchmarks use): per segment one enqueue call
#   (assumption 20 us: context setup, binding checks) and one cudaGraphLaunch, priced as one
#   kernel launch (CUDA 12.6+ launches straight-line graphs in constant time, NVIDIA blog
#   "Constant Time Launch for Straight-Line CUDA Graphs", 2024).
# - PyTorch eager: per-op Python + dispatcher overhead is ~10 us on desktop x86 (the commonly
#   measured figure for small ops in PyTorch's own overhead benchmarks); ~2x on an A78AE: 20 us.
# - MLC (TVM relax VM): a packed-function call per kernel, lighter than PyTorch's dispatcher
#   (assumption 2 us over the launch) and one VM function call per segment (assumption 10 us).
# - MLC's q4f16 group quantization covers every nn.Linear, lm_head included (mlc-llm
#   quantization/group_quantization.py), unlike bitsandbytes/TensorRT-LLM which keep it FP16.
# - A device-to-host sync of a few bytes: cudaMemcpyAsync + cudaStreamSynchronize round trip;
#   ~10 us on x86 (assumption), ~20 us on the A78AE.
# - MLC compiles its own 4-bit GEMMs (TVM), so bitsandbytes' NF4 kernels never run there.
RUNTIMES: Registry[Runtime] = Registry("runtime")
RUNTIMES.register(
    Runtime(
        name="tensorrt",
        launch_us=5.0,
        dispatch_us=0.0,
        segment_us=20.0,
        whole_segment=True,
        sync_us=20.0,
        fuses=True,
        graph_replay=True,
        engine_fusions=True,
        source="assumed: CUDA (graph) launch ~2.5 us x86 -> 5 us A78AE; enqueue call 20 us",
    )
)
RUNTIMES.register(
    Runtime(
        name="torch-eager",
        launch_us=5.0,
        dispatch_us=20.0,
        segment_us=0.0,
        whole_segment=False,
        sync_us=20.0,
        fuses=False,
        source="assumed: eager per-op overhead ~10 us x86 -> 20 us A78AE, plus the launch",
    )
)
RUNTIMES.register(
    Runtime(
        name="mlc",
        launch_us=5.0,
        dispatch_us=2.0,
        segment_us=10.0,
        whole_segment=True,
        sync_us=20.0,
        fuses=True,
        own_nf4_kernels=True,
        fp16_roles=frozenset(),
        source="assumed: TVM packed call 2 us + launch; gpu_gap_cycles, token_us fitted",
    )
)


@cache
def _fitted() -> dict[str, dict[str, float]]:
    """Fitted runtime parameters by runtime name (empty if the package ships no fit)."""
    path = resources.files("orin_emu") / "data" / FIT_FILE
    if not path.is_file():
        return {}
    data = json.loads(path.read_text())
    return {name: dict(entry["params"]) for name, entry in data.get("runtimes", {}).items()}


def get_runtime(name: str, *, fitted: bool = True) -> Runtime:
    """The named runtime, with its fitted parameters applied unless ``fitted=False``."""
    runtime = RUNTIMES.get(name)
    return replace(runtime, **_fitted().get(name, {})) if fitted else runtime


def cpu_scale(mode: PowerMode) -> float:
    """Multiplier on host times for the mode's CPU clock (slower clock, longer launches)."""
    return REF_CPU_MHZ / mode.cpu_max_mhz
