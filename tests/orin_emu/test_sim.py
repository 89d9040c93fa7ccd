"""Simulator behaviour on a small synthetic model: determinism, load, thermals, exits, modes."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import orin_emu
from orin_emu.errors import EmuError
from orin_emu.hardware import KernelTable
from orin_emu.memory import plan_memory
from orin_emu.profile import load_profile
from orin_emu.runtime import get_runtime
from orin_emu.segments import SegmentedModel
from orin_emu.sim import SimConfig, Simulator, emulate
from orin_emu.workload import WorkloadOptions, build_plan

EXITS = (2, 4, 6)
PROBS = (0.3, 0.2, 0.1)
DECODE_GRAPHS = Path(orin_emu.__file__).parent / "data" / "decode_graphs"


@pytest.fixture(scope="module")
def profile():
    return load_profile("jetson-agx-orin-64gb")


@pytest.fixture
def model(fake_model):
    return fake_model(layers=8, d=512, exits=EXITS)


def nav_plan(model, steps=200, seed=0, probs=PROBS):
    opts = WorkloadOptions(steps=steps, exit_layers=EXITS, exit_probs=probs, seed=seed)
    return build_plan("nav-step", model, opts)


def latencies(model, plan, profile, detailed=0, **cfg):
    sim = Simulator(model, plan, SimConfig(profile=profile, **cfg))
    return sim.run(detailed_steps=detailed).latency_s.copy()


def test_same_seed_same_numbers_other_seed_other_noise(model, profile):
    plan = nav_plan(model)
    a = latencies(model, plan, profile, cpu_load=0.5, seed=1)
    b = latencies(model, plan, profile, cpu_load=0.5, seed=1)
    c = latencies(model, plan, profile, cpu_load=0.5, seed=2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    other = nav_plan(model, seed=5)
    assert not np.array_equal(other.step_routes, plan.step_routes)


def test_cpu_load_slows_steps(model, profile):
    plan = nav_plan(model, steps=400)
    idle = latencies(model, plan, profile, cpu_load=0.0, thermal=False)
    busy = latencies(model, plan, profile, cpu_load=0.9, thermal=False)
    assert busy.mean() > idle.mean() * 1.02
    eager_idle = latencies(model, plan, profile, runtime="torch-eager", thermal=False)
    assert eager_idle.mean() > idle.mean()  # per-op dispatch costs more host time


def test_hot_ambient_throttles(model, profile):
    # A tiny heat capacity makes the junction follow power within a few control periods.
    fast = replace(profile, thermal=replace(profile.thermal, c_j_per_c=0.05))
    plan = nav_plan(model, steps=3000, probs=(0.0, 0.0, 0.0))
    cool = Simulator(model, plan, SimConfig(profile=fast, ambient_c=20.0, jitter=0.0)).run()
    hot = Simulator(model, plan, SimConfig(profile=fast, ambient_c=85.0, jitter=0.0)).run()
    hot_clocks = [c for _, _, c in hot.timeline]
    assert min(hot_clocks) < profile.mode().gpu_max_mhz
    assert min(c for _, _, c in cool.timeline) == profile.mode().gpu_max_mhz
    assert hot.latency_s.mean() > cool.latency_s.mean() * 1.05
    assert max(t for _, t, _ in hot.timeline) > fast.thermal.trip_c


def test_clock_cap_slows_compute_bound_steps(profile, fake_model):
    big = fake_model(layers=4, d=2048, exits=(1, 2, 3), vision_tokens=512, prompt=64)
    plan = build_plan(
        "nav-step", big, WorkloadOptions(steps=20, exit_layers=(1, 2, 3), exit_probs=(0, 0, 0))
    )
    full = latencies(big, plan, profile, thermal=False, jitter=0.0)
    capped = latencies(big, plan, profile, thermal=False, jitter=0.0, clock_cap=0.8)
    ratio = capped.mean() / full.mean()
    assert 1.1 < ratio < 1300 / 1020 + 0.01  # cap snaps to the 1020 MHz step


def test_exit_is_cheaper_and_mean_is_the_mixture(model, profile):
    plan = nav_plan(model, steps=2000)
    lat = latencies(model, plan, profile, thermal=False, jitter=0.0)
    per_route = [lat[plan.step_routes == r] for r in range(len(EXITS) + 1)]
    for samples in per_route:  # no noise: one latency per route
        assert np.ptp(samples) < 1e-12
    costs = [s[0] for s in per_route]
    assert costs == sorted(costs)  # exiting at layer 2 is cheapest, full depth dearest
    freq = np.bincount(plan.step_routes, minlength=4) / plan.steps
    np.testing.assert_allclose(freq, [*PROBS, 1 - sum(PROBS)], atol=0.035)
    assert lat.mean() == pytest.approx(float(np.dot(freq, costs)), rel=1e-12)


@pytest.mark.parametrize("runtime", ["tensorrt", "torch-eager", "mlc"])
def test_detailed_mode_matches_fast_mode(model, profile, runtime):
    plan = nav_plan(model, steps=30)
    quiet = dict(runtime=runtime, thermal=False, jitter=0.0)
    fast = latencies(model, plan, profile, **quiet)
    slow = latencies(model, plan, profile, detailed=30, **quiet)
    np.testing.assert_allclose(slow, fast, rtol=1e-9)
    noisy = dict(runtime=runtime, cpu_load=0.6, seed=3)  # same draws in both modes
    np.testing.assert_allclose(
        latencies(model, plan, profile, detailed=30, **noisy),
        latencies(model, plan, profile, **noisy),
        rtol=1e-9,
    )


def test_eager_starves_gpu_when_cpu_is_slow(model, profile):
    """At the 15W mode's 1.1 GHz CPU eager launch time, not the GPU, sets the latency."""
    plan = build_plan("llm-decode", model, WorkloadOptions(steps=2, new_tokens=8))
    sim = Simulator(
        model,
        plan,
        SimConfig(
            profile=profile, power_mode="15W", runtime="torch-eager", thermal=False, jitter=0.0
        ),
    )
    units = sim.pricer.units(1, sim.state.clock_mhz, 1.0)
    assert units.cpu_s.sum() > units.gpu_s.sum()  # the host is the bottleneck ...
    assert units.finish_s(1.0) == pytest.approx(
        units.host_s + units.cpu_s.sum() + units.gpu_s[-1], rel=1e-9
    )  # ... GPU waits


