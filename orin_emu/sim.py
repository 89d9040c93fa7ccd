"""The SimPy emulator: an inference thread, a GPU queue, bursty CPU load and a DVFS governor.

Two levels keep it fast and exact. Kernels are priced once, vectorised, per segment pass and per
GPU clock (``KernelTable``); a *chunk* (segment passes up to a device-to-host sync) is then one
SimPy event whose duration is the exact result of the CPU-enqueues-ahead / GPU-drains-in-order
pipeline: with unit ``k`` enqueued at CPU time ``s * C_k`` and taking ``G_k`` on the GPU, the GPU
finishes at ``max_k (s * C_k + sum_{j>=k} G_j)`` (a max-plus recurrence, so no per-kernel
events). Background load and thermal state are SimPy processes that change the CPU slowdown
``s``, the DRAM share and the GPU clock between chunks. The detailed mode simulates the same
pipeline kernel by kernel (a GPU process draining a ``simpy.Store``) for Chrome traces; a test
holds both modes to the same step latency.

Background-load model (assumptions, written down because nothing here is published):
- ``--cpu-load X`` is on/off bursts: during a burst other processes keep every online core busy,
  so the on-fraction is X. Burst lengths are exponential with mean ``BURST_MS``.
- In a burst the inference thread is one of n+1 runnable threads on n cores: Linux CFS gives it
  n/(n+1) of a core (host work slows by (n+1)/n), and when the GPU finishes, the thread is
  descheduled with probability 1/(n+1) and waits up to one CFS slice before it sees the result.
- Busy background cores stream ``BG_DRAM_GBS_PER_CORE`` from the unified DRAM, which the GPU
  loses (``dram_share``).
State is sampled when a chunk starts; a chunk is short next to a burst (see the constants).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, replace

import numpy as np
import simpy
from tqdm import tqdm

from orin_emu.chrome_trace import write_trace
from orin_emu.errors import EmuError
from orin_emu.hardware import KernelTable
from orin_emu.ir import Kernel
from orin_emu.memory import MemoryReport, peak_memory
from orin_emu.power import Activity, ThermalModel, module_power_w
from orin_emu.profile import Profile
from orin_emu.report import RunResult
from orin_emu.runtime import Runtime, cpu_scale, get_runtime
from orin_emu.workload import Chunk, Pass, StepPlan, WorkloadOptions, build_plan

BURST_MS = 100.0  # assumption: bursty co-located work (perception/SLAM) at ~10 Hz granularity
BG_DRAM_GBS_PER_CORE = 4.0  # assumption: mixed CPU work, ~1/4 of an A78AE core's stream bandwidth
JITTER_SIGMA = 0.01  # assumption: 1% run-to-run spread of a chunk's time (lognormal)
CFS_MIN_GRANULARITY_MS = 0.75  # Linux CFS default, scaled by 1 + log2(min(ncpu, 8))
PROGRESS_EVERY = 4096  # steps between progress-bar updates (kept off the hot path)
INTERPOLATE_PASTS = 4  # more distinct KV lengths than this: interpolate kernels between the ends


def cfs_slice_s(cores: int) -> float:
    """CFS minimum granularity for ``cores`` CPUs (kernel default tunable scaling: log)."""
    return CFS_MIN_GRANULARITY_MS * (1 + math.log2(min(max(cores, 1), 8))) * 1e-3


@dataclass(frozen=True)
class SimConfig:
    """Everything that conditions a run besides the model and the workload plan."""

    profile: Profile
    power_mode: str | None = None
    runtime: str = "tensorrt"
    precision: str | None = None
    nf4_kernel: str = "bnb"
    cpu_load: float = 0.0
    ambient_c: float | None = None
    cooling: str | None = None
    clock_cap: float = 1.0
    thermal: bool = True
    period_ms: float | None = None
    seed: int = 0
    jitter: float = JITTER_SIGMA
    burst_ms: float = BURST_MS
    runtime_params: tuple[tuple[str, float], ...] = ()  # overrides (used by the runtime fit)

    def resolved_runtime(self) -> Runtime:
        """The runtime with its fitted parameters, then these overrides."""
        params = dict(self.runtime_params)
        return replace(get_runtime(self.runtime, fitted=not params), **params)

    def __post_init__(self) -> None:
        checks = (
            ("--cpu-load", self.cpu_load, 0.0, 1.0),
            ("--clock-cap", self.clock_cap, 0.05, 1.0),
            ("jitter", self.jitter, 0.0, 0.5),
            ("burst_ms", self.burst_ms, 1e-3, 1e6),
        )
        for flag, value, lo, hi in checks:
            if not (lo <= value <= hi):  # also rejects NaN
                raise EmuError(f"{flag} {value}: must be in [{lo}, {hi}]")
        if self.period_ms is not None and not 0.0 < self.period_ms <= 3.6e6:
            raise EmuError(f"--period-ms {self.period_ms}: must be in (0, 3600000]")
        if self.ambient_c is not None and not -40.0 <= self.ambient_c <= 85.0:
            raise EmuError(f"--ambient-c {self.ambient_c}: must be in [-40, 85] C")
        coolings = self.profile.thermal.r_c_per_w
        if self.cooling is not None and self.cooling not in coolings:
            raise EmuError(
                f"--cooling {self.cooling!r}: unknown for {self.profile.name}; "
                f"allowed: {', '.join(coolings)}"
            )
        self.profile.mode(self.power_mode)  # unknown power mode: EmuError naming the allowed
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise EmuError(f"--seed {self.seed}: must be an integer in 0..2**63-1")


@dataclass(frozen=True)
class Units:
    """A chunk as the pipeline sees it: enqueue units (CPU) and the kernels they hold (GPU)."""

    host_s: float  # CPU work before the first enqueue (at s = 1)
    cpu_s: np.ndarray  # [units] CPU time to enqueue each unit (at s = 1)
    gpu_s: np.ndarray  # [units] GPU time of each unit
    kernel_unit: np.ndarray  # [kernels] unit index of each launched kernel
    kernel_s: np.ndarray  # [kernels] GPU time of each launched kernel
    kernel_names: tuple[str, ...]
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


class ChunkPricer:
    """Kernel lists per segment pass and chunk costs per (GPU clock, DRAM share), all cached."""

    def __init__(
        self,
        model,
        plan: StepPlan,
        profile: Profile,
        mode,
        runtime: Runtime,
        precision: str | None,
        nf4_kernel: str,
    ):
        self.model, self.plan, self.profile, self.mode = model, plan, profile, mode
        self.runtime, self.precision, self.nf4_kernel = runtime, precision, nf4_kernel
        self.cpu_scale = cpu_scale(mode)
        self._kernels: dict[tuple[str, int, int], list[Kernel]] = {}
        self._tables: dict[tuple[str, int, int], tuple[KernelTable, np.ndarray]] = {}
        self._priced: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._units: dict[tuple, Units] = {}
        pasts: dict[tuple[str, int], set[int]] = {}
        for chunk in plan.chunks:
            for p in chunk.passes:
                pasts.setdefault((p.segment, p.seq), set()).add(p.past)
        self._past_range = {
            k: (min(v), max(v)) for k, v in pasts.items() if len(v) > INTERPOLATE_PASTS
        }

    def _exact(self, segment: str, seq: int, past: int) -> list[Kernel]:
        key = (segment, seq, past)
        if key in self._kernels:
            return self._kernels[key]
        kernels = self.model.kernels(
            segment,
            seq=seq,
            past=past,
            runtime=self.runtime.name,
            precision=self.precision,
            nf4_kernel=self.nf4_kernel,
        )
        self._kernels[key] = kernels
        return kernels

    def kernels(self, p: Pass) -> list[Kernel]:
        """The kernels of one pass (interpolated between the KV ends for long decodes)."""
        span = self._past_range.get((p.segment, p.seq))
        if span is None or p.past in span:
            return self._exact(p.segment, p.seq, p.past)
        lo, hi = self._exact(p.segment, p.seq, span[0]), self._exact(p.segment, p.seq, span[1])
        if [k.name for k in lo] != [k.name for k in hi]:  # graph changed shape: price exactly
            return self._exact(p.segment, p.seq, p.past)
        return _lerp_kernels(lo, hi, (p.past - span[0]) / (span[1] - span[0]))

    def _table(self, p: Pass) -> tuple[KernelTable, np.ndarray]:
        key = (p.segment, p.seq, p.past)
        if key not in self._tables:
            ks = self.kernels(p)
            launched = np.fromiter((k.kind != "view" for k in ks), dtype=bool, count=len(ks))
            self._tables[key] = (KernelTable.from_kernels(ks), launched)
        return self._tables[key]

    def _price(self, p: Pass, clock: float, share: float) -> tuple[np.ndarray, np.ndarray]:
        key = (p.segment, p.seq, p.past, clock, share)
        if key not in self._priced:
            table, launched = self._table(p)
            times = table.times_s(self.profile, self.mode, clock, share)
            energy = table.energy_j(self.profile, self.mode, clock, times)
            times = np.where(launched, times + self.runtime.gpu_gap_us * 1e-6, 0.0)
            self._priced[key] = (times, np.where(launched, energy, 0.0))
        return self._priced[key]

    def units(self, index: int, clock: float, share: float) -> Units:
        """Enqueue units of chunk ``index``: one per segment pass, or one per op (eager)."""
        key = (index, clock, share)
        if key not in self._units:
            self._units[key] = self._build(self.plan.chunks[index], clock, share)
        return self._units[key]

    def _build(self, chunk: Chunk, clock: float, share: float) -> Units:
        rt, scale = self.runtime, self.cpu_scale * 1e-6
        cpu, gpu, k_unit, k_time, names, segs, layers = [], [], [], [], [], [], []
        labels: list[str] = []
        energy = flops = 0.0
        for p in chunk.passes:
            table, launched = self._table(p)
            times, joules = self._price(p, clock, share)
            energy += float(joules.sum())
            flops += float(table.total_flops)
            ks = self.kernels(p)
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
            labels += [where] if rt.whole_segment else [f"{where} {k.name}" for k in ks]
            cpu += [c * scale for c in per_op]
            gpu += per_gpu
            for i in np.flatnonzero(launched):
                k_unit.append(base + owner[i])
                k_time.append(times[i])
                names.append(ks[i].name)
                segs.append(p.segment)
                layers.append(p.layer if p.layer is not None else ks[i].layer)
        return Units(
            chunk.host_us * scale,
            np.asarray(cpu, dtype=np.float64),
            np.asarray(gpu, dtype=np.float64),
            np.asarray(k_unit, dtype=np.int64),
            np.asarray(k_time, dtype=np.float64),
            tuple(names),
            tuple(segs),
            tuple(layers),
            tuple(labels),
            energy,
            flops,
        )


@dataclass
class PowerMeter:
    """Integrates a piecewise-constant GPU dynamic power between thermal ticks."""

    env: simpy.Environment
    watts: float = 0.0
    _since: float = 0.0
    _joules: float = 0.0

    def set(self, watts: float) -> None:
        now = self.env.now
        self._joules += self.watts * (now - self._since)
        self.watts, self._since = watts, now

    def take(self) -> float:
        self.set(self.watts)
        joules, self._joules = self._joules, 0.0
        return joules


@dataclass
class Recorder:
    """What a run produces, filled in by the inference process."""

    steps: int
    latency_s: np.ndarray = field(init=False)
    energy_j: np.ndarray = field(init=False)
    flops: np.ndarray = field(init=False)
    prefill_s: np.ndarray = field(init=False)
    decode_s: np.ndarray = field(init=False)
    missed: np.ndarray = field(init=False)
    timeline: list[tuple[float, float, float]] = field(default_factory=list)  # t, temp, clock
    trace: list[tuple] = field(default_factory=list)  # (tid, name, start_s, dur_s, args)
    bg_on_s: float = 0.0
    thermal_shutdown: bool = False  # the junction reached shutdown_c (a real module powers off)

    def __post_init__(self) -> None:
        for name in ("latency_s", "energy_j", "flops", "prefill_s", "decode_s"):
            setattr(self, name, np.zeros(self.steps))
        self.missed = np.zeros(self.steps, dtype=bool)


class Simulator:
    """One emulated run of ``plan`` on ``model`` under ``cfg``; call :meth:`run` once."""

    def __init__(self, model, plan: StepPlan, cfg: SimConfig):
        self.plan, self.cfg = plan, cfg
        self.profile = cfg.profile
        self.mode = cfg.profile.mode(cfg.power_mode)
        self.runtime = cfg.resolved_runtime()
        self.pricer = ChunkPricer(
            model, plan, self.profile, self.mode, self.runtime, cfg.precision, cfg.nf4_kernel
        )
        self.env = simpy.Environment()
        self.meter = PowerMeter(self.env)
        self.cores = self.mode.cpu_cores_online
        self.bg_on = False
        self.cap_mhz = self._cap_clock()
        self.clock = self.cap_mhz
        self.thermal = self._make_thermal() if cfg.thermal else None
        if self.thermal is not None:
            self.clock = min(self.thermal.clock_mhz, self.cap_mhz)
        bg_bw = self.cores * BG_DRAM_GBS_PER_CORE / self.mode.dram_bw_gbs
        # bg state -> (CPU slowdown of host work, DRAM share left to the GPU)
        self.states = {
            False: (1.0, 1.0),
            True: ((self.cores + 1) / self.cores, max(0.1, 1 - bg_bw)),
        }
        self._slice_s = cfs_slice_s(self.cores)
        self._costs: dict[tuple[int, float, bool], tuple[float, float, float]] = {}
        self._base_w: dict[tuple[bool, float], float] = {}
        self.rec = Recorder(plan.steps)

    # -- setup -------------------------------------------------------------------------------
    def _cap_clock(self) -> float:
        """Highest DVFS step at or below clock_cap x max (a fixed throttle snaps to the ladder)."""
        limit = self.cfg.clock_cap * self.mode.gpu_max_mhz * (1 + 1e-9)
        steps = [f for f in self.mode.gpu_clock_steps_mhz if f <= limit]
        return steps[-1] if steps else self.mode.gpu_clock_steps_mhz[0]

    def _make_thermal(self) -> ThermalModel:
        return ThermalModel(
            self.profile,
            self.mode,
            ambient_c=self.cfg.ambient_c,
            cooling=self.cfg.cooling,
            clock_cap=self.cfg.clock_cap,
        )

    def _draws(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per step and chunk: jitter factor, 'descheduled at sync' and the wait fraction."""
        rng = np.random.default_rng([self.cfg.seed, 2])
        shape = (self.plan.steps, len(self.plan.chunks))
        jitter = (
            rng.lognormal(0.0, self.cfg.jitter, size=shape) if self.cfg.jitter else np.ones(shape)
        )
        hit = rng.random(shape) < 1.0 / (self.cores + 1)
        return jitter, hit, rng.random(shape)

    # -- processes ---------------------------------------------------------------------------
    def _background(self) -> simpy.events.Event:
        """On/off bursts of other processes: on-fraction = cpu_load."""
        load, mean_on = self.cfg.cpu_load, self.cfg.burst_ms * 1e-3
        rng = np.random.default_rng([self.cfg.seed, 3])
        if load <= 0.0:
            return
        if load >= 1.0:
            self.bg_on = True
            return
        mean_off = mean_on * (1.0 - load) / load
        self.bg_on = bool(rng.random() < load)  # start in the stationary distribution
        while True:
            block = rng.exponential(1.0, size=256)
            for x in block:
                dt = x * (mean_on if self.bg_on else mean_off)
                yield self.env.timeout(dt)
                if self.bg_on:
                    self.rec.bg_on_s += dt
                self.bg_on = not self.bg_on

    def _base_power_w(self, background: bool) -> float:
        """Module power without GPU kernels: static, GPU idle, busy cores and their DRAM traffic.

        The inference thread holds one core throughout a step (CUDA's default sync spins);
        a burst adds every online core and its DRAM stream.
        """
        key = (background, self.clock)
        if key not in self._base_w:
            busy = 1 + (self.cores if background else 0)
            bg_bytes = self.cores * BG_DRAM_GBS_PER_CORE * 1e9 if background else 0.0
            act = Activity(cpu_cores_busy=busy, dram_bytes_per_s=bg_bytes)
            self._base_w[key] = module_power_w(self.profile, self.mode, self.clock, act)
        return self._base_w[key]

    def _governor(self) -> simpy.events.Event:
        """Each DVFS interval: last interval's power -> thermal model -> GPU clock."""
        dt = self.profile.thermal.dvfs_interval_ms * 1e-3
        while True:
            yield self.env.timeout(dt)
            watts = self._base_power_w(self.bg_on) + self.meter.take() / dt
            self.thermal.step(dt, watts)
            self.clock = min(self.thermal.clock_mhz, self.cap_mhz)
            self.rec.timeline.append((self.env.now, self.thermal.temp_c, self.clock))

    def _cost(self, index: int) -> tuple[float, float, float]:
        """(GPU drain time, dynamic energy, FLOPs) of a chunk in the current state, cached."""
        key = (index, self.clock, self.bg_on)
        cost = self._costs.get(key)
        if cost is None:
            slowdown, share = self.states[self.bg_on]
            units = self.pricer.units(index, self.clock, share)
            cost = (units.finish_s(slowdown), units.energy_j, units.flops)
            self._costs[key] = cost
        return cost

    def _sync_s(self, hit: bool, wait: float) -> float:
        """Host side of the D2H sync, plus the CFS wait when a burst had descheduled us."""
        slowdown = self.states[self.bg_on][0]
        sync = slowdown * self.runtime.sync_us * 1e-6 * self.pricer.cpu_scale
        return sync + (wait * self._slice_s if (hit and self.bg_on) else 0.0)

    def _inference(self, detailed_steps: int) -> simpy.events.Event:
        """The inference thread: steps, each a route of chunks (one event per chunk)."""
        env, rec, plan, meter = self.env, self.rec, self.plan, self.meter
        jitter, hit, wait = (a.tolist() for a in self._draws())  # lists index faster
        period = self.cfg.period_ms * 1e-3 if self.cfg.period_ms else None
        own_w = self._base_power_w(False)  # a step's own energy leaves the background out
        phase = [(c.prefill_tokens > 0, c.decode_tokens > 0) for c in plan.chunks]
        latency, energy_j, flops_n, prefill, decode = [], [], [], [], []
        cost, sync_s, timeout = self._cost, self._sync_s, env.timeout
        for step, route in enumerate(plan.step_routes.tolist()):
            if period is not None and env.now < step * period:
                meter.set(0.0)
                yield timeout(step * period - env.now)
            if not step % PROGRESS_EVERY:
                self._bar.update(min(PROGRESS_EVERY, plan.steps - step))
            start = env.now
            energy = flops = pre = dec = 0.0
            for index in plan.routes[route]:
                t0, j = env.now, jitter[step][index]
                sync = sync_s(hit[step][index], wait[step][index])  # state at chunk start
                if step < detailed_steps:
                    joules, work = yield from self._chunk_detailed(index, j, step)
                    rec.trace.append(("cpu", "sync (device-to-host)", env.now, sync, {}))
                    meter.set(0.0)
                    yield timeout(sync)
                else:  # one event: the pipeline's drain time, then the sync
                    drain, joules, work = cost(index)
                    busy = drain * j + sync
                    meter.set(joules / busy if busy > 0 else 0.0)
                    yield timeout(busy)
                energy += joules
                flops += work
                is_prefill, is_decode = phase[index]
                if is_prefill:
                    pre += env.now - t0
                if is_decode:
                    dec += env.now - t0
            latency.append(env.now - start)
            energy_j.append(energy + own_w * latency[-1])
            flops_n.append(flops)
            prefill.append(pre)
            decode.append(dec)
            if period is not None:
                rec.missed[step] = env.now > (step + 1) * period
        rec.latency_s[:], rec.energy_j[:], rec.flops[:] = latency, energy_j, flops_n
        rec.prefill_s[:], rec.decode_s[:] = prefill, decode

    def _chunk_detailed(self, index: int, jitter: float, step: int):
        """The same chunk kernel by kernel: the CPU enqueues units, a GPU process drains them."""
        env, rec = self.env, self.rec
        slowdown, share = self.states[self.bg_on]
        units = self.pricer.units(index, self.clock, share)
        queue = simpy.Store(env)
        kernels_of = [np.flatnonzero(units.kernel_unit == u) for u in range(len(units.cpu_s))]
        tag = {"step": step, "chunk": self.plan.chunks[index].name}

        def gpu():
            for unit in range(len(units.cpu_s)):
                yield queue.get()
                for k in kernels_of[unit]:
                    dur = units.kernel_s[k] * jitter
                    rec.trace.append(
                        (
                            "gpu",
                            units.kernel_names[k],
                            env.now,
                            dur,
                            {
                                "segment": units.kernel_segments[k],
                                "layer": units.kernel_layers[k],
                                **tag,
                            },
                        )
                    )
                    yield env.timeout(dur)

        drained = env.process(gpu())
        drain = units.finish_s(slowdown) * jitter
        self.meter.set(units.energy_j / drain if drain > 0 else 0.0)
        host = units.host_s * slowdown * jitter
        if host:
            rec.trace.append(("cpu", "host work", env.now, host, tag))
            yield env.timeout(host)
        for unit, cpu in enumerate(units.cpu_s):
            dur = cpu * slowdown * jitter
            rec.trace.append(("cpu", f"enqueue {units.unit_labels[unit]}", env.now, dur, tag))
            yield env.timeout(dur)
            queue.put(unit)
        yield drained
        return units.energy_j, units.flops

    # -- run ---------------------------------------------------------------------------------
    def run(self, detailed_steps: int = 0) -> Recorder:
        """Run every step of the plan; the first ``detailed_steps`` go kernel by kernel."""
        env = self.env
        # tqdm on stderr, silent when stderr is not a terminal (disable=None)
        self._bar = tqdm(total=self.plan.steps, unit="step", disable=None, leave=False,
                         file=sys.stderr, desc="emulating")  # fmt: skip
        env.process(self._background())
        if self.thermal is not None:
            self.rec.timeline.append((0.0, self.thermal.temp_c, self.clock))
            env.process(self._governor())
        else:
            self.rec.timeline.append((0.0, float("nan"), self.clock))
        done = env.process(self._inference(detailed_steps))
        env.run(until=done)
        self._bar.close()
        self.rec.thermal_shutdown = bool(self.thermal is not None and self.thermal.shutdown)
        self.rec.timeline.append(
            (env.now, self.thermal.temp_c if self.thermal else float("nan"), self.clock)
        )
        return self.rec


