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

Memory does not grow with the run: steps are played in blocks of ``BLOCK_STEPS`` whose random
draws are made per block (``StepDraws``, the same numbers as one draw for the whole run) and
whose metrics are streamed (``orin_emu.stats``); the timeline is decimated as it is recorded.
"""

from __future__ import annotations

import copy
import math
import sys
from dataclasses import dataclass, field

import numpy as np
import simpy
from tqdm import tqdm

from orin_emu.breakdown import step_breakdown
from orin_emu.chrome_trace import write_trace
from orin_emu.errors import EmuError
from orin_emu.formats import WeightFormat, get_format
from orin_emu.manifest import SimModel
from orin_emu.memory import plan_memory
from orin_emu.power import Activity, ThermalModel, check_thermal_options, module_power_w
from orin_emu.pricing import ChunkPricer, PassKernels
from orin_emu.profile import PowerMode, Profile
from orin_emu.report import NoFit, RunResult
from orin_emu.runtime import NF4_KERNELS, Runtime, get_runtime
from orin_emu.stats import StepMetrics, Timeline
from orin_emu.workload import StepPlan, WorkloadOptions, build_plan, check_seed

BURST_MS = 100.0  # assumption: bursty co-located work (perception/SLAM) at ~10 Hz granularity
BG_DRAM_GBS_PER_CORE = 4.0  # assumption: mixed CPU work, ~1/4 of an A78AE core's stream bandwidth
JITTER_SIGMA = 0.01  # assumption: 1% run-to-run spread of a chunk's time (lognormal)
CFS_MIN_GRANULARITY_MS = 0.75  # Linux CFS default, scaled by 1 + log2(min(ncpu, 8))
BLOCK_STEPS = 4096  # steps per block of draws and metrics (and per progress-bar update)
SKIP_BLOCK = 1 << 16  # draws skipped per call when positioning a generator


def cfs_slice_s(cores: int) -> float:
    """CFS minimum granularity for ``cores`` CPUs (kernel default tunable scaling: log)."""
    return CFS_MIN_GRANULARITY_MS * (1 + math.log2(min(max(cores, 1), 8))) * 1e-3


@dataclass(frozen=True)
class SimConfig:
    """Everything that conditions a run besides the model and the workload plan.

    ``runtime`` and ``precision`` take registry entries (or their names, resolved here once).
    """

    profile: Profile
    power_mode: str | None = None
    runtime: Runtime | str = "tensorrt"
    precision: WeightFormat | str | None = None
    nf4_kernel: str = "bnb"
    cpu_load: float = 0.0
    ambient_c: float | None = None
    cooling: str | None = None
    clock_cap: float = 1.0
    thermal: bool = True
    thermal_start: str | float = "cold"  # "cold", "steady" or a temperature in C (power.py)
    period_ms: float | None = None
    seed: int = 0
    jitter: float = JITTER_SIGMA
    burst_ms: float = BURST_MS
    ignore_memory: bool = False  # emulate a configuration that does not fit in memory anyway

    def __post_init__(self) -> None:
        if isinstance(self.runtime, str):
            object.__setattr__(self, "runtime", get_runtime(self.runtime))
        if isinstance(self.precision, str):
            object.__setattr__(self, "precision", get_format(self.precision))
        checks = (
            ("--cpu-load", self.cpu_load, 0.0, 1.0),
            ("jitter", self.jitter, 0.0, 0.5),
            ("burst_ms", self.burst_ms, 1e-3, 1e6),
        )
        for flag, value, lo, hi in checks:
            if not (lo <= value <= hi):  # also rejects NaN
                raise EmuError(f"{flag} {value}: must be in [{lo}, {hi}]")
        if self.period_ms is not None and not 0.0 < self.period_ms <= 3.6e6:
            raise EmuError(f"--period-ms {self.period_ms}: must be in (0, 3600000]")
        if self.nf4_kernel not in NF4_KERNELS:
            raise EmuError(f"--nf4-kernel {self.nf4_kernel!r}: allowed: {', '.join(NF4_KERNELS)}")
        check_thermal_options(
            self.profile, self.ambient_c, self.cooling, self.clock_cap, self.thermal_start
        )
        if not self.thermal and self.thermal_start != "cold":
            raise EmuError(
                f"--thermal-start {self.thermal_start}: needs the thermal model (drop --no-thermal)"
            )
        self.profile.mode(self.power_mode)  # unknown power mode: EmuError naming the allowed
        check_seed(self.seed)

    @property
    def mode(self) -> PowerMode:
        return self.profile.mode(self.power_mode)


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


class StepDraws:
    """Per step and chunk: the jitter factor, 'descheduled at the sync' and the CFS wait
    fraction, handed out ``block(n)`` steps at a time. They are the numbers of one
    (steps, chunks) draw of each - lognormal jitters, then the hits' uniforms, then the waits'
    - from one stream: each kind is read from a copy of the generator positioned where its
    whole-run draw starts (a uniform double is one 64-bit PCG64 output, so ``advance``
    positions the waits; the jitters are skipped by drawing them)."""

    def __init__(self, seed: int, steps: int, chunks: int, sigma: float, p_hit: float):
        self.chunks, self.sigma, self.p_hit = chunks, sigma, p_hit
        rng = np.random.default_rng([seed, 2])
        self._jitter = copy.deepcopy(rng)
        n = steps * chunks
        for done in range(0, n if sigma else 0, SKIP_BLOCK):  # lognormal = exp(normal)
            rng.standard_normal(min(SKIP_BLOCK, n - done))
        self._hit, self._wait = rng, copy.deepcopy(rng)
        self._wait.bit_generator.advance(n)

    def block(self, steps: int) -> tuple[list, list, list]:
        """(jitter, hit, wait) of the next ``steps`` steps, as nested lists [step][chunk]."""
        shape = (steps, self.chunks)
        sigma = self.sigma
        jitter = self._jitter.lognormal(0.0, sigma, size=shape) if sigma else np.ones(shape)
        hit = self._hit.random(shape) < self.p_hit
        return jitter.tolist(), hit.tolist(), self._wait.random(shape).tolist()


@dataclass
class Recorder:
    """What a run produces, filled in by the inference process; memory does not grow with
    the steps (``metrics`` streams, ``timeline`` decimates) unless ``samples`` keeps every
    step's latency."""

    samples: bool = False
    metrics: StepMetrics = field(init=False)
    timeline: Timeline = field(default_factory=Timeline)  # (t, temp, clock) rows
    trace: list[tuple] = field(default_factory=list)  # (tid, name, start_s, dur_s, args)
    bg_on_s: float = 0.0
    peak_power_w: float = 0.0  # highest per-step average module power (background left out)
    thermal_shutdown: bool = False  # the junction reached shutdown_c (a real module powers off)

    def __post_init__(self) -> None:
        self.metrics = StepMetrics(self.samples)

    @property
    def latency_s(self) -> np.ndarray:
        return self.metrics.latency.values

    @property
    def energy_j(self) -> np.ndarray:
        return self.metrics.energy.values


