"""`edgenav emulate`'s outputs tell where the time goes and the truth about the run (issue 9):
the --breakdown roofline table, its plot, a readable multi-step trace, power against the mode's
budget, TOPS for integer math, the thermal-settling warning, --help and --version."""

from __future__ import annotations

import json
import re
from importlib.metadata import version
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from edgenav.cli import main
from orin_emu.formats import FORMATS
from orin_emu.profile import PROFILES_DIR, list_profiles, load_profile
from orin_emu.runtime import RUNTIMES
from orin_emu.workload import WORKLOADS

NANO = "jetson-orin-nano-8gb"
EAGER = ("--runtime", "torch-eager")  # one kernel per node: TensorRT fuses the Add into the GEMM


def big_gemm_onnx(path: Path) -> Path:
    """A 512x1024x1024 GEMM (compute-bound on every Orin) then a residual Add (memory-bound)."""
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((1024, 1024)).astype(np.float32), "fc.weight")
    nodes = [
        helper.make_node("MatMul", ["x", "fc.weight"], ["h"], name="node_MatMul_16"),
        helper.make_node("Add", ["h", "x"], ["y"], name="node_Add_17"),
    ]
    graph = helper.make_graph(
        nodes,
        "gemm",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 512, 1024])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 512, 1024])],
        [w],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)]), path)
    return path


@pytest.fixture(scope="module")
def graph(tmp_path_factory) -> Path:
    return big_gemm_onnx(tmp_path_factory.mktemp("graph") / "gemm.onnx")


def emulate(capsys, graph: Path, *extra: str, code: int = 0) -> tuple[str, str]:
    capsys.readouterr()
    argv = ["emulate", "--onnx", str(graph), "--profile", NANO, "--workload", "single-pass",
            "--steps", "4", *extra]  # fmt: skip
    assert main(argv) == code
    out = capsys.readouterr()
    return out.out, out.err


def summary(capsys, graph: Path, *extra: str) -> dict:
    return json.loads(emulate(capsys, graph, "--json", *extra)[0])


# -- --breakdown and --plot ----------------------------------------------------------------------
def test_breakdown_json_has_every_kernel_with_its_roofline(capsys, graph):
    """Old main: no --breakdown option (argparse error, exit 2)."""
    s = summary(capsys, graph, "--breakdown", *EAGER)
    rows = s["breakdown"]
    keys = {"name", "node", "segment", "layer", "flops", "bytes", "intensity", "bound", "time_s",
            "share"}  # fmt: skip
    assert rows and all(keys <= set(r) for r in rows)
    assert sum(r["share"] for r in rows) == pytest.approx(1.0)
    gemm = next(r for r in rows if r["node"] == "node_MatMul_16")
    add = next(r for r in rows if r["node"] == "node_Add_17")
    assert gemm["flops"] == pytest.approx(2 * 512 * 1024 * 1024)
    assert gemm["bound"] == "compute" and add["bound"] == "memory"
    assert gemm["intensity"] == pytest.approx(gemm["flops"] / gemm["bytes"])
    # the step's FLOPs, all of them in the table
    per_step = s["achieved_tflops"] * 1e12 * s["latency_ms"]["mean"] * 1e-3
    assert sum(r["flops"] for r in rows) == pytest.approx(per_step, rel=0.05)
    assert s["breakdown_layers"][0]["kernels"] == len(rows)
    assert s["roofline"]["dram_gbs"] == pytest.approx(load_profile(NANO).mode().dram_bw_gbs)


def test_breakdown_table_names_kernels_readably(capsys, graph):
    out, _ = emulate(capsys, graph, "--breakdown")
    assert "FLOP/B" in out and "bound" in out and "share" in out
    line = next(x for x in out.splitlines() if x.startswith("gemm#1"))
    assert "node_MatMul_16" in line and "compute" in line


def test_plot_writes_a_png_roofline(capsys, graph, tmp_path):
    png = tmp_path / "roof.png"
    out, _ = emulate(capsys, graph, "--breakdown", "--plot", str(png))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"roofline plot written to {png}" in out


def test_plot_without_breakdown_is_one_line_error(capsys, graph, tmp_path):
    _, err = emulate(capsys, graph, "--plot", str(tmp_path / "r.png"), code=2)
    assert err.count("\n") == 1 and "--breakdown" in err


# -- trace ---------------------------------------------------------------------------------------
def test_trace_has_readable_names_costs_and_n_steps(capsys, graph, tmp_path):
    """Old main: raw ONNX names, no FLOPs/bytes/bound, step 0 only, no --trace-steps."""
    trace = tmp_path / "t.json"
    emulate(capsys, graph, "--trace-out", str(trace), "--trace-steps", "3", *EAGER)
    data = json.loads(trace.read_text())
    gpu = [e for e in data["traceEvents"] if e["ph"] == "X" and e["cat"] == "gpu"]
    assert {e["args"]["step"] for e in gpu} == {0, 1, 2}
    assert data["otherData"]["steps"] == 3
    for e in gpu:
        assert not e["name"].startswith("node_") and e["args"]["node"].startswith("node_")
        assert {"flops", "bytes", "bound"} <= set(e["args"])
    assert {e["name"] for e in gpu} == {"gemm#1 single", "elementwise#1 single"}