def test_trace_is_valid_chrome_json(model, profile, tmp_path):
    plan = nav_plan(model, steps=5)
    out = tmp_path / "trace.json"
    result = emulate(model, plan, SimConfig(profile=profile, cpu_load=0.3), trace_out=str(out))
    trace = json.loads(out.read_text())
    events = [e for e in trace["traceEvents"] if e["ph"] == "X"]
    gpu = [e for e in events if e["tid"] == 2]
    route = plan.routes[plan.step_routes[0]]
    expected = sum(
        sum(
            k.kind != "view"
            for k in model.kernels(
                p.segment, seq=p.seq, past=p.past, runtime=get_runtime("tensorrt")
            )
        )
        for i in route
        for p in plan.chunks[i].passes
    )
    assert len(gpu) == expected
    assert {e["args"]["segment"] for e in gpu} >= {"vision", "decoder"}
    assert any(e["name"].startswith("sync") for e in events)
    end = max(e["ts"] + e["dur"] for e in events)
    assert end == pytest.approx(result.latency_s[0] * 1e6, rel=1e-9)
    assert all(e["dur"] >= 0 for e in events)


def test_llm_decode_rates(model, profile):
    plan = build_plan(
        "llm-decode", model, WorkloadOptions(steps=3, prompt_tokens=16, new_tokens=32)
    )
    s = emulate(model, plan, SimConfig(profile=profile, runtime="mlc")).summary()
    assert s["decode_tokens_per_s"] > 0 and s["prefill_tokens_per_s"] > s["decode_tokens_per_s"]
    nav = emulate(model, nav_plan(model, steps=3), SimConfig(profile=profile)).summary()
    assert nav["decode_tokens_per_s"] is None and nav["prefill_tokens_per_s"] is None


def test_long_decode_interpolation_matches_exact_pricing(model, profile):
    """KV lengths between the priced ends give the same chunk cost as exact kernels."""
    plan = build_plan("llm-decode", model, WorkloadOptions(steps=1, new_tokens=20))
    sim = Simulator(model, plan, SimConfig(profile=profile, runtime="mlc", thermal=False))
    chunk = plan.chunks[7]
    p = chunk.passes[1]
    exact = KernelTable(
        model.kernels(p.segment, seq=p.seq, past=p.past, runtime=get_runtime("mlc"))
    )
    mixed = KernelTable(sim.pricer.kernels(p))
    mode = profile.mode()
    np.testing.assert_allclose(
        mixed.times_s(profile, mode, 1300.0), exact.times_s(profile, mode, 1300.0), rtol=1e-9
    )


