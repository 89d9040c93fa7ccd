"""The orin_budget plugin as a user meets it (pytester): models by architecture, config.json
or variant name; one-line failures; JUnit properties; budgets TOML files as tests."""

from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
from importlib.metadata import entry_points
from pathlib import Path

import pytest

import edgenav.emu_sources  # noqa: F401  (pytester's inline runs unload modules imported in them)
import edgenav.model.export  # noqa: F401  (torch: imported once, not per inline run)
import orin_emu.sim  # noqa: F401
from edgenav.commands.emulate import add_arguments
from orin_emu.workload import DEFAULT_STEPS

pytest_plugins = ["pytester"]

CONFIGS = Path(edgenav.emu_sources.__file__).parent / "configs"
PROFILES = Path(__file__).resolve().parents[1] / "profiles"
NANO = 'precision="nf4", steps=3, thermal=False'
# Llama-2-70B in FP16 holds 138 GB of weights: no Orin module has that memory
HUGE = 'arch="llama-2-70b", precision="fp16", workload="llm-decode", new_tokens=2, steps=2'


@pytest.fixture(scope="module", autouse=True)
def _exports():
    """Export here, before any inline run: torch's ONNX exporter fails once an inline run has
    unloaded the modules it imported; the inline runs then find the (hermetic) cache warm."""
    from edgenav.emu_sources import variant_export
    from edgenav.model.arch_export import export_arch

    for arch in ("nano", "llama-2-70b"):
        export_arch(arch)
    variant_export("fp16", "nano")


def failure_lines(result, test: str) -> list[str]:
    """The lines pytest prints for one failed test (between its header and the next one)."""
    out = result.stdout.lines
    start = next(i for i, line in enumerate(out) if line.startswith("_") and f" {test} " in line)
    end = next(i for i in range(start + 1, len(out)) if out[i].startswith(("_", "=")))
    return [line for line in out[start + 1 : end] if line.strip()]


def test_arch_name_config_and_relative_paths(pytester):
    """Old plugin: arch= was an unknown option and paths were taken from the cwd."""
    sub = pytester.mkdir("sub")
    shutil.copy(CONFIGS / "nano.json", sub / "mine.json")
    shutil.copy(PROFILES / "jetson-orin-nano-8gb.toml", sub / "my-module.toml")
    (sub / "test_models.py").write_text(f"""
import pytest

@pytest.mark.orin_budget(arch="mine.json", profile="my-module.toml", p95_ms=10_000, {NANO})
def test_profile_file_next_to_the_test():
    pass

@pytest.mark.orin_budget(arch="nano", p95_ms=10_000, {NANO})
def test_builtin():
    pass

@pytest.mark.orin_budget(arch="mine.json", p95_ms=10_000, {NANO})
def test_config_next_to_the_test():
    pass

def test_fixture_resolves_from_the_test_folder(orin_emulate):
    s = orin_emulate(arch="mine.json", {NANO})
    assert s["inputs"]["model"] == "mine.json" and s["steps"] == 3
""")
    pytester.runpytest("sub", "-p", "no:cacheprovider").assert_outcomes(passed=4)