def _weights_by_instance(
    model, plan: StepPlan, precision: str | None, runtime: str
) -> dict[str, int]:
    """Stored weight bytes of every segment instance the plan runs (decoder once per layer), in
    the format ``runtime`` stores them (MLC quantizes lm_head too)."""
    per_segment = model.weight_bytes(precision, runtime=runtime)
    used = {p.segment for chunk in plan.chunks for p in chunk.passes}
    out = {}
    for seg in model.segments:
        name = seg["name"]
        if seg.get("shares_weights_with") in used:
            continue  # tied weights (e.g. lm_head = embedding) are stored once
        if name in used:
            copies = len(seg.get("layers", ())) if seg.get("role") == "decoder" else 1
            out[name] = int(per_segment.get(name, 0)) * max(copies, 1)
    return out


def plan_memory(model, plan: StepPlan, pricer: ChunkPricer, profile: Profile) -> MemoryReport:
    """Peak memory of the plan: weights used, worst chunk's activations, KV at the end."""
    decoders = {s["name"] for s in model.segments if s.get("role") == "decoder"}
    chunks, kv_pass = [], None
    for chunk in plan.chunks:
        passes = [pricer.kernels(p) for p in chunk.passes]
        chunks.append((passes, [p.segment in decoders for p in chunk.passes]))
        kv_pass = next(
            (ks for p, ks in zip(chunk.passes, passes, strict=True) if p.segment in decoders),
            kv_pass,
        )
    return peak_memory(
        weights_by_segment=_weights_by_instance(model, plan, pricer.precision, pricer.runtime.name),
        chunks=chunks,
        kv_pass=kv_pass,
        num_kv_layers=model.num_layers,
        cuda_reserved_gb=profile.cuda_reserved_gb,
        dram_gb=profile.dram_gb,
        os_reserved_gb=profile.os_reserved_gb,
    )


