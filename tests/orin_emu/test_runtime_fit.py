"""Every calibration point (hardware microbenchmarks, power, end-to-end) within 10%; fixed
GPU costs per token in GPU cycles."""

from __future__ import annotations

import json

import pytest

from edgenav.cli import main


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("ORIN_EMU_CACHE", str(tmp_path_factory.mktemp("orin_emu_cache")))
    from orin_emu import runtime_fit  # noqa: F401  (registers the decode points)
    from orin_emu.calibration import calibration_report

    runtime_fit._model.cache_clear()
    yield calibration_report()
    mp.undo()


def test_every_point_within_ten_percent(report):
    ids = {row["id"] for row in report}
    assert {
        "llama-3.2-1b-w4a16-decode",
        "llama-3.2-3b-w4a16-decode",
        "tinyllama-1.1b-w4a16-decode",
        "llama-3-8b-trtllm-int4-context-512",
        "llama-3-8b-trtllm-int4-decode-512",
        "dram-read-bw",
        "bf16-gemm",
    } <= ids
    bad = {r["id"]: round(r["error_pct"], 2) for r in report if abs(r["error_pct"]) > 10.0}
    assert not bad


def test_runtime_fit_provenance():
    from orin_emu.calibration import calibration_points
    from orin_emu.runtime import get_runtime
    from orin_emu.runtime_fit import FIT_PATH, FITTED

    fit = json.loads(FIT_PATH.read_text())["runtimes"]
    for name, entry in fit.items():
        assert set(entry["params"]) <= set(FITTED)  # only the parameters nothing else pins
        assert set(entry["fitted_to"]) <= set(calibration_points())
        runtime = get_runtime(name)
        assert all(getattr(runtime, k) == v for k, v in entry["params"].items())
    assert get_runtime("mlc", fitted=False).token_us == 0.0  # the default is not the fit


def test_calibrate_command_prints_every_point(report, capsys):
    assert main(["calibrate"]) == 0
    out = capsys.readouterr().out
    for row in report:
        assert row["id"] in out
    assert "error %" in out and f"{len(report)} points" in out


def test_per_token_fixed_gpu_cost_grows_at_15w():
    """Launch latency and the fitted GPU gap are GPU cycles: at the 15W mode's 408 MHz a
    Llama-3.2-1B decode token pays 1300/408 x the fixed GPU time it pays at MAXN."""
    from orin_emu import runtime_fit
    from orin_emu.formats import get_format
    from orin_emu.hardware import KernelTable
    from orin_emu.pricing import ChunkPricer, PassKernels
    from orin_emu.profile import load_profile
    from orin_emu.runtime import get_runtime
    from orin_emu.workload import WorkloadOptions, build_plan

    model, runtime = runtime_fit._model("llama-3.2-1b"), get_runtime("mlc")
    assert runtime.gpu_gap_cycles > 0
    plan = build_plan("llm-decode", model, WorkloadOptions(steps=1, prompt_tokens=16, new_tokens=2))
    agx = load_profile("jetson-agx-orin-64gb")
    fixed = {}
    for name in ("MAXN", "15W"):
        mode = agx.mode(name)
        kernels = PassKernels(model, plan, runtime, get_format("w4a16"), "bnb")
        pricer = ChunkPricer(kernels, plan, agx, mode)
        total = 0.0
        for p in plan.chunks[1].passes:  # the decoded token
            pp = pricer.priced(p, mode.gpu_max_mhz)
            table = KernelTable(pp.kernels)
            launch = table.components_s(agx, mode, mode.gpu_max_mhz)[0]
            roofline = table.times_s(agx, mode, mode.gpu_max_mhz) - launch
            total += float(pp.time_s.sum() - roofline[pp.launched].sum())
        fixed[name] = total
    ratio = agx.mode("MAXN").gpu_max_mhz / agx.mode("15W").gpu_max_mhz
    assert fixed["15W"] / fixed["MAXN"] == pytest.approx(ratio, rel=1e-6)