@pytest.mark.parametrize(
    "bad",
    [
        dict(cpu_load=1.5),
        dict(cpu_load=float("nan")),
        dict(clock_cap=0.0),
        dict(period_ms=-1.0),
        dict(ambient_c=300.0),
    ],
)
def test_bad_sim_config(profile, bad):
    with pytest.raises(EmuError):
        SimConfig(profile=profile, **bad)


def test_mlc_stores_lm_head_in_the_precision(profile):
    """MLC quantizes the vocabulary projection; TensorRT/bitsandbytes keep it FP16. The rule is
    SegmentedModel's (real graphs here, not the fake): the kernels and the memory both follow it."""
    model = SegmentedModel.load(DECODE_GRAPHS / "tinyllama-1.1b")  # lm_head not tied to embed
    plan = build_plan("llm-decode", model, WorkloadOptions(steps=1, prompt_tokens=4, new_tokens=2))
    head = plan.chunks[0].passes[-1]
    weights, memory = {}, {}
    for runtime in ("mlc", "tensorrt"):
        cfg = SimConfig(profile=profile, runtime=runtime, precision="w4a16", thermal=False)
        pricer = Simulator(model, plan, cfg).pricer
        weights[runtime] = sum(k.weight_bytes for k in pricer.kernels(head))
        mem = plan_memory(model, plan, cfg.runtime, cfg.precision, cfg.nf4_kernel, profile)
        memory[runtime] = mem.weights_by_segment[head.segment]
    assert weights["tensorrt"] > 2 * 32000 * 2048  # vocab x hidden, FP16
    assert weights["mlc"] < 0.35 * weights["tensorrt"]
    assert memory == weights  # memory stores lm_head as the kernels read it


def test_control_period_idles_and_counts_misses(model, profile):
    plan = nav_plan(model, steps=50)
    quiet = dict(profile=profile, thermal=False, jitter=0.0)
    free = Simulator(model, plan, SimConfig(**quiet)).run().latency_s.copy()
    slow = Simulator(model, plan, SimConfig(period_ms=free.max() * 2e3, **quiet))
    rec = slow.run()
    np.testing.assert_allclose(rec.latency_s, free, rtol=1e-12)  # idle gaps do not add latency
    assert rec.metrics.misses == 0
    assert slow.env.now == pytest.approx(49 * free.max() * 2 + rec.latency_s[-1], rel=1e-9)
    tight = Simulator(model, plan, SimConfig(period_ms=free.mean() * 0.5e3, **quiet)).run()
    assert tight.metrics.misses > 0.9 * plan.steps


def test_energy_follows_depth(model, profile):
    plan = nav_plan(model, steps=400)
    rec = Simulator(model, plan, SimConfig(profile=profile, thermal=False, jitter=0.0)).run()
    by_route = [rec.energy_j[plan.step_routes == r].mean() for r in range(4)]
    assert by_route == sorted(by_route) and by_route[0] > 0
    mean_w = rec.energy_j.sum() / rec.latency_s.sum()
    assert profile.power.static_w < mean_w < 3 * profile.mode().power_budget_w


def test_steady_thermal_start_throttles_a_short_hot_run(fake_model):
    """45 C, passive, 200 steps: from cold the heatsink (minutes) barely warms and the clock
    stays at the cap; from the steady state of the same workload the run is throttled from step
    0 (a lower clock, a higher latency), and the 'not settled' warning is gone."""
    nx = load_profile("jetson-orin-nx-16gb")
    model = fake_model(layers=8, d=1024, exits=EXITS)
    plan = nav_plan(model)
    runs = {}
    for start in ("cold", "steady"):
        cfg = SimConfig(profile=nx, ambient_c=45.0, cooling="passive", thermal_start=start)
        runs[start] = emulate(model, plan, cfg)
    cold, steady = runs["cold"], runs["steady"]
    top = nx.mode().gpu_max_mhz
    assert {c for _, _, c in cold.timeline.rows()} == {top}
    assert max(c for _, _, c in steady.timeline.rows()) < top
    assert steady.metrics.latency.mean() > cold.metrics.latency.mean() * 1.1
    assert steady.timeline.rows()[0][1] > nx.thermal.release_c  # starts hot
    assert any("--thermal-start steady" in w for w in cold.warnings())
    assert not any("steady state" in w for w in steady.warnings())
    with pytest.raises(EmuError, match="needs the thermal model"):
        SimConfig(profile=nx, thermal=False, thermal_start="steady")
