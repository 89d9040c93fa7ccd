"""Per-run results: latency distribution, memory, throughput, energy, exits, timelines.

``RunResult.summary()`` is the JSON object of the CLI contract (``edgenav emulate --json``);
``RunResult.table()`` the readable form. Rates that a workload does not define are ``None``.
The per-step metrics are streamed (``orin_emu.stats``: exact up to ``EXACT_SAMPLES`` steps,
quantiles within ``SKETCH_ALPHA`` beyond); ``summary(samples=True)`` adds every step's latency,
which the run must have kept (``emulate(..., samples=True)``, ``--samples``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orin_emu.breakdown import StepBreakdown
from orin_emu.memory import MemoryReport
from orin_emu.stats import Series, StepMetrics, Timeline

# exp(-3) = 5%: after three of the slow (heatsink) time constants the temperature rise is within
# 5% of its steady state, the usual "settled" criterion for a first-order response.
SETTLE_TIME_CONSTANTS = 3.0


def _timeline_json(rows: list[tuple[float, float, float]]) -> dict[str, list[float | None]]:
    def num(x: float) -> float | None:
        return None if math.isnan(x) else round(float(x), 6)

    return {
        "t_s": [num(r[0]) for r in rows],
        "temp_c": [num(r[1]) for r in rows],
        "clock_mhz": [num(r[2]) for r in rows],
    }


def _power_text(pw: dict, mode: str | None) -> str:
    text = f"mean {pw['mean']:.1f} W  peak {pw['peak']:.1f} W"
    if pw["budget"] is None:
        return text
    verdict = "within" if pw["within_budget"] else "OVER"
    return f"{text}  ({verdict} the {mode} budget of {pw['budget']:.0f} W)"


def fallback_line(counts: dict[str, int]) -> str:
    """The report line: 3 ops of 2 kinds priced by fallback: Foo (2), Bar (1) (most first)."""
    total, kinds = sum(counts.values()), len(counts)
    by_count = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    listed = ", ".join(f"{op} ({n})" for op, n in by_count)
    return (
        f"{total} op{'s' * (total != 1)} of {kinds} kind{'s' * (kinds != 1)} priced by fallback:"
        f" {listed} (memory bound: no cost function; --strict-ops refuses them)"
    )


@dataclass
class RunResult:
    """Everything one emulated run produced: streamed per-step metrics, steps per route."""

    workload: str
    metrics: StepMetrics
    route_counts: np.ndarray  # [routes] steps that took each route
    route_layers: tuple[int, ...]
    exit_layers: tuple[int, ...]
    memory: MemoryReport
    timeline: Timeline
    prefill_tokens: int = 0  # per step
    decode_tokens: int = 0  # per step
    deadline: bool = False  # steps had a control period (misses are counted)
    bg_on_fraction: float = 0.0
    thermal_shutdown: bool = False
    inputs: dict = field(default_factory=dict)
    power_budget_w: float | None = None  # the power mode's module budget
    peak_power_w: float = 0.0  # highest per-step average module power
    throughput_unit: str = "TFLOPS"  # "TOPS" where the priced format does integer math
    duration_s: float = 0.0  # emulated time of the whole run
    thermal_tau_s: float | None = None  # the thermal model's slow time constant (None: off)
    thermal_start: str | float = "cold"  # the state the run started in (power.THERMAL_STARTS)
    breakdown: StepBreakdown | None = None  # one full-depth step kernel by kernel, on request
    depth_source: str = ""  # where nav-step's exit depths came from ("" for other workloads)
    fallback_ops: dict[str, int] = field(default_factory=dict)  # op -> nodes priced by fallback

    @property
    def latency_s(self) -> np.ndarray:
        """Every step's latency (s), where the run kept them (see the module docstring)."""
        return self.metrics.latency.values

    @property
    def exit_ratio(self) -> dict:
        """Fraction of steps that left early, overall and per exit layer."""
        n = self.metrics.steps
        counts = self.route_counts.tolist()
        per = {str(layer): counts[i] / n for i, layer in enumerate(self.exit_layers)}
        early = sum(counts[: len(self.exit_layers)]) / n if self.exit_layers else 0.0
        return {"early": early if n else 0.0, "per_exit": per}

    def _rate(self, tokens: int, seconds: Series) -> float | None:
        if self.workload != "llm-decode" or tokens <= 0 or seconds.sum() <= 0:
            return None
        return float(tokens * seconds.count / seconds.sum())

    def power(self) -> dict:
        """Module power while steps run (energy / latency, background load left out, as in
        ``energy_mj_per_step``) against the power mode's budget."""
        m = self.metrics
        total_s = m.latency.sum()
        mean = float(m.energy.sum() / total_s) if total_s > 0 else 0.0
        peak, budget = float(self.peak_power_w), self.power_budget_w
        return {
            "mean": mean,
            "peak": peak,
            "budget": budget,
            "within_budget": bool(budget is None or max(mean, peak) <= budget),
        }

    def warnings(self) -> list[str]:
        """What makes the figures less than they seem: ops priced by the fallback, a
        configuration emulated although it does not fit (``ignore_memory``), power over budget,
        an unsettled thermal state."""
        out = [fallback_line(self.fallback_ops)] if self.fallback_ops else []
        if not self.memory.fits:
            out.append(
                f"{self.memory.no_fit_text()}: a real module would fail to load it "
                "(emulated anyway, --ignore-memory)"
            )
        pw = self.power()
        mode = self.inputs.get("power_mode", "this")
        if not pw["within_budget"]:
            which = "mean" if pw["mean"] > pw["budget"] else "peak"
            out.append(
                f"{which} power {max(pw['mean'], pw['peak']):.1f} W exceeds the {mode} mode's "
                f"budget of {pw['budget']:.0f} W: a real module would cap its clocks"
            )
        settle = self.settle_s
        if settle is not None and self.duration_s < settle and self.thermal_start != "steady":
            step_s = self.duration_s / max(self.metrics.steps, 1)
            need = math.ceil(settle / step_s) if step_s > 0 else 0
            out.append(
                f"the run emulates {self.duration_s:.3g} s, short of the {settle:.0f} s the "
                f"thermal model needs to approach steady state ({SETTLE_TIME_CONSTANTS:g} x "
                f"its {self.thermal_tau_s:.0f} s heatsink time constant): temperature and "
                f"throttling are not settled; start from the steady state with --thermal-start "
                f"steady, or run more --steps (about {need})"
            )
        return out

    @property
    def settle_s(self) -> float | None:
        """Emulated time after which the thermal state is within 5% of steady (None: off)."""
        return None if self.thermal_tau_s is None else SETTLE_TIME_CONSTANTS * self.thermal_tau_s

    def summary(self, samples: bool = False) -> dict:
        """The contract's JSON object: metrics first, then the inputs echoed; ``samples`` adds
        ``latency_samples_ms`` (every step)."""
        m = self.metrics
        total_s = m.latency.sum()
        layers = int(np.dot(self.route_counts, self.route_layers))
        out = {
            "fits": self.memory.fits,
            "latency_ms": m.latency.summary(scale=1e3),
            "peak_memory_gb": self.memory.total_bytes / 1e9,
            "achieved_tflops": float(m.flops.sum() / total_s / 1e12) if total_s > 0 else 0.0,
            "throughput_unit": self.throughput_unit,  # of achieved_tflops: TOPS for integer math
            "power_w": self.power(),
            "energy_mj_per_step": float(m.energy.mean() * 1e3),
            "decode_tokens_per_s": self._rate(self.decode_tokens, m.decode),
            "prefill_tokens_per_s": self._rate(self.prefill_tokens, m.prefill),
            "exit_ratio": self.exit_ratio,
            "mean_exit_layer": layers / m.steps,
            "depth_source": self.depth_source or None,
            "memory": self.memory.to_dict(),
            "steps": m.steps,
            "cpu_load_measured": self.bg_on_fraction,
            "thermal_shutdown": self.thermal_shutdown,
            "timeline": _timeline_json(self.timeline.rows()),
            "emulated_s": self.duration_s,
            "thermal_settle_s": self.settle_s,
            "fallback_ops": dict(self.fallback_ops),
            "warnings": self.warnings(),
        }
        if samples:
            out["latency_samples_ms"] = [round(x * 1e3, 6) for x in self.latency_s.tolist()]
        if self.deadline:
            out["deadline_miss_ratio"] = m.misses / m.steps
        if self.breakdown is not None:
            out |= self.breakdown.to_dict()
        out["inputs"] = dict(self.inputs)
        return out

    def table(self) -> str:
        """A plain-text report for a terminal."""
        s = self.summary()
        lat = s["latency_ms"]
        temps = [t for t in s["timeline"]["temp_c"] if t is not None]
        clocks = [c for c in s["timeline"]["clock_mhz"] if c is not None]
        mem = s["memory"]
        inp = self.inputs
        rows = [
            ("model", f"{inp.get('model', '?')}  ({inp.get('precision')}, {inp.get('runtime')})"),
            ("device", f"{inp.get('profile')}  {inp.get('power_mode')}"),
            ("workload", f"{self.workload}  x {s['steps']} steps"),
            ("latency ms", "  ".join(f"{k} {v:.2f}" for k, v in lat.items())),
            (
                "peak memory",
                f"{s['peak_memory_gb']:.2f} GB  (weights {mem['weights_gb']:.2f}, "
                f"activations {mem['activations_gb']:.3f}, KV {mem['kv_cache_gb']:.3f}, "
                f"runtime {mem['runtime_reserved_gb']:.2f}; "
                f"{'fits' if mem['fits'] else 'DOES NOT FIT'} in "
                f"{mem['available_gb']:.1f} GB)",
            ),
            ("achieved", f"{s['achieved_tflops']:.2f} {s['throughput_unit']}"),
            ("energy", f"{s['energy_mj_per_step']:.1f} mJ/step"),
            ("power", _power_text(s["power_w"], inp.get("power_mode"))),
        ]
        if "parts" in inp:  # which parts are stored in which format
            rows.insert(1, ("parts", ", ".join(f"{k} {v}" for k, v in inp["parts"].items())))
        if s["decode_tokens_per_s"] is not None:
            rows.append(
                (
                    "tokens/s",
                    f"decode {s['decode_tokens_per_s']:.1f}  "
                    f"prefill {s['prefill_tokens_per_s']:.1f}",
                )
            )
        if self.exit_layers:
            per = ", ".join(f"L{k}: {v:.1%}" for k, v in s["exit_ratio"]["per_exit"].items())
            rows.append(
                (
                    "early exits",
                    f"{s['exit_ratio']['early']:.1%}  ({per}); "
                    f"mean depth {s['mean_exit_layer']:.1f}",
                )
            )
        if self.depth_source:
            rows.append(("depth", self.depth_source))
        if temps:
            rows.append(
                ("temperature", f"{temps[0]:.1f} -> {temps[-1]:.1f} C (max {max(temps):.1f})")
            )
        if clocks:
            rows.append(
                ("GPU clock", f"{clocks[0]:.0f} -> {clocks[-1]:.0f} MHz (min {min(clocks):.0f})")
            )
        if self.thermal_shutdown:
            rows.append(
                (
                    "THERMAL",
                    "junction reached the shutdown temperature: a real module would power off",
                )
            )
        if "deadline_miss_ratio" in s:
            rows.append(("deadline misses", f"{s['deadline_miss_ratio']:.1%}"))
        rows += [("WARNING", w) for w in s["warnings"]]
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


@dataclass
class NoFit:
    """A configuration whose peak memory exceeds the module's usable DRAM: a real module fails
    to load it, so nothing was emulated and there are no latency, power or energy figures."""

    workload: str
    memory: MemoryReport
    inputs: dict = field(default_factory=dict)
    breakdown: None = None  # nothing ran

    def summary(self, samples: bool = False) -> dict:
        """The contract's JSON object of a configuration that does not fit: ``fits`` false,
        the memory decomposition, no latency fields (``samples``: there are none)."""
        return {
            "fits": False,
            "does_not_fit": self.memory.no_fit_text(),
            "peak_memory_gb": self.memory.total_bytes / 1e9,
            "memory": self.memory.to_dict(),
            "inputs": dict(self.inputs),
        }

    def table(self) -> str:
        return self.memory.no_fit_text()
