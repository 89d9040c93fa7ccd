"""Bounded memory: streamed per-step metrics (exact, then a sketch of documented accuracy),
block-wise random draws equal to whole-run ones, decimated timelines, bounded sizes."""

from __future__ import annotations

import json
import math
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orin_emu.errors import EmuError
from orin_emu.profile import load_profile
from orin_emu.sim import SimConfig, Simulator
from orin_emu.workload import WorkloadOptions, build_plan

AGX = load_profile("jetson-agx-orin-64gb")


def whole_run_draws(seed, steps, chunks, sigma, p_hit):
    """What the simulator drew before it streamed: one (steps, chunks) array of each."""
    rng = np.random.default_rng([seed, 2])
    shape = (steps, chunks)
    jitter = rng.lognormal(0.0, sigma, size=shape) if sigma else np.ones(shape)
    return jitter, rng.random(shape) < p_hit, rng.random(shape)


@pytest.mark.parametrize("sigma", [0.01, 0.0])
@pytest.mark.parametrize("blocks", [(5000,), (1, 4096, 903), (2500, 2500)])
def test_block_draws_are_the_whole_run_draws(sigma, blocks):
    from orin_emu.sim import StepDraws

    steps, chunks = sum(blocks), 4
    draws = StepDraws(7, steps, chunks, sigma, 0.2)
    got = [np.concatenate(part) for part in zip(*(draws.block(n) for n in blocks), strict=True)]
    for mine, theirs in zip(got, whole_run_draws(7, steps, chunks, sigma, 0.2), strict=True):
        np.testing.assert_array_equal(mine, theirs)


def test_series_is_numpy_exactly_up_to_the_limit_then_streams():
    from orin_emu.stats import Series

    values = np.random.default_rng(0).lognormal(-1.0, 0.5, size=5000)
    exact = Series(exact=5000)
    for block in np.array_split(values, 7):
        exact.extend(block)
    assert exact.kept and exact.sum() == float(values.sum())
    p50, p95, p99 = np.percentile(values * 1e3, [50, 95, 99])
    assert exact.summary(1e3)["p95"] == float(p95) and exact.summary(1e3)["p99"] == float(p99)
    streamed = Series(exact=1000)
    for block in np.array_split(values, 7):
        streamed.extend(block)
    assert not streamed.kept and streamed.count == 5000
    with pytest.raises(EmuError, match="kept for up to 1000 steps"):
        streamed.values  # noqa: B018
    s = streamed.summary()
    assert s["min"] == values.min() and s["max"] == values.max()
    assert s["mean"] == pytest.approx(values.mean(), rel=1e-13)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(1e-6, 3600.0), min_size=2, max_size=400),
    st.integers(1, 50),
    st.integers(1, 8),
)
def test_sketch_quantiles_are_within_alpha_of_numpy(values, exact, pieces):
    """The documented accuracy: every streamed quantile within SKETCH_ALPHA of np.percentile."""
    from orin_emu.stats import SKETCH_ALPHA, Series

    data = np.asarray(values)
    series = Series(exact=exact)
    for block in np.array_split(data, pieces):
        series.extend(block)
    got = series.summary()
    for q in (50, 95, 99):
        want = float(np.percentile(data, q))
        assert abs(got[f"p{q}"] - want) <= SKETCH_ALPHA * want * (1 + 1e-9)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 5000))
def test_timeline_is_bounded_and_keeps_first_last_and_even_spacing(n):
    from orin_emu.stats import TIMELINE_POINTS, Timeline

    timeline = Timeline()
    rows = [(float(i), 20.0, 1300.0) for i in range(n)]
    for row in rows:
        timeline.append(row)
    picked = timeline.rows()
    assert len(timeline._kept) <= 2 * TIMELINE_POINTS + 1 and len(picked) <= TIMELINE_POINTS + 1
    if n:
        assert picked[0] == rows[0] and picked[-1] == rows[-1]
    stride = max(1, math.ceil(n / TIMELINE_POINTS))
    if n <= 2 * TIMELINE_POINTS:  # as the report thinned the full list before
        assert picked == rows[::stride] + ([rows[-1]] if (n - 1) % stride else [])
    gaps = {b[0] - a[0] for a, b in zip(picked[:-2], picked[1:-1], strict=False)}
    assert len(gaps) <= 1


def nav_sim(model, steps, **cfg) -> Simulator:
    opts = WorkloadOptions(steps=steps, exit_layers=(2, 4, 6), exit_probs=(0.3, 0.2, 0.1))
    plan = build_plan("nav-step", model, opts)
    return Simulator(model, plan, SimConfig(profile=AGX, **cfg))


def nav_run(model, steps, **cfg):
    return nav_sim(model, steps, **cfg).run()


def traced_peak(run) -> int:
    tracemalloc.start()
    try:
        run()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_memory_per_step_is_a_few_bytes_not_a_kilobyte(fake_model):
    """It grew ~0.9 KB per step (8.9 GB at 10^7 steps); now only the exact buffers grow (5 x
    8 bytes a step, up to EXACT_SAMPLES) and the plan's route per step (8 bytes)."""
    model = fake_model(layers=8, exits=(2, 4, 6))
    nav_run(model, 10, thermal=False)  # warm the pricer caches of the fake
    small = traced_peak(lambda: nav_run(model, 9_000, thermal=False))  # both: several blocks
    large = traced_peak(lambda: nav_run(model, 25_000, thermal=False))
    assert (large - small) / 16_000 < 100  # ~50 bytes now, ~650 (Python objects) before


def test_timeline_stays_bounded_over_long_emulated_time(fake_model):
    """One thermal sample per DVFS interval: 5 steps an hour apart are 72,000 samples."""
    sim = nav_sim(fake_model(layers=8, exits=(2, 4, 6)), 5, period_ms=3.6e6)
    rows = list(sim.run().timeline)
    assert sim.env.now / sim.thermal.interval_s > 50_000  # thermal samples taken
    assert len(rows) <= 201 and rows[-1][0] == sim.env.now  # TIMELINE_POINTS + the last row


def manifest_with(tmp_path, **changes):
    from orin_emu.manifest import FORMAT

    (tmp_path / "g.onnx").write_bytes(b"")
    m = {
        "format": FORMAT,
        "model": "m",
        "num_layers": 2,
        "tokens": {"prompt": 8},
        "segments": [{"name": "d", "role": "decoder", "onnx": "g.onnx", "layers": [1, 2]}],
    }
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps(m | changes))  # fmt: skip
    return path


@pytest.mark.parametrize(
    "changes, where",
    [
        ({"tokens": {"vision": 10**9}}, "tokens"),
        ({"tokens": {"prompt": True}}, "tokens"),
        ({"num_layers": 10**6}, "num_layers"),
    ],
)
def test_manifest_sizes_are_bounded(tmp_path, changes, where):
    from orin_emu.manifest import Manifest

    with pytest.raises(EmuError, match=where):
        Manifest.read(manifest_with(tmp_path, **changes))
