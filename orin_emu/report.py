"""Per-run results: latency distribution, memory, throughput, energy, exits, timelines.

``RunResult.summary()`` is the JSON object of the CLI contract (``edgenav emulate --json``);
``RunResult.table()`` the readable form. Rates that a workload does not define are ``None``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orin_emu.memory import MemoryReport

TIMELINE_POINTS = 200  # clock/temperature timelines are thinned to about this many points


def latency_stats_ms(latency_s: np.ndarray) -> dict[str, float]:
    ms = np.asarray(latency_s, dtype=np.float64) * 1e3
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {
        "mean": float(ms.mean()),
        "p50": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "min": float(ms.min()),
        "max": float(ms.max()),
    }


def _thin(rows: list[tuple[float, float, float]]) -> dict[str, list[float | None]]:
    stride = max(1, math.ceil(len(rows) / TIMELINE_POINTS))
    picked = rows[::stride] + ([rows[-1]] if rows and (len(rows) - 1) % stride else [])

    def num(x: float) -> float | None:
        return None if math.isnan(x) else round(float(x), 6)

    return {
        "t_s": [num(r[0]) for r in picked],
        "temp_c": [num(r[1]) for r in picked],
        "clock_mhz": [num(r[2]) for r in picked],
    }


@dataclass
class RunResult:
    """Everything one emulated run produced (arrays are per step)."""

    workload: str
    latency_s: np.ndarray
    energy_j: np.ndarray
    flops: np.ndarray
    step_routes: np.ndarray
    route_layers: tuple[int, ...]
    exit_layers: tuple[int, ...]
    memory: MemoryReport
    timeline: list[tuple[float, float, float]]
    prefill_s: np.ndarray
    decode_s: np.ndarray
    prefill_tokens: int = 0  # per step
    decode_tokens: int = 0  # per step
    deadline_missed: np.ndarray | None = None
    bg_on_fraction: float = 0.0
    thermal_shutdown: bool = False
    inputs: dict = field(default_factory=dict)

    @property
    def exit_ratio(self) -> dict:
        """Fraction of steps that left early, overall and per exit layer."""
        n = len(self.step_routes)
        per = {
            str(layer): float(np.mean(self.step_routes == i))
            for i, layer in enumerate(self.exit_layers)
        }
        early = (
            float(np.mean(self.step_routes < len(self.exit_layers))) if self.exit_layers else 0.0
        )
        return {"early": early if n else 0.0, "per_exit": per}

    def _rate(self, tokens: int, seconds: np.ndarray) -> float | None:
        if self.workload != "llm-decode" or tokens <= 0 or seconds.sum() <= 0:
            return None
        return float(tokens * len(seconds) / seconds.sum())

    def summary(self) -> dict:
        """The contract's JSON object: metrics first, then the inputs echoed."""
        total_s = float(self.latency_s.sum())
        out = {
            "latency_ms": latency_stats_ms(self.latency_s),
            "peak_memory_gb": self.memory.total_bytes / 1e9,
            "achieved_tflops": float(self.flops.sum() / total_s / 1e12) if total_s > 0 else 0.0,
            "energy_mj_per_step": float(self.energy_j.mean() * 1e3),
            "decode_tokens_per_s": self._rate(self.decode_tokens, self.decode_s),
            "prefill_tokens_per_s": self._rate(self.prefill_tokens, self.prefill_s),
            "exit_ratio": self.exit_ratio,
            "mean_exit_layer": float(np.asarray(self.route_layers)[self.step_routes].mean()),
            "memory": self.memory.to_dict(),
            "steps": int(len(self.latency_s)),
            "cpu_load_measured": self.bg_on_fraction,
            "thermal_shutdown": self.thermal_shutdown,
            "timeline": _thin(self.timeline),
            "latency_samples_ms": [round(float(x) * 1e3, 6) for x in self.latency_s],
        }
        if self.deadline_missed is not None:
            out["deadline_miss_ratio"] = float(np.mean(self.deadline_missed))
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
            ("achieved", f"{s['achieved_tflops']:.2f} TFLOPS"),
            ("energy", f"{s['energy_mj_per_step']:.1f} mJ/step"),
        ]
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
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