def emulate(
    model,
    plan: StepPlan,
    cfg: SimConfig,
    *,
    trace_out: str | None = None,
    inputs: dict | None = None,
) -> RunResult:
    """Run ``plan`` on ``model`` under ``cfg`` and collect the report (and a trace of step 0)."""
    sim = Simulator(model, plan, cfg)
    rec = sim.run(detailed_steps=1 if trace_out else 0)
    chunks = plan.chunks
    route0 = plan.routes[-1]
    result = RunResult(
        workload=plan.workload,
        latency_s=rec.latency_s,
        energy_j=rec.energy_j,
        flops=rec.flops,
        step_routes=plan.step_routes,
        route_layers=plan.route_layers,
        exit_layers=plan.exit_layers,
        memory=plan_memory(model, plan, sim.pricer, cfg.profile),
        timeline=rec.timeline,
        prefill_s=rec.prefill_s,
        decode_s=rec.decode_s,
        prefill_tokens=sum(chunks[i].prefill_tokens for i in route0),
        decode_tokens=sum(chunks[i].decode_tokens for i in route0),
        deadline_missed=rec.missed if cfg.period_ms else None,
        bg_on_fraction=rec.bg_on_s / sim.env.now if sim.env.now > 0 else 0.0,
        thermal_shutdown=rec.thermal_shutdown,
        inputs=dict(inputs or {}),
    )
    if trace_out:
        meta = {
            "device": f"{cfg.profile.name} {sim.mode.name}",
            "step": 0,
            "exit_layer": int(plan.route_layers[plan.step_routes[0]]),
        }
        write_trace(trace_out, rec.trace, meta)
    return result


def run_workload(
    model,
    workload: str,
    opts: WorkloadOptions,
    cfg: SimConfig,
    *,
    trace_out: str | None = None,
    inputs: dict | None = None,
) -> RunResult:
    """Plan the named workload (with the runtime's per-token host cost) and emulate it."""
    plan = build_plan(workload, model, opts, token_us=cfg.resolved_runtime().token_us)
    return emulate(model, plan, cfg, trace_out=trace_out, inputs=inputs)