@dataclass
class MachineState:
    """What the processes share (SimPy's machine-shop pattern): the background load writes
    ``background``, the governor writes ``clock_mhz``, the inference thread reads both when a
    chunk starts."""

    background: bool
    clock_mhz: float


class HostModel:
    """The CPU side in each background state: slowdown of host work, DRAM share left to the GPU,
    and module power without GPU kernels (cached per state and clock)."""

    def __init__(self, profile: Profile, mode: PowerMode):
        self.profile, self.mode, self.cores = profile, mode, mode.cpu_cores_online
        bg_bw = self.cores * BG_DRAM_GBS_PER_CORE / mode.dram_bw_gbs
        self.states = {  # background on? -> (CPU slowdown of host work, DRAM share of the GPU)
            False: (1.0, 1.0),
            True: ((self.cores + 1) / self.cores, max(0.1, 1 - bg_bw)),
        }
        self.slice_s = cfs_slice_s(self.cores)
        self._base_w: dict[tuple[bool, float], float] = {}

    def base_power_w(self, background: bool, clock_mhz: float) -> float:
        """Module power without GPU kernels: static, GPU idle, busy cores and their DRAM traffic.

        The inference thread holds one core throughout a step (CUDA's default sync spins);
        a burst adds every online core and its DRAM stream.
        """
        key = (background, clock_mhz)
        if key not in self._base_w:
            busy = 1 + (self.cores if background else 0)
            bg_bytes = self.cores * BG_DRAM_GBS_PER_CORE * 1e9 if background else 0.0
            act = Activity(cpu_cores_busy=busy, dram_bytes_per_s=bg_bytes)
            self._base_w[key] = module_power_w(self.profile, self.mode, clock_mhz, act)
        return self._base_w[key]