def test_variant_by_name_through_the_entry_point(pytester):
    """variant= is edgenav's: it reaches orin_emu through the orin_emu.model_sources seam."""
    names = [ep.value for ep in entry_points(group="orin_emu.model_sources")]
    assert names == ["edgenav.emu_sources"]
    pytester.makepyfile("""
import pytest

@pytest.mark.orin_budget(variant="fp16", scale="nano", peak_memory_gb=64, steps=2, thermal=False)
def test_variant():
    pass

@pytest.mark.orin_budget(variant="fp17", scale="nano", peak_memory_gb=64)
def test_typo():
    pass
""")
    result = pytester.runpytest("-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, failed=1)
    assert failure_lines(result, "test_typo") == [
        "variant='fp17': unknown; allowed: fp16, deer-vla, int8-ptq, gptq-4bit, static-qlora, "
        "edgenav-qe, only-dee"
    ]


def test_breach_is_one_line_naming_everything(pytester):
    pytester.makepyfile(f"""
import pytest

@pytest.mark.orin_budget(arch="nano", p95_ms=1e-6, profile="jetson-orin-nx-16gb",
                         power_mode="25W", {NANO})
def test_tight():
    pass
""")
    result = pytester.runpytest("-p", "no:cacheprovider")
    result.assert_outcomes(failed=1)
    (line,) = failure_lines(result, "test_tight")
    assert line.startswith("orin_budget exceeded: p95_ms: emulated ")
    assert line.endswith(
        "> budget 1e-06 (model nano, profile jetson-orin-nx-16gb, power mode 25W, "
        "workload nav-step)"
    )


def test_a_model_that_does_not_fit_fails_every_budget(pytester):
    """Old plugin: a generous latency budget passed though the weights exceed the DRAM."""
    pytester.makepyfile(f"""
import pytest

@pytest.mark.orin_budget({HUGE}, p95_ms=1e12, profile="jetson-orin-nano-8gb")
def test_latency():
    pass

@pytest.mark.orin_budget({HUGE}, energy_mj_per_step=1e12, profile="jetson-agx-orin-64gb")
def test_energy():
    pass
""")
    result = pytester.runpytest("-p", "no:cacheprovider")
    result.assert_outcomes(failed=2)
    for test in ("test_latency", "test_energy"):
        (line,) = failure_lines(result, test)
        assert line.startswith("does not fit: needs ") and "GB usable (model " in line


def test_mistyped_options_are_one_line(pytester):
    pytester.makepyfile(f"""
import pytest

@pytest.mark.orin_budget(arch="nano", p95_ms=10, stpes=3)
def test_option():
    pass

@pytest.mark.orin_budget(arch="nano", p95_ms=10, precision="nf5")
def test_precision():
    pass

@pytest.mark.orin_budget(arch="nano", model="x.onnx", p95_ms=10)
def test_two_models():
    pass

def test_fixture(orin_emulate):
    orin_emulate(arch="nano", profile="jetson-orin-nano-9gb", {NANO})

def test_not_ours():
    from orin_emu.errors import EmuError
    raise EmuError("a test of its own")
""")
    result = pytester.runpytest("-p", "no:cacheprovider")
    result.assert_outcomes(failed=5)
    assert len(failure_lines(result, "test_not_ours")) > 1  # keeps its traceback
    lines = {t: failure_lines(result, t) for t in ("test_option", "test_precision",
                                                    "test_two_models", "test_fixture")}  # fmt: skip
    assert all(len(v) == 1 for v in lines.values()), lines
    assert lines["test_option"][0].startswith("orin_emulate: unknown option(s) ['stpes']")
    assert "'nf5'" in lines["test_precision"][0]
    assert lines["test_two_models"][0].startswith("give the model as exactly one of model=")
    assert "jetson-orin-nano-9gb" in lines["test_fixture"][0]


def test_passing_tests_record_their_figures(pytester):
    pytester.makepyfile(f"""
import pytest

@pytest.mark.orin_budget(arch="nano", p95_ms=10_000, peak_memory_gb=64, {NANO})
def test_ok():
    pass
""")
    pytester.runpytest("-p", "no:cacheprovider", "--junitxml=out.xml").assert_outcomes(passed=1)
    props = {
        p.get("name"): p.get("value") for p in ET.parse(pytester.path / "out.xml").iter("property")
    }
    assert float(props["p95_ms"]) > 0 and float(props["peak_memory_gb"]) > 0
    assert props["budget_p95_ms"] == "10000.0" and props["model"] == "nano"
    assert props["profile"] == "jetson-agx-orin-64gb" and props["power_mode"] == "MAXN"


def test_budgets_toml_becomes_tests(pytester):
    sub = pytester.mkdir("ci")
    shutil.copy(CONFIGS / "nano.json", sub / "mine.json")
    (sub / "budgets.toml").write_text("""
[[budget]]
name = "roomy"
arch = "mine.json"
precision = "nf4"
steps = 3
p95_ms = 10000

[[budget]]
name = "tight"
arch = "nano"
profile = "jetson-orin-nano-8gb"
steps = 3
p95_ms = 0.001
""")
    (sub / "budgets-broken.toml").write_text("[[budget]]\narch = 'nano'\n")
    (sub / "other.toml").write_text("not = [a budgets file")
    result = pytester.runpytest("ci", "-p", "no:cacheprovider", "--continue-on-collection-errors")
    result.assert_outcomes(passed=1, failed=1, errors=1)
    (line,) = failure_lines(result, "tight")
    assert "p95_ms: emulated" in line and "profile jetson-orin-nano-8gb" in line
    result.stdout.fnmatch_lines(["*budgets-broken.toml*give at least one budget of*"])


def test_cli_and_plugin_default_to_the_same_steps():
    """Old code: the CLI emulated 100 steps, the plugin 200."""
    import argparse

    from orin_emu.pytest_plugin import emulate_summary

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.get_default("steps") == DEFAULT_STEPS
    summary = emulate_summary(arch="nano", thermal=False)
    assert summary["steps"] == DEFAULT_STEPS
