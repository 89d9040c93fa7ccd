"""Emulator speed: steps/s of the issue's configuration, and the cost of building its traces.

Configuration (issue 2, "Performance"): nav-step, openvla-7b at nf4, exits 6/12/18 with
probabilities 0.3/0.1/0.05, --cpu-load 0.7, thermal on, AGX Orin 64GB MAXN, TensorRT.

1. Trace build from scratch: weightless export of openvla-7b (with the action heads) and every
   segment traced + lowered into fresh, empty caches (target < 60 s).
2. Emulated steps per second from cached traces, one process, one core (target >= 20,000):
   - "loop": the SimPy run alone (Simulator.run), chunk costs already priced;
   - "end to end": a fresh Simulator incl. pricing every chunk it meets, and the report.
Run: ``.venv/bin/python benchmarks/bench_emulator.py [--steps N]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

EXITS, PROBS = (6, 12, 18), (0.3, 0.1, 0.05)


def build_from_scratch(tmp: Path):
    """Export + trace + lower everything nav-step needs, with empty caches; returns model, times."""
    os.environ["EDGENAV_CACHE"] = str(tmp / "edgenav")
    os.environ["ORIN_EMU_CACHE"] = str(tmp / "orin_emu")
    from edgenav.model.arch_export import export_arch
    from orin_emu.formats import get_format
    from orin_emu.pricing import PassKernels
    from orin_emu.runtime import get_runtime
    from orin_emu.segments import SegmentedModel
    from orin_emu.workload import WorkloadOptions, build_plan

    t0 = time.perf_counter()
    manifest = export_arch("openvla-7b", EXITS)
    t1 = time.perf_counter()
    model = SegmentedModel.load(manifest)
    plan = build_plan("nav-step", model, WorkloadOptions(steps=1, exit_layers=EXITS,
                                                         exit_probs=PROBS))  # fmt: skip
    nf4 = get_format("nf4")
    kernels = PassKernels(model, plan, get_runtime("tensorrt"), nf4, "bnb")
    for chunk in plan.chunks:
        for p in chunk.passes:
            kernels(p)
    model.weight_bytes(nf4)
    t2 = time.perf_counter()
    return manifest, t1 - t0, t2 - t1


def _rate(steps: int, fn) -> tuple[float, float]:
    """(steps per wall second, steps per CPU second of this process) of ``fn()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return steps / (time.perf_counter() - wall), steps / (time.process_time() - cpu)


def steps_per_second(manifest: Path, steps: int) -> tuple[tuple, tuple, dict]:
    from orin_emu.profile import load_profile
    from orin_emu.segments import SegmentedModel
    from orin_emu.sim import SimConfig, Simulator, emulate
    from orin_emu.workload import WorkloadOptions, build_plan

    model = SegmentedModel.load(manifest)  # a new object: kernels come from the disk cache
    opts = WorkloadOptions(steps=steps, exit_layers=EXITS, exit_probs=PROBS, seed=0)
    plan = build_plan("nav-step", model, opts)
    cfg = SimConfig(profile=load_profile("jetson-agx-orin-64gb"), precision="nf4", cpu_load=0.7,
                    seed=0)  # fmt: skip
    out = {}
    end_to_end = _rate(steps, lambda: out.setdefault("s", emulate(model, plan, cfg).summary()))
    first = Simulator(model, plan, cfg)  # price every state this run meets, then time a twin
    first.run()
    warm = Simulator(model, plan, cfg)
    warm.pricer, warm._costs = first.pricer, first._costs
    return _rate(steps, warm.run), end_to_end, out["s"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        manifest, export_s, trace_s = build_from_scratch(Path(tmp))
        print(
            f"openvla-7b traces from scratch: export {export_s:.1f} s + trace/lower "
            f"{trace_s:.1f} s = {export_s + trace_s:.1f} s (target < 60 s)"
        )
        loop, e2e, summary = steps_per_second(manifest, args.steps)
    lat = summary["latency_ms"]
    print(f"nav-step openvla-7b nf4, exits 6/12/18, cpu-load 0.7, thermal on, {args.steps} steps:")
    print("  emulated steps/s     per wall s   per CPU s   (target >= 20,000; the CPU figure")
    print("                                                is this process alone on a shared host)")
    print(f"  simulation loop    {loop[0]:12,.0f} {loop[1]:11,.0f}")
    print(
        f"  end to end         {e2e[0]:12,.0f} {e2e[1]:11,.0f}   (kernels from disk cache, "
        "pricing, memory, report)"
    )
    print(
        f"  latency ms mean {lat['mean']:.1f} p95 {lat['p95']:.1f}; "
        f"exit ratio {summary['exit_ratio']['early']:.3f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