def background_load(env: simpy.Environment, state: MachineState, rec: Recorder, cfg: SimConfig):
    """On/off bursts of other processes (on-fraction = cpu_load); writes ``state.background``."""
    load, mean_on = cfg.cpu_load, cfg.burst_ms * 1e-3
    rng = np.random.default_rng([cfg.seed, 3])
    if load <= 0.0:
        return
    if load >= 1.0:
        state.background = True
        return
    mean_off = mean_on * (1.0 - load) / load
    state.background = bool(rng.random() < load)  # start in the stationary distribution
    while True:
        block = rng.exponential(1.0, size=256)
        for x in block:
            dt = x * (mean_on if state.background else mean_off)
            yield env.timeout(dt)
            if state.background:
                rec.bg_on_s += dt
            state.background = not state.background


def governor(
    env: simpy.Environment,
    state: MachineState,
    rec: Recorder,
    thermal: ThermalModel,
    meter: PowerMeter,
    host: HostModel,
    cap_mhz: float,
):
    """Each DVFS interval: last interval's power -> thermal model -> ``state.clock_mhz``."""
    dt = thermal.interval_s
    while True:
        yield env.timeout(dt)
        watts = host.base_power_w(state.background, state.clock_mhz) + meter.take() / dt
        thermal.step(dt, watts)
        state.clock_mhz = min(thermal.clock_mhz, cap_mhz)
        rec.timeline.append((env.now, thermal.temp_c, state.clock_mhz))