def test_traced_run_prints_plain_json_power(capsys, graph, tmp_path):
    """Kernel-by-kernel steps carry numpy times: the power figures must still be plain JSON."""
    s = summary(capsys, graph, "--trace-out", str(tmp_path / "t.json"), "--period-ms", "5")
    assert isinstance(s["power_w"]["within_budget"], bool) and s["power_w"]["peak"] > 0


def test_trace_steps_beyond_the_run_is_an_error(capsys, graph, tmp_path):
    _, err = emulate(capsys, graph, "--trace-out", str(tmp_path / "t.json"), "--trace-steps",
                     "9", code=2)  # fmt: skip
    assert "--trace-steps 9: must be in [1, --steps 4]" in err and err.count("\n") == 1


# -- power, TOPS, thermal settling ----------------------------------------------------------------
def test_power_is_reported_against_the_mode_budget(capsys, graph):
    """Old main: average power was never printed nor checked."""
    s = summary(capsys, graph)
    pw = s["power_w"]
    assert 0 < pw["mean"] <= pw["peak"]
    assert pw["budget"] == load_profile(NANO).mode().power_budget_w and pw["within_budget"]
    assert pw["mean"] == pytest.approx(s["energy_mj_per_step"] / s["latency_ms"]["mean"])
    out, _ = emulate(capsys, graph)
    assert re.search(r"^power +mean [\d.]+ W +peak [\d.]+ W +\(within", out, re.M)


def test_power_over_budget_is_flagged(capsys, graph, tmp_path):
    """A profile whose modes allow 1 W: the run exceeds it and says so."""
    text = (PROFILES_DIR / f"{NANO}.toml").read_text()
    low = re.sub(r"power_budget_w = \{ value = [\d.]+", "power_budget_w = { value = 1.0", text)
    path = tmp_path / "low-budget.toml"
    path.write_text(low)
    out, _ = emulate(capsys, graph, "--profile", str(path))
    assert re.search(r"^WARNING +mean power [\d.]+ W exceeds the \S+ mode's budget of 1 W", out,
                     re.M)  # fmt: skip
    s = json.loads(emulate(capsys, graph, "--profile", str(path), "--json")[0])
    assert not s["power_w"]["within_budget"] and "exceeds" in s["warnings"][0]


@pytest.mark.parametrize("fmt", [f.name for f in FORMATS])
def test_integer_formats_report_tops(capsys, graph, fmt):
    """Old main: 'TFLOPS' whatever the precision."""
    unit = "TOPS" if FORMATS.get(fmt).int8_activations else "TFLOPS"
    s = summary(capsys, graph, "--precision", fmt)
    assert s["throughput_unit"] == unit
    out, _ = emulate(capsys, graph, "--precision", fmt)
    assert re.search(rf"^achieved +[\d.]+ {unit}$", out, re.M)


def test_short_run_warns_that_thermal_state_is_unsettled(capsys, graph):
    """Old main: 100 steps of a few ms never approach the heatsink's minutes, silently."""
    s = summary(capsys, graph)
    assert s["emulated_s"] < s["thermal_settle_s"]
    assert any("run more --steps" in w for w in s["warnings"])
    out, _ = emulate(capsys, graph)
    assert re.search(r"^WARNING +the run emulates .* run more --steps \(about \d+\)$", out, re.M)


def test_long_or_unmodelled_run_has_no_thermal_warning(capsys, graph):
    # 3 steps 1000 s apart: 2000 s emulated, past 3 heatsink time constants of the nano's fan
    long = summary(capsys, graph, "--steps", "3", "--period-ms", "1000000")
    assert long["emulated_s"] > long["thermal_settle_s"] and long["warnings"] == []
    off = summary(capsys, graph, "--no-thermal")
    assert off["thermal_settle_s"] is None and off["warnings"] == []


# -- --help and --version ------------------------------------------------------------------------
def help_text(capsys) -> str:
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main(["emulate", "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


def test_help_gives_defaults_choices_and_an_example(capsys):
    """Old main: no defaults, no choices for --power-mode/--cooling, no workloads, no examples."""
    text = help_text(capsys)
    flat = " ".join(text.split())
    assert "(default: tensorrt)" in flat and "(default: 100)" in flat
    assert ", ".join(RUNTIMES.names()) in flat
    for w in WORKLOADS:
        assert f"{w.name}: {w.description}" in text
    for name in list_profiles():
        prof = load_profile(name)
        line = next(x for x in text.splitlines() if x.strip().startswith(f"{name}:"))
        assert all(m in line for m in prof.power_modes)
        assert all(c in line for c in prof.thermal.r_c_per_w)
    assert "examples:" in text and "edgenav emulate --arch" in text


def test_every_emulate_option_has_help(capsys):
    text = help_text(capsys)
    options = re.findall(r"^  (--[a-z0-9-]+)(?: [A-Z_.0-9]+)?(.*)$", text, re.M)
    assert len(options) > 20
    blank = [opt for opt, rest in options if not rest.strip()]
    # an option whose help wrapped to the next line is followed by an indented line
    for opt in blank:
        after = text.split(opt, 1)[1].splitlines()[1]
        assert after.startswith(" " * 10) and after.strip(), f"{opt} has no help"


def test_version_comes_from_package_metadata(capsys):
    """Old main: `edgenav --version` was an argparse error."""
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"edgenav {version('edgenav-qe')}"
