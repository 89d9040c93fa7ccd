"""The orin_budget pytest plugin, exercised through pytester on the synthetic model."""

from __future__ import annotations

from pathlib import Path

import pytest

import orin_emu.sim  # noqa: F401  (import numpy/simpy once: pytester's inline runs unload new modules)
from orin_emu.errors import EmuError

pytest_plugins = ["pytester"]

FAKES = str(Path(__file__).with_name("conftest.py"))  # the shared FakeModel, loaded by path
HEADER = f"""
import importlib.util
import pytest
spec = importlib.util.spec_from_file_location("fakes", {FAKES!r})
fakes = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fakes)
MODEL = fakes.FakeModel(layers=8, exits=(2, 4, 6))
OPTS = dict(steps=50, exit_layers=(2, 4, 6), exit_probs=(0.5, 0.2, 0.1), thermal=False)
"""


def test_budget_marker_passes_and_fails(pytester):
    pytester.makepyfile(
        HEADER
        + """
@pytest.mark.orin_budget(MODEL, p95_ms=10_000, peak_memory_gb=64, **OPTS)
def test_generous():
    pass

@pytest.mark.orin_budget(MODEL, p95_ms=1e-6, profile="jetson-orin-nx-16gb", **OPTS)
def test_tight():
    pass
"""
    )
    result = pytester.runpytest("-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, failed=1)
    result.stdout.fnmatch_lines(["*orin_budget exceeded: p95_ms: emulated * > budget 1e-06*"])


def test_fixture_returns_the_summary(pytester):
    pytester.makepyfile(
        HEADER
        + """
def test_compare(orin_emulate):
    agx = orin_emulate(MODEL, profile="jetson-agx-orin-64gb", **OPTS)
    nano = orin_emulate(MODEL, profile="jetson-orin-nano-8gb", **OPTS)
    assert set(agx) >= {"latency_ms", "peak_memory_gb", "energy_mj_per_step", "exit_ratio"}
    assert nano["latency_ms"]["p95"] > agx["latency_ms"]["p95"]

def test_unknown_option(orin_emulate):
    with pytest.raises(ValueError, match="unknown option"):
        orin_emulate(MODEL, warp_drive=True)
"""
    )
    result = pytester.runpytest("-p", "no:cacheprovider")
    result.assert_outcomes(passed=2)


def test_budget_on_a_shipped_manifest(pytester, monkeypatch, tmp_path):
    """A real segment folder (the decode-calibration graphs orin_emu ships) by path."""
    import orin_emu

    monkeypatch.setenv("ORIN_EMU_CACHE", str(tmp_path / "cache"))
    folder = Path(orin_emu.__file__).parent / "data" / "decode_graphs" / "llama-3.2-1b"
    pytester.makepyfile(f"""
import pytest

@pytest.mark.orin_budget({str(folder)!r}, p95_ms=1000, workload="llm-decode", runtime="mlc",
                         precision="w4a16", steps=1, new_tokens=4, thermal=False)
def test_decode_fits():
    pass
""")
    pytester.runpytest("-p", "no:cacheprovider").assert_outcomes(passed=1)


def test_wrong_typed_options_are_refused_naming_the_key(fake_model):
    from orin_emu.pytest_plugin import emulate_summary

    model = fake_model(layers=8, exits=(2, 4, 6))
    cases = {
        "thermal": "no",  # a non-empty string is true: it was taken as thermal=True
        "exit_layers": 6,
        "cpu_load": float("nan"),
        "steps": 2.5,
        "runtime": 5,
        "exit_probs": ["a"],
    }
    for key, value in cases.items():
        with pytest.raises(EmuError, match=rf"^orin_emulate: {key}=.* is not a "):
            emulate_summary(model, **{key: value})
    good = emulate_summary(model, steps=5, exit_layers=[2], exit_probs=[0.5], thermal=False)
    assert good["steps"] == 5


def test_bad_budgets_are_refused_naming_the_key(pytester):
    pytester.makepyfile(
        HEADER
        + """
@pytest.mark.orin_budget(MODEL, p95_ms=float("nan"), **OPTS)
def test_nan():
    pass

@pytest.mark.orin_budget(MODEL, p95_ms="fast", **OPTS)
def test_text():
    pass

@pytest.mark.orin_budget(MODEL, peak_memory_gb=-1, **OPTS)
def test_negative():
    pass
"""
    )
    result = pytester.runpytest("-p", "no:cacheprovider")
    result.assert_outcomes(failed=3)
    result.stdout.fnmatch_lines(["*orin_budget: p95_ms=nan must be a finite number >= 0*"])
    result.stdout.fnmatch_lines(["*orin_budget: p95_ms='fast' must be a finite number >= 0*"])
    result.stdout.fnmatch_lines(["*orin_budget: peak_memory_gb=-1 must be*"])