class Simulator:
    """One emulated run of ``plan`` on ``model`` under ``cfg``; call :meth:`run` once."""

    def __init__(self, model: SimModel, plan: StepPlan, cfg: SimConfig, samples: bool = False):
        self.plan, self.cfg = plan, cfg
        self.profile, self.mode, self.runtime = cfg.profile, cfg.mode, cfg.runtime
        kernels = PassKernels(model, plan, cfg.runtime, cfg.precision, cfg.nf4_kernel)
        self.pricer = ChunkPricer(kernels, plan, self.profile, self.mode)
        self.env = simpy.Environment()
        self.meter = PowerMeter(self.env)
        self.host = HostModel(self.profile, self.mode)
        self.cap_mhz = self.mode.gpu_clock_steps_mhz[self.mode.cap_level(cfg.clock_cap)]
        self.thermal = self._make_thermal() if cfg.thermal else None
        clock = self.cap_mhz if self.thermal is None else min(self.thermal.clock_mhz, self.cap_mhz)
        self.state = MachineState(background=False, clock_mhz=clock)
        self._costs: dict[tuple[int, float, bool], tuple[float, float, float]] = {}
        self._phase = [(c.prefill_tokens > 0, c.decode_tokens > 0) for c in plan.chunks]
        self.rec = Recorder(samples)

    def _make_thermal(self) -> ThermalModel:
        thermal = ThermalModel(
            self.profile,
            self.mode,
            ambient_c=self.cfg.ambient_c,
            cooling=self.cfg.cooling,
            clock_cap=self.cfg.clock_cap,
        )
        thermal.start(self.cfg.thermal_start, self._mean_power_w)
        return thermal

    def _mean_power_w(self, clock_mhz: float) -> float:
        """Mean module power of the plan's steps at a GPU clock, as the governor integrates it:
        each route weighted by the steps that take it, a step lasting at least the control
        period, background bursts at their on-fraction (their slowdown left out)."""
        plan, load = self.plan, self.cfg.cpu_load
        base = (1 - load) * self.host.base_power_w(False, clock_mhz)
        base += load * self.host.base_power_w(True, clock_mhz)
        sync = self.runtime.sync_us * 1e-6 * self.pricer.cpu_scale
        period = self.cfg.period_ms * 1e-3 if self.cfg.period_ms else 0.0
        counts = np.bincount(plan.step_routes, minlength=len(plan.routes)).tolist()
        wall = joules = 0.0
        for route, n in zip(plan.routes, counts, strict=True):
            units = [self.pricer.units(i, clock_mhz, 1.0) for i in route]
            wall += n * max(sum(u.finish_s(1.0) + sync for u in units), period)
            joules += n * sum(u.energy_j for u in units)
        return base + joules / wall if wall > 0 else base

    def _cost(self, index: int) -> tuple[float, float, float]:
        """(GPU drain time, dynamic energy, FLOPs) of a chunk in the current state, cached."""
        state = self.state
        key = (index, state.clock_mhz, state.background)
        cost = self._costs.get(key)
        if cost is None:
            slowdown, share = self.host.states[state.background]
            units = self.pricer.units(index, state.clock_mhz, share)
            cost = (units.finish_s(slowdown), units.energy_j, units.flops)
            self._costs[key] = cost
        return cost

    def _sync_s(self, hit: bool, wait: float) -> float:
        """Host side of the D2H sync, plus the CFS wait when a burst had descheduled us."""
        background = self.state.background
        slowdown = self.host.states[background][0]
        sync = slowdown * self.runtime.sync_us * 1e-6 * self.pricer.cpu_scale
        return sync + (wait * self.host.slice_s if (hit and background) else 0.0)

    def _inference(self, detailed_steps: int):
        """The inference thread: steps in blocks, each step a route of chunks."""
        plan = self.plan
        p_hit = 1.0 / (self.host.cores + 1)
        draws = StepDraws(self.cfg.seed, plan.steps, len(plan.chunks), self.cfg.jitter, p_hit)
        period = self.cfg.period_ms * 1e-3 if self.cfg.period_ms else None
        own_w = self.host.base_power_w(False, self.state.clock_mhz)  # background left out
        for first in range(0, plan.steps, BLOCK_STEPS):
            routes = plan.step_routes[first : first + BLOCK_STEPS].tolist()  # lists index faster
            self._bar.update(len(routes))
            jitter, hit, wait = draws.block(len(routes))
            rows, misses = [], 0
            for i, route in enumerate(routes):
                step = first + i
                if period is not None and self.env.now < step * period:
                    self.meter.set(0.0)
                    yield self.env.timeout(step * period - self.env.now)
                start = self.env.now
                draw = (jitter[i], hit[i], wait[i])
                energy, flops, pre, dec = yield from self._step(step, route, draw, detailed_steps)
                latency = self.env.now - start
                rows.append((latency, energy + own_w * latency, flops, pre, dec))
                misses += int(period is not None and self.env.now > (step + 1) * period)
            self.rec.metrics.add(*zip(*rows, strict=True), misses=misses)
            peak = max((e / t for t, e, *_ in rows if t > 0), default=0.0)
            self.rec.peak_power_w = max(self.rec.peak_power_w, float(peak))

    def _step(self, step: int, route: int, draw: tuple[list, list, list], detailed_steps: int):
        """One step's chunks (one event each, or kernel by kernel in the first
        ``detailed_steps``): (energy, FLOPs, prefill s, decode s)."""
        env, meter, timeout = self.env, self.meter, self.env.timeout
        jitter, hit, wait = draw
        energy = flops = pre = dec = 0.0
        for index in self.plan.routes[route]:
            t0, j = env.now, jitter[index]
            sync = self._sync_s(hit[index], wait[index])  # state at chunk start
            if step < detailed_steps:
                joules, work = yield from self._chunk_detailed(index, j, step)
                self.rec.trace.append(("cpu", "sync (device-to-host)", env.now, sync, {}))
                meter.set(0.0)
                yield timeout(sync)
            else:  # one event: the pipeline's drain time, then the sync
                drain, joules, work = self._cost(index)
                busy = drain * j + sync
                meter.set(joules / busy if busy > 0 else 0.0)
                yield timeout(busy)
            energy += joules
            flops += work
            is_prefill, is_decode = self._phase[index]
            pre += env.now - t0 if is_prefill else 0.0
            dec += env.now - t0 if is_decode else 0.0
        return energy, flops, pre, dec

    def _chunk_detailed(self, index: int, jitter: float, step: int):
        """The same chunk kernel by kernel: the CPU enqueues units, a GPU process drains them."""
        env, rec = self.env, self.rec
        slowdown, share = self.host.states[self.state.background]
        units = self.pricer.units(index, self.state.clock_mhz, share)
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
                                "node": units.kernel_nodes[k],
                                "flops": units.kernel_flops[k],
                                "bytes": units.kernel_bytes[k],
                                "bound": units.kernel_bounds[k],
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
            rec.trace.append(("cpu", units.unit_labels[unit], env.now, dur, tag))
            yield env.timeout(dur)
            queue.put(unit)
        yield drained
        return units.energy_j, units.flops

    # -- run ---------------------------------------------------------------------------------
    def run(self, detailed_steps: int = 0) -> Recorder:
        """Run every step of the plan; the first ``detailed_steps`` go kernel by kernel."""
        env, state, rec, thermal = self.env, self.state, self.rec, self.thermal
        # tqdm on stderr, silent when stderr is not a terminal (disable=None)
        self._bar = tqdm(total=self.plan.steps, unit="step", disable=None, leave=False,
                         file=sys.stderr, desc="emulating")  # fmt: skip
        env.process(background_load(env, state, rec, self.cfg))
        if thermal is not None:
            rec.timeline.append((0.0, thermal.temp_c, state.clock_mhz))
            env.process(governor(env, state, rec, thermal, self.meter, self.host, self.cap_mhz))
        else:
            rec.timeline.append((0.0, float("nan"), state.clock_mhz))
        done = env.process(self._inference(detailed_steps))
        env.run(until=done)
        self._bar.close()
        rec.thermal_shutdown = bool(thermal is not None and thermal.shutdown)
        rec.timeline.append((env.now, thermal.temp_c if thermal else float("nan"), state.clock_mhz))
        return rec


def _throughput_unit(model: SimModel, cfg: SimConfig) -> str:
    """TOPS where the priced weight format does its GEMMs in integer math, else TFLOPS."""
    fmt = cfg.precision
    if fmt is None and model.manifest.precision:
        fmt = get_format(model.manifest.precision)
    return "TOPS" if fmt is not None and fmt.int8_activations else "TFLOPS"


def emulate(
    model: SimModel,
    plan: StepPlan,
    cfg: SimConfig,
    *,
    trace_out: str | None = None,
    trace_steps: int = 1,
    inputs: dict | None = None,
    samples: bool = False,
    breakdown: bool = False,
) -> RunResult | NoFit:
    """Run ``plan`` on ``model`` under ``cfg`` and collect the report (and a trace of the first
    ``trace_steps`` steps); ``samples`` keeps every step's latency (8 bytes a step) for
    ``summary(samples=True)``; ``breakdown`` adds the kernels of one full-depth step.

    A configuration whose peak memory exceeds the module's usable DRAM is not run (a real
    module fails to load it): the result is a ``NoFit``, unless ``cfg.ignore_memory``."""
    if trace_out and not 1 <= trace_steps <= plan.steps:
        raise EmuError(f"--trace-steps {trace_steps}: must be in [1, --steps {plan.steps}]")
    memory = plan_memory(model, plan, cfg.runtime, cfg.precision, cfg.nf4_kernel, cfg.profile)
    if not (memory.fits or cfg.ignore_memory):
        return NoFit(workload=plan.workload, memory=memory, inputs=dict(inputs or {}))
    sim = Simulator(model, plan, cfg, samples)
    rec = sim.run(detailed_steps=trace_steps if trace_out else 0)
    chunks = plan.chunks
    route0 = plan.routes[-1]
    result = RunResult(
        workload=plan.workload,
        metrics=rec.metrics,
        route_counts=np.bincount(plan.step_routes, minlength=len(plan.routes)),
        route_layers=plan.route_layers,
        exit_layers=plan.exit_layers,
        memory=memory,
        timeline=rec.timeline,
        prefill_tokens=sum(chunks[i].prefill_tokens for i in route0),
        decode_tokens=sum(chunks[i].decode_tokens for i in route0),
        deadline=bool(cfg.period_ms),
        bg_on_fraction=rec.bg_on_s / sim.env.now if sim.env.now > 0 else 0.0,
        thermal_shutdown=rec.thermal_shutdown,
        inputs=dict(inputs or {}),
        power_budget_w=sim.mode.power_budget_w,
        peak_power_w=rec.peak_power_w,
        throughput_unit=_throughput_unit(model, cfg),
        duration_s=sim.env.now,
        thermal_tau_s=sim.thermal.rc.time_constants_s[1] if sim.thermal else None,
        thermal_start=cfg.thermal_start,
        breakdown=step_breakdown(sim.pricer, plan, sim.cap_mhz) if breakdown else None,
        depth_source=plan.meta.get("depth_source", ""),
    )
    if trace_out:
        meta = {
            "device": f"{cfg.profile.name} {sim.mode.name}",
            "steps": trace_steps,
            "exit_layers": [int(plan.route_layers[r]) for r in plan.step_routes[:trace_steps]],
        }
        write_trace(trace_out, rec.trace, meta)
    return result


def run_workload(
    model: SimModel,
    workload: str,
    opts: WorkloadOptions,
    cfg: SimConfig,
    *,
    inputs: dict | None = None,
    **kwargs,
) -> RunResult | NoFit:
    """Plan the named workload (with the runtime's per-token host cost) and emulate it;
    ``kwargs`` are :func:`emulate`'s (trace, samples, breakdown)."""
    plan = build_plan(workload, model, opts, token_us=cfg.runtime.token_us)
    return emulate(model, plan, cfg, inputs=inputs, **kwargs)
